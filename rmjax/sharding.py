"""Logical axis names, the one rules table that maps them to mesh axes, and mesh helpers.

Every parameter and activation in rmjax carries logical axis names (MaxText style). Changing
the parallelism of a run means changing the rules (``config.sharding.rules``), never a model.

Mesh axes are always ``("data", "fsdp", "tensor")``. rmjax builds meshes with
``AxisType.Auto`` on purpose: models annotate activations with
``nn.with_logical_constraint`` (GSPMD-style hints that XLA propagates), which Explicit axes
would refuse. Use ``jax.set_mesh(mesh)`` around tracing so the hints resolve.

Parameter names (used in ``nn.with_logical_partitioning``):
  ``vocab``      vocabulary rows of embeddings / LM head
  ``embed``      model (residual stream) width, vision and text
  ``mlp``        MLP hidden width
  ``heads``      flattened query heads x head_dim (q/o projections, fused vision qkv)
  ``kv_heads``   flattened key/value heads x head_dim
  ``norm``       feature axis of a norm scale/bias (replicated)
  ``patch``      flattened C*T*P*P pixel patch (vision patch embedding input)
  ``merge``      4*vision_hidden input of the vision mergers
  ``pos``        learned position-embedding rows (vision)
  ``lora_rank``  LoRA rank (replicated)
Activation names (used in ``nn.with_logical_constraint``):
  ``act_batch``, ``act_length``, ``act_embed``, ``act_heads``, ``act_kv_heads``,
  ``act_mlp``, ``act_vocab``
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

MESH_AXES = ("data", "fsdp", "tensor")

# The default rules: FSDP shards every large parameter over `fsdp`; `tensor` splits heads,
# MLP and vocabulary; the batch is split over `data` and `fsdp` together.
DEFAULT_RULES: tuple[tuple[str, Any], ...] = (
    # parameters
    ("vocab", "tensor"),
    ("embed", "fsdp"),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("kv_heads", "tensor"),
    ("merge", "fsdp"),
    ("patch", None),
    ("pos", None),
    ("norm", None),
    ("lora_rank", None),
    # activations
    ("act_batch", ("data", "fsdp")),
    ("act_length", None),
    ("act_embed", None),
    ("act_heads", "tensor"),
    ("act_kv_heads", "tensor"),
    ("act_mlp", "tensor"),
    ("act_vocab", "tensor"),
)


def make_mesh(shape: Mapping[str, int] | Sequence[int], devices=None) -> Mesh:
    """Builds a ``("data", "fsdp", "tensor")`` mesh with Auto axis types.

    Args:
      shape: sizes per axis, as a mapping (missing axes default to 1; one axis may be -1 to
        take the remaining devices) or a 3-sequence in ``MESH_AXES`` order.
      devices: devices to use (default: all of ``jax.devices()``).
    """
    devices = list(jax.devices() if devices is None else devices)
    if isinstance(shape, Mapping):
        unknown = set(shape) - set(MESH_AXES)
        if unknown:
            raise ValueError(f"mesh shape has unknown axes {sorted(unknown)}; axes are {MESH_AXES}")
        sizes = [int(shape.get(axis, 1)) for axis in MESH_AXES]
    else:
        sizes = [int(s) for s in shape]
        if len(sizes) != len(MESH_AXES):
            raise ValueError(f"mesh shape {sizes} must have {len(MESH_AXES)} entries {MESH_AXES}")
    if sizes.count(-1) > 1:
        raise ValueError(f"at most one mesh axis may be -1, got {sizes}")
    if -1 in sizes:
        known = int(np.prod([s for s in sizes if s != -1]))
        sizes[sizes.index(-1)] = len(devices) // known
    if int(np.prod(sizes)) != len(devices):
        raise ValueError(
            f"mesh {dict(zip(MESH_AXES, sizes))} needs {int(np.prod(sizes))} devices, "
            f"but {len(devices)} are available"
        )
    return jax.make_mesh(
        tuple(sizes), MESH_AXES, axis_types=(AxisType.Auto,) * len(MESH_AXES), devices=devices
    )


def rules_from_config(rules: Sequence[Sequence[Any]] | None) -> tuple[tuple[str, Any], ...]:
    """Normalises a rules table from a config (lists from ml_collections) to tuples."""
    if rules is None:
        return DEFAULT_RULES
    normalised = []
    for rule in rules:
        if len(rule) != 2:
            raise ValueError(f"a sharding rule is (logical_name, mesh_axes), got {rule!r}")
        name, axes = rule
        if isinstance(axes, list):
            axes = tuple(axes)
        normalised.append((str(name), axes))
    return tuple(normalised)


def logical_to_sharding(logical_tree, mesh: Mesh, rules=None):
    """Maps a tree of logical ``PartitionSpec``s to ``NamedSharding``s on ``mesh``."""
    return nn.logical_to_mesh_sharding(logical_tree, mesh, rules_from_config(rules))


def param_shardings(abstract_variables, mesh: Mesh, rules=None):
    """Shardings for a (possibly abstract) variables tree with ``nn.Partitioned`` leaves.

    Leaves without logical names are replicated.
    """
    logical = nn.get_partition_spec(abstract_variables)
    return logical_to_sharding(logical, mesh, rules)


def path_str(path) -> str:
    """Joins a ``jax.tree_util`` key path into ``'a/b/c'`` (used by all regex rules)."""
    parts = []
    for key in path:
        if isinstance(key, jax.tree_util.DictKey):
            parts.append(str(key.key))
        elif isinstance(key, jax.tree_util.GetAttrKey):
            parts.append(str(key.name))
        elif isinstance(key, jax.tree_util.SequenceKey):
            parts.append(str(key.idx))
        else:
            parts.append(str(key))
    return "/".join(parts)


def match_regex_rules(tree, rules: Sequence[tuple[str, Any]], *, default=None):
    """Returns a tree with, per leaf, the value of the first ``(regex, value)`` rule whose
    regex ``re.fullmatch``es the leaf's ``'a/b/c'`` path (big_vision style)."""
    compiled = [(re.compile(pattern), value) for pattern, value in rules]

    def pick(path, _):
        name = path_str(path)
        for pattern, value in compiled:
            if pattern.fullmatch(name):
                return value
        return default

    return jax.tree_util.tree_map_with_path(pick, tree)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())
