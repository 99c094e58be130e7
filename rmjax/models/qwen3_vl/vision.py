"""The Qwen3-VL vision tower in Flax linen (params under ``params['visual']``).

Patch embedding (a Dense over HF's flattened ``C*T*P*P`` patches, equal to HF's Conv3d with
kernel = stride), a learned position grid bilinearly resampled to each image's patch grid
(align_corners=True), 2-D axial rotary attention that is bidirectional within each image,
LayerNorm/GELU-tanh blocks, a 2x2 patch merger and one deepstack merger per entry of
``deepstack_visual_indexes``. Fixed-size images batch as ``[num_images, S, D]``, so the
tower jits with static shapes; all per-grid tables (position taps, rotary angles) are NumPy
constants of the static ``grid_hw``.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rmjax.lora import Dense, LoRAConfig
from rmjax.models.qwen3_vl.config import Qwen3VLVisionConfig
from rmjax.models.qwen3_vl.preprocess import to_merge_block_order

_ACTIVATIONS = {
    "gelu_pytorch_tanh": functools.partial(jax.nn.gelu, approximate=True),
    "gelu": functools.partial(jax.nn.gelu, approximate=False),
    "silu": jax.nn.silu,
}


def layer_norm(name: str, dtype, param_dtype) -> nn.LayerNorm:
    """LayerNorm (eps 1e-6) computed in fp32, scale/bias with logical axis ``norm``."""
    return nn.LayerNorm(
        epsilon=1e-6,
        dtype=dtype,
        param_dtype=param_dtype,
        use_fast_variance=False,
        scale_init=nn.with_logical_partitioning(nn.initializers.ones_init(), ("norm",)),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), ("norm",)),
        name=name,
    )


def rotate_half(x: jax.Array) -> jax.Array:
    """``[x1, x2] -> [-x2, x1]`` over the last axis (the RoPE pairing of HF's Qwen models)."""
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def apply_rotary(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotates ``x [..., heads, head_dim]`` in fp32; ``cos``/``sin`` broadcast to ``[..., 1, head_dim]``."""
    x32 = x.astype(jnp.float32)
    return (x32 * cos + rotate_half(x32) * sin).astype(x.dtype)


def position_embedding_taps(grid_hw: tuple[int, int], side: int, merge: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear (align_corners=True) taps of a ``side x side`` table for an ``h x w`` grid.

    Returns:
      ``(indices [h*w, 4] int32, weights [h*w, 4] float32)`` in merge-block patch order.
    """
    h, w = grid_hw

    def axis_taps(size):
        src = np.arange(size, dtype=np.float64) * (side - 1) / max(size - 1, 1)
        floor = np.floor(src)
        taps = np.clip(floor[:, None].astype(np.int64) + np.arange(2), 0, side - 1)
        weights = np.clip(1.0 - np.abs(src[:, None] - floor[:, None] - np.arange(2)), 0.0, None)
        return taps, weights

    h_taps, h_weights = axis_taps(h)
    w_taps, w_weights = axis_taps(w)
    indices = h_taps[:, None, :, None] * side + w_taps[None, :, None, :]  # [h, w, 2, 2]
    weights = h_weights[:, None, :, None] * w_weights[None, :, None, :]
    indices = to_merge_block_order(indices.reshape(h, w, 4), merge)
    weights = to_merge_block_order(weights.reshape(h, w, 4), merge)
    return indices.astype(np.int32), weights.astype(np.float32)


def vision_rotary(grid_hw: tuple[int, int], head_dim: int, theta: float, merge: int) -> tuple[np.ndarray, np.ndarray]:
    """2-D axial rotary tables ``(cos, sin) [h*w, head_dim]`` in merge-block patch order.

    ``head_dim // 4`` frequencies; angles ``[row * f, col * f]`` cover half the head dim and
    are repeated once more, so the rotate-half pairing rotates the whole head.
    """
    h, w = grid_hw
    inv_freq = 1.0 / theta ** (np.arange(0, head_dim // 2, 2, dtype=np.float32) / (head_dim // 2))
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    positions = to_merge_block_order(np.stack([rows, cols], -1), merge).astype(np.float32)  # [S, 2]
    angles = (positions[:, :, None] * inv_freq.astype(np.float32)).reshape(h * w, -1)
    angles = np.concatenate([angles, angles], axis=-1)
    return np.cos(angles), np.sin(angles)


class VisionAttention(nn.Module):
    """Bidirectional self-attention within each image. ``x [N, S, D]`` -> ``[N, S, D]``.

    ``attention_impl``: ``jax.nn.dot_product_attention``'s implementation (``xla``/``cudnn``;
    no mask either way)."""

    config: Qwen3VLVisionConfig
    dtype: Any
    param_dtype: Any
    lora: LoRAConfig | None
    attention_impl: str = "xla"

    @nn.compact
    def __call__(self, x, cos, sin):
        cfg = self.config
        dense = functools.partial(Dense, lora=self.lora, dtype=self.dtype, param_dtype=self.param_dtype)
        n, s, _ = x.shape
        qkv = dense(3 * cfg.hidden_size, ("embed", "heads"), name="qkv")(x)
        qkv = qkv.reshape(n, s, 3, cfg.num_heads, cfg.head_dim)
        query, key, value = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        cos, sin = cos[:, None, :], sin[:, None, :]
        query, key = apply_rotary(query, cos, sin), apply_rotary(key, cos, sin)
        axes = ("act_batch", "act_length", "act_heads", None)
        query, key, value = (nn.with_logical_constraint(t, axes) for t in (query, key, value))
        out = jax.nn.dot_product_attention(query, key, value, implementation=self.attention_impl)
        out = out.reshape(n, s, cfg.hidden_size)
        return dense(cfg.hidden_size, ("heads", "embed"), name="proj")(out)


class VisionMLP(nn.Module):
    config: Qwen3VLVisionConfig
    dtype: Any
    param_dtype: Any
    lora: LoRAConfig | None

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        dense = functools.partial(Dense, lora=self.lora, dtype=self.dtype, param_dtype=self.param_dtype)
        hidden = _ACTIVATIONS[cfg.hidden_act](dense(cfg.intermediate_size, ("embed", "mlp"), name="linear_fc1")(x))
        hidden = nn.with_logical_constraint(hidden, ("act_batch", "act_length", "act_mlp"))
        return dense(cfg.hidden_size, ("mlp", "embed"), name="linear_fc2")(hidden)


class VisionBlock(nn.Module):
    """Pre-norm block: ``x + attn(norm1(x))``, then ``x + mlp(norm2(x))``."""

    config: Qwen3VLVisionConfig
    dtype: Any
    param_dtype: Any
    lora: LoRAConfig | None
    attention_impl: str = "xla"

    @nn.compact
    def __call__(self, x, cos, sin):
        kwargs = dict(config=self.config, dtype=self.dtype, param_dtype=self.param_dtype, lora=self.lora)
        attention = VisionAttention(**kwargs, attention_impl=self.attention_impl, name="attn")
        x = x + attention(layer_norm("norm1", self.dtype, self.param_dtype)(x), cos, sin)
        x = x + VisionMLP(**kwargs, name="mlp")(layer_norm("norm2", self.dtype, self.param_dtype)(x))
        return nn.with_logical_constraint(x, ("act_batch", "act_length", "act_embed"))


class PatchMerger(nn.Module):
    """Merges each 2x2 block: ``[N, S, D] -> [N, S/4, out_hidden]``.

    The main merger normalises per patch before the merge view; deepstack mergers
    (``postshuffle_norm``) normalise the merged ``4*D`` vector.
    """

    config: Qwen3VLVisionConfig
    postshuffle_norm: bool
    dtype: Any
    param_dtype: Any
    lora: LoRAConfig | None

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        dense = functools.partial(Dense, lora=self.lora, dtype=self.dtype, param_dtype=self.param_dtype)
        n, s, d = x.shape
        merged_dim = d * cfg.spatial_merge_size**2
        norm = layer_norm("norm", self.dtype, self.param_dtype)
        if self.postshuffle_norm:
            x = norm(x.reshape(n, -1, merged_dim))
        else:
            x = norm(x).reshape(n, -1, merged_dim)
        x = jax.nn.gelu(dense(merged_dim, ("merge", "mlp"), name="linear_fc1")(x), approximate=False)
        x = dense(cfg.out_hidden_size, ("mlp", "embed"), name="linear_fc2")(x)
        return nn.with_logical_constraint(x, ("act_batch", "act_length", "act_embed"))


class Qwen3VisionModel(nn.Module):
    """The vision tower over fixed-size images; usable alone over ``params['visual']``.

    Attributes:
      config: the vision config.
      dtype: compute dtype name; param_dtype: init dtype name.
      remat: rematerialise each block.
      lora: LoRA config (alpha) for params that carry LoRA leaves.
      attention_impl: ``xla`` or ``cudnn`` (``Qwen3VLConfig.attention_impl``).
    """

    config: Qwen3VLVisionConfig
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: bool = False
    lora: LoRAConfig | None = None
    attention_impl: str = "xla"

    @nn.compact
    def __call__(self, patches, grid_hw, token_mask=None, mask_embedding=None):
        """Encodes images.

        Args:
          patches: ``[N, S, C*T*P*P]`` HF-layout patches of N images, merge-block order.
          grid_hw: static ``(h, w)`` patch grid with ``h * w == S``.
          token_mask: optional ``[N, S] bool`` (merge-block order); True patches are replaced
            by ``mask_embedding`` before the position embedding and the blocks.
          mask_embedding: ``[D]`` (vision hidden size), required with ``token_mask``.

        Returns:
          ``(merged [N, S/merge^2, out_hidden], deepstack)``: deepstack is a tuple of arrays
          of the same shape, one per ``deepstack_visual_indexes`` entry.
        """
        cfg = self.config
        dtype, param_dtype = jnp.dtype(self.dtype), jnp.dtype(self.param_dtype)
        h, w = (int(v) for v in grid_hw)
        if patches.ndim != 3 or patches.shape[1:] != (h * w, cfg.patch_dim):
            raise ValueError(f"patches must be [N, {h * w}, {cfg.patch_dim}] for grid_hw {(h, w)}, "
                             f"got {tuple(patches.shape)}")
        if h % cfg.spatial_merge_size or w % cfg.spatial_merge_size:
            raise ValueError(f"grid_hw {(h, w)} is not divisible by spatial_merge_size {cfg.spatial_merge_size}")

        x = Dense(cfg.hidden_size, ("patch", "embed"), lora=self.lora, dtype=dtype, param_dtype=param_dtype,
                  name="patch_embed")(patches)
        if token_mask is not None:
            if mask_embedding is None or mask_embedding.shape != (cfg.hidden_size,):
                raise ValueError(f"token_mask needs mask_embedding of shape ({cfg.hidden_size},), got "
                                 f"{None if mask_embedding is None else tuple(mask_embedding.shape)}")
            if token_mask.shape != patches.shape[:2]:
                raise ValueError(f"token_mask must be {tuple(patches.shape[:2])}, got {tuple(token_mask.shape)}")
            x = jnp.where(token_mask[..., None], mask_embedding.astype(dtype), x)

        tap_indices, tap_weights = position_embedding_taps((h, w), cfg.num_grid_per_side, cfg.spatial_merge_size)
        pos_table = nn.Embed(
            cfg.num_position_embeddings, cfg.hidden_size, dtype=jnp.float32, param_dtype=param_dtype,
            embedding_init=nn.with_logical_partitioning(nn.initializers.normal(0.02), ("pos", "embed")),
            name="pos_embed",
        )
        pos = jnp.sum(pos_table(jnp.asarray(tap_indices)) * jnp.asarray(tap_weights)[..., None], axis=1)
        x = (x + pos.astype(dtype)[None]).astype(dtype)
        x = nn.with_logical_constraint(x, ("act_batch", "act_length", "act_embed"))

        cos, sin = (jnp.asarray(t) for t in vision_rotary((h, w), cfg.head_dim, cfg.rope_theta,
                                                            cfg.spatial_merge_size))
        block_cls = nn.remat(VisionBlock) if self.remat else VisionBlock
        kwargs = dict(dtype=dtype, param_dtype=param_dtype, lora=self.lora)
        deepstack = []
        for index in range(cfg.depth):
            x = block_cls(config=cfg, **kwargs, attention_impl=self.attention_impl, name=f"blocks_{index}")(x, cos, sin)
            if index in cfg.deepstack_visual_indexes:
                k = cfg.deepstack_visual_indexes.index(index)
                deepstack.append(PatchMerger(cfg, True, **kwargs, name=f"deepstack_merger_{k}")(x))
        merged = PatchMerger(cfg, False, **kwargs, name="merger")(x)
        return merged, tuple(deepstack)
