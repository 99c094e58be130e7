"""Every user path goes through the filesystem layer (``rmjax.paths``, ``etils.epath``).

A test-only scheme, ``rmjaxtest://``, is registered with epath: its backend maps
``rmjaxtest://a/b`` onto ``<tmp>/mapped/a/b`` and its paths print as the URI, so any code that
bypasses epath (``open``, ``os.makedirs``, ``os.path.abspath`` on the string) writes a
``rmjaxtest:`` folder into the current directory instead. The runs below work in a fresh, empty
current directory with their workdirs and outputs under the scheme and fail if anything appears
there, or anywhere in the test's temporary directory outside the mapped one.

Two libraries have their own I/O beside epath, as for ``gs://``: orbax writes array data through
TensorStore (whose native GCS driver takes ``gs://``) and ``tf.summary`` through TensorFlow's
filesystems. The scheme stands in for those drivers: TensorStore's path normaliser and
``tf.summary.create_file_writer`` are wrapped to map it onto the same directory, and the
wrapper of the latter records the logdir it was given (the URI, intact). No test here names a
cloud bucket, starts a cloud client or touches the network.
"""

from __future__ import annotations

import json
import os
import shutil

import cv2
import jax
import numpy as np
import pytest
import tensorflow as tf
from etils import epath
from etils.epath import backend as epath_backend
from etils.epath import gpath
from orbax.checkpoint._src.serialization import tensorstore_utils

from configs import monitor as monitor_configs
from configs import pretrain as pretrain_configs
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset
from launch import export as launch_export
from launch import monitor as launch_monitor
from launch import pretrain as launch_pretrain
from rmjax import logs, paths, runs
from rmjax.data.config import DataConfig
from rmjax.data.reader import EpisodeSource
from rmjax.evaluation import offline
from rmjax.orchestrator import filmstrip
from rmjax.serve import bundle as bundle_lib
from rmjax.serve.bundle import load_bundle
from rmjax.train import checkpoint, metrics_writer

import toy_run
from tiny_tokenizer import save_tiny_tokenizer

SCHEME = "rmjaxtest"
PREFIX = SCHEME + "://"


class MappedBackend(epath_backend.Backend):
    """epath's local backend with every ``rmjaxtest://`` path mapped under ``root``."""

    root: str | None = None
    _os = epath_backend.os_backend

    def local(self, path) -> str:
        text = os.fspath(path)
        if self.root is None or not text.startswith(PREFIX):
            raise AssertionError(f"the mapped backend got {text!r} (root {self.root})")
        return os.path.join(self.root, text[len(PREFIX):])

    def uri(self, local) -> str:
        relative = os.path.relpath(os.fspath(local), self.root)
        return PREFIX + ("" if relative == "." else relative)

    def open(self, path, mode):
        return self._os.open(self.local(path), mode)

    def exists(self, path):
        return self._os.exists(self.local(path))

    def isdir(self, path):
        return self._os.isdir(self.local(path))

    def listdir(self, path):
        return self._os.listdir(self.local(path))

    def glob(self, path):
        return [self.uri(found) for found in self._os.glob(self.local(path))]

    def walk(self, top, *, top_down=True, on_error=None):
        for root, dirs, files in self._os.walk(self.local(top), top_down=top_down, on_error=on_error):
            yield self.uri(root), dirs, files

    def makedirs(self, path, *, exist_ok=False, mode=None):
        self._os.makedirs(self.local(path), exist_ok=exist_ok, mode=mode)

    def mkdir(self, path, *, exist_ok=False, mode=None):
        self._os.mkdir(self.local(path), exist_ok=exist_ok, mode=mode)

    def rmtree(self, path):
        self._os.rmtree(self.local(path))

    def remove(self, path):
        self._os.remove(self.local(path))

    def rename(self, path, dst):
        self._os.rename(self.local(path), self.local(dst))

    def replace(self, path, dst):
        self._os.replace(self.local(path), self.local(dst))

    def copy(self, path, dst, overwrite):
        self._os.copy(self.local(path), self.local(dst), overwrite)

    def stat(self, path):
        return self._os.stat(self.local(path))


BACKEND = MappedBackend()


