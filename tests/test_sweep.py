"""The study sweep: big_vision style hyper products expand into the paper's 10 runs and their commands."""

from __future__ import annotations

import collections
import os
import subprocess
import sys

import pytest

from launch import sweep
from launch.sweep import hyper

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STUDY = os.path.join(REPO, "configs", "study.py")
VARS = {"data": "/bench", "stage1": "/runs/pretrain"}


def test_hyper_combinators():
    assert hyper.sweep("a", [1, 2]) == [{"a": 1}, {"a": 2}]
    assert hyper.product([hyper.sweep("a", [1, 2]), hyper.fixed("b", "x"), hyper.sweep("c", [3, 4])]) == [
        {"a": 1, "b": "x", "c": 3}, {"a": 1, "b": "x", "c": 4}, {"a": 2, "b": "x", "c": 3},
        {"a": 2, "b": "x", "c": 4}]
    assert hyper.chainit([hyper.sweep("a", [1]), hyper.sweep("b", [2, 3])]) == [{"a": 1}, {"b": 2}, {"b": 3}]
    assert hyper.zipit([hyper.sweep("a", [1, 2]), hyper.sweep("b", [3, 4])]) == [{"a": 1, "b": 3}, {"a": 2, "b": 4}]
    with pytest.raises(ValueError, match="set by two sweeps"):
        hyper.product([hyper.fixed("a", 1), hyper.fixed("a", 2)])
    with pytest.raises(ValueError, match="different lengths"):
        hyper.zipit([hyper.sweep("a", [1, 2]), hyper.sweep("b", [3])])


def test_study_expands_into_the_papers_ten_runs(tmp_path):
    runs = sweep.expand(sweep.load_sweep_module(STUDY), str(tmp_path), VARS, python="python")
    assert len(runs) == 10  # 2 methods x 2 budgets x 2 seeds + pointwise x 1 budget x 2 seeds
    cells = collections.Counter((run.labels["method"], run.labels["budget"]) for run in runs)
    assert cells == {("robomonitor", "13"): 2, ("robomonitor", "25"): 2, ("qwen_temporal", "13"): 2,
                     ("qwen_temporal", "25"): 2, ("qwen_pointwise", "13"): 2}
    assert {run.labels["seed"] for run in runs} == {0, 1}
    names = [run.name for run in runs]
    assert names[0] == "robomonitor_b13_s0" and "qwen_pointwise_b13_s1" in names and len(set(names)) == 10
    assert all(run.workdir == str(tmp_path / run.name) for run in runs)


def test_study_commands(tmp_path):
    runs = sweep.expand(sweep.load_sweep_module(STUDY), str(tmp_path), VARS, python="python")
    by_name = {run.name: run for run in runs}
    ours, pointwise = by_name["robomonitor_b25_s1"], by_name["qwen_pointwise_b13_s0"]
    assert ours.train_command[:5] == ["python", "-m", "launch.sft", "--config=configs/sft.py:tiny",
                                      f"--workdir={tmp_path}/robomonitor_b25_s1"]
    assert "--config.data.label_budget=25" in ours.train_command and "--config.seed=1" in ours.train_command
    assert "--config.data.path=/bench/monitor/1.0.0" in ours.train_command
    assert "--config.init.pretrained_branch=/runs/pretrain/export" in ours.train_command
    assert "--config.init.pretrained_branch=" in pointwise.train_command  # the baselines start from the base VLM
    assert "--config.loss.pointwise=True" in pointwise.train_command
    assert ours.eval_command == ["python", "-m", "launch.evaluate", f"--checkpoint={tmp_path}/robomonitor_b25_s1",
                                 "--data=/bench/test/1.0.0", f"--out={tmp_path}/robomonitor_b25_s1/eval",
                                 "--method=robomonitor", "--budget=25", "--seed=1"]
    lines = sweep.command_lines(runs, str(tmp_path), "python")
    assert len(lines) == 11
    assert lines[0].startswith("python -m launch.sft ") and " && python -m launch.evaluate " in lines[0]
    assert lines[-1].startswith(f"python -m launch.evaluate --table --out={tmp_path} ")
    assert lines[-1].count("/eval") == 10


def test_each_point_configures_its_method_in_configs_sft(tmp_path):
    """Applied to configs/sft.py, a point's overrides give the method it is labelled with."""
    from configs import sft

    for run in sweep.expand(sweep.load_sweep_module(STUDY), str(tmp_path), VARS):
        config = sft.get_config("tiny")
        for key, value in run.overrides.items():
            *parents, leaf = key.split(".")[1:]
            node = config
            for parent in parents:
                node = node[parent]
            assert leaf in node, f"{key} is not a field of configs/sft.py"
            node[leaf] = value
        assert sft.method_name(config) == run.labels["method"], run.name
        assert config.data.label_budget == run.labels["budget"] and config.seed == run.labels["seed"]


def test_overrides_are_formatted_for_ml_collections():
    assert sweep.format_override("config.seed", 1) == "--config.seed=1"
    assert sweep.format_override("config.loss.pointwise", True) == "--config.loss.pointwise=True"
    assert sweep.format_override("config.data.cameras", ["corner", "corner4"]) == \
        "--config.data.cameras=('corner', 'corner4')"


def test_missing_variable_is_named(tmp_path):
    with pytest.raises(KeyError, match="--var stage1=..."):
        sweep.expand(sweep.load_sweep_module(STUDY), str(tmp_path), {"data": "/bench"})


def test_cli_prints_one_line_per_run(tmp_path):
    out = subprocess.run([sys.executable, "-m", "launch.sweep", f"--sweep={STUDY}", f"--workdir={tmp_path}",
                          "--var=data=/bench", "--var=stage1=/s", "--dry_run"], cwd=REPO, capture_output=True,
                         text=True, check=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 11 and all(line.startswith("python -m launch.") for line in lines)


def test_run_sequentially_skips_evaluated_runs_then_builds_the_table(tmp_path, monkeypatch):
    runs = sweep.expand(sweep.load_sweep_module(STUDY), str(tmp_path), VARS, python="python")
    done = runs[0]
    os.makedirs(os.path.dirname(done.report_path))
    open(done.report_path, "w").close()
    executed = []
    monkeypatch.setattr(sweep.subprocess, "run", lambda command, check, env: executed.append(command))
    path = sweep.run_sequentially(runs, str(tmp_path), "python")
    assert path == str(tmp_path / "table1.md")
    assert len(executed) == 2 * 9 + 1 and done.train_command not in executed
    assert executed[0] == runs[1].train_command and executed[1] == runs[1].eval_command
    assert executed[-1] == sweep.table_command(runs, str(tmp_path), "python")
