"""Checkpoint checksums: a changed byte anywhere in a step's files is found and the step falls back.

``rmjax.train.checksums`` is checked on plain files; ``Checkpointer`` on small dict states
(every file of a step damaged in turn) and once through the toy training loop, whose resumed
metrics must equal an uninterrupted run's (exact: same code, batches a function of the step).
"""

from __future__ import annotations

import logging
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import toy_run as toy
from rmjax.train import checkpoint, checksums, metrics_writer

COMPARED = ("loss", "mse", "l1", "grad_norm", "learning_rate", "eval_loss")
MAX_FILES_DAMAGED = 24  # bounds the per-file loop (a dict state's step has ~11 files)


def _flip_byte(path) -> None:
    """XORs the middle byte of ``path`` with 1 (a single flipped bit, same size)."""
    with open(path, "r+b") as f:
        middle = os.path.getsize(path) // 2
        f.seek(middle)
        byte = f.read(1)[0]
        f.seek(middle)
        f.write(bytes([byte ^ 1]))


def test_manifest_names_the_first_changed_file(tmp_path):
    (tmp_path / "state" / "d").mkdir(parents=True)
    (tmp_path / "state" / "d" / "chunk").write_bytes(bytes(range(256)) * 40)
    (tmp_path / "data.json").write_text('{"next_batch": 4}')
    (tmp_path / "skipped").write_text("rewritten later")
    manifest = checksums.compute_manifest(str(tmp_path), exclude=("skipped",))
    assert sorted(manifest["files"]) == ["data.json", "state/d/chunk"]
    checksums.write_manifest(str(tmp_path), manifest)
    assert checksums.read_manifest(str(tmp_path)) == manifest
    assert checksums.first_mismatch(str(tmp_path), manifest) is None

    (tmp_path / "skipped").write_text("not covered")
    assert checksums.first_mismatch(str(tmp_path), manifest) is None
    _flip_byte(tmp_path / "state" / "d" / "chunk")
    assert checksums.first_mismatch(str(tmp_path), manifest).startswith("state/d/chunk has crc32c ")
    (tmp_path / "data.json").write_text('{"next_batch": 44}')
    assert checksums.first_mismatch(str(tmp_path), manifest) == "data.json has 18 bytes, 17 when saved"
    (tmp_path / "data.json").unlink()
    assert checksums.first_mismatch(str(tmp_path), manifest) == "data.json is missing"

    assert checksums.read_manifest(str(tmp_path / "state")) is None
    (tmp_path / checksums.MANIFEST_FILE).write_text('{"files": {"a": 1}, "algorithm": "crc32c"}')
    with pytest.raises(ValueError, match="checksums.json is not a checksum manifest"):
        checksums.read_manifest(str(tmp_path))


def _dict_state(step: int) -> dict:
    return {
        "params": {"kernel": jnp.full((64, 32), float(step)), "bias": jnp.arange(32.0) + step},
        "step": jnp.asarray(step, jnp.int32),
    }


@pytest.fixture(scope="module")
def _two_steps(tmp_path_factory):
    """A workdir with async-saved steps 1 and 2 of ``_dict_state`` (and a best step 2)."""
    workdir = tmp_path_factory.mktemp("checksummed")
    ckpt = checkpoint.Checkpointer(str(workdir), save_every=1, keep=3, best_metric="score", handle_sigterm=False)
    for step in (1, 2):
        assert ckpt.save(step, _dict_state(step), {"next_batch": step})
    assert ckpt.save_best(2, _dict_state(2)["params"], {"score": 1.0})
    ckpt.close()
    return workdir


def _files_of_step(step_dir) -> list[str]:
    """The step's non-empty item files (``state/...``, ``data/...``) and its checksums.json."""
    items = [os.path.relpath(os.path.join(root, name), step_dir).replace(os.sep, "/")
             for root, _, names in os.walk(step_dir) if root != str(step_dir) for name in names]
    manifest = [checksums.MANIFEST_FILE] if (step_dir / checksums.MANIFEST_FILE).exists() else []
    return sorted(name for name in items if os.path.getsize(step_dir / name) > 0) + manifest


def _largest_data_file(step_dir) -> str:
    """The biggest OCDBT data file: array chunks, which orbax reads back without any check."""
    return max((name for name in _files_of_step(step_dir) if "ocdbt.process_0/d/" in name),
               key=lambda name: os.path.getsize(step_dir / name))


