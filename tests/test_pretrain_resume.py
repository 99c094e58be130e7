"""Stage 1 survives kill -9: ``python -m launch.pretrain`` killed after its step-2
checkpoint, then restarted, logs the same metrics as an uninterrupted run, bit for bit (CPU:
same code and XLA, the data stream and RNG restored at the step). Its own file so that
pytest-xdist runs it beside test_pretrain_train.py, not after it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from pretrain_tiny import TEST_OVERRIDES, write_tiny_dataset
from rmjax import runs
from rmjax.train import metrics_writer

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMPARED = ("loss", "loss_future", "loss_inv", "loss_mask", "grad_norm", "learning_rate")


@pytest.fixture(scope="module")
def data_path(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("rlds"))


def _start(workdir, data_path, cache_dir, **overrides):
    """``python -m launch.pretrain`` in a subprocess; the runs share a persistent XLA cache
    (the same program compiles once, not three times)."""
    flags = [f"--config.{name}={value}" for name, value in {
        **TEST_OVERRIDES, "data.dataset_dir": data_path, **overrides}.items()]
    env = dict(os.environ, PYTHONPATH=REPO, JAX_COMPILATION_CACHE_DIR=str(cache_dir),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    with open(os.path.join(workdir, "stderr.txt"), "a") as stderr:
        return subprocess.Popen(
            [sys.executable, "-m", "launch.pretrain", "--config=configs/pretrain.py:tiny",
             f"--workdir={workdir}", *flags],
            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=stderr,
        )


def _finish(process, workdir, timeout_s=300) -> int:
    try:
        return process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError((workdir / "stderr.txt").read_text()[-3000:])


def _logged(workdir) -> dict[int, dict]:
    path = os.path.join(workdir, metrics_writer.METRICS_FILE)
    records = metrics_writer.read_metrics(path) if os.path.exists(path) else []
    steps = [r["step"] for r in records]
    assert steps == sorted(set(steps)), f"duplicated or unordered steps: {steps}"
    return {r["step"]: r for r in records}


@pytest.mark.slow  # 227 s on 2 idle cores (2026-12-16): three launcher processes
def test_kill_9_then_resume_gives_the_uninterrupted_losses(data_path, tmp_path):
    total_steps = 12
    run_flags = dict(total_steps=total_steps, checkpoint_every=2, log_every=1, eval_every=4,
                     eval_batches=1, num_devices=1)
    cache_dir = tmp_path / "xla_cache"
    killed_dir, reference_dir = tmp_path / "killed", tmp_path / "reference"
    killed_dir.mkdir()
    reference_dir.mkdir()
    assert _finish(_start(reference_dir, data_path, cache_dir, **run_flags), reference_dir) == 0

    process = _start(killed_dir, data_path, cache_dir, **run_flags)
    deadline = time.monotonic() + 240
    while not ((killed_dir / "checkpoints" / "2").exists() and max(_logged(killed_dir), default=0) >= 3):
        assert process.poll() is None, (killed_dir / "stderr.txt").read_text()[-3000:]
        assert time.monotonic() < deadline, "timed out waiting for checkpoint 2 and step 3"
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    killed_at = max(_logged(killed_dir))
    assert process.returncode == -signal.SIGKILL and killed_at < total_steps, killed_at

    assert _finish(_start(killed_dir, data_path, cache_dir, **run_flags), killed_dir) == 0
    assert "resumed from step" in (killed_dir / "stderr.txt").read_text()
    reference, resumed_records = _logged(reference_dir), _logged(killed_dir)
    assert sorted(resumed_records) == sorted(reference) == list(range(1, total_steps + 1))
    for step_number, expected in reference.items():
        for name in COMPARED + ("eval_loss",):
            if name in expected:
                assert resumed_records[step_number][name] == expected[name], (step_number, name)
    assert all("eval_loss" in reference[s] for s in (4, 8, 12))
    for workdir in (killed_dir, reference_dir):
        branch, _ = runs.read_branch_export(str(workdir / "export"))
        assert branch.metadata["step"] == total_steps