@epath.register_path_cls(PREFIX)
class MappedPath(gpath.PosixGPath):
    """``rmjaxtest://a/b``: kept as ``/rmjaxtest/a/b`` parts, printed as the URI (as epath's gs://)."""

    def __new__(cls, *parts):
        joined = "/".join(os.fspath(part) for part in parts)
        if joined.startswith(PREFIX):
            return super().__new__(cls, f"/{SCHEME}/{joined[len(PREFIX):]}")
        return super().__new__(cls, *parts)

    @property
    def _uri_scheme(self):
        return SCHEME if len(self.parts) >= 2 and self.parts[:2] == ("/", SCHEME) else None

    @property
    def _backend(self):
        return BACKEND


def _files_under(directory) -> set[str]:
    return {os.path.relpath(os.path.join(root, name), directory)
            for root, _, names in os.walk(directory) for name in names}


@pytest.fixture
def mapped(tmp_path, monkeypatch):
    """The scheme mapped onto ``tmp_path/mapped``, run from the empty ``tmp_path/cwd``; after the
    test nothing may be in the current directory nor beside ``mapped``. Yields the mapped
    directory and the logdirs ``tf.summary.create_file_writer`` was given."""
    root, cwd = tmp_path / "mapped", tmp_path / "cwd"
    root.mkdir()
    cwd.mkdir()
    monkeypatch.setattr(BACKEND, "root", str(root))
    monkeypatch.chdir(cwd)
    normalize = tensorstore_utils._normalize_path  # TensorStore's own driver for the scheme (docstring)
    monkeypatch.setattr(tensorstore_utils, "_normalize_path", lambda path: normalize(
        BACKEND.local(path) if os.fspath(path).startswith(PREFIX) else path))
    logdirs = []
    create_file_writer = tf.summary.create_file_writer

    def mapped_file_writer(logdir, *args, **kwargs):
        logdirs.append(logdir)
        return create_file_writer(BACKEND.local(logdir), *args, **kwargs)

    monkeypatch.setattr(tf.summary, "create_file_writer", mapped_file_writer)
    yield root, logdirs
    assert not os.listdir(cwd), f"written to the current directory, bypassing epath: {_files_under(cwd)}"
    assert sorted(os.listdir(tmp_path)) == ["cwd", "mapped"], sorted(os.listdir(tmp_path))


def test_the_scheme_maps_and_bypasses_are_caught(mapped):
    root, _ = mapped
    path = paths.as_path(PREFIX + "a/b", "--out")
    assert str(path) == PREFIX + "a/b" and str(path.parent / "c") == PREFIX + "a/c" and not paths.is_local(path)
    paths.ensure_writable_dir(path, "--out")
    paths.write_text_atomic(path / "x.json", "{}")
    assert (root / "a" / "b" / "x.json").read_text() == "{}" and paths.relative_files(PREFIX + "a") == ["b/x.json"]
    os.makedirs(str(path), exist_ok=True)  # what a bypass does: a local folder named "rmjaxtest:"
    assert os.path.isdir(os.path.join("rmjaxtest:", "a", "b"))
    shutil.rmtree("rmjaxtest:")  # (the fixture's check would fail otherwise)


@pytest.mark.slow
def test_toy_run_checkpoints_metrics_logs_and_tensorboard_go_through_the_layer(mapped):
    """The real loop (orbax checkpoints with checksums, metrics.jsonl, TensorBoard, log.txt) on a
    workdir under the scheme, then resumed from it. ~20 s of CPU; 29-50 s wall on the loaded
    2-core machine."""
    root, logdirs = mapped
    workdir = PREFIX + "toy"
    config = toy_run.get_config()
    config.total_steps, config.checkpoint_every, config.eval_every, config.tensorboard = 4, 2, 0, True
    log_path = logs.setup(workdir)
    try:
        first = toy_run.train(config, workdir)
        config.total_steps = 6
        resumed = toy_run.train(config, workdir)
    finally:
        logs.setup(None, show_libraries=True)
    assert int(first.step) == 4 and int(resumed.step) == 6
    assert log_path == PREFIX + "toy/log.txt" and "checkpoint" in (root / "toy" / "log.txt").read_text()
    assert logdirs == [PREFIX + "toy/tensorboard"] * 2 and os.listdir(root / "toy" / "tensorboard")
    steps = [record["step"] for record in metrics_writer.read_metrics(PREFIX + "toy/metrics.jsonl")]
    assert steps == [1, 2, 3, 4, 5, 6]
    saved = sorted(os.listdir(root / "toy" / "checkpoints"))
    assert saved == ["4", "6"] and (root / "toy" / "checkpoints" / "6" / "checksums.json").is_file()
    assert checkpoint.parse_step_dir(PREFIX + "toy/checkpoints/6") == (PREFIX + "toy", "checkpoints", 6)


