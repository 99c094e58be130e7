"""A self-contained serving bundle of a trained monitor: export and verified loading.

``export_bundle`` writes (``BUNDLE/``)::

  metadata.json       format, versions (jax, jaxlib, flax, rmjax), source checkpoint, platforms,
                      each function's input/output signature, sha256 of every other file
  config.json         the training config, the stage-1 branch document, MonitorConfig, Qwen3-VL
                      (HF dict), method and step
  phases.json         the phase vocabulary (``schema.PHASES``, index order of phase_probs)
  preprocess.json     cameras (order), frame size, dtype/value range, normalisation mean/std,
                      patch/merge sizes, window H and context delta
  prompt.json         the token layout (``PromptLayout``) and the tokenizer kind
  tokenizer/          HF tokenizer files (kind "hf"), absent for the byte-level fallback
  params/             orbax: the monitor's params with the stage-2 LoRA merged into the kernels
  functions/<name>.jaxexport   ``jax.export``-serialised ``rmjax.serve.steps`` functions
                      (``stream_step``, ``window_step``; leading batch dimension symbolic)
  hf/                 optional (``hf=True``): the VLM (merged) as HF safetensors
  operating_point.json   optional: the run's calibrated alarm rule (``rmjax.evaluation.calibration``;
                      ``Bundle.operating_point``, the streaming monitor's ``alarm``)

``load_bundle(BUNDLE)`` checks every checksum first (a changed, missing or unlisted file is a
``BundleError`` naming it; after one full check a marker ``BUNDLE/.verified.json`` binds each
file's digest to its size, mtime, ctime and inode, so later loads hash only files whose stat
changed: a rewritten byte changes the ctime, which no ``touch`` can restore), deserialises the functions, restores the params into the
functions' own input signature and rebuilds the host-side prompt encoder. It never builds the
Flax model: everything computed on device runs through the deserialised functions.

Every file is written and read through ``rmjax.paths`` (``etils.epath``), so a bundle may live
at a URI (``gs://bucket/bundle``). The verified-once marker is kept for local bundles only: its
stat key needs ctime and inode, which an object store does not give, so a remote bundle is
hashed in full at every load. Exporting writes ``.bundle-<random>/`` beside ``out_dir`` and
renames it into place when complete (atomic on a local disk; an object store copies).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib.metadata
import json
import logging
import os
import tempfile
import uuid
from collections.abc import Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

import rmjax
from rmjax import paths
from rmjax.convert import save_hf_qwen3_vl
from rmjax.data import schema
from rmjax.evaluation import calibration
from rmjax.models.prompt import ByteTokenizer, HFTokenizer, PromptEncoder, PromptLayout
from rmjax.models.qwen3_vl.config import Qwen3VLConfig
from rmjax.models.qwen3_vl.preprocess import QWEN3_VL_IMAGE_MEAN, QWEN3_VL_IMAGE_STD
from rmjax.models.tokenizer import load_tokenizer, tokenizer_files

BUNDLE_FORMAT = "rmjax.serve.bundle/1"
METADATA_FILE = "metadata.json"
CONFIG_FILE = "config.json"
PHASES_FILE = "phases.json"
PREPROCESS_FILE = "preprocess.json"
PROMPT_FILE = "prompt.json"
OPERATING_POINT_FILE = "operating_point.json"
TOKENIZER_DIR = "tokenizer"
PARAMS_DIR = "params"
FUNCTIONS_DIR = "functions"
HF_DIR = "hf"
FUNCTION_SUFFIX = ".jaxexport"
VERIFIED_FILE = ".verified.json"   # the verified-once marker (not part of the bundle's checksums)
FUNCTIONS = ("stream_step", "window_step")
BATCH_SIZES = (1, 2, 4, 8, 16)     # the batch sizes a bundle compiles (a batch is padded up to one)


class BundleError(ValueError):
    """A bundle that is missing, tampered with or inconsistent (the message names the file)."""


def _rmjax_version() -> str:
    try:
        return importlib.metadata.version("rmjax")
    except Exception:  # not installed as a distribution (a source checkout)
        return getattr(rmjax, "__version__", "unknown")


def versions() -> dict[str, str]:
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "flax": flax.__version__,
            "rmjax": _rmjax_version(), "bundle_format": BUNDLE_FORMAT}


def sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with paths.as_path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _bundle_files(root: epath.Path) -> list[str]:
    """Every file under ``root`` except metadata.json and the marker, as sorted ``/``-joined relative paths."""
    return [relative for relative in paths.relative_files(root, (METADATA_FILE,))
            if not relative.startswith(VERIFIED_FILE.split(".json")[0])]


def _aval_text(aval) -> str:
    return f"{np.dtype(aval.dtype).name}{list(aval.shape)}"


def _signature(exported) -> dict[str, Any]:
    """Human-readable input/output signature of an ``Exported`` (params summarised)."""
    args, _ = jax.tree.unflatten(exported.in_tree, exported.in_avals)
    params_leaves = jax.tree.leaves(args[0])
    inputs = [jax.tree.map(_aval_text, arg) for arg in args[1:]]
    outputs = jax.tree.map(_aval_text, jax.tree.unflatten(exported.out_tree, exported.out_avals))
    return {"params": {"leaves": len(params_leaves), "elements": int(sum(np.prod(a.shape) for a in params_leaves))},
            "inputs": inputs, "outputs": outputs, "platforms": list(exported.platforms)}


def _plain(value):
    return value.to_dict() if hasattr(value, "to_dict") else value


def _image_hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, int):
        return image_size, image_size
    return tuple(int(n) for n in image_size)


def _write_json(path: epath.Path, value) -> None:
    path.write_text(json.dumps(value, indent=1, sort_keys=True))


def export_bundle(out_dir: str, *, model, encoder: PromptEncoder, params, config, branch_document=None,
                  method: str | None = None, step: int | None = None, source: str = "",
                  tokenizer_dir: str | None = None, hf: bool = False,
                  platforms=None, overwrite: bool = False, operating_point: Mapping[str, Any] | None = None) -> str:
    """Writes the bundle of a monitor (layout in the module docstring); returns its absolute path.

    Args:
      model, encoder: ``rmjax.models.monitor.monitor_from_config(config, branch_document)``.
      params: the monitor's unboxed params (with stage-2 LoRA leaves; they are merged here).
      config: the training ConfigDict (``configs/monitor.py``).
      branch_document: the stage-1 export's config.json (RoboMonitor), or None.
      method: the run's study method (``rmjax.runs.LoadedMonitor.method``, which also reads the
        copy of an ``init.vision_tower`` export's document); None: ``method_name(config,
        branch_document)``, enough for a run that starts from no stage-1 tower.
      step, source: provenance (the checkpoint's step and path).
      tokenizer_dir: HF tokenizer files to copy (None: the byte-level fallback).
      hf: also write the merged VLM as HF safetensors under ``hf/``.
      platforms: ``jax.export`` platforms, e.g. ``("cpu", "cuda")`` (None: the default backend).
      overwrite: replace an existing ``out_dir``.
      operating_point: the run's ``operating_point.json`` dict (copied into the bundle), or None.
    """
    # Export only: loading a bundle imports no training code (rmjax.serve.steps, rmjax.models.monitor).
    from rmjax.models.monitor import method_name
    from rmjax.serve import steps  # export only, see above

    out_dir = paths.as_path(out_dir, "out_dir")
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FileExistsError(f"{out_dir} exists and is not empty (pass overwrite=True / --overwrite)")
    image_hw = _image_hw(config.data.image_size)
    merged_model, merged_params = steps.merged_monitor(model, params)
    merged_params = jax.tree.map(np.asarray, merged_params)
    logging.info("exporting the monitor's step functions (jax.export, platforms %s)", platforms or "default")
    exported = steps.export_functions(merged_model, merged_params, image_hw, platforms=platforms)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = out_dir.parent / f".bundle-{uuid.uuid4().hex}"  # renamed into place when complete
    staging.mkdir()
    try:
        (staging / FUNCTIONS_DIR).mkdir()
        for name, function in exported.items():
            (staging / FUNCTIONS_DIR / (name + FUNCTION_SUFFIX)).write_bytes(function.serialize())
        with ocp.StandardCheckpointer() as checkpointer:
            checkpointer.save(staging / PARAMS_DIR, merged_params)
            checkpointer.wait_until_finished()

        qwen = merged_model.qwen_config
        vision = qwen.vision
        _write_json(staging / CONFIG_FILE, {
            "training_config": _plain(config), "branch_document": branch_document,
            "monitor": merged_model.config.to_dict(), "qwen3_vl": qwen.to_hf_dict(), "dtype": qwen.dtype,
            "method": method or method_name(config, branch_document),
            "step": step,
        })
        _write_json(staging / PHASES_FILE, {"phases": list(schema.PHASES)})
        _write_json(staging / PREPROCESS_FILE, {
            "cameras": list(config.data.cameras), "image_hw": list(image_hw), "channels": "RGB", "dtype": "uint8",
            "value_range": [0, 255], "rescale": 1.0 / 255.0, "image_mean": list(QWEN3_VL_IMAGE_MEAN),
            "image_std": list(QWEN3_VL_IMAGE_STD), "patch_size": vision.patch_size,
            "temporal_patch_size": vision.temporal_patch_size, "spatial_merge_size": vision.spatial_merge_size,
            "window": merged_model.config.window, "context_delta": merged_model.config.context_delta,
            "resize": "frames of any size are resized to image_hw with the training pipeline's resize "
                      "(rmjax.data.pipeline.resize_frames: bilinear, antialiased when shrinking by > 1.25x)",
            "padding": "before the episode start the window holds copies of frame 0 (masked out of the VLM)",
        })
        layout = dataclasses.asdict(encoder.layout)
        tokenizer_kind = "byte" if isinstance(encoder.tokenizer, ByteTokenizer) else "hf"
        if tokenizer_kind == "hf":
            if not tokenizer_dir:
                raise ValueError("the encoder uses a HF tokenizer: pass tokenizer_dir (its files go into the bundle)")
            (staging / TOKENIZER_DIR).mkdir()
            for path in tokenizer_files(tokenizer_dir):
                paths.copy_file(path, staging / TOKENIZER_DIR / path.name)
        _write_json(staging / PROMPT_FILE, {"layout": layout, "tokenizer": tokenizer_kind})
        if operating_point is not None:
            calibration.check_operating_point(operating_point)
            _write_json(staging / OPERATING_POINT_FILE, dict(operating_point))
        if hf:
            save_hf_qwen3_vl(qwen, merged_params["vlm"], staging / HF_DIR)

        files = {relative: sha256(staging / relative) for relative in _bundle_files(staging)}
        _write_json(staging / METADATA_FILE, {
            "format": BUNDLE_FORMAT, "versions": versions(),
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "source": {"checkpoint": source, "step": step},
            "functions": {name: {"file": f"{FUNCTIONS_DIR}/{name}{FUNCTION_SUFFIX}", **_signature(function)}
                          for name, function in exported.items()},
            "files": files,
        })
        if out_dir.exists():
            out_dir.rmtree()
        staging.rename(out_dir)
    except BaseException:
        try:
            staging.rmtree(missing_ok=True)
        except OSError as error:
            logging.warning("could not remove the staging directory %s (%s)", staging, error)
        raise
    logging.info("wrote bundle %s (%d files)", out_dir, len(files) + 1)
    return str(out_dir)


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def _read_json(root: epath.Path, name: str):
    path = root / name
    try:
        with path.open() as f:
            return json.load(f)
    except json.JSONDecodeError as error:
        raise BundleError(f"{path} is not valid JSON: {error}") from None


def _stat_key(path: epath.Path) -> list[int]:
    """``[size, mtime_ns, ctime_ns, inode]`` of a local file: any write to the file changes its
    ctime. (epath's stat has whole-second mtimes and neither ctime nor inode: local bundles only.)"""
    stat = os.stat(path)
    return [stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns, stat.st_ino]


def _read_marker(root: epath.Path) -> dict:
    """``{relative: [sha256, *stat key]}`` of the files verified at the last load ({} if none/unreadable)."""
    try:
        with (root / VERIFIED_FILE).open() as f:
            marker = json.load(f)
    except (OSError, ValueError):
        return {}
    return marker if isinstance(marker, dict) else {}


def _write_marker(root: epath.Path, verified: dict) -> None:
    """Writes the marker atomically; a read-only bundle is simply re-hashed at every load."""
    if verified == _read_marker(root):
        return
    temporary = root / f".verified-{uuid.uuid4().hex}"
    try:
        temporary.write_text(json.dumps(verified, sort_keys=True))
        temporary.replace(root / VERIFIED_FILE)
    except OSError as error:
        logging.info("bundle %s: no verified-once marker written (%s); every load re-hashes", root, error)


def verify_bundle(root: str | os.PathLike) -> dict:
    """Checks ``root/metadata.json`` and every checksum in it; returns the metadata.

    Raises ``BundleError`` naming the first missing, changed or unlisted file. Files whose stat
    matches the verified-once marker are not hashed again (module docstring; local bundles).
    """
    root = paths.as_path(root, "bundle")
    local = paths.is_local(root)
    metadata_path = root / METADATA_FILE
    if not metadata_path.is_file():
        raise BundleError(f"{metadata_path} not found: {root} is not an rmjax serving bundle "
                          "(write one with python -m launch.export)")
    metadata = _read_json(root, METADATA_FILE)
    if not isinstance(metadata, dict) or metadata.get("format") != BUNDLE_FORMAT:
        found = metadata.get("format") if isinstance(metadata, dict) else type(metadata).__name__
        raise BundleError(f"{metadata_path}: format {found!r}, this loader reads {BUNDLE_FORMAT!r}")
    listed = metadata.get("files")
    if not isinstance(listed, dict) or not listed:
        raise BundleError(f"{metadata_path} lists no file checksums")
    verified = _read_marker(root) if local else {}
    stats = {}
    for relative, digest in sorted(listed.items()):
        path = root / relative
        if not path.is_file():
            raise BundleError(f"bundle file {relative} is missing from {root}")
        if local:
            stats[relative] = _stat_key(path)
            if verified.get(relative) == [digest, *stats[relative]]:
                continue  # hashed before and unchanged since (same size, mtime, ctime, inode)
        if sha256(path) != digest:
            raise BundleError(f"bundle file {relative} fails its sha256 check (changed since export): {path}")
    if local:
        _write_marker(root, {relative: [digest, *stats[relative]] for relative, digest in listed.items()})
    unlisted = sorted(set(_bundle_files(root)) - set(listed))
    if unlisted:
        raise BundleError(f"bundle {root} holds files that metadata.json does not list: {unlisted[:5]}")
    exported_with = metadata.get("versions", {}).get("jax")
    if exported_with != jax.__version__:
        logging.warning("bundle %s was exported with jax %s, loading with jax %s", root, exported_with,
                        jax.__version__)
    return metadata


@dataclasses.dataclass
class Bundle:
    """A loaded bundle: device params, the deserialised step functions and the prompt encoder.

    ``step_batch(states, frames, first, prompts)`` runs ``stream_step`` for B sessions in one
    device call (padded up to the next of ``batch_sizes``, each size compiled once and shared by
    every session; ``warm_up()`` compiles them all); ``window_batch`` runs ``window_step``.
    Both are thread-safe and take no lock. From the bundle's JSON files: ``cameras``,
    ``image_hw``, ``window`` (H), ``context_delta`` (D), ``phases``, ``use_branch``, and
    ``operating_point`` (the alarm rule dict, None when the run had none).
    """

    path: str
    metadata: dict
    config: dict
    preprocess: dict
    phases: tuple[str, ...]
    encoder: PromptEncoder
    params: Any
    exported: dict[str, Any]
    batch_sizes: tuple[int, ...] = BATCH_SIZES
    operating_point: dict | None = None

    def __post_init__(self):
        self.batch_sizes = tuple(sorted(set(int(n) for n in self.batch_sizes)))
        if not self.batch_sizes or self.batch_sizes[0] < 1:
            raise ValueError(f"batch_sizes must be positive ints, got {self.batch_sizes}")
        stream, window = self.exported["stream_step"], self.exported["window_step"]

        def stream_batch(params, states, *inputs):   # per-session states -> one batch and back
            stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *states)
            outputs, new = stream.call(params, stacked, *inputs)
            return outputs, tuple(jax.tree.map(lambda leaf: leaf[row], new) for row in range(len(states)))

        self._stream = jax.jit(stream_batch)
        self._window = jax.jit(window.call)
        state_avals = self.input_avals("stream_step")[0]
        # Committed to the params' device, as every state stream_step returns: one jit cache entry per
        # batch size for new and running sessions alike (an uncommitted zeros would compile again).
        device = jax.tree.leaves(self.params)[0].sharding
        self.initial_state = jax.tree.map(lambda aval: jax.device_put(jnp.zeros(aval.shape[1:], aval.dtype), device),
                                          state_avals)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.preprocess["cameras"])

    @property
    def image_hw(self) -> tuple[int, int]:
        return tuple(int(n) for n in self.preprocess["image_hw"])

    @property
    def window(self) -> int:
        return int(self.preprocess["window"])

    @property
    def context_delta(self) -> int:
        return int(self.preprocess["context_delta"])

    @property
    def use_branch(self) -> bool:
        return "branch_history" in self.input_avals("stream_step")[0]

    @property
    def max_batch(self) -> int:
        return self.batch_sizes[-1]

    def input_avals(self, name: str) -> tuple:
        """The input avals of function ``name`` after the params (its exported signature; the
        leading batch dimension is symbolic)."""
        args, _ = jax.tree.unflatten(self.exported[name].in_tree, self.exported[name].in_avals)
        return tuple(args[1:])

    def _bucket(self, count: int) -> int:
        if not 1 <= count <= self.max_batch:
            raise ValueError(f"a batch of {count} sessions; this bundle batches 1..{self.max_batch}")
        return next(size for size in self.batch_sizes if size >= count)

    def step_batch(self, states, frames: np.ndarray, first: np.ndarray, prompts) -> tuple[dict, list]:
        """``stream_step`` for B sessions in one call.

        Args:
          states: B per-session states (``initial_state`` before a session's first step).
          frames: uint8 ``[B, C, h, w, 3]``; first: bool ``[B]`` (timestep 0).
          prompts: ``(input_ids [B, L], attention_mask [B, L], position_ids [B, 3, L])`` int32.
        Returns:
          ``({"phase_probs" [B, K], "p_fail" [B], "p_comp" [B]} NumPy, B new states)``.
        """
        count = len(states)
        size = self._bucket(count)
        pad = lambda x: np.concatenate([x, np.repeat(x[:1], size - count, 0)]) if size > count else x  # noqa: E731
        inputs = (pad(np.asarray(frames, np.uint8)), pad(np.asarray(first, bool)),
                  *(pad(np.asarray(x, np.int32)) for x in prompts))
        # Padding rows copy row 0 (state and inputs alike): they then never make stream_step
        # recompute an instruction cache that no real row needs.
        outputs, new = self._stream(self.params, tuple(states) + (states[0],) * (size - count), *inputs)
        return {key: np.asarray(value)[:count] for key, value in outputs.items()}, list(new[:count])

    def window_batch(self, frames: np.ndarray, prompts) -> dict:
        """``window_step``: frames uint8 ``[B, H + D, C, h, w, 3]`` and prompts as in ``step_batch``
        -> ``{"phase_probs" [B, H, K], "p_fail" [B, H], "p_comp" [B, H]}`` NumPy."""
        outputs = self._window(self.params, np.asarray(frames, np.uint8), *(np.asarray(x, np.int32) for x in prompts))
        return {key: np.asarray(value) for key, value in outputs.items()}

    def blank_prompts(self, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(input_ids, attention_mask, position_ids)`` of ``size`` sessions, zeros (mask ones): the
        prompt shapes ``step_batch`` and ``window_batch`` take, for compiling and cost analysis."""
        length = self.encoder.layout.length
        return (np.zeros((size, length), np.int32), np.ones((size, length), np.int32),
                np.zeros((size, 3, length), np.int32))

    def warm_up(self, sizes: tuple[int, ...] | None = None, window: bool = False) -> None:
        """Compiles ``stream_step`` at ``sizes`` (default every batch size) and with ``window``
        ``window_step`` at B = 1, by calls on zeros."""
        for size in self.batch_sizes if sizes is None else sizes:
            prompts = self.blank_prompts(size)
            frames = np.zeros((size, len(self.cameras), *self.image_hw, 3), np.uint8)
            _, states = self.step_batch([self.initial_state] * size, frames, np.ones(size, bool), prompts)
            self.step_batch(states, frames, np.zeros(size, bool), prompts)   # running sessions: same compile
        if window:
            frames = np.zeros((1, self.window + self.context_delta, len(self.cameras), *self.image_hw, 3), np.uint8)
            self.window_batch(frames, self.blank_prompts(1))


def _load_bundle_tokenizer(directory: epath.Path):
    """``load_tokenizer`` of the bundle's ``tokenizer/``; transformers reads local files only, so
    a remote bundle's tokenizer files are copied to a temporary local directory first."""
    if paths.is_local(directory):
        return load_tokenizer(directory)
    with tempfile.TemporaryDirectory(prefix="rmjax-tokenizer-") as local:
        for file in directory.iterdir():
            paths.copy_file(file, os.path.join(local, file.name))
        return load_tokenizer(local)


def _prompt_encoder(root: epath.Path, prompt: Mapping[str, Any], qwen_config: Qwen3VLConfig) -> PromptEncoder:
    layout = PromptLayout(**prompt["layout"])
    if prompt["tokenizer"] == "hf":
        tokenizer = HFTokenizer(_load_bundle_tokenizer(root / TOKENIZER_DIR), qwen_config)
    elif prompt["tokenizer"] == "byte":
        tokenizer = ByteTokenizer(qwen_config)
    else:
        raise BundleError(f"{root / PROMPT_FILE}: unknown tokenizer kind {prompt['tokenizer']!r}")
    if tokenizer.readout_token_id != layout.readout_token_id:
        raise BundleError(f"{root}: the tokenizer's readout id {tokenizer.readout_token_id} differs from the "
                          f"layout's {layout.readout_token_id} (prompt.json / tokenizer/ mismatch)")
    return PromptEncoder(layout, tokenizer, qwen_config)


def load_bundle(path: str | os.PathLike, *, device: jax.Device | None = None, batch_sizes: tuple[int, ...] = BATCH_SIZES) -> Bundle:
    """Verifies and loads the bundle at ``path`` onto ``device`` (default: the first device);
    ``batch_sizes``: the session batch sizes ``Bundle.step_batch`` compiles."""
    root = paths.as_path(path, "bundle")
    metadata = verify_bundle(root)
    exported = {}
    for name, entry in metadata["functions"].items():
        with (root / entry["file"]).open("rb") as f:
            try:
                exported[name] = jax.export.deserialize(bytearray(f.read()))
            except Exception as error:  # a checksum-valid file from an incompatible jax
                raise BundleError(f"{entry['file']}: jax {jax.__version__} cannot deserialise it "
                                  f"({type(error).__name__}: {error})") from error
    for name in FUNCTIONS:
        if name not in exported:
            raise BundleError(f"{root}/metadata.json lists no {name!r} function")
    config = _read_json(root, CONFIG_FILE)
    qwen_config = Qwen3VLConfig.from_hf_dict(config["qwen3_vl"])
    encoder = _prompt_encoder(root, _read_json(root, PROMPT_FILE), qwen_config)

    device = device or jax.devices()[0]
    placement = jax.sharding.SingleDeviceSharding(device)
    args, _ = jax.tree.unflatten(exported["stream_step"].in_tree, exported["stream_step"].in_avals)
    target = jax.tree.map(lambda aval: jax.ShapeDtypeStruct(aval.shape, aval.dtype, sharding=placement), args[0])
    with ocp.StandardCheckpointer() as checkpointer:
        try:
            params = checkpointer.restore(root / PARAMS_DIR, target)
        except Exception as error:
            raise BundleError(f"{root}/{PARAMS_DIR}: the params do not match the exported functions' signature "
                              f"({type(error).__name__}: {error})") from error
    phases = tuple(_read_json(root, PHASES_FILE)["phases"])
    if phases != schema.PHASES:
        logging.warning("bundle %s has phases %s; this rmjax has %s (the bundle's are reported)", root, phases,
                        schema.PHASES)
    operating_point = None
    if (root / OPERATING_POINT_FILE).is_file():
        operating_point = _read_json(root, OPERATING_POINT_FILE)
        try:
            calibration.check_operating_point(operating_point, where=str(root / OPERATING_POINT_FILE))
        except ValueError as error:
            raise BundleError(str(error)) from None
    return Bundle(str(root), metadata, config, _read_json(root, PREPROCESS_FILE), phases, encoder, params, exported,
                  batch_sizes, operating_point)
