"""LoRA: target selection, B=0 identity, strip (frozen base, no copy), merge, NumPy reference.

Tolerances: stripped params give bit-identical outputs; B=0 adds an exact zero but compiles
to a different fusion, so <= 1e-5 abs on logits of magnitude ~1-10; merged kernels vs LoRA-on
outputs <= 1e-4 abs on logits of magnitude ~10 (fp32 reassociation); the Dense vs NumPy
reference <= 1e-5.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipelines import synthetic_hf
from rmjax import lora
from rmjax.models.qwen3_vl import Qwen3VL, Qwen3VLConfig, get_rope_index

TARGETS = (r"visual/blocks_\d+/attn/qkv", r"visual/merger/linear_fc1",
           r"language_model/layers_1/self_attn/(q|v)_proj", r"language_model/layers_\d+/mlp/down_proj")
EXPECTED_MODULES = {
    "visual/blocks_0/attn/qkv", "visual/blocks_1/attn/qkv", "visual/merger/linear_fc1",
    "language_model/layers_1/self_attn/q_proj", "language_model/layers_1/self_attn/v_proj",
    "language_model/layers_0/mlp/down_proj", "language_model/layers_1/mlp/down_proj",
}
LORA = lora.LoRAConfig(rank=4, alpha=8.0, targets=TARGETS)


@pytest.fixture(scope="module")
def setup():
    config = Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict("mha_untied"), lora=LORA)
    abstract, params = synthetic_hf.random_rmjax_params(config)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 1, 32, 64, 3), dtype=np.uint8)
    image = [config.vision_start_token_id] + [config.image_token_id] * 2 + [config.vision_end_token_id]
    ids = np.array([[3] + image + [4, 5], [6, 7] + image + [8]])
    position_ids, _ = get_rope_index(ids, np.array([[1, 2, 4]] * 2), None, config)
    model = Qwen3VL(config)
    forward = jax.jit(lambda p: model.apply({"params": p}, ids, images=images, position_ids=position_ids).logits)
    return config, abstract, params, forward


def lora_modules(tree) -> set[str]:
    paths = {"/".join(str(k.key) for k in path[:-1])
             for path, _ in jax.tree_util.tree_leaves_with_path(tree, is_leaf=lambda x: isinstance(x, nn.Partitioned))
             if path[-1].key == "lora_a"}
    return paths


def test_targets_select_exact_modules_and_axes(setup):
    _, abstract, params, _ = setup
    with_lora = lora.init_lora(params, LORA, jax.random.key(1))
    assert lora_modules(with_lora) == EXPECTED_MODULES
    qkv = with_lora["visual"]["blocks_0"]["attn"]["qkv"]
    assert qkv["lora_a"].shape == (qkv["kernel"].shape[0], 4) and qkv["lora_b"].shape == (4, qkv["kernel"].shape[1])
    assert not np.any(np.asarray(qkv["lora_b"])) and np.std(np.asarray(qkv["lora_a"])) > 0.05
    mask = lora.lora_mask(with_lora)
    assert sum(jax.tree.leaves(mask)) == 2 * len(EXPECTED_MODULES)
    # Boxed (abstract) trees: the LoRA leaves get the kernel's logical axes plus lora_rank.
    boxed = jax.eval_shape(lambda: lora.init_lora(abstract, LORA, jax.random.key(1)))
    assert lora_modules(boxed) == EXPECTED_MODULES
    down = boxed["language_model"]["layers_0"]["mlp"]["down_proj"]
    assert down["lora_a"].names == ("mlp", "lora_rank") and down["lora_b"].names == ("lora_rank", "embed")


def test_zero_b_and_stripped_params_equal_base(setup):
    _, _, params, forward = setup
    with_lora = lora.init_lora(params, LORA, jax.random.key(1))
    base_logits = forward(params)
    np.testing.assert_allclose(np.asarray(forward(with_lora)), np.asarray(base_logits), atol=1e-5, rtol=0)
    stripped = lora.strip_lora(with_lora)
    assert jax.tree.structure(stripped) == jax.tree.structure(params)
    assert all(a is b for a, b in zip(jax.tree.leaves(stripped), jax.tree.leaves(params)))  # no copy
    np.testing.assert_array_equal(np.asarray(forward(stripped)), np.asarray(base_logits))


def test_merge_equals_lora_on(setup):
    _, _, params, forward = setup
    with_lora = lora.init_lora(params, LORA, jax.random.key(1))
    keys = iter(jax.random.split(jax.random.key(2), 100))
    trained = jax.tree_util.tree_map_with_path(
        lambda path, x: jax.random.normal(next(keys), x.shape) * 0.3 if path[-1].key == "lora_b" else x, with_lora)
    lora_logits = forward(trained)
    base_logits = forward(params)
    assert np.abs(np.asarray(lora_logits) - np.asarray(base_logits)).max() > 0.1  # LoRA is active
    merged = lora.merge_lora(trained, LORA)
    assert jax.tree.structure(merged) == jax.tree.structure(params)
    np.testing.assert_allclose(np.asarray(forward(merged)), np.asarray(lora_logits), atol=1e-4, rtol=0)


def test_dense_matches_numpy_reference():
    config = lora.LoRAConfig(rank=3, alpha=6.0, targets=(".*",))
    dense = lora.Dense(5, ("embed", "mlp"), lora=config)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 7, 4)).astype(np.float32)
    kernel, bias = rng.standard_normal((4, 5)), rng.standard_normal(5)
    lora_a, lora_b = rng.standard_normal((4, 3)), rng.standard_normal((3, 5))
    params = {"kernel": kernel, "bias": bias, "lora_a": lora_a, "lora_b": lora_b}
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    got = dense.apply({"params": params}, x)
    expected = x @ kernel + bias + 2.0 * (x @ lora_a) @ lora_b
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-5, rtol=0)


def test_errors():
    params = {"visual": {"blocks_0": {"attn": {"qkv": {"kernel": jnp.zeros((4, 12)), "bias": jnp.zeros(12)}}}}}
    with pytest.raises(ValueError, match=r"match no Dense module path"):
        lora.init_lora(params, lora.LoRAConfig(2, 4.0, (r"visual/blocks_\d+/attn/qkv", "nothing/here")),
                       jax.random.key(0))
    with pytest.raises(ValueError, match="tuple of regexes"):
        lora.LoRAConfig(2, 4.0, "visual/.*")
    dense = lora.Dense(12, ("embed", "heads"), lora=None)
    with_lora = lora.init_lora(params, lora.LoRAConfig(2, 4.0, (".*qkv",)), jax.random.key(0))
    with pytest.raises(ValueError, match="config has lora=None"):
        dense.apply({"params": with_lora["visual"]["blocks_0"]["attn"]["qkv"]}, jnp.zeros((1, 4)))
