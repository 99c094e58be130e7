"""Issue 10.6: the same command on the same machine gives an identical report.json.

The tiny monitor is trained from scratch twice in the same workdir (a short run on synthetic
episodes), its operating point chosen on the validation split (``runs.calibrate_run``) and it
is evaluated on the test split (``offline.evaluate_split``, what ``launch.evaluate`` runs) each
time; ``operating_point.json`` and ``report.json`` must come out byte for byte the same. Both
passes run in this process (a fresh interpreter per pass would add ~20 s of imports each), so
a dependence on the interpreter itself (hash seeds) would not show here; the data order,
initialisation, training steps, checkpoint choice, calibration and metrics would. Cost: the
XLA compiles of both passes dominate, 200-240 s of CPU measured on the shared 2-core machine
under load (hence ``slow``).
"""

from __future__ import annotations

import os
import shutil

import pytest

from configs import monitor as monitor_configs
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from launch import monitor as launch
from rmjax import runs
from rmjax.data.config import DataConfig
from rmjax.evaluation import offline

TOTAL_STEPS = 6


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    splits = {"train": make_synthetic_episodes(4, T=(10, 12), image_size=32, seed=0),
              "validation": make_synthetic_episodes(3, T=(10, 12), image_size=32, seed=1, id_prefix="val"),
              "test": make_synthetic_episodes(3, T=(10, 12), image_size=32, seed=2, id_prefix="test")}
    return write_synthetic_dataset(tmp_path_factory.mktemp("repro_data"), splits=splits, image_size=32)


def _config(data_path):
    config = monitor_configs.get_config(f"tiny,data_path={data_path},total_steps={TOTAL_STEPS}")
    config.data.image_size = 32
    config.qwen.text_config.num_hidden_layers = 1
    config.num_devices = 1
    config.eval_every = TOTAL_STEPS // 2
    config.checkpoint_every = 1000
    config.tensorboard = False
    config.progress = False
    return config


def _train_calibrate_evaluate(data_path, workdir, out_dir):
    """One pass of the command; returns the bytes of operating_point.json and report.json."""
    for directory in (workdir, out_dir):
        shutil.rmtree(directory, ignore_errors=True)
    launch.train(_config(data_path), workdir)
    runs.calibrate_run(workdir)
    loaded = runs.load_monitor(workdir)
    data_config = offline.eval_data_config(DataConfig.from_dict(loaded.config.data), dataset_dir=data_path,
                                           split="test")
    offline.evaluate_split(loaded.predict_fn, data_config, out_dir, operating_point=runs.read_operating_point(workdir),
                           provenance={"checkpoint": workdir, "step": loaded.step, "method": loaded.method,
                                       "budget": "all", "seed": int(loaded.config.seed)},
                           plot=False, progress=False)
    with open(os.path.join(workdir, runs.OPERATING_POINT_FILE), "rb") as f:
        point = f.read()
    with open(os.path.join(out_dir, "report.json"), "rb") as f:
        report = f.read()
    return point, report


@pytest.mark.slow
def test_the_same_command_twice_gives_an_identical_report(dataset, tmp_path):
    workdir, out_dir = str(tmp_path / "run"), str(tmp_path / "eval")
    first = _train_calibrate_evaluate(dataset, workdir, out_dir)
    second = _train_calibrate_evaluate(dataset, workdir, out_dir)
    assert b'"num_episodes": 3' in first[1] and b'"operating_point"' in first[1]
    assert first[0] == second[0], "operating_point.json differs between two identical runs"
    assert first[1] == second[1], "report.json differs between two identical runs"
