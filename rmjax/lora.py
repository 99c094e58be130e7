"""LoRA for every vision and text projection: a LoRA-capable Dense and param-tree helpers.

A projection ``y = x @ kernel + bias`` becomes ``y + (alpha / rank) * (x @ lora_a) @ lora_b``
when, and only when, its params hold ``lora_a [in, r]`` and ``lora_b [r, out]``. So one
model definition serves both the adapted encoder (params with LoRA) and the frozen base
(``strip_lora(params)``, the same arrays without the LoRA leaves, no copy): E_theta vs E_0
of predictive pre-training.

Params get LoRA leaves from :func:`init_lora` (B zero-initialised, so the adapted model
starts equal to the base), which matches ``LoRAConfig.targets`` regexes against module
paths such as ``'visual/blocks_3/attn/qkv'`` or ``'language_model/layers_0/self_attn/q_proj'``
(``re.fullmatch``, paths as in the full Qwen3-VL param tree). It works on converted HF
params, on freshly initialised ones, on ``nn.Partitioned`` boxed trees (the LoRA leaves
inherit the kernel's logical axes plus ``lora_rank``) and under ``jax.eval_shape``.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

LORA_KEYS = ("lora_a", "lora_b")


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """rank r, scale alpha/r, and regexes (``re.fullmatch``) over module paths."""

    rank: int
    alpha: float
    targets: tuple[str, ...]

    def __post_init__(self):
        if self.rank <= 0:
            raise ValueError(f"LoRA rank must be positive, got {self.rank}")
        if isinstance(self.targets, str):
            raise ValueError(f"LoRA targets must be a tuple of regexes, got the string {self.targets!r}")
        for pattern in self.targets:
            re.compile(pattern)

    @property
    def scale(self) -> float:
        return self.alpha / self.rank

    def matches(self, module_path: str) -> bool:
        return any(re.fullmatch(pattern, module_path) for pattern in self.targets)


class Dense(nn.Module):
    """``x @ kernel (+ bias)`` with logical axes, plus LoRA if its params are present.

    Attributes:
      features: output width.
      kernel_axes: logical names of ``kernel [in, out]``; the bias takes ``kernel_axes[1]``.
      use_bias: add a bias.
      lora: the LoRA config (alpha); required only when LoRA params are present.
      dtype: compute dtype; param_dtype: init dtype.

    ``x: [..., in]`` -> ``[..., features]``.
    """

    features: int
    kernel_axes: tuple[str, str]
    use_bias: bool = True
    lora: LoRAConfig | None = None
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    kernel_init: Callable = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(self.kernel_init, self.kernel_axes),
            (x.shape[-1], self.features),
            self.param_dtype,
        )
        x = x.astype(self.dtype)
        y = jnp.dot(x, kernel.astype(self.dtype))
        if self.use_bias:
            bias = self.param(
                "bias",
                nn.with_logical_partitioning(nn.initializers.zeros_init(), self.kernel_axes[1:]),
                (self.features,),
                self.param_dtype,
            )
            y = y + bias.astype(self.dtype)
        if self.has_variable("params", "lora_a"):
            if self.lora is None:
                raise ValueError(f"params of {'/'.join(self.scope.path)} hold LoRA leaves but the model "
                                 "config has lora=None (set config.lora to give alpha)")
            lora_a = self.get_variable("params", "lora_a").astype(self.dtype)
            lora_b = self.get_variable("params", "lora_b").astype(self.dtype)
            y = y + jnp.dot(jnp.dot(x, lora_a), lora_b) * jnp.asarray(self.lora.scale, self.dtype)
        return y


def _is_module(node) -> bool:
    return isinstance(node, Mapping) and "kernel" in node


def _unbox(leaf):
    return leaf.value if isinstance(leaf, nn.Partitioned) else leaf


def init_lora(params: Mapping[str, Any], config: LoRAConfig, rng: jax.Array) -> dict[str, Any]:
    """Adds ``lora_a ~ N(0, 1/in)`` and ``lora_b = 0`` to every targeted Dense.

    Args:
      params: a Qwen3-VL params tree (``{'visual': ..., 'language_model': ..., ...}``), raw or
        ``nn.Partitioned``-boxed.
      config: rank and target regexes.
      rng: PRNG key.

    Returns:
      A new tree (other leaves shared, not copied). Raises ``ValueError`` naming any target
      regex that matches no module with a kernel.
    """
    used = set()
    counter = [0]

    def visit(node, path):
        if not isinstance(node, Mapping):
            return node
        out = {key: visit(child, path + (key,)) for key, child in node.items()}
        name = "/".join(path)
        if _is_module(node) and any(re.fullmatch(p, name) for p in config.targets):
            used.update(p for p in config.targets if re.fullmatch(p, name))
            kernel = node["kernel"]
            value = _unbox(kernel)
            fan_in, fan_out = value.shape
            key = jax.random.fold_in(rng, counter[0])
            counter[0] += 1
            lora_a = jax.random.normal(key, (fan_in, config.rank), jnp.float32) / jnp.sqrt(fan_in)
            lora_a = lora_a.astype(value.dtype)
            lora_b = jnp.zeros((config.rank, fan_out), value.dtype)
            if isinstance(kernel, nn.Partitioned):
                # Same box type as the kernel (``LogicallyPartitioned`` for logical names), so
                # the rules table maps LoRA leaves like every other param.
                in_axis, out_axis = kernel.names
                lora_a = kernel.replace(value=lora_a, names=(in_axis, "lora_rank"))
                lora_b = kernel.replace(value=lora_b, names=("lora_rank", out_axis))
            out["lora_a"], out["lora_b"] = lora_a, lora_b
        return out

    result = visit(params, ())
    unused = [p for p in config.targets if p not in used]
    if unused:
        raise ValueError(f"LoRA target regexes {unused} match no Dense module path "
                         "(paths look like 'visual/blocks_0/attn/qkv')")
    return result


def strip_lora(params: Mapping[str, Any]) -> dict[str, Any]:
    """The frozen base: the same tree without LoRA leaves (arrays shared, nothing copied)."""
    if not isinstance(params, Mapping):
        return params
    return {key: strip_lora(child) for key, child in params.items() if key not in LORA_KEYS}


def merge_lora(params: Mapping[str, Any], config: LoRAConfig) -> dict[str, Any]:
    """Folds ``scale * lora_a @ lora_b`` into each kernel (fp32 sum, cast back); drops LoRA."""
    if not isinstance(params, Mapping):
        return params
    out = {key: merge_lora(child, config) for key, child in params.items() if key not in LORA_KEYS}
    if "lora_a" in params:
        kernel = _unbox(params["kernel"])
        delta = jnp.dot(_unbox(params["lora_a"]).astype(jnp.float32), _unbox(params["lora_b"]).astype(jnp.float32))
        merged = (kernel.astype(jnp.float32) + config.scale * delta).astype(kernel.dtype)
        out["kernel"] = params["kernel"].replace_boxed(merged) if isinstance(params["kernel"], nn.Partitioned) \
            else merged
    return out


def lora_mask(params: Mapping[str, Any]) -> Any:
    """Bool tree with the structure of ``params``: True exactly on LoRA leaves."""
    def mark(path, _):
        return any(getattr(key, "key", None) in LORA_KEYS for key in path)

    return jax.tree_util.tree_map_with_path(mark, params)
