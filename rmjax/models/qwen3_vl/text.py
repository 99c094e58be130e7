"""The Qwen3-VL text decoder in Flax linen (params under ``params['language_model']``).

Token embedding with image-token replacement (and optional per-token-id embedding
overrides), pre-norm decoder layers with GQA attention (q/k RMSNorm over head_dim, then
interleaved multimodal RoPE), SwiGLU MLP, deepstack injection after the first layers, and a
final RMSNorm. Attention is causal plus a key padding mask through
``jax.nn.dot_product_attention``, whose arguments ``attention_arguments`` builds for the
configured implementation (``Qwen3VLConfig.attention_impl``); with ``"xla"`` a full sequence
is attended in blocks of queries (``blocked_causal_attention``: the masked upper half of the
logits is never computed).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rmjax.lora import Dense, LoRAConfig
from rmjax.models.qwen3_vl.config import ATTENTION_IMPLEMENTATIONS, Qwen3VLTextConfig
from rmjax.models.qwen3_vl.vision import apply_rotary


def rms_norm(name: str, eps: float, dtype, param_dtype) -> nn.RMSNorm:
    """RMSNorm computed in fp32, scale with logical axis ``norm``."""
    return nn.RMSNorm(
        epsilon=eps,
        dtype=dtype,
        param_dtype=param_dtype,
        use_fast_variance=False,
        scale_init=nn.with_logical_partitioning(nn.initializers.ones_init(), ("norm",)),
        name=name,
    )


def mrope_axis_of_frequency(mrope_section: tuple[int, int, int], num_frequencies: int) -> np.ndarray:
    """Which position row (0=t, 1=h, 2=w) drives each rotary frequency (interleaved MRoPE).

    Frequency ``j`` uses h when ``j % 3 == 1 and j < 3 * sections[1]``, w when
    ``j % 3 == 2 and j < 3 * sections[2]``, else t: THWTHW... with a TTTT tail.
    """
    axis = np.zeros(num_frequencies, np.int32)
    for row, offset in ((1, 1), (2, 2)):
        axis[offset:3 * mrope_section[row]:3] = row
    return axis


def text_rotary(position_ids: jax.Array, config: Qwen3VLTextConfig) -> tuple[jax.Array, jax.Array]:
    """``position_ids [3, B, L]`` -> fp32 ``(cos, sin) [B, L, head_dim]``."""
    half = config.head_dim // 2
    inv_freq = 1.0 / config.rope_theta ** (np.arange(0, config.head_dim, 2, dtype=np.float32) / config.head_dim)
    axis = mrope_axis_of_frequency(config.mrope_section, half)
    positions = jnp.take(position_ids.astype(jnp.float32), jnp.asarray(axis), axis=0)  # [half, B, L]
    angles = jnp.moveaxis(positions, 0, -1) * jnp.asarray(inv_freq.astype(np.float32))
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


class TextAttention(nn.Module):
    """GQA self-attention. ``x [B, L, D]`` -> ``[B, L, D]``."""

    config: Qwen3VLTextConfig
    dtype: Any
    param_dtype: Any
    lora: LoRAConfig | None
    attention_impl: str = "xla"

    @nn.compact
    def __call__(self, x, cos, sin, attention_mask, rows=None, prefix=None, return_kv: bool = False):
        """``attention_mask``: ``[B, L]`` (1 = token) or None; ``rows``: None, or the indices of ``x``
        whose outputs alone are computed (``[B, len(rows), D]``; every position is still a key).

        ``prefix``: None, or ``(key, value) [B, P, K, hd]`` (normed and rotated) of the P positions
        before ``x``'s (``Qwen3TextModel.prefix_cache``): ``x``, ``cos``, ``sin`` are then positions
        P.. only, attending the prefix's keys and their own causally, and ``attention_mask`` covers
        all of them. ``return_kv``: also return this call's own ``(key, value)``."""
        cfg = self.config
        dense = functools.partial(Dense, use_bias=False, lora=self.lora, dtype=self.dtype,
                                  param_dtype=self.param_dtype)
        b, length, _ = x.shape
        hd = cfg.head_dim
        queries = x if rows is None else x[:, rows]
        query = dense(cfg.num_attention_heads * hd, ("embed", "heads"), name="q_proj")(queries)
        key = dense(cfg.num_key_value_heads * hd, ("embed", "kv_heads"), name="k_proj")(x)
        value = dense(cfg.num_key_value_heads * hd, ("embed", "kv_heads"), name="v_proj")(x)
        query = query.reshape(b, queries.shape[1], cfg.num_attention_heads, hd)
        key = key.reshape(b, length, cfg.num_key_value_heads, hd)
        value = value.reshape(b, length, cfg.num_key_value_heads, hd)
        query = rms_norm("q_norm", cfg.rms_norm_eps, self.dtype, self.param_dtype)(query)
        key = rms_norm("k_norm", cfg.rms_norm_eps, self.dtype, self.param_dtype)(key)
        cos, sin = cos[:, :, None, :], sin[:, :, None, :]
        key = apply_rotary(key, cos, sin)
        if rows is not None:
            cos, sin = cos[:, rows], sin[:, rows]
        query = apply_rotary(query, cos, sin)
        query = nn.with_logical_constraint(query, ("act_batch", "act_length", "act_heads", None))
        key = nn.with_logical_constraint(key, ("act_batch", "act_length", "act_kv_heads", None))
        value = nn.with_logical_constraint(value, ("act_batch", "act_length", "act_kv_heads", None))
        own = (key, value)
        offset = 0
        if prefix is not None:
            offset = prefix[0].shape[1]
            key = jnp.concatenate([prefix[0].astype(key.dtype), key], axis=1)
            value = jnp.concatenate([prefix[1].astype(value.dtype), value], axis=1)
        if self.attention_impl == "xla" and rows is None:
            out = blocked_causal_attention(query, key, value, attention_mask, query_offset=offset)
        else:
            absolute = None if rows is None and not offset else offset + (np.arange(length) if rows is None else rows)
            arguments = attention_arguments(attention_mask, b, offset + length, self.attention_impl, absolute)
            out = jax.nn.dot_product_attention(query, key, value, **arguments)
        out = out.reshape(b, queries.shape[1], cfg.num_attention_heads * hd)
        out = dense(cfg.hidden_size, ("heads", "embed"), name="o_proj")(out)
        return (out, own) if return_kv else out