# Orbax leaves an un-awaited coroutine behind when a restore fails ("Event loop is closed").
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_flipped_byte_in_any_file_of_a_step_falls_back(_two_steps, tmp_path, caplog):
    target = jax.eval_shape(lambda: _dict_state(0))
    step_files = _files_of_step(_two_steps / "checkpoints" / "2")
    assert any("ocdbt.process_0/d/" in name for name in step_files)
    assert "data/metadata" in step_files and len(step_files) <= MAX_FILES_DAMAGED

    for index, name in enumerate([None, *step_files]):
        workdir = tmp_path / str(index)
        shutil.copytree(_two_steps, workdir)
        if name is not None:
            _flip_byte(workdir / "checkpoints" / "2" / name)
        ckpt = checkpoint.Checkpointer(str(workdir), save_every=1, keep=3, handle_sigterm=False)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            restored, data_state = ckpt.restore_latest(target)
        ckpt.close()
        expected_step = 2 if name is None else 1
        assert data_state == {"next_batch": expected_step}, name
        np.testing.assert_array_equal(np.asarray(restored["params"]["bias"]), np.arange(32.0) + expected_step)
        if name is None:
            continue
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert any("step 2" in m and "falling back" in m and (name in m or name == checksums.MANIFEST_FILE)
                   for m in warnings), (name, warnings)
        assert not (workdir / "checkpoints" / "2").exists(), name
        assert len(os.listdir(workdir / "checkpoints_corrupt")) == 1, name


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_damaged_best_is_moved_aside(_two_steps, tmp_path, caplog):
    workdir = tmp_path / "run"
    shutil.copytree(_two_steps, workdir)
    params_target = jax.eval_shape(lambda: _dict_state(0)["params"])
    data_file = _largest_data_file(workdir / "best" / "2")
    _flip_byte(workdir / "best" / "2" / data_file)

    ckpt = checkpoint.Checkpointer(str(workdir), save_every=1, best_metric="score", handle_sigterm=False)
    assert ckpt.best_value() == 1.0
    with caplog.at_level(logging.WARNING):
        assert ckpt.restore_best(params_target) is None
    assert any("best checkpoint step 2" in r.getMessage() and data_file in r.getMessage() for r in caplog.records)
    assert not (workdir / "best" / "2").exists() and len(os.listdir(workdir / "best_corrupt")) == 1
    assert ckpt.best_value() is None
    assert ckpt.save_best(3, _dict_state(3)["params"], {"score": 0.5})  # a new best is written again
    best_step, params = ckpt.restore_best(params_target)
    assert best_step == 3
    np.testing.assert_array_equal(np.asarray(params["bias"]), np.arange(32.0) + 3)
    ckpt.close()


def _records_by_step(workdir) -> dict[int, dict]:
    records = metrics_writer.read_metrics(os.path.join(workdir, metrics_writer.METRICS_FILE))
    return {r["step"]: r for r in records}


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_resume_past_damaged_steps_reproduces_uninterrupted_run(tmp_path, caplog):
    """A run killed after saving step 12, whose steps 12 and 8 then get one flipped byte each,
    resumes from 4 and logs what an uninterrupted run logs."""
    config = toy.get_config()
    config.total_steps, config.checkpoint_every, config.keep_checkpoints = 16, 4, 4
    reference_dir, damaged_dir = tmp_path / "reference", tmp_path / "damaged"
    toy.train(config, str(reference_dir))
    shutil.copytree(reference_dir, damaged_dir)
    shutil.rmtree(damaged_dir / "checkpoints" / "16")  # killed before step 16 was saved
    for step in (12, 8):
        step_dir = damaged_dir / "checkpoints" / str(step)
        _flip_byte(step_dir / _largest_data_file(step_dir))

    with caplog.at_level(logging.INFO):
        toy.train(config, str(damaged_dir))
    messages = [r.getMessage() for r in caplog.records]
    assert any("resumed from step 4" in m for m in messages), messages
    assert sum("checksum mismatch" in m and "falling back" in m for m in messages) == 2
    assert len(os.listdir(damaged_dir / "checkpoints_corrupt")) == 2

    reference, resumed = _records_by_step(reference_dir), _records_by_step(damaged_dir)
    assert sorted(resumed) == sorted(reference) == list(range(1, 17))
    for step_number in range(5, 17):
        for name in COMPARED:
            if name in reference[step_number]:
                assert resumed[step_number][name] == reference[step_number][name], (step_number, name)


def test_restore_params_of_a_damaged_step_names_the_file(_two_steps, tmp_path):
    workdir = tmp_path / "run"
    shutil.copytree(_two_steps, workdir)
    data_file = _largest_data_file(workdir / "checkpoints" / "2")
    _flip_byte(workdir / "checkpoints" / "2" / data_file)
    ckpt = checkpoint.Checkpointer(str(workdir), save_every=1, handle_sigterm=False)
    params_target = jax.eval_shape(lambda: _dict_state(0)["params"])
    np.testing.assert_array_equal(np.asarray(ckpt.restore_params(1, params_target)["bias"]), np.arange(32.0) + 1)
    with pytest.raises(ValueError, match=f"checkpoints/2 is damaged \\(checksum mismatch: {data_file} has crc32c"):
        ckpt.restore_params(2, params_target)
    ckpt.close()
