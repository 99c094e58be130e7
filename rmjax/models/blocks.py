"""General transformer blocks with logical axis names on every parameter and activation.

Used by the stage-1 heads (``rmjax.models.pretrain``: C_phi, P_psi, the masked decoder)::

  dense(features, axes, name, dtype)   Dense; kernel axes ``axes`` ([in, out]), bias ``(axes[1],)``
  layer_norm(name)                     float32 LayerNorm, eps 1e-6
  tokens_constraint(x [B, L, D])       the activation axes (batch over data x fsdp)
  Attention(num_heads)(queries [B, Lq, D], inputs [B, Lk, D], mask [B, 1, Lq, Lk]) -> [B, Lq, D]
  TransformerBlock(num_heads, mlp_dim)(tokens [B, L, D], mask) -> [B, L, D]   pre-LN, GELU MLP
  Transformer(num_layers, num_heads, mlp_dim)(tokens [B, L, D], mask) -> [B, L, D] float32
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def dense(features: int, axes: tuple[str | None, str | None], name: str, dtype) -> nn.Dense:
    """A Dense whose kernel carries logical ``axes`` ([in, out]) and bias ``(axes[1],)``."""
    return nn.Dense(
        features,
        dtype=dtype,
        kernel_init=nn.with_logical_partitioning(nn.initializers.xavier_uniform(), axes),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), (axes[1],)),
        name=name,
    )


def layer_norm(name: str) -> nn.LayerNorm:
    return nn.LayerNorm(
        epsilon=1e-6,
        dtype=jnp.float32,
        scale_init=nn.with_logical_partitioning(nn.initializers.ones_init(), ("norm",)),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), ("norm",)),
        name=name,
    )


def tokens_constraint(x):
    """Marks ``x: [B, L, D]`` with the activation axes (batch split over data x fsdp)."""
    return nn.with_logical_constraint(x, ("act_batch", "act_length", "act_embed"))


class Attention(nn.Module):
    """Multi-head attention of ``queries [B, Lq, D]`` over ``inputs [B, Lk, D]``.

    ``mask: [B, 1, Lq, Lk] bool`` (True = attend) or None (all pairs).
    """

    num_heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, queries, inputs, mask=None):
        width = queries.shape[-1]
        head_dim = width // self.num_heads

        def heads(name, x):
            y = dense(width, ("embed", "heads"), name, self.dtype)(x)
            y = y.reshape(*y.shape[:-1], self.num_heads, head_dim)
            return nn.with_logical_constraint(y, ("act_batch", "act_length", "act_heads", None))

        q, k, v = heads("query", queries), heads("key", inputs), heads("value", inputs)
        attended = jax.nn.dot_product_attention(q, k, v, mask=mask)
        attended = attended.reshape(*attended.shape[:-2], width)
        return dense(width, ("heads", "embed"), "out", self.dtype)(attended)


class TransformerBlock(nn.Module):
    """Pre-LN transformer block over ``tokens [B, L, D]`` (self-attention + GELU MLP)."""

    num_heads: int
    mlp_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens, mask=None):
        normed = layer_norm("norm1")(tokens).astype(self.dtype)
        tokens = tokens + Attention(self.num_heads, self.dtype, name="attn")(normed, normed, mask)
        tokens = tokens_constraint(tokens)
        normed = layer_norm("norm2")(tokens).astype(self.dtype)
        hidden = dense(self.mlp_dim, ("embed", "mlp"), "mlp_in", self.dtype)(normed)
        hidden = nn.with_logical_constraint(nn.gelu(hidden), ("act_batch", "act_length", "act_mlp"))
        tokens = tokens + dense(tokens.shape[-1], ("mlp", "embed"), "mlp_out", self.dtype)(hidden)
        return tokens_constraint(tokens)


class Transformer(nn.Module):
    """``num_layers`` blocks then a final LayerNorm: ``tokens [B, L, D] -> [B, L, D]`` f32."""

    num_layers: int
    num_heads: int
    mlp_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens, mask=None):
        tokens = tokens.astype(self.dtype)
        for index in range(self.num_layers):
            tokens = TransformerBlock(
                self.num_heads, self.mlp_dim, self.dtype, name=f"block_{index}"
            )(tokens, mask)
        return layer_norm("final_norm")(tokens)