class TextMLP(nn.Module):
    """SwiGLU: ``down(silu(gate(x)) * up(x))``."""

    config: Qwen3VLTextConfig
    dtype: Any
    param_dtype: Any
    lora: LoRAConfig | None

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        dense = functools.partial(Dense, use_bias=False, lora=self.lora, dtype=self.dtype,
                                  param_dtype=self.param_dtype)
        gate = dense(cfg.intermediate_size, ("embed", "mlp"), name="gate_proj")(x)
        up = dense(cfg.intermediate_size, ("embed", "mlp"), name="up_proj")(x)
        hidden = nn.with_logical_constraint(jax.nn.silu(gate) * up, ("act_batch", "act_length", "act_mlp"))
        return dense(cfg.hidden_size, ("mlp", "embed"), name="down_proj")(hidden)


class DecoderLayer(nn.Module):
    config: Qwen3VLTextConfig
    dtype: Any
    param_dtype: Any
    lora: LoRAConfig | None
    attention_impl: str = "xla"

    @nn.compact
    def __call__(self, x, cos, sin, attention_mask, rows=None, prefix=None, return_kv: bool = False):
        """``rows``: None or the positions whose outputs alone are computed; ``prefix``, ``return_kv``
        (then ``(x, (key, value))``): ``TextAttention``'s."""
        cfg = self.config
        kwargs = dict(config=cfg, dtype=self.dtype, param_dtype=self.param_dtype, lora=self.lora)
        normed = rms_norm("input_layernorm", cfg.rms_norm_eps, self.dtype, self.param_dtype)(x)
        residual = x if rows is None else x[:, rows]
        attended = TextAttention(**kwargs, attention_impl=self.attention_impl, name="self_attn")(
            normed, cos, sin, attention_mask, rows, prefix, return_kv)
        attended, own = attended if return_kv else (attended, None)
        x = residual + attended
        normed = rms_norm("post_attention_layernorm", cfg.rms_norm_eps, self.dtype, self.param_dtype)(x)
        x = x + TextMLP(**kwargs, name="mlp")(normed)
        x = nn.with_logical_constraint(x, ("act_batch", "act_length", "act_embed"))
        return (x, own) if return_kv else x


def attention_mask_4d(attention_mask: jax.Array | None, batch: int, length: int) -> jax.Array:
    """Causal AND key-padding mask ``[B, 1, L, L]`` bool from ``attention_mask [B, L]`` (1 = token)."""
    causal = jnp.tril(jnp.ones((length, length), bool))[None, None]
    if attention_mask is None:
        return jnp.broadcast_to(causal, (batch, 1, length, length))
    return causal & attention_mask.astype(bool)[:, None, None, :]


QUERY_BLOCK = 128   # queries per block of ``blocked_causal_attention``


