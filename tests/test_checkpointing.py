"""Checkpoints and metrics logs that survive kill -9, SIGTERM and a damaged latest step.

The interrupted runs are ``tests/toy_run.py`` subprocesses (the toy model in the real loop,
``rmjax.train.loop``); the uninterrupted reference runs in-process through the same ``train``. Tolerance of the resume test: exact
(bit-equal losses on CPU: same code, same XLA, batches a pure function of the step).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import toy_run as toy
from rmjax import sharding
from rmjax.train import checkpoint, metrics_writer

TOY_SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "toy_run.py")
COMPARED = ("loss", "mse", "l1", "grad_norm", "learning_rate", "eval_loss")


def _start_toy(workdir, **overrides) -> subprocess.Popen:
    flags = [f"--config.{name}={value}" for name, value in overrides.items()]
    with open(os.path.join(workdir, "stderr.txt"), "a") as stderr:
        return subprocess.Popen(
            [sys.executable, TOY_SCRIPT, f"--workdir={workdir}", *flags],
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )


def _logged_steps(workdir) -> list[int]:
    path = os.path.join(workdir, metrics_writer.METRICS_FILE)
    return [r["step"] for r in metrics_writer.read_metrics(path)] if os.path.exists(path) else []


def _wait_for(predicate, process, what: str, timeout_s: float = 240.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if process.poll() is not None:
            raise AssertionError(f"toy run exited with {process.returncode} before {what}")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _finish(process, workdir, timeout_s: float = 120.0) -> int:
    try:
        return process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError(open(os.path.join(workdir, "stderr.txt")).read()[-3000:])


def _records_by_step(workdir) -> dict[int, dict]:
    records = metrics_writer.read_metrics(os.path.join(workdir, metrics_writer.METRICS_FILE))
    steps = [r["step"] for r in records]
    assert steps == sorted(set(steps)), f"duplicated or unordered steps in metrics.jsonl: {steps}"
    return {r["step"]: r for r in records}


def test_kill_9_then_resume_reproduces_uninterrupted_run(tmp_path):
    total_steps, save_every = 16, 4
    reference_dir, killed_dir = tmp_path / "reference", tmp_path / "killed"
    killed_dir.mkdir()

    process = _start_toy(killed_dir, total_steps=total_steps, checkpoint_every=save_every, step_sleep_s=0.3)
    checkpoint_4 = killed_dir / "checkpoints" / "4"
    _wait_for(lambda: checkpoint_4.exists() and max(_logged_steps(killed_dir), default=0) >= 6,
              process, "checkpoint 4 and step 6")
    process.send_signal(signal.SIGKILL)
    process.wait()
    killed_at = max(_logged_steps(killed_dir))
    assert killed_at < total_steps and process.returncode == -signal.SIGKILL

    resumed = _start_toy(killed_dir, total_steps=total_steps, checkpoint_every=save_every)
    assert _finish(resumed, killed_dir) == 0
    stderr = (killed_dir / "stderr.txt").read_text()
    assert "resumed from step" in stderr

    config = toy.get_config()
    config.total_steps, config.checkpoint_every = total_steps, save_every
    toy.train(config, str(reference_dir))

    reference, resumed_records = _records_by_step(reference_dir), _records_by_step(killed_dir)
    assert sorted(resumed_records) == sorted(reference) == list(range(1, total_steps + 1))
    for step_number, expected in reference.items():
        for name in COMPARED:
            if name in expected:
                assert resumed_records[step_number][name] == expected[name], (step_number, name)


def test_sigterm_saves_current_step_and_exits_cleanly(tmp_path):
    process = _start_toy(tmp_path, total_steps=1000, checkpoint_every=100, step_sleep_s=0.2)
    _wait_for(lambda: max(_logged_steps(tmp_path), default=0) >= 3, process, "step 3")
    process.send_signal(signal.SIGTERM)
    assert _finish(process, tmp_path) == 0
    stopped_at = max(_logged_steps(tmp_path))
    assert 3 <= stopped_at < 100
    assert sorted(int(d) for d in os.listdir(tmp_path / "checkpoints")) == [stopped_at]

    # The checkpoint restores to exactly that step (train() with nothing left to do).
    config = toy.get_config()
    config.total_steps = stopped_at
    assert int(toy.train(config, str(tmp_path)).step) == stopped_at


@pytest.fixture(scope="module")
def _trained_workdir(tmp_path_factory):
    """One toy run with synchronous checkpoints at steps 4 and 8, and its restore target."""
    workdir = tmp_path_factory.mktemp("trained")
    config = toy.get_config()
    config.total_steps, config.checkpoint_every, config.keep_checkpoints, config.async_save = 8, 4, 3, False
    toy.train(config, str(workdir))
    mesh = toy.make_mesh(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(None)):
        run = toy.build(config, mesh).run
    return workdir, run.abstract_state()


@pytest.fixture()
def toy_checkpoints(_trained_workdir, tmp_path):
    """A private copy of the trained workdir (tests damage it) and the restore target."""
    source, target = _trained_workdir
    workdir = tmp_path / "run"
    shutil.copytree(source, workdir)
    return workdir, target


def _state_files(step_dir):
    return [os.path.join(root, name) for root, _, names in os.walk(step_dir / "state") for name in names]


# Orbax leaves an un-awaited coroutine behind when a restore fails ("Event loop is closed").
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["truncate_data", "delete_manifest"])
def test_corrupt_latest_falls_back_to_previous(toy_checkpoints, damage, caplog):
    workdir, target = toy_checkpoints
    latest = workdir / "checkpoints" / "8"
    if damage == "truncate_data":
        data_files = [f for f in _state_files(latest) if f"ocdbt.process_0{os.sep}d{os.sep}" in f]
        assert data_files
        for path in data_files:
            os.truncate(path, os.path.getsize(path) // 2)
    else:
        os.remove(latest / "state" / "manifest.ocdbt")

    ckpt = checkpoint.Checkpointer(str(workdir), save_every=4, keep=3, handle_sigterm=False)
    with caplog.at_level(logging.WARNING):
        restored_state, data_state = ckpt.restore_latest(target)
    assert int(restored_state.step) == 4 and data_state == {"next_batch": 4}
    assert any("step 8" in r.getMessage() and "falling back" in r.getMessage() for r in caplog.records)
    assert not latest.exists() and len(os.listdir(workdir / "checkpoints_corrupt")) == 1
    # Training goes on from 4 and may write step 8 again.
    assert ckpt.save(8, restored_state, {"next_batch": 8}, force=True)
    ckpt.wait_until_finished()
    assert ckpt.latest_step() == 8
    ckpt.close()


def test_config_change_is_an_error_not_a_fallback(toy_checkpoints):
    workdir, target = toy_checkpoints
    wider = jax.tree.map(lambda leaf: leaf, target)
    kernel = wider.params["hidden"]["kernel"]
    wider.params["hidden"]["kernel"] = jax.ShapeDtypeStruct((32, 64), kernel.dtype, sharding=kernel.sharding)
    ckpt = checkpoint.Checkpointer(str(workdir), save_every=4, keep=3, handle_sigterm=False)
    with pytest.raises(ValueError, match=r"(?s)does not fit the model/optimizer of this config.*"
                                         r"mis-shaped  params/hidden/kernel: expected \(32, 64\), got \(32, 32\)"):
        ckpt.restore_latest(wider)
    assert sorted(os.listdir(workdir / "checkpoints")) == ["4", "8"]  # nothing moved aside
    ckpt.close()


def test_restore_params_reads_one_step_and_names_mismatches(toy_checkpoints):
    """``restore_params``: the params of ``checkpoints/<step>`` only; another step or tree is named."""
    workdir, target = toy_checkpoints
    ckpt = checkpoint.Checkpointer(str(workdir), save_every=4, keep=3, handle_sigterm=False)
    restored_state, _ = ckpt.restore_latest(target)
    params = ckpt.restore_params(8, target.params)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(params), jax.device_get(restored_state.params))
    assert not np.array_equal(np.asarray(ckpt.restore_params(4, target.params)["head"]["kernel"]),
                              np.asarray(params["head"]["kernel"]))
    with pytest.raises(FileNotFoundError, match=r"no checkpoint at step 5; saved steps: \[4, 8\]"):
        ckpt.restore_params(5, target.params)
    wider = jax.tree.map(lambda leaf: leaf, target.params)
    wider["head"]["kernel"] = jax.ShapeDtypeStruct((32, 9), np.float32)
    with pytest.raises(ValueError, match=r"(?s)8: the saved params do not match the model.*"
                                         r"mis-shaped  head/kernel: expected float32\(32, 9\), got float32\(32, 8\)"):
        ckpt.restore_params(8, wider)
    assert checkpoint.parse_step_dir(str(workdir / "checkpoints" / "8")) == (str(workdir), "checkpoints", 8)
    assert checkpoint.parse_step_dir(str(workdir / "best" / "3")) == (str(workdir), "best", 3)
    assert checkpoint.parse_step_dir(str(workdir)) is None
    ckpt.close()


def test_best_checkpoint_keeps_the_best_metric(toy_checkpoints):
    workdir, target = toy_checkpoints
    ckpt = checkpoint.Checkpointer(str(workdir), save_every=4, keep=3, best_metric="score", handle_sigterm=False)
    train_state, _ = ckpt.restore_latest(target)
    params = train_state.params
    assert ckpt.best_value() is None
    assert ckpt.save_best(10, params, {"score": 0.5, "loss": 1.0})
    assert not ckpt.save_best(20, params, {"score": 0.4})  # worse: not written
    shifted = jax.tree.map(lambda leaf: leaf + 1.0, params)
    assert ckpt.save_best(30, shifted, {"score": 0.7})
    ckpt.wait_until_finished()
    assert ckpt.best_value() == pytest.approx(0.7)
    assert sorted(os.listdir(workdir / "best")) == ["30"]
    best_step, best_params = ckpt.restore_best(target.params)
    assert best_step == 30
    np.testing.assert_array_equal(np.asarray(best_params["head"]["kernel"]), np.asarray(shifted["head"]["kernel"]))
    with pytest.raises(KeyError, match="score"):
        ckpt.save_best(40, params, {"loss": 0.1})
    ckpt.close()

    # On resume the stored best is read back from disk.
    reopened = checkpoint.Checkpointer(str(workdir), save_every=4, best_metric="score", handle_sigterm=False)
    assert reopened.best_value() == pytest.approx(0.7)
    assert not reopened.save_best(40, params, {"score": 0.6})
    reopened.close()


def test_metrics_writer_truncates_on_resume_and_writes_tensorboard(tmp_path):
    path = tmp_path / metrics_writer.METRICS_FILE
    writer = metrics_writer.MetricsWriter(str(tmp_path), total_steps=10, batch_size=4, progress=False)
    for step_number in range(1, 7):
        writer.write(step_number, {"loss": np.float32(1.0 / step_number), "learning_rate": 0.1})
    writer.close()
    with open(path, "a") as f:
        f.write('{"step": 7, "lo')  # torn last line of a killed run

    resumed = metrics_writer.MetricsWriter(str(tmp_path), total_steps=10, batch_size=4, resume_step=4, progress=False)
    record = resumed.write(5, {"loss": 0.5, "learning_rate": 0.1})
    resumed.close()
    records = metrics_writer.read_metrics(str(path))
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5]
    assert records[-1] == record and set(record) == {"step", "loss", "learning_rate", "examples_per_s"}
    assert json.loads(path.read_text().splitlines()[1])["loss"] == pytest.approx(0.5)

    import tensorflow as tf

    event_files = os.listdir(tmp_path / "tensorboard")
    assert event_files
    tags = {
        (value.tag, event.step)
        for name in event_files
        for event in tf.compat.v1.train.summary_iterator(str(tmp_path / "tensorboard" / name))
        for value in event.summary.value
    }
    assert {("loss", 1), ("loss", 6), ("learning_rate", 5), ("examples_per_s", 5)} <= tags


def test_relative_workdir_is_accepted(tmp_path, monkeypatch):
    """``--workdir=runs/x`` (relative, as the README's commands use) saves and restores."""
    monkeypatch.chdir(tmp_path)
    ckpt = checkpoint.Checkpointer("runs/relative", save_every=1, keep=1, handle_sigterm=False)
    train_state = {"w": jnp.arange(4.0)}
    assert ckpt.save(1, train_state, {"next_batch": 1}, force=True)
    ckpt.wait_until_finished()
    restored, data_state = ckpt.restore_latest(jax.eval_shape(lambda: train_state))
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.arange(4.0))
    assert data_state == {"next_batch": 1}
    assert (tmp_path / "runs" / "relative" / "checkpoints" / "1").is_dir()
    ckpt.close()
