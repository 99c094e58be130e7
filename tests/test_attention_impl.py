"""``attention_impl``: the cuDNN arguments attend to exactly the keys of today's dense-mask path.

No GPU here, so the arguments built for ``implementation="cudnn"`` are run with
``implementation="xla"`` and compared with the dense causal & key-padding mask, for no padding,
right padding, the monitor's left padding with padded timesteps inside the sequence, and the
serving path's query rows; and a whole Qwen3-VL forward with ``attention_impl="cudnn"`` hands
``cudnn`` to every attention call and (run as XLA) computes the same logits. The XLA path's
``blocked_causal_attention`` (query blocks against their causal keys only) equals the dense mask
to 1e-6 at every query that attends a key, for a block that does not divide L and one block,
and with its queries after a cached prefix of keys (``query_offset``). The decoder over a
sequence's positions after a cached prefix (``Qwen3TextModel.prefix_cache``, what a streaming
monitor keeps of its instruction) equals the whole sequence's at those positions, to 1e-5.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipelines import synthetic_hf
from rmjax.models.qwen3_vl import Qwen3VL, Qwen3VLConfig, dummy_inputs, init_variables
from rmjax.models.qwen3_vl.text import Qwen3TextModel, attention_arguments, attention_mask_4d, \
    blocked_causal_attention

B, L, HEADS, KV_HEADS, HEAD_DIM = 3, 12, 4, 2, 8
MASKS = {
    "none": None,
    "right_padded": np.array([[1] * 12, [1] * 9 + [0] * 3, [1] * 5 + [0] * 7], np.int32),
    # instruction block left-padded, then a padded timestep (4 tokens), then real timesteps
    "monitor": np.array([[0, 0, 1, 1, 0, 0, 0, 0, 1, 1, 1, 1], [1] * 12, [0, 1, 1, 1, 1, 1, 1, 1, 0, 1, 1, 1]],
                        np.int32),
}


def _as_xla(arguments):
    return {**arguments, "implementation": "xla"}


def _attention_inputs(seed: int, name: str):
    """Random ``(query, key, value)``, the ``[B, L]`` padding mask ``MASKS[name]`` and its dense
    causal & key-padding mask."""
    q_key, k_key, v_key = jax.random.split(jax.random.key(seed), 3)
    query = jax.random.normal(q_key, (B, L, HEADS, HEAD_DIM))
    key = jax.random.normal(k_key, (B, L, KV_HEADS, HEAD_DIM))
    value = jax.random.normal(v_key, (B, L, KV_HEADS, HEAD_DIM))
    mask = None if MASKS[name] is None else jnp.asarray(MASKS[name])
    return (query, key, value), mask, attention_mask_4d(mask, B, L)


@pytest.mark.parametrize("name", sorted(MASKS))
@pytest.mark.parametrize("rows", [None, np.array([10, 11])])
def test_cudnn_arguments_attend_like_the_dense_mask(name, rows):
    (query, key, value), mask, dense = _attention_inputs(0, name)
    queries = query if rows is None else query[:, rows]
    expected = jax.nn.dot_product_attention(queries, key, value, mask=dense if rows is None else dense[:, :, rows])
    cudnn = attention_arguments(mask, B, L, "cudnn", rows)
    assert cudnn.pop("implementation") == "cudnn"
    if rows is None:
        assert cudnn["is_causal"] is True  # cuDNN skips the masked half instead of reading a causal mask
        if mask is None:
            assert "mask" not in cudnn
    got = jax.nn.dot_product_attention(queries, key, value, **cudnn)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-6, atol=1e-6)
    xla = attention_arguments(mask, B, L, "xla", rows)
    np.testing.assert_array_equal(np.asarray(jax.nn.dot_product_attention(queries, key, value, **xla)),
                                  np.asarray(expected))


@pytest.mark.parametrize("name", sorted(MASKS))
@pytest.mark.parametrize("block", [5, 12])
def test_blocked_causal_attention_equals_the_dense_mask(name, block):
    qkv, mask, dense = _attention_inputs(2, name)
    expected = np.asarray(jax.nn.dot_product_attention(*qkv, mask=dense))
    got = np.asarray(jax.jit(blocked_causal_attention, static_argnums=4)(*qkv, mask, block))
    attends = np.asarray(dense).any(axis=-1)[:, 0]               # [B, L]: the query sees some key
    assert attends.sum() > B * L // 2
    np.testing.assert_allclose(got[attends], expected[attends], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", sorted(MASKS))
@pytest.mark.parametrize("offset", [4, 7])
def test_blocked_attention_after_a_prefix_equals_the_dense_mask_rows(name, offset):
    qkv, mask, dense = _attention_inputs(3, name)
    query, key, value = qkv
    expected = np.asarray(jax.nn.dot_product_attention(query[:, offset:], key, value, mask=dense[:, :, offset:]))
    got = np.asarray(blocked_causal_attention(query[:, offset:], key, value, mask, 3, query_offset=offset))
    attends = np.asarray(dense).any(axis=-1)[:, 0, offset:]
    np.testing.assert_allclose(got[attends], expected[attends], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("implementation", ["xla", "cudnn"])
@pytest.mark.parametrize("output_positions", [None, (13, 17)])
@pytest.mark.parametrize("variant", ["mha_untied", "gqa_tied"])
def test_decoder_after_a_cached_prefix_equals_the_whole_sequence(monkeypatch, implementation, output_positions,
                                                                 variant):
    """A left-padded prefix of P = 6 text tokens, then image tokens (with deepstack) and text; a
    padded span after the prefix. cudnn's arguments run as XLA (no GPU here); the GQA variant's
    layers are rematerialised (as in the 4B training config)."""
    original = jax.nn.dot_product_attention
    monkeypatch.setattr(jax.nn, "dot_product_attention", lambda *a, **k: original(*a, **_as_xla(k)))
    config = Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict(variant)).text
    decoder = Qwen3TextModel(config, attention_impl=implementation, remat=variant == "gqa_tied")
    batch, length, prefix = 2, 18, 6
    rng = np.random.default_rng(0)
    input_ids = rng.integers(1, 50, (batch, length)).astype(np.int32)
    visual_mask = np.zeros((batch, length), bool)
    visual_mask[:, [7, 8, 9, 12, 13]] = True
    attention_mask = np.ones((batch, length), np.int32)
    attention_mask[0, :2] = 0          # the prefix left-padded
    attention_mask[1, 10:12] = 0       # a padded span after it
    position_ids = np.cumsum(attention_mask, -1)[None].repeat(3, 0).astype(np.int32)
    visual_embeds = rng.normal(size=(int(visual_mask.sum()), config.hidden_size)).astype(np.float32)
    deepstack = tuple(rng.normal(size=visual_embeds.shape).astype(np.float32) for _ in range(2))
    inputs = dict(input_ids=input_ids, position_ids=position_ids, attention_mask=attention_mask,
                  visual_mask=visual_mask, visual_embeds=visual_embeds, deepstack_embeds=deepstack,
                  output_positions=output_positions)
    variables = decoder.init(jax.random.key(0), **inputs)
    whole = np.asarray(decoder.apply(variables, **inputs))
    cache = decoder.apply(variables, input_ids, position_ids, attention_mask, prefix, method="prefix_cache")
    assert len(cache) == config.num_hidden_layers and cache[0][0].shape[:2] == (batch, prefix)
    after = np.asarray(decoder.apply(variables, **inputs, prefix=cache))
    expected = whole if output_positions is not None else whole[:, prefix:]
    assert after.shape == expected.shape
    np.testing.assert_allclose(after, expected, rtol=1e-5, atol=1e-5)


def test_unknown_implementation_is_refused():
    with pytest.raises(ValueError, match="attention_impl 'flash'"):
        attention_arguments(None, B, L, "flash")
    with pytest.raises(ValueError, match="attention_impl 'flash'"):
        Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict("mha_untied"), attention_impl="flash")


def test_model_switch_reaches_every_attention_call(monkeypatch):
    config = Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict("mha_untied"))
    variables = init_variables(config, jax.random.key(1))
    inputs = dummy_inputs(config)
    inputs["attention_mask"] = np.ones_like(inputs["input_ids"])
    inputs["attention_mask"][0, -1] = 0
    expected = Qwen3VL(config).apply(variables, **inputs)
    seen = []
    original = jax.nn.dot_product_attention

    def as_xla(*args, **kwargs):  # no GPU here: record the implementation, run XLA
        seen.append(kwargs.get("implementation"))
        return original(*args, **_as_xla(kwargs))

    monkeypatch.setattr(jax.nn, "dot_product_attention", as_xla)
    got = Qwen3VL(config.replace(attention_impl="cudnn")).apply(variables, **inputs)
    layers = config.vision.depth + config.text.num_hidden_layers
    assert seen == ["cudnn"] * layers
    np.testing.assert_allclose(np.asarray(got.logits), np.asarray(expected.logits), rtol=1e-5, atol=1e-5)