def blocked_causal_attention(query, key, value, attention_mask: jax.Array | None, block: int = QUERY_BLOCK,
                             query_offset: int = 0):
    """Causal & key-padding attention, ``query [B, L, N, hd]``, ``key`` / ``value [B, O + L, K, hd]``
    -> ``[B, L, N, hd]``, in blocks of ``block`` queries, each against the keys up to its last
    query only. Query i sits at position ``query_offset`` (O) + i: the keys of the O positions
    before it (a cached prefix) come first; ``attention_mask [B, O + L]``.

    Equal to ``jax.nn.dot_product_attention`` with ``attention_mask_4d`` up to float summation
    order at every query that attends a key (a key past a block's last query has weight exactly
    0 there; a padding query before the first token, which attends none, averages the values of
    its block's keys instead of all L: no token reads it). It never computes the masked upper
    half of the ``[L, L]`` logits, and each block's logits stay cache-sized: the monitor's
    decoder over a 128 px, H = 8 window (L = 1128) runs ~3x faster on CPU.
    """
    batch, length = query.shape[:2]
    outputs = []
    for start in range(0, length, block):
        stop = min(start + block, length)
        last = query_offset + stop   # keys up to the block's last query
        causal = (np.arange(last)[None, :] <= np.arange(query_offset + start, last)[:, None])[None, None]
        mask = (jnp.broadcast_to(causal, (batch, 1, stop - start, last)) if attention_mask is None
                else causal & attention_mask[:, None, None, :last].astype(bool))
        outputs.append(jax.nn.dot_product_attention(query[:, start:stop], key[:, :last], value[:, :last],
                                                    mask=mask, implementation="xla"))
    return outputs[0] if len(outputs) == 1 else jnp.concatenate(outputs, axis=1)


def attention_arguments(attention_mask: jax.Array | None, batch: int, length: int, implementation: str,
                        rows: np.ndarray | None = None) -> dict:
    """Keyword arguments of ``jax.nn.dot_product_attention`` for causal attention over the tokens
    of ``attention_mask [B, L]`` (1 = token; None: no padding), queries at positions ``rows``
    (None: all).

    ``"xla"``: the dense causal & key-padding ``mask [B, 1, L, L]`` (``TextAttention`` attends a
    full sequence with ``blocked_causal_attention`` instead: the same keys). ``"cudnn"``:
    ``is_causal=True``, so cuDNN's fused kernel never computes the masked half, plus only the
    key padding, as a mask (jax hands it to cuDNN as a bias). The
    padding cannot be sequence lengths: the monitor's prompts are left-padded and pad whole
    timesteps inside the sequence, which ``key_value_seq_lengths`` (padding at the end only)
    would attend to. With ``rows`` (queries not aligned with keys) the dense mask's rows.
    Either way the same keys are attended (tests check it on CPU with ``implementation="xla"``).
    """
    if implementation not in ATTENTION_IMPLEMENTATIONS:
        raise ValueError(f"attention_impl {implementation!r} is not one of {ATTENTION_IMPLEMENTATIONS}")
    if implementation == "xla" or rows is not None:
        mask = attention_mask_4d(attention_mask, batch, length)
        return {"mask": mask if rows is None else mask[:, :, rows], "implementation": implementation}
    arguments = {"is_causal": True, "implementation": implementation}
    if attention_mask is not None:
        keys = attention_mask.astype(bool)[:, None, None, :]
        arguments["mask"] = jnp.broadcast_to(keys, (batch, 1, length, length))
    return arguments


