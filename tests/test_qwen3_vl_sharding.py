"""The real Qwen3-VL-4B shape through ``jax.eval_shape`` and its sharding on 8 CPU devices.

Checks the exact parameter counts of the released 4B model (415,347,712 vision params,
4,437,815,808 total with the tied LM head), that DEFAULT_RULES on a (data=2, fsdp=4,
tensor=1) mesh shard every parameter over 1M elements, reports bytes per device, and runs a
tiny model jitted on that mesh with sharded params and batch (logical constraints resolve)
to the same outputs as on one device; per-block remat keeps values and gradients.
"""

from __future__ import annotations

import json
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipelines import synthetic_hf
from rmjax import sharding
from rmjax.models.qwen3_vl import Qwen3VL, Qwen3VLConfig, get_rope_index
from rmjax.models.qwen3_vl.model import init_variables

CONFIG_4B = pathlib.Path(__file__).parents[1] / "configs" / "qwen3_vl_4b_config.json"  # the release config.json


def count(tree) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def abstract_4b():
    config = Qwen3VLConfig.from_hf_dict(json.loads(CONFIG_4B.read_text()))
    return config, jax.eval_shape(lambda: init_variables(config, jax.random.key(0)))["params"]


def test_4b_parameter_counts(abstract_4b):
    config, abstract = abstract_4b
    params = nn.unbox(abstract)
    assert config.tie_word_embeddings and "lm_head" not in params
    assert count(params["visual"]) == 415_347_712
    assert count(params) == 4_437_815_808


def test_4b_default_rules_shard_every_large_param(abstract_4b):
    _, abstract = abstract_4b
    assert len(jax.devices()) >= 8, "conftest.py sets 8 simulated CPU devices"
    mesh = sharding.make_mesh({"data": 2, "fsdp": 4, "tensor": 1}, devices=jax.devices()[:8])
    shardings = sharding.param_shardings(abstract, mesh)
    params = nn.unbox(abstract)
    replicated_large = []
    bytes_per_device = {"float32": 0, "bfloat16": 0}
    for (path, leaf), named in zip(jax.tree_util.tree_leaves_with_path(params), jax.tree.leaves(shardings),
                                   strict=True):
        shard = named.shard_shape(leaf.shape)
        if leaf.size > 1_000_000 and int(np.prod(shard)) == leaf.size:
            replicated_large.append(sharding.path_str(path))
        bytes_per_device["float32"] += int(np.prod(shard)) * 4
        bytes_per_device["bfloat16"] += int(np.prod(shard)) * 2
    assert not replicated_large, f"params over 1M elements left replicated: {replicated_large}"
    total = count(params)
    # fsdp=4 splits every large param; the remaining replicated params are norms and biases.
    assert bytes_per_device["float32"] < total * 4 / 4 * 1.001
    print(f"4B bytes per device on (data=2, fsdp=4): fp32 {bytes_per_device['float32'] / 2**30:.3f} GiB, "
          f"bf16 {bytes_per_device['bfloat16'] / 2**30:.3f} GiB (total fp32 {total * 4 / 2**30:.2f} GiB)")


def test_tiny_forward_on_mesh_equals_single_device():
    config = Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict("mha_untied"))
    abstract, params = synthetic_hf.random_rmjax_params(config)
    rng = np.random.default_rng(0)
    batch = 8
    images = rng.integers(0, 256, (batch, 1, 32, 64, 3), dtype=np.uint8)
    image = [config.vision_start_token_id] + [config.image_token_id] * 2 + [config.vision_end_token_id]
    ids = np.array([[5] + image + rng.integers(0, 240, 3).tolist() for _ in range(batch)])
    mask = np.ones_like(ids)
    mask[:2, :1] = 0
    position_ids, _ = get_rope_index(ids, np.array([[1, 2, 4]] * batch), mask, config)
    model = Qwen3VL(config)

    def forward(p, i, x, m, pos):
        return model.apply({"params": p}, i, images=x, attention_mask=m, position_ids=pos).logits

    single = jax.jit(forward)(params, ids, images, mask, position_ids)

    mesh = sharding.make_mesh({"data": 2, "fsdp": 4, "tensor": 1}, devices=jax.devices()[:8])
    param_sharding = sharding.param_shardings(abstract, mesh)
    batch_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(("data", "fsdp")))
    pos_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, ("data", "fsdp")))
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.DEFAULT_RULES):
        sharded = jax.jit(forward)(
            jax.device_put(params, param_sharding), jax.device_put(ids, batch_sharding),
            jax.device_put(images, batch_sharding), jax.device_put(mask, batch_sharding),
            jax.device_put(position_ids, pos_sharding),
        )
    assert sharded.sharding.spec[0] == ("data", "fsdp")  # the act_batch constraint held
    np.testing.assert_allclose(np.asarray(sharded), np.asarray(single), atol=1e-4, rtol=0)
    assert jnp.isfinite(sharded).all()


def test_remat_keeps_values_and_gradients():
    """Per-block remat changes memory, not math: one checkpoint per vision block and decoder
    layer in the traced graph, and the same logits and gradients (<= 1e-5) as without."""
    config = Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict("mha_untied"))
    _, params = synthetic_hf.random_rmjax_params(config)
    images = np.random.default_rng(0).integers(0, 256, (1, 1, 32, 64, 3), dtype=np.uint8)
    image = [config.vision_start_token_id] + [config.image_token_id] * 2 + [config.vision_end_token_id]
    ids = np.array([[3] + image + [4, 5]])
    position_ids, _ = get_rope_index(ids, np.array([[1, 2, 4]]), None, config)
    remat_config = config.replace(remat=True)

    def forward(cfg, p, with_images=True):
        if with_images:
            return Qwen3VL(cfg).apply({"params": p}, ids, images=images, position_ids=position_ids).logits
        return Qwen3VL(cfg).apply({"params": p}, np.array([[3, 4, 5, 6, 7, 8]])).logits

    jaxpr = jax.make_jaxpr(lambda p: forward(remat_config, p))(params)
    checkpoints = [eqn for eqn in jaxpr.eqns if "remat" in eqn.primitive.name or "checkpoint" in eqn.primitive.name]
    assert len(checkpoints) == config.vision.depth + config.text.num_hidden_layers

    def loss_and_grads(cfg):
        def loss(p):
            logits = forward(cfg, p, with_images=False)
            return jnp.mean(jax.nn.logsumexp(logits, -1)), logits

        (_, logits), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
        return logits, grads["language_model"]

    plain_logits, plain_grads = loss_and_grads(config)
    remat_logits, remat_grads = loss_and_grads(remat_config)
    np.testing.assert_allclose(np.asarray(remat_logits), np.asarray(plain_logits), atol=1e-5, rtol=0)
    for plain, remat in zip(jax.tree.leaves(plain_grads), jax.tree.leaves(remat_grads), strict=True):
        np.testing.assert_allclose(np.asarray(remat), np.asarray(plain), atol=1e-5, rtol=0)
    assert np.abs(np.asarray(plain_grads["layers_0"]["self_attn"]["q_proj"]["kernel"])).max() > 0
