"""A resumed run must keep its config (``rmjax.runs.check_resume_config``): what changed is listed."""

import json
import logging

import ml_collections
import pytest

from configs import common
from launch import check_config
from rmjax import runs


def _config(**changes):
    config = ml_collections.ConfigDict({
        "seed": 0, "progress": True, "total_steps": 800,
        "model": {"fusion_dropout": 0.5, "fusion_heads": 4},
        "data": {"cameras": ["corner4", "behindGripper"], "window": 8},
    })
    for key, value in changes.items():
        target = config
        *parents, leaf = key.split(".")
        for parent in parents:
            target = target[parent]
        target[leaf] = value
    return config


def _resumable(tmp_path, config):
    runs.write_run_config(tmp_path, config, runs.CONFIG_FILE)
    (tmp_path / "checkpoints" / "100").mkdir(parents=True)
    return tmp_path


def test_a_resumed_run_with_another_config_is_refused_naming_every_change(tmp_path):
    workdir = _resumable(tmp_path, _config())
    runs.check_resume_config(workdir, _config(), runs.CONFIG_FILE)                  # the same: resumes
    runs.check_resume_config(workdir, _config(progress=False), runs.CONFIG_FILE)    # how it reports: free
    changed = _config(**{"model.fusion_dropout": 0.0, "data.cameras": ["corner4"]})
    with pytest.raises(ValueError) as error:
        runs.check_resume_config(workdir, changed, runs.CONFIG_FILE)
    message = str(error.value)
    assert "model.fusion_dropout: 0.5 -> 0.0" in message
    assert "data.cameras: ['corner4', 'behindGripper'] -> ['corner4']" in message
    assert "--allow_config_change" in message and "total_steps" not in message
    added = _config()
    added.model.new_key = True
    with pytest.raises(ValueError, match=r"model.new_key: '\(absent\)' -> True"):
        runs.check_resume_config(workdir, added, runs.CONFIG_FILE)


def test_a_key_added_later_reads_as_the_value_older_runs_trained_with(tmp_path):
    """A config recorded before ``model.fuse_fail`` existed trained with the failure path fused:
    the current default (True) is no change, False is one; ``model.fusion_dropout`` recorded
    absent reads as 0.0, so small's 0.5 is a change."""
    workdir = _resumable(tmp_path, _config())
    recorded = runs._read_json(workdir / runs.CONFIG_FILE)
    del recorded["model"]["fusion_dropout"]
    (workdir / runs.CONFIG_FILE).write_text(json.dumps(recorded))
    later = _config(**{"model.fusion_dropout": 0.0})
    later.model.fuse_fail = True
    runs.check_resume_config(workdir, later, runs.CONFIG_FILE)
    later.model.fuse_fail = False
    with pytest.raises(ValueError, match=r"model.fuse_fail: True -> False"):
        runs.check_resume_config(workdir, later, runs.CONFIG_FILE)
    assert runs.config_changes(recorded, _config().to_dict()) == ["model.fusion_dropout: 0.0 -> 0.5"]


def test_allow_change_warns_and_a_fresh_workdir_is_not_checked(tmp_path, caplog):
    workdir = _resumable(tmp_path / "run", _config())
    with caplog.at_level(logging.WARNING):
        runs.check_resume_config(workdir, _config(seed=3), runs.CONFIG_FILE, allow_change=True)
    assert "seed: 0 -> 3" in caplog.text
    fresh = tmp_path / "fresh"                       # a recorded config but no checkpoint yet
    runs.write_run_config(fresh, _config(), runs.CONFIG_FILE)
    runs.check_resume_config(fresh, _config(seed=3), runs.CONFIG_FILE)
    (fresh / "checkpoints").mkdir()
    runs.check_resume_config(fresh, _config(seed=3), runs.CONFIG_FILE)   # an empty checkpoints/ neither
    runs.check_resume_config(tmp_path / "absent", _config(seed=3), runs.CONFIG_FILE)


def test_config_changes_compares_nested_values_and_tuples_as_lists():
    assert runs.config_changes({"a": {"b": [1, 2]}, "c": 1}, {"a": {"b": (1, 2)}, "c": 1}) == []
    assert runs.config_changes({"a": {"b": 1}}, {"a": {"b": 2}, "log_every": 5}) == ["a.b: 1 -> 2"]


def test_check_config_resolves_a_launcher_command_and_compares_it_with_the_recorded_config(tmp_path):
    """``launch.check_config`` (what ``launch.sweep`` asks before skipping a finished run): the
    command's config file, variant and overrides resolve as the launcher would; the same command
    gives no change, a changed override or default names its key, a run that recorded nothing
    gives ``record`` None, a command whose config does not resolve an error."""
    argv = ["--config=configs/monitor.py:tiny", f"--workdir={tmp_path}", "--config.seed=2",
            "--config.data.cameras=corner4,behindGripper"]
    config = common.resolve_config(argv)
    assert config.seed == 2 and list(config.data.cameras) == ["corner4", "behindGripper"]
    runs.write_run_config(tmp_path, config, runs.CONFIG_FILE)
    job = {"name": "run", "step": "train", "workdir": str(tmp_path), "argv": argv}
    assert check_config.check_job(job) == {"record": str(tmp_path / runs.CONFIG_FILE), "changes": [], "error": None}
    changed = check_config.check_job(dict(job, argv=[*argv, "--config.model.fusion_dropout=0.25",
                                                     "--config.progress=False"]))
    assert changed["changes"] == ["model.fusion_dropout: 0.0 -> 0.25"]      # progress: free to change
    assert check_config.check_job(dict(job, step="pretrain"))["record"] is None   # no pretrain_config.json
    broken = check_config.check_job(dict(job, argv=[*argv, "--config.model.no_such_key=1"]))
    assert broken["error"] and "no_such_key" in broken["error"]
    with pytest.raises(ValueError, match="records no config"):
        check_config.check_job(dict(job, step="evaluate"))
