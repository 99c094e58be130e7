"""Hugging Face Qwen3-VL <-> rmjax parameter conversion and orbax checkpoints.

Every tensor goes through the one key table in ``rmjax/models/qwen3_vl/checkpoint_keys.py``
(HF key regex -> rmjax path + layout). The expected rmjax tree (paths, shapes, logical axis
names) is the model's own abstract init (``jax.eval_shape``), so a checkpoint is checked
against exactly what ``Qwen3VL(config)`` will ask for, and every missing, unexpected or
mis-shaped key is named in one error before any tensor is read.

Loading streams: each safetensors tensor is read alone (``np.fromfile`` at the offset its
header gives), converted on the host, placed (straight into a sharded ``jax.Array`` when a
mesh is given) and dropped, so host memory peaks at about one tensor above the placed params.

Dtype policy: ``dtype=None`` keeps each tensor's checkpoint dtype (a bf16 checkpoint gives
bf16 params, and HF -> rmjax -> HF is bitwise); ``dtype=...`` casts every param on the host
before placement. The model's compute dtype is the config's business, not the converter's.

Both directions check every float tensor for NaN/inf as it streams through (after any cast, so
an overflowing ``dtype`` is caught too) and raise ``NonFiniteTensorError`` naming it;
``allow_non_finite=True`` (``--allow_non_finite``) converts it with a warning instead.

Public API:
  load_hf_qwen3_vl(hf_dir, *, dtype=None, mesh=None, rules=None, allow_non_finite=False)
      -> (config, params)
  save_hf_qwen3_vl(config, params, out_dir, *, dtype=None, max_shard_bytes=...,
                   allow_non_finite=False) -> out_dir
  save_params(path, params, config) / load_params(path, *, mesh=None, rules=None)
  abstract_params(config) -> boxed abstract params (``nn.LogicallyPartitioned`` leaves)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib
import struct
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from flax import traverse_util
from safetensors.numpy import save, save_file
from tqdm import tqdm

from rmjax import paths
from rmjax import sharding as rm_sharding
from rmjax import tree as param_tree
from rmjax.lora import LORA_KEYS
from rmjax.models.qwen3_vl import Qwen3VLConfig, checkpoint_keys, init_variables
from rmjax.models.tokenizer import TOKENIZER_FILES

log = logging.getLogger(__name__)

SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
CONFIG_FILE = "config.json"
PARAMS_SUBDIR = "params"
LM_HEAD_KEY = "lm_head.weight"
EMBED_KEY = "model.language_model.embed_tokens.weight"
DEFAULT_MAX_SHARD_BYTES = 2 * 1024**3
# Files of the tokenizer / processor that travel with a checkpoint (copied by the CLI).
SIDE_FILES = TOKENIZER_FILES + (
    "chat_template.jinja",
    "chat_template.json",
    "preprocessor_config.json",
    "video_preprocessor_config.json",
    "processor_config.json",
    "generation_config.json",
)


class CheckpointMismatchError(ValueError):
    """A checkpoint whose keys or shapes do not match the model its config describes."""


class NonFiniteTensorError(ValueError):
    """A tensor read or written by the converter holds NaN or inf."""


# Float dtypes whose NaN/inf are the values with all exponent bits set (IEEE 754 layout).
_IEEE_FLOATS = tuple(np.dtype(t) for t in (np.float16, ml_dtypes.bfloat16, np.float32, np.float64))
_FINITE_CHUNK = 1 << 22  # values checked at a time: bounded temporaries, one pass


def non_finite_summary(array: np.ndarray) -> str | None:
    """None when a host array holds no NaN/inf (always for integer and bool arrays), else e.g.
    ``"1 NaN and 0 inf among 4096 values (the first at index (3, 17))"``.

    One pass in chunks of 2^22 values over the bit patterns (``|bits| >= bits(inf)`` exactly
    when the exponent is all ones), so bf16 costs what float32 does; only a tensor found
    non-finite is read again, to count.
    """
    if array.dtype not in _IEEE_FLOATS:
        return None
    bits = np.ascontiguousarray(array).reshape(-1).view(f"u{array.dtype.itemsize}")
    magnitude_mask = bits.dtype.type(np.iinfo(bits.dtype).max >> 1)
    inf_bits = np.array(np.inf, array.dtype).view(bits.dtype)[()]
    buffer = np.empty(min(bits.size, _FINITE_CHUNK), bits.dtype)
    for start in range(0, bits.size, _FINITE_CHUNK):
        magnitudes = buffer[: min(_FINITE_CHUNK, bits.size - start)]
        np.bitwise_and(bits[start:start + magnitudes.size], magnitude_mask, out=magnitudes)
        if magnitudes.max() >= inf_bits:
            first = np.unravel_index(start + int(np.argmax(magnitudes >= inf_bits)), array.shape)
            values = array.reshape(-1)
            return (f"{int(np.isnan(values).sum())} NaN and {int(np.isinf(values).sum())} inf among "
                    f"{values.size} values (the first at index {tuple(int(i) for i in first)})")
    return None


def _check_finite(array: np.ndarray, what: str, allow_non_finite: bool) -> None:
    """Raises NonFiniteTensorError naming ``what`` when ``array`` holds NaN/inf (or warns, if allowed)."""
    summary = non_finite_summary(array)
    if summary is None:
        return
    if allow_non_finite:
        log.warning("%s has %s (kept: allow_non_finite)", what, summary)
        return
    raise NonFiniteTensorError(
        f"{what} has {summary}; pass allow_non_finite=True (--allow_non_finite) to convert it anyway")


# ---------------------------------------------------------------------------------------
# The expected tree
# ---------------------------------------------------------------------------------------


def abstract_params(config) -> dict:
    """The model's abstract params: nested dict of ``nn.LogicallyPartitioned(ShapeDtypeStruct)``.

    ``jax.eval_shape`` over the model's own ``init_variables``, so no memory is allocated and
    the tree is exactly the one the model's ``apply`` expects.
    """
    return jax.eval_shape(lambda: init_variables(config, jax.random.key(0)))["params"]


def _flat(tree: Mapping) -> dict[str, Any]:
    """``{'a': {'b': x}}`` -> ``{'a/b': x}`` (leaves of any type, boxes kept)."""
    return traverse_util.flatten_dict(dict(tree), sep="/")


def _expected_shapes(abstract) -> dict[str, tuple[int, ...]]:
    return {path: tuple(leaf.shape) for path, leaf in _flat(nn.meta.unbox(abstract)).items()}


def _shardings(abstract, mesh, rules) -> dict[str, jax.sharding.Sharding]:
    """Flat ``path -> NamedSharding`` from the model's logical names (or one device).

    Raises ValueError naming every param whose shape the mesh cannot split evenly.
    """
    if mesh is None:
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return {path: device for path in _flat(nn.meta.unbox(abstract))}
    shardings = _flat(rm_sharding.param_shardings(abstract, mesh, rules))
    uneven = []
    for path, shape in _expected_shapes(abstract).items():
        try:
            shardings[path].shard_shape(shape)
        except ValueError:
            uneven.append(f"  {path} {shape} -> {shardings[path].spec}")
    if uneven:
        raise ValueError(
            f"mesh {dict(mesh.shape)} cannot split {len(uneven)} params evenly under the sharding "
            "rules; change the mesh or the rules:\n" + "\n".join(uneven)
        )
    return shardings


def _mismatch_report(
    expected: Mapping[str, tuple[int, ...]],
    got: Mapping[str, tuple[int, ...]],
    unexpected_extra: list[str],
    *,
    source: str,
    key_of: Mapping[str, str] | None = None,
) -> str | None:
    """``rmjax.tree.mismatch_report`` with every rmjax path named by its HF key too (``key_of``
    or the key table), so a reader can find it in the checkpoint. ``expected``/``got`` map
    rmjax paths to rmjax-layout shapes; ``unexpected_extra`` are HF keys the table does not know.
    """
    key_of = key_of or {}

    def name(path: str) -> str:
        mapped = checkpoint_keys.path_to_hf_key(path)
        hf_key = key_of.get(path, mapped[0] if mapped else None)
        return f"{hf_key} (rmjax {path})" if hf_key else path

    return param_tree.mismatch_report(expected, got, source=source, unexpected_extra=unexpected_extra, name=name)


def _rmjax_shape(hf_shape: tuple[int, ...], layout: str) -> tuple[int, ...]:
    """The rmjax-side shape of an HF tensor under a table layout (no data touched)."""
    if layout == "copy":
        return tuple(hf_shape)
    if layout == "linear":
        return tuple(reversed(hf_shape))
    if layout == "conv3d":
        return (math.prod(hf_shape[1:]), hf_shape[0])
    raise ValueError(f"unknown layout {layout!r}")


def _hf_shape(rmjax_shape: tuple[int, ...], layout: str, vision) -> tuple[int, ...]:
    """The HF-side shape of an rmjax param (the conv kernel shape comes from ``vision``)."""
    if layout == "copy":
        return tuple(rmjax_shape)
    if layout == "linear":
        return tuple(reversed(rmjax_shape))
    if layout == "conv3d":
        patch = vision.patch_size
        shape = (rmjax_shape[1], vision.in_channels, vision.temporal_patch_size, patch, patch)
        if math.prod(shape[1:]) != rmjax_shape[0]:
            raise CheckpointMismatchError(
                f"patch embedding kernel {rmjax_shape} does not match the config's "
                f"in_channels x temporal_patch_size x patch_size^2 = {shape[1:]}"
            )
        return shape
    raise ValueError(f"unknown layout {layout!r}")


# ---------------------------------------------------------------------------------------
# HF -> rmjax
# ---------------------------------------------------------------------------------------


def _read_hf_config(hf_dir: pathlib.Path) -> dict:
    path = hf_dir / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{hf_dir} has no {CONFIG_FILE}; is it a Hugging Face model dir?")
    with open(path) as f:
        return json.load(f)


def _checkpoint_files(hf_dir: pathlib.Path) -> list[pathlib.Path]:
    """The safetensors files of a checkpoint (the index's shards, or the single file)."""
    index_path = hf_dir / INDEX_FILE
    if index_path.is_file():
        with open(index_path) as f:
            weight_map = json.load(f).get("weight_map")
        if not isinstance(weight_map, dict) or not weight_map:
            raise CheckpointMismatchError(f"{index_path} has no 'weight_map' entries")
        names = sorted(set(weight_map.values()))
        absent = [n for n in names if not (hf_dir / n).is_file()]
        if absent:
            raise FileNotFoundError(f"{index_path} names shard files that do not exist: {absent}")
        return [hf_dir / n for n in names]
    if (hf_dir / SINGLE_FILE).is_file():
        return [hf_dir / SINGLE_FILE]
    found = sorted(p.name for p in hf_dir.iterdir())
    raise FileNotFoundError(
        f"{hf_dir} has neither {SINGLE_FILE} nor {INDEX_FILE} (found {found}); only "
        "safetensors checkpoints are supported (no pickle .bin files)"
    )


# safetensors dtype names -> NumPy dtypes (bf16 from ml_dtypes, as JAX uses).
SAFETENSORS_DTYPES = {
    "F64": np.dtype(np.float64), "F32": np.dtype(np.float32), "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8),
    "BOOL": np.dtype(np.bool_),
}


@dataclasses.dataclass(frozen=True)
class TensorEntry:
    """Where one tensor lives: ``file``, absolute byte ``offset``, ``dtype`` and ``shape``."""

    file: pathlib.Path
    offset: int
    dtype: np.dtype
    shape: tuple[int, ...]


def _read_safetensors_header(file: pathlib.Path) -> dict[str, TensorEntry]:
    """Parses a safetensors header (``u64 n`` + ``n`` bytes of JSON, then the raw data).

    Tensors are then read with ``np.fromfile`` at these offsets rather than through
    ``safe_open``: its only bf16-capable reader (``framework="flax"``) goes through a
    jax.Array first, which measured ~2x the checkpoint in peak host memory; this reads each
    tensor into exactly one host buffer.
    """
    size = file.stat().st_size
    with open(file, "rb") as f:
        prefix = f.read(8)
        header_len = struct.unpack("<Q", prefix)[0] if len(prefix) == 8 else -1
        if not 0 < header_len <= size - 8:
            raise CheckpointMismatchError(f"{file} is not a safetensors file (bad header length)")
        header = json.loads(f.read(header_len))
    data_start = 8 + header_len
    entries = {}
    for key, info in header.items():
        if key == "__metadata__":
            continue
        dtype = SAFETENSORS_DTYPES.get(info.get("dtype"))
        if dtype is None:
            raise CheckpointMismatchError(
                f"{file}: tensor {key} has unsupported dtype {info.get('dtype')!r} "
                f"(supported: {sorted(SAFETENSORS_DTYPES)})"
            )
        shape = tuple(int(d) for d in info["shape"])
        begin, end = info["data_offsets"]
        if end - begin != math.prod(shape) * dtype.itemsize or data_start + end > size:
            raise CheckpointMismatchError(
                f"{file}: tensor {key} {info['dtype']}{list(shape)} spans bytes [{begin}, {end}) "
                f"of a {size - data_start}-byte data section (truncated or corrupt file)"
            )
        entries[key] = TensorEntry(file, data_start + begin, dtype, shape)
    return entries


def _scan_checkpoint(hf_dir: pathlib.Path) -> dict[str, TensorEntry]:
    """``hf_key -> TensorEntry`` over all files of a checkpoint, from the headers only."""
    entries: dict[str, TensorEntry] = {}
    for file in _checkpoint_files(hf_dir):
        for key, entry in _read_safetensors_header(file).items():
            if key in entries:
                raise CheckpointMismatchError(f"key {key} is in both {entries[key].file} and {file}")
            entries[key] = entry
    index_path = hf_dir / INDEX_FILE
    if index_path.is_file():
        with open(index_path) as f:
            weight_map = json.load(f)["weight_map"]
        wrong = sorted(k for k, name in weight_map.items()
                       if k not in entries or entries[k].file.name != name)
        if wrong:
            raise CheckpointMismatchError(f"{index_path} places keys in files that do not hold them: {wrong}")
    return entries


def _read_tensor(entry: TensorEntry) -> np.ndarray:
    """One tensor as a host NumPy array (bf16 as ``ml_dtypes.bfloat16``)."""
    count = math.prod(entry.shape)
    return np.fromfile(entry.file, dtype=entry.dtype, count=count, offset=entry.offset).reshape(entry.shape)


def _place(array: np.ndarray, sharding: jax.sharding.Sharding) -> jax.Array:
    """Host array -> ``jax.Array`` with ``sharding``; each device gets only its slice."""
    return jax.make_array_from_callback(
        array.shape, sharding, lambda index: np.ascontiguousarray(array[index])
    )


def load_hf_qwen3_vl(hf_dir, *, dtype=None, mesh=None, rules=None, allow_non_finite=False):
    """Loads a local Hugging Face Qwen3-VL directory into rmjax params.

    Args:
      hf_dir: directory with ``config.json`` and ``model.safetensors`` or sharded
        ``model-0000K-of-0000N.safetensors`` + ``model.safetensors.index.json`` (bf16/fp32).
      dtype: cast every param to this dtype; None keeps the checkpoint's dtype per tensor.
      mesh: a ``jax.sharding.Mesh``; each tensor is placed straight into a ``jax.Array``
        sharded by the model's logical axis names under ``rules``. None: ``jax.devices()[0]``.
      rules: logical -> mesh axis rules (default ``rmjax.sharding.DEFAULT_RULES``).
      allow_non_finite: convert tensors holding NaN/inf (with a warning) instead of raising.

    Returns:
      ``(config, params)``: the ``Qwen3VLConfig`` from ``config.json`` and a nested dict of
      unboxed ``jax.Array``s, ready for ``Qwen3VL(config).apply({"params": params}, ...)``.

    Raises:
      CheckpointMismatchError: naming every missing, unexpected and mis-shaped key at once
        (checked from the safetensors headers before any tensor is read), or a tied
        ``lm_head.weight`` that differs from the embedding.
      NonFiniteTensorError: naming the first tensor (HF key and file) that holds NaN/inf,
        after the cast to ``dtype``; nothing is returned.
    """
    hf_dir = pathlib.Path(hf_dir)
    config = Qwen3VLConfig.from_hf_dict(_read_hf_config(hf_dir))
    abstract = abstract_params(config)
    expected = _expected_shapes(abstract)
    tied = config.tie_word_embeddings
    dtype = None if dtype is None else jnp.dtype(dtype)

    entries = _scan_checkpoint(hf_dir)
    plan: dict[str, tuple[str, str]] = {}  # rmjax path -> (hf key, layout)
    got: dict[str, tuple[int, ...]] = {}
    unknown: list[str] = []
    tied_lm_head = False
    for key, entry in entries.items():
        if key == LM_HEAD_KEY and tied:
            tied_lm_head = True  # checked against the embedding below
            continue
        mapped = checkpoint_keys.hf_key_to_path(key)
        if mapped is None:
            unknown.append(key)
            continue
        path, layout = mapped
        plan[path] = (key, layout)
        got[path] = _rmjax_shape(entry.shape, layout)
    report = _mismatch_report(
        expected, got, unknown, source=f"checkpoint {hf_dir} does not match its {CONFIG_FILE}",
        key_of={p: k for p, (k, _) in plan.items()},
    )
    if report:
        raise CheckpointMismatchError(report)

    shardings = _shardings(abstract, mesh, rules)
    log.info("loading %d tensors from %s (dtype=%s, mesh=%s)", len(plan), hf_dir, dtype,
             None if mesh is None else dict(mesh.shape))
    flat_params = {}
    for path in tqdm(sorted(plan), desc="HF -> rmjax", unit="tensor"):
        key, layout = plan[path]
        tensor = _read_tensor(entries[key])
        if dtype is not None:  # cast before the layout change: the check reads a contiguous array
            tensor = tensor.astype(dtype)
        _check_finite(tensor, f"{entries[key].file}: tensor {key}", allow_non_finite)
        flat_params[path] = _place(checkpoint_keys.hf_to_rmjax_array(tensor, layout), shardings[path])
        del tensor
    if tied_lm_head:
        _check_tied_lm_head(entries, allow_non_finite)
    return config, traverse_util.unflatten_dict(flat_params, sep="/")


def _check_tied_lm_head(entries, allow_non_finite: bool) -> None:
    lm_head = _read_tensor(entries[LM_HEAD_KEY])
    _check_finite(lm_head, f"{entries[LM_HEAD_KEY].file}: tensor {LM_HEAD_KEY}", allow_non_finite)
    embedding = _read_tensor(entries[EMBED_KEY])
    if lm_head.shape != embedding.shape or not np.array_equal(lm_head, embedding, equal_nan=allow_non_finite):
        raise CheckpointMismatchError(
            f"config ties the LM head to the embedding (tie_word_embeddings=true), but the "
            f"checkpoint's {LM_HEAD_KEY} {lm_head.shape} differs from {EMBED_KEY} "
            f"{embedding.shape}; set tie_word_embeddings=false in config.json to keep it"
        )


# ---------------------------------------------------------------------------------------
# rmjax -> HF
# ---------------------------------------------------------------------------------------


def _check_no_lora(flat_params: Mapping[str, Any]) -> None:
    lora = sorted(p for p in flat_params if p.rsplit("/", 1)[-1] in LORA_KEYS)
    if lora:
        raise ValueError(
            f"params hold {len(lora)} unmerged LoRA leaves (e.g. {lora[:3]}); merge them into "
            "the base with rmjax.lora.merge_lora(...) before exporting to Hugging Face"
        )


def _check_params(flat_params: Mapping[str, Any], abstract, source: str) -> None:
    got = {p: tuple(np.shape(v)) for p, v in flat_params.items()}
    report = _mismatch_report(_expected_shapes(abstract), got, [], source=source)
    if report:
        raise CheckpointMismatchError(report)


def save_hf_qwen3_vl(
    config,
    params,
    out_dir,
    *,
    dtype=None,
    max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
    allow_non_finite: bool = False,
) -> epath.Path:
    """Writes rmjax params as a Hugging Face checkpoint that ``from_pretrained`` loads.

    Args:
      config: the ``Qwen3VLConfig`` the params belong to (written as ``config.json``).
      params: nested dict of arrays (boxed or not); LoRA must already be merged.
      out_dir: output directory (created; a local path or a URI, written through ``rmjax.paths``).
      dtype: cast every tensor to this dtype; None keeps each param's dtype.
      max_shard_bytes: tensors are packed into ``model-0000K-of-0000N.safetensors`` files of
        at most this many bytes (plus ``model.safetensors.index.json``); one file if it fits.
      allow_non_finite: write tensors holding NaN/inf (with a warning) instead of raising
        NonFiniteTensorError naming the first one (HF key and rmjax path, after the cast to
        ``dtype``); on that error the files already written are removed.

    Returns the output directory. Params are fetched to the host one tensor at a time while
    the shard holding them is written, so host memory peaks at about one shard.
    """
    flat_params = _flat(nn.meta.unbox(params))
    _check_no_lora(flat_params)
    _check_params(flat_params, abstract_params(config), source="params do not match the config")
    dtype = None if dtype is None else jnp.dtype(dtype)
    hf_config = config.to_hf_dict()

    layout_of: dict[str, tuple[str, str, tuple[int, ...]]] = {}  # path -> (key, layout, shape)
    for path, value in flat_params.items():
        mapped = checkpoint_keys.path_to_hf_key(path)
        if mapped is None:
            raise CheckpointMismatchError(f"rmjax param {path} has no row in the HF key table")
        key, layout = mapped
        layout_of[path] = (key, layout, _hf_shape(tuple(np.shape(value)), layout, config.vision))

    def nbytes(path):
        value = flat_params[path]
        return math.prod(np.shape(value)) * (dtype or jnp.dtype(value.dtype)).itemsize

    shards: list[list[str]] = [[]]
    shard_bytes = 0
    for path in sorted(layout_of, key=lambda p: layout_of[p][0]):
        size = nbytes(path)
        if shards[-1] and shard_bytes + size > max_shard_bytes:
            shards.append([])
            shard_bytes = 0
        shards[-1].append(path)
        shard_bytes += size

    out_dir = paths.as_path(out_dir, "out_dir")
    stale = sorted(p.name for p in out_dir.glob("*.safetensors*")) if out_dir.is_dir() else []
    if stale:
        raise FileExistsError(f"{out_dir} already holds a checkpoint ({stale[:3]}...); "
                              "export to a new directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    names = (
        [SINGLE_FILE]
        if len(shards) == 1
        else [f"model-{k + 1:05d}-of-{len(shards):05d}.safetensors" for k in range(len(shards))]
    )
    weight_map = {}
    saved_dtypes = set()
    bar = tqdm(total=len(layout_of), desc="rmjax -> HF", unit="tensor")
    try:
        for name, shard in zip(names, shards):
            tensors = {}
            for path in shard:
                key, layout, hf_shape = layout_of[path]
                array = np.asarray(jax.device_get(flat_params[path]))
                if dtype is not None:
                    array = array.astype(dtype)
                tensors[key] = np.ascontiguousarray(checkpoint_keys.rmjax_to_hf_array(array, layout, hf_shape))
                _check_finite(tensors[key], f"param {path} (HF {key})", allow_non_finite)
                saved_dtypes.add(str(tensors[key].dtype))
                weight_map[key] = name
                bar.update()
            if paths.is_local(out_dir):
                save_file(tensors, str(out_dir / name), metadata={"format": "pt"})
            else:  # safetensors writes local files only: the shard's bytes go through epath
                (out_dir / name).write_bytes(save(tensors, metadata={"format": "pt"}))
            del tensors
    except NonFiniteTensorError:
        for name in names:
            (out_dir / name).unlink(missing_ok=True)
        raise
    finally:
        bar.close()
    if len(shards) > 1:
        total = sum(nbytes(p) for p in layout_of)
        (out_dir / INDEX_FILE).write_text(json.dumps(
            {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}, indent=2))
    if len(saved_dtypes) == 1:
        hf_config["dtype"] = saved_dtypes.pop()
    (out_dir / CONFIG_FILE).write_text(json.dumps(hf_config, indent=2))
    log.info("wrote %d tensors in %d file(s) to %s", len(layout_of), len(shards), out_dir)
    return out_dir


# ---------------------------------------------------------------------------------------
# Orbax
# ---------------------------------------------------------------------------------------


def save_params(path, params, config) -> epath.Path:
    """Writes ``path/params`` (orbax, StandardSave) and ``path/config.json`` (HF form).

    The config is JSON (``config.to_hf_dict()``), so ``Qwen3VLConfig.from_hf_dict`` reads it
    back; no pickle. ``path/params`` must not exist yet. ``path`` may be a URI (``rmjax.paths``).
    """
    path = paths.as_path(path)
    params_dir = path / PARAMS_SUBDIR
    if params_dir.exists():
        raise FileExistsError(f"{params_dir} already exists; refusing to overwrite a checkpoint")
    path.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(params_dir, nn.meta.unbox(params))
        checkpointer.wait_until_finished()
    (path / CONFIG_FILE).write_text(json.dumps(config.to_hf_dict(), indent=2))
    log.info("saved orbax params + %s to %s", CONFIG_FILE, path)
    return path


def load_params(path, *, mesh=None, rules=None):
    """Restores ``(config, params)`` written by :func:`save_params`.

    With ``mesh``, every array is restored straight into its ``NamedSharding`` from the
    model's logical names under ``rules``; otherwise onto ``jax.devices()[0]``. Dtypes are
    the saved ones. The saved tree is checked against the config's model first.
    """
    path = paths.as_path(path)
    config_path, params_dir = path / CONFIG_FILE, path / PARAMS_SUBDIR
    if not config_path.is_file() or not params_dir.is_dir():
        raise FileNotFoundError(
            f"{path} is not an rmjax checkpoint (needs {CONFIG_FILE} and {PARAMS_SUBDIR}/)")
    config = Qwen3VLConfig.from_hf_dict(json.loads(config_path.read_text()))
    abstract = abstract_params(config)
    with ocp.StandardCheckpointer() as checkpointer:
        saved = _flat(checkpointer.metadata(params_dir).item_metadata.tree)
        _check_params(saved, abstract, source=f"orbax checkpoint {params_dir} does not match {config_path}")
        shardings = _shardings(abstract, mesh, rules)
        target = {
            p: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=shardings[p]) for p, m in saved.items()
        }
        restored = checkpointer.restore(params_dir, traverse_util.unflatten_dict(target, sep="/"))
    return config, restored
