"""Config and output errors a person can read, before anything heavy starts (issue 14.5, 14.6).

The launchers run as a user runs them (``python -m launch.X``); each case gives a second,
later error too (no data, no checkpoint, no bundle), so the message proves which check came
first: the output / port / config check, before any model, data or bundle is touched.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import ml_collections
import pytest

from configs import common
from configs import pretrain as pretrain_configs
from rmjax import paths

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _launch(module: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", TF_CPP_MIN_LOG_LEVEL="2", JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


# ----------------------------------------------------------------------------- config errors


def test_override_problem_names_the_closest_fields_and_the_list_length():
    config = pretrain_configs.get_config("tiny")
    assert common.override_problem(config, "data.cameras") is None
    assert common.override_problem(config, "data.cameras[1]") is None
    typo = common.override_problem(config, "data.camras")
    assert "config.data has no field 'camras'" in typo and "Did you mean cameras" in typo
    past = common.override_problem(config, "data.cameras[2]")
    assert "config.data.cameras has 2 items" in past and "--config.data.cameras=a,b,c" in past
    assert "not a list" in common.override_problem(config, "total_steps[0]")
    assert "no field 'x'" in common.override_problem(ml_collections.ConfigDict({"a": {"b": 1}}), "a.x")


def test_schedule_with_warmup_not_before_total_steps_is_refused():
    config = pretrain_configs.get_config("tiny")
    config.optim.warmup_steps = config.total_steps
    with pytest.raises(ValueError, match=r"config.optim.warmup_steps=200 must be in \[0, config.total_steps=200\)"):
        common.check_schedule(config)
    config.optim.warmup_steps = config.total_steps - 1
    common.check_schedule(config)


@pytest.mark.parametrize("override, message", [
    ("--config.data.camras=a", "config.data has no field 'camras'. Did you mean cameras"),
    ("--config.data.cameras[2]=a", "set the whole list instead: --config.data.cameras=a,b,c"),
    ("--config.optim.warmup_steps=500", "config.optim.warmup_steps=500 must be in [0, config.total_steps=200)"),
])
def test_config_errors_from_the_command_line(tmp_path, override, message):
    workdir = tmp_path / "run"
    result = _launch("launch.pretrain", "--config=configs/pretrain.py:tiny", f"--workdir={workdir}", override)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "FATAL config error: " in result.stderr and message in result.stderr, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert not workdir.exists()  # refused while parsing flags: nothing was started


# ----------------------------------------------------------------------------- fail fast


def test_ensure_writable_and_new_dirs(tmp_path):
    assert paths.ensure_writable_dir(str(tmp_path / "a" / "b"), "--out") == str(tmp_path / "a" / "b")
    assert os.listdir(tmp_path / "a" / "b") == []  # the probe is gone
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(paths.OutputPathError, match=r"--out=.*file/sub: cannot write there"):
        paths.ensure_writable_dir(str(blocker / "sub"), "--out")
    with pytest.raises(paths.OutputPathError, match="exists and is not a directory"):
        paths.ensure_writable_dir(str(blocker), "--out")
    with pytest.raises(paths.OutputPathError, match="already exists"):
        paths.ensure_new_dir(str(tmp_path / "a"), "--out")
    assert paths.ensure_new_dir(str(tmp_path / "a"), "--out", overwrite=True) == str(tmp_path / "a")
    with pytest.raises(paths.OutputPathError, match="is empty"):
        paths.ensure_writable_dir("", "--workdir")


def test_launchers_check_their_outputs_first(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    unwritable = str(blocker / "out")
    cases = [
        ("launch.evaluate", [f"--checkpoint={tmp_path}/missing", f"--data={tmp_path}/missing", f"--out={unwritable}"]),
        ("launch.monitor", ["--config=configs/monitor.py:tiny", f"--workdir={unwritable}"]),
        ("launch.export", [f"--checkpoint={tmp_path}/missing", f"--out={tmp_path}"]),  # exists, no --overwrite
    ]
    for module, args in cases:
        result = _launch(module, *args)
        assert result.returncode != 0, (module, result.stderr[-2000:])
        last = result.stderr.strip().splitlines()[-1]
        assert last.startswith("FATAL: --"), (module, result.stderr[-2000:])
        assert ("cannot write there" in last) or ("already exists" in last), (module, last)


def test_calibrate_from_predictions_takes_no_data_and_names_what_is_missing(tmp_path):
    """``launch.calibrate --from_predictions`` reads the files of the last calibration: a data flag
    with it is a usage error, a run without those files an error saying to calibrate first."""
    (tmp_path / "config.json").write_text("{}")
    both = _launch("launch.calibrate", f"--checkpoint={tmp_path}", "--from_predictions", f"--conformal_data={tmp_path}")
    assert both.returncode != 0 and "it takes neither --conformal_data nor --batch_size" in both.stderr
    bare = _launch("launch.calibrate", f"--checkpoint={tmp_path}", "--from_predictions")
    last = bare.stderr.strip().splitlines()[-1]
    assert bare.returncode != 0 and last.startswith("FATAL: --checkpoint=") and "calibrate it first" in last, last


def test_serve_checks_its_port_before_loading_the_bundle(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        result = _launch("launch.serve", f"--bundle={tmp_path}/no_bundle", "--host=127.0.0.1", f"--port={port}")
    last = result.stderr.strip().splitlines()[-1]
    assert result.returncode != 0 and last.startswith(f"FATAL: --host=127.0.0.1 --port={port}: cannot listen"), \
        result.stderr[-2000:]