class Qwen3TextModel(nn.Module):
    """The decoder; ``attend`` gives tied-embedding logits. ``attention_impl``: ``attention_arguments``."""

    config: Qwen3VLTextConfig
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: bool = False
    lora: LoRAConfig | None = None
    attention_impl: str = "xla"

    def setup(self):
        cfg = self.config
        dtype, param_dtype = jnp.dtype(self.dtype), jnp.dtype(self.param_dtype)
        self.embed_tokens = nn.Embed(
            cfg.vocab_size, cfg.hidden_size, dtype=dtype, param_dtype=param_dtype,
            embedding_init=nn.with_logical_partitioning(nn.initializers.normal(0.02), ("vocab", "embed")),
        )
        # return_kv (argument 7, counting self) selects the outputs: static under remat.
        layer_cls = nn.remat(DecoderLayer, static_argnums=(7,)) if self.remat else DecoderLayer
        self.layers = [layer_cls(cfg, dtype, param_dtype, self.lora, self.attention_impl)
                       for _ in range(cfg.num_hidden_layers)]
        self.norm = rms_norm(None, cfg.rms_norm_eps, dtype, param_dtype)

    def __call__(
        self,
        input_ids: jax.Array,
        position_ids: jax.Array,
        attention_mask: jax.Array | None = None,
        visual_mask: jax.Array | None = None,
        visual_embeds: jax.Array | None = None,
        deepstack_embeds: tuple[jax.Array, ...] = (),
        token_embedding_overrides: Mapping[int, jax.Array] | None = None,
        output_positions: tuple[int, ...] | None = None,
        prefix: tuple[tuple[jax.Array, jax.Array], ...] | None = None,
    ) -> jax.Array:
        """Runs the decoder.

        Args:
          input_ids: ``[B, L]`` int.
          position_ids: ``[3, B, L]`` (t, h, w) MRoPE positions.
          attention_mask: ``[B, L]`` 1 for tokens, 0 for padding (None: no padding).
          visual_mask: ``[B, L]`` bool, True at image-token positions.
          visual_embeds: ``[T_img, D]`` image embeddings in sequence order (row-major over B, L).
          deepstack_embeds: tuple of ``[T_img, D]``; entry k is added at visual positions after
            decoder layer k.
          token_embedding_overrides: ``{token_id: [D] row}`` replacing the embedding-table row
            of that id (e.g. a learned readout-token embedding).
          output_positions: only these positions' hidden states (the last layer computes those
            rows alone): ``[B, len(output_positions), D]``.
          prefix: ``prefix_cache`` of the same sequence's first P positions (no image token
            among them), one ``(key, value)`` per layer: only positions P.. are computed, and the
            result is ``[B, L - P, D]`` (or the ``output_positions`` rows), the same numbers as
            without it up to float summation order.

        Returns:
          ``[B, L, D]`` final hidden states after the last RMSNorm.
        """
        batch, length = input_ids.shape
        dtype = jnp.dtype(self.dtype)
        x = self.embed_tokens(input_ids)
        for token_id, row in (token_embedding_overrides or {}).items():
            x = jnp.where((input_ids == int(token_id))[..., None], row.astype(dtype), x)
        if visual_embeds is not None:
            # Row r of the flattened sequence reads visual row (number of visual tokens before r).
            source = jnp.clip(jnp.cumsum(visual_mask.reshape(-1)) - 1, 0, visual_embeds.shape[0] - 1)

            def at_visual_positions(table, fill, positions=None):
                rows = jnp.take(table.astype(dtype), source, axis=0).reshape(batch, length, -1)
                is_visual = visual_mask
                if positions is not None:
                    rows, is_visual = rows[:, positions], visual_mask[:, positions]
                return jnp.where(is_visual[..., None], rows, fill)

            x = at_visual_positions(visual_embeds, x)
        x = nn.with_logical_constraint(x.astype(dtype), ("act_batch", "act_length", "act_embed"))
        cos, sin = text_rotary(position_ids, self.config)
        start = 0 if prefix is None else prefix[0][0].shape[1]     # positions computed: start..
        if prefix is not None:
            if len(prefix) != len(self.layers):
                raise ValueError(f"prefix holds {len(prefix)} layers' keys and values, the decoder has {len(self.layers)}")
            x, cos, sin = x[:, start:], cos[:, start:], sin[:, start:]
        rows = None                                                 # indices into x
        for index, layer in enumerate(self.layers):
            if output_positions is not None and index == len(self.layers) - 1:
                rows = np.asarray(output_positions) - start
            x = layer(x, cos, sin, attention_mask, rows, None if prefix is None else prefix[index], False)
            if visual_embeds is not None and index < len(deepstack_embeds):
                positions = None if not start and rows is None else start + (
                    np.arange(length - start) if rows is None else rows)
                x = x + at_visual_positions(deepstack_embeds[index], jnp.zeros((), dtype), positions)
        return self.norm(x)

    def prefix_cache(self, input_ids: jax.Array, position_ids: jax.Array, attention_mask: jax.Array | None,
                     length: int) -> tuple[tuple[jax.Array, jax.Array], ...]:
        """Per layer ``(key, value) [B, P, K, hd]`` (normed and rotated) of the first ``length`` = P
        positions of a sequence that holds no image token and no token of
        ``token_embedding_overrides`` there (the monitor's instruction block): under causal attention they depend on those positions alone, so ``__call__(...,
        prefix=...)`` over the same sequence reuses them. Inputs as ``__call__``'s, the whole sequence."""
        ids = input_ids[:, :length]
        x = self.embed_tokens(ids).astype(jnp.dtype(self.dtype))
        cos, sin = text_rotary(position_ids[:, :, :length], self.config)
        mask = None if attention_mask is None else attention_mask[:, :length]
        cache = []
        for layer in self.layers:
            x, own = layer(x, cos, sin, mask, None, None, True)
            cache.append(own)
        return tuple(cache)

    def attend(self, hidden: jax.Array) -> jax.Array:
        """Tied LM head: ``hidden [B, L, D] @ embed_tokens.T`` -> ``[B, L, V]``."""
        return self.embed_tokens.attend(hidden)