def test_closed_loop_filmstrips_are_written_through_the_layer(mapped, tmp_path_factory):
    """``filmstrip.write_image`` (launch.closed_loop's filmstrips) under the scheme: the bytes
    ``cv2.imwrite`` writes to a local file."""
    root, _ = mapped
    image = np.random.default_rng(0).integers(0, 256, (24, 40, 3), np.uint8)
    local = str(tmp_path_factory.mktemp("filmstrip") / "x.jpg")
    assert cv2.imwrite(local, image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    paths.as_path(PREFIX + "films").mkdir()
    filmstrip.write_image(PREFIX + "films/x.jpg", image)
    assert (root / "films" / "x.jpg").read_bytes() == open(local, "rb").read()


def test_a_remote_bundles_tokenizer_is_loaded_through_a_local_copy(mapped, tmp_path_factory):
    """transformers reads local files only: a bundle's ``tokenizer/`` under the scheme is copied
    to a temporary local directory first (``bundle._load_bundle_tokenizer``)."""
    root, _ = mapped
    local = tmp_path_factory.mktemp("tokenizer")
    expected = save_tiny_tokenizer(local)
    shutil.copytree(local, root / "bundle" / "tokenizer")
    loaded = bundle_lib._load_bundle_tokenizer(paths.as_path(PREFIX + "bundle/tokenizer"))
    assert loaded.encode("push the block") == expected.encode("push the block")


@pytest.mark.parametrize("path", ["foo://bucket/run", "gs:/bucket/run", "gs:"])
def test_a_path_no_backend_opens_is_an_error_naming_the_flag(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(paths.UnsupportedPathError, match=f"--workdir={path}: "):
        paths.as_path(path, "--workdir")
    with pytest.raises(SystemExit, match=f"FATAL: --workdir={path}: "):
        paths.exit_unless_writable(path, "--workdir")
    with pytest.raises(SystemExit, match=f"FATAL: --config.data.dataset_dir={path}: "):
        paths.exit_unless_supported(path, "--config.data.dataset_dir")
    with pytest.raises(paths.UnsupportedPathError, match="workdir="):
        checkpoint.Checkpointer(path, save_every=1, handle_sigterm=False)
    with pytest.raises(paths.UnsupportedPathError, match="dataset_dir="):
        EpisodeSource(path, "train")
    with pytest.raises(paths.UnsupportedPathError, match="no filesystem backend handles foo://|missing a slash"):
        runs.read_operating_point(path)
    assert not os.listdir(tmp_path)


def test_uris_stay_intact_and_local_paths_become_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # Pure string handling: building a path touches no backend (no client, no network).
    assert str(paths.as_path("gs://bucket/run")) == "gs://bucket/run" and not paths.is_local("gs://bucket/run")
    assert paths.as_path("run/eval") == epath.Path(str(tmp_path / "run" / "eval")) and paths.is_local("run")
    assert PREFIX in paths.known_schemes() and "gs://" in paths.known_schemes()


# --------------------------------------------------------------------------------------------
# The whole study under the scheme: pre-training, SFT, calibration, evaluation, export
# --------------------------------------------------------------------------------------------


def _pretrain_config(data_path):
    config = pretrain_configs.get_config("tiny")
    config.data.dataset_dir = data_path
    config.qwen.vision_config.depth = 1
    config.model.context_layers = config.model.predictor_layers = 1
    config.num_devices, config.total_steps, config.batch_size, config.optim.warmup_steps = 1, 1, 4, 0
    config.eval_every, config.checkpoint_every = 0, 1000
    config.tensorboard = config.progress = False
    return config


def _monitor_config(data_path):
    config = monitor_configs.get_config(f"tiny,data_path={data_path},total_steps=1")
    config.qwen.vision_config.depth = config.qwen.text_config.num_hidden_layers = 1
    config.num_devices, config.eval_every, config.checkpoint_every, config.optim.warmup_steps = 1, 1, 1000, 0
    config.tensorboard = config.progress = False
    return config


@pytest.fixture(scope="module")
def local_dataset(tmp_path_factory):
    """A labelled synthetic RLDS dataset on local disk: ``(root, dataset directory relative to it)``."""
    splits = {"train": make_synthetic_episodes(4, T=(10, 12), image_size=64, seed=0),
              "validation": make_synthetic_episodes(2, T=(10, 12), image_size=64, seed=1, id_prefix="val"),
              "test": make_synthetic_episodes(2, T=(10, 12), image_size=64, seed=2, id_prefix="test")}
    root = tmp_path_factory.mktemp("fs_layer_data")
    return root, os.path.relpath(write_synthetic_dataset(root, splits=splits, image_size=64), root)


@pytest.mark.slow
def test_pretrain_sft_calibrate_evaluate_export_under_the_scheme(mapped, local_dataset):
    """Data, runs, evaluation and bundle all under the scheme (``rmjaxtest://data/...`` is a copy
    of the local dataset); the fixture fails the test if any of it lands elsewhere. The XLA
    compiles dominate: 3.5-4 min of CPU, 510-530 s wall on the loaded 2-core machine."""
    root, _ = mapped
    shutil.copytree(local_dataset[0], root / "data")
    data = PREFIX + "data/" + local_dataset[1]

    stage1 = launch_pretrain.train(_pretrain_config(data), PREFIX + "stage1")
    assert stage1.finished and (root / "stage1" / "export" / "config.json").is_file()
    branch, document = runs.read_branch_export(PREFIX + "stage1/export")
    assert document["metadata"]["dataset"] == data and branch.has_context

    workdir = PREFIX + "monitor"
    trained = launch_monitor.train(_monitor_config(data), workdir)
    assert trained.finished and os.listdir(root / "monitor" / "best")
    (root / "monitor" / offline.HELD_OUT_PREDICTIONS_FILE).write_text("an earlier calibration's")
    point = runs.calibrate_run(workdir)
    assert runs.read_operating_point(workdir) == json.loads((root / "monitor" / "operating_point.json").read_text())
    assert not (root / "monitor" / offline.HELD_OUT_PREDICTIONS_FILE).exists()  # not this point's: removed
    again = runs.recalibrate_run(workdir)   # from the predictions it wrote, through the same filesystem layer
    assert (again["k"], again["n"]) == (point["k"], point["n"])
    assert again["threshold"] == pytest.approx(point["threshold"], abs=1e-6)
    assert again["provenance"]["predictions"] == PREFIX + "monitor/" + offline.CALIBRATION_PREDICTIONS_FILE

    loaded = runs.load_monitor(workdir)
    data_config = offline.eval_data_config(DataConfig.from_dict(loaded.config.data), dataset_dir=data, split="test")
    output = offline.evaluate_split(loaded.predict_fn, data_config, PREFIX + "eval", operating_point=point,
                                    provenance={"checkpoint": workdir}, plot=True, progress=False)
    assert output.report_path == PREFIX + "eval/report.json" and output.timeline_paths
    assert {"report.json", "predictions.csv", "detection_curve.png"} <= set(os.listdir(root / "eval"))
    assert (root / "eval" / "detection_curve.png").read_bytes()[:4] == b"\x89PNG"

    bundle_path = launch_export.export_checkpoint(workdir, PREFIX + "bundle")
    assert bundle_path == PREFIX + "bundle"
    bundle = load_bundle(bundle_path, batch_sizes=(1,))
    assert bundle.operating_point == again and bundle.path == PREFIX + "bundle"   # the run's point now
    assert not (root / "bundle" / ".verified.json").exists()  # remote bundles are hashed at every load
    assert jax.tree.leaves(bundle.params)
