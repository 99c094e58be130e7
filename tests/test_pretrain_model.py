"""Stage-1 model: loss terms vs rmjax.losses, E_0 without gradient, masking, inputs, export, 4B build.

Uses the ``tiny`` config of configs/pretrain.py (random tiny Qwen3-VL vision tower, 64 px,
2 cameras) with a batch of 2 random examples.
"""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import pretrain as pretrain_configs
from rmjax import sharding
from rmjax.losses import pretrain as pretrain_losses
from rmjax.models import pretrain
from rmjax.models.qwen3_vl import preprocess
from rmjax.tree import merge_params

B = 2


def _random_batch(config, batch_size=B, image_size=64, seed=0):
    model_config = config.model
    rng = np.random.default_rng(seed)
    images = lambda: rng.integers(  # noqa: E731
        0, 256, (batch_size, 2, model_config.num_cameras, image_size, image_size, 3), dtype=np.uint8
    )
    tau = rng.integers(1, model_config.tau_max + 1, batch_size).astype(np.int32)
    tau[0] = 2  # at least one example with padded actions
    return {
        "context_images": images(),
        "future_images": images(),
        "state": rng.normal(size=(batch_size, model_config.state_dim)).astype(np.float32),
        "actions": rng.normal(size=(batch_size, model_config.tau_max, model_config.action_dim)).astype(np.float32),
        "action_mask": np.arange(model_config.tau_max)[None, :] < tau[:, None],
        "tau": tau,
    }


def _with_nonzero_lora(params, seed=1):
    """LoRA B is 0 at init (E_theta == E_0); give it values so the two differ."""
    keys = iter(jax.random.split(jax.random.PRNGKey(seed), 1000))

    def visit(path, leaf):
        if sharding.path_str(path).endswith("lora_b"):
            return 0.2 * jax.random.normal(next(keys), leaf.shape, leaf.dtype)
        return leaf

    return jax.tree_util.tree_map_with_path(visit, params)


def tiny_test_config():
    """The ``tiny`` config, one layer per module (tests compile it; CPU time is scarce)."""
    config = pretrain_configs.get_config("tiny")
    config.qwen.vision_config.depth = 1
    config.model.context_layers = 1
    config.model.predictor_layers = 1
    return config


@pytest.fixture(scope="module")
def setup():
    config = tiny_test_config()
    model, qwen_config = pretrain.model_from_config(config)
    batch = _random_batch(config)
    params = jax.jit(lambda rng: nn.meta.unbox(pretrain.init_params(model, rng, batch)))(jax.random.PRNGKey(0))
    params = _with_nonzero_lora(params)
    return config, model, qwen_config, batch, params


_APPLY_CACHE = {}


def _apply(model, params, batch, rng):
    """(model inputs, model outputs, E_0 targets) for one batch, jitted once per model."""
    if id(model) not in _APPLY_CACHE:
        def apply(params, batch, rng):
            args, grid_hw = pretrain.model_inputs(model, batch, rng)
            targets = pretrain.target_features(model, params, args[0], args[1], grid_hw)
            return args, model.apply({"params": params}, *args, grid_hw=grid_hw), targets

        _APPLY_CACHE[id(model)] = jax.jit(apply)
    return _APPLY_CACHE[id(model)](params, batch, rng)


def test_loss_terms_are_the_loss_functions_of_the_outputs(setup):
    """Every term of pretrain_loss equals rmjax.losses applied to the model's outputs."""
    config, model, _, batch, params = setup
    rng = jax.random.PRNGKey(3)
    loss, metrics = jax.jit(pretrain.make_loss_fn(model, config.sharding.rules))(params, batch, rng)
    args, outputs, targets = _apply(model, params, batch, rng)
    merged_mask = args[-1]
    expected_future = pretrain_losses.feature_prediction_loss(
        outputs["future"], targets[:, 1], jnp.ones(outputs["future"].shape[:-1], bool)
    )
    expected_inv = pretrain_losses.inverse_dynamics_loss(
        outputs["actions"], batch["actions"], batch["action_mask"], delta=config.model.huber_delta
    )
    expected_mask = pretrain_losses.masked_prediction_loss(outputs["masked_present"], targets[:, 0], merged_mask)
    np.testing.assert_allclose(metrics["loss_future"], expected_future, rtol=1e-5)
    np.testing.assert_allclose(metrics["loss_inv"], expected_inv, rtol=1e-5)
    np.testing.assert_allclose(metrics["loss_mask"], expected_mask, rtol=1e-5)
    total = expected_future + config.model.lambda_inv * expected_inv + config.model.lambda_mask * expected_mask
    np.testing.assert_allclose(loss, total, rtol=1e-5)
    assert 0 < float(metrics["masked_fraction"]) < 1
    # shapes of every output
    n = 16  # 64 px / patch 8 / merge 2 = 4 x 4 merged tokens
    cameras, out_dim = config.model.num_cameras, config.qwen.vision_config.out_hidden_size
    assert outputs["future"].shape == (B, cameras, n, out_dim)
    assert outputs["masked_present"].shape == (B, cameras, n, out_dim)
    assert outputs["actions"].shape == (B, config.model.tau_max, config.model.action_dim)
    assert targets.shape == (B, 2, cameras, n, out_dim)


def test_targets_are_the_frozen_base_encoder_without_gradient(setup):
    """E_0 = the tower on the same base arrays without LoRA; no gradient enters the target path."""
    _, model, _, batch, params = setup
    context_patches, future_patches, grid_hw = pretrain._patchify_batch(model, batch)
    targets_of = lambda p: pretrain.target_features(  # noqa: E731
        model, p, context_patches, future_patches, grid_hw
    )
    targets = _apply(model, params, batch, jax.random.PRNGKey(0))[2]
    no_lora_model = dataclasses.replace(model.visual, lora=None)
    frame_t = context_patches[:, 1].reshape(-1, *context_patches.shape[-2:])
    encode = jax.jit(lambda module, p: module.apply({"params": p}, frame_t, grid_hw=grid_hw)[0],
                     static_argnums=0)
    base_tokens = encode(no_lora_model, pretrain.strip_lora(params["visual"]))
    np.testing.assert_allclose(targets[:, 0].reshape(base_tokens.shape), base_tokens, atol=1e-5)
    adapted_tokens = encode(model.visual, params["visual"])
    assert float(jnp.max(jnp.abs(adapted_tokens - base_tokens))) > 1e-3, "LoRA should change E_theta"

    target_grads = jax.jit(jax.grad(lambda p: jnp.sum(targets_of(p) ** 2)))(params)
    for path, grad in jax.tree_util.tree_flatten_with_path(target_grads)[0]:
        assert not np.any(np.asarray(grad)), f"gradient through E_0 into {sharding.path_str(path)}"


def test_block_masks_are_aligned_rectangles_in_merge_block_order():
    rng = jax.random.PRNGKey(0)
    sample = jax.jit(pretrain.sample_block_masks, static_argnums=(1, 2), static_argnames=("num_blocks", "max_block"))
    masks = sample(rng, (64, 3), (4, 6), num_blocks=2, max_block=2)
    assert masks.shape == (64, 3, 24) and masks.dtype == jnp.bool_
    counts = np.asarray(masks).sum(-1)
    assert counts.min() >= 1 and counts.max() <= 8
    grid = np.asarray(masks).reshape(64 * 3, 4, 6)
    # a single block is a filled rectangle: its bounding box is all True
    single = np.asarray(sample(rng, (200,), (4, 6), num_blocks=1, max_block=3))
    for mask in single.reshape(200, 4, 6):
        rows, cols = np.nonzero(mask)
        assert mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1].all()
    assert grid.any(axis=(0, 2)).all() and grid.any(axis=(0, 1)).all(), "every row/col gets masked"
    # the patch mask (each merged token's 2x2 patches, repeat in merge-block order) equals the
    # raster upsampling of the merged mask put into merge-block order
    raster = np.repeat(np.repeat(grid, 2, axis=1), 2, axis=2)[..., None]  # [N, 8, 12, 1]
    in_block_order = np.asarray(preprocess.to_merge_block_order(jnp.asarray(raster), 2))[..., 0]
    np.testing.assert_array_equal(in_block_order, np.repeat(grid.reshape(-1, 24), 4, axis=-1))
    with pytest.raises(ValueError, match="could mask the whole"):
        pretrain.sample_block_masks(rng, (1,), (2, 2), num_blocks=1, max_block=2)


def test_masked_pixels_do_not_reach_the_masked_present_decoder(setup):
    """Masking happens before E_theta's attention: pixels inside masked blocks are invisible."""
    _, model, _, batch, params = setup
    rng = jax.random.PRNGKey(5)
    args, outputs, _ = _apply(model, params, batch, rng)
    merged_mask = np.asarray(args[-1]).reshape(B, -1, 4, 4)  # [B, C, 4, 4] merged grid
    pixel_mask = np.repeat(np.repeat(merged_mask, 16, axis=2), 16, axis=3)  # 16 px per merged token
    changed = dict(batch)
    context = batch["context_images"].copy()
    noise = np.random.default_rng(1).integers(0, 256, context[:, 1].shape, dtype=np.uint8)
    context[:, 1] = np.where(pixel_mask[..., None], noise, context[:, 1])
    changed["context_images"] = context
    _, changed_outputs, _ = _apply(model, params, changed, rng)
    np.testing.assert_allclose(changed_outputs["masked_present"], outputs["masked_present"], atol=1e-5)
    assert float(jnp.max(jnp.abs(changed_outputs["summary"] - outputs["summary"]))) > 1e-4


def test_state_and_actions_enter_only_the_predictor(setup):
    _, model, _, batch, params = setup
    rng = jax.random.PRNGKey(2)
    _, outputs, _ = _apply(model, params, batch, rng)
    changed = dict(batch, state=batch["state"] + 3.0)
    invalid = ~batch["action_mask"]
    changed["actions"] = np.where(invalid[..., None], 100.0, batch["actions"]).astype(np.float32)
    _, changed_outputs, _ = _apply(model, params, changed, rng)
    for name in ("summary", "masked_present", "actions"):
        np.testing.assert_array_equal(changed_outputs[name], outputs[name], err_msg=name)
    assert float(jnp.max(jnp.abs(changed_outputs["future"] - outputs["future"]))) > 1e-4
    # commands past tau are neither seen nor attended
    padded_only = dict(batch, actions=changed["actions"])
    _, padded_outputs, _ = _apply(model, params, padded_only, rng)
    np.testing.assert_allclose(padded_outputs["future"], outputs["future"], atol=1e-6)


def test_bad_batches_name_the_key(setup):
    _, model, _, batch, params = setup
    rng = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="missing keys \\['tau'\\]"):
        pretrain.pretrain_loss(params, {k: v for k, v in batch.items() if k != "tau"}, rng, model)
    with pytest.raises(ValueError, match="batch\\['state'\\] must have shape"):
        pretrain.pretrain_loss(params, dict(batch, state=batch["state"][:, :3]), rng, model)
    with pytest.raises(ValueError, match="context_images"):
        pretrain.pretrain_loss(params, dict(batch, context_images=batch["context_images"][:, :1]), rng, model)
    with pytest.raises(ValueError, match="action_mask.*bool"):
        pretrain.pretrain_loss(params, dict(batch, action_mask=batch["action_mask"].astype(np.float32)), rng, model)


def test_export_and_load_pretrained_branch(setup, tmp_path):
    config, model, qwen_config, batch, params = setup
    directory = pretrain.export_pretrained_branch(
        str(tmp_path / "export"), params, model, qwen_config, metadata={"cameras": ["front", "wrist"]}
    )
    branch = pretrain.load_pretrained_branch(directory)
    assert branch.metadata == {"cameras": ["front", "wrist"]}
    assert sorted(branch.params) == ["context_encoder", "visual"]
    assert branch.model.config == model.config and branch.qwen_config == qwen_config
    tokens, summary = jax.jit(branch.encode)(batch["context_images"])
    _, outputs, _ = _apply(model, params, batch, jax.random.PRNGKey(0))
    np.testing.assert_allclose(summary, outputs["summary"], atol=1e-5)
    assert tokens.shape == (B, 2 * config.model.num_cameras * 16, config.model.width)
    with pytest.raises(FileNotFoundError, match="not a pre-trained branch"):
        pretrain.load_pretrained_branch(str(tmp_path))


def test_qwen3vl_4b_config_builds_and_shards():
    """The paper-scale config traces (jax.eval_shape) and every large param is sharded."""
    config = pretrain_configs.get_config("qwen3vl_4b")
    model, _ = pretrain.model_from_config(config)
    batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                         _random_batch(config, batch_size=8, image_size=config.data.image_size))
    abstract = jax.eval_shape(lambda rng, batch: pretrain.init_params(model, rng, batch),
                              jax.random.PRNGKey(0), batch)
    unboxed = nn.meta.unbox(abstract)
    vision_base = pretrain.strip_lora(unboxed["visual"])
    assert sum(int(np.prod(x.shape)) for x in jax.tree.leaves(vision_base)) == 415_347_712
    lora = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(unboxed["visual"])) - 415_347_712
    assert lora > 0
    mesh = sharding.make_mesh({"data": 2, "fsdp": 4})
    shardings = sharding.param_shardings(abstract, mesh, config.sharding.rules)
    for (path, leaf), leaf_sharding in zip(jax.tree_util.tree_flatten_with_path(unboxed)[0],
                                           jax.tree.leaves(shardings)):
        if np.prod(leaf.shape) > 1_000_000:
            assert leaf_sharding.spec != jax.sharding.PartitionSpec() and any(leaf_sharding.spec), \
                sharding.path_str(path)
    loss_shape = jax.eval_shape(pretrain.make_loss_fn(model, config.sharding.rules), unboxed, batch,
                                jax.random.PRNGKey(0))
    assert loss_shape[0].shape == ()


def test_merge_params_replaces_base_weights_and_keeps_lora(setup):
    """Init from a converted checkpoint: base tower leaves replaced, LoRA and heads kept."""
    _, _, _, _, params = setup
    loaded = jax.tree.map(lambda x: x + 1.0, pretrain.strip_lora(params["visual"]))
    merged = {**params, "visual": merge_params(params["visual"], loaded, where="converted -> visual")}
    qkv = merged["visual"]["blocks_0"]["attn"]["qkv"]
    np.testing.assert_array_equal(qkv["kernel"], loaded["blocks_0"]["attn"]["qkv"]["kernel"])
    np.testing.assert_array_equal(qkv["lora_b"], params["visual"]["blocks_0"]["attn"]["qkv"]["lora_b"])
    assert merged["predictor"] is params["predictor"]
    broken = dict(loaded, patch_embed={"kernel": loaded["patch_embed"]["kernel"][:1]})
    with pytest.raises(ValueError, match=r"(?s)converted -> visual: .*1 missing, 0 unexpected, 1 mis-shaped.*"
                                         r"missing     patch_embed/bias.*mis-shaped  patch_embed/kernel: expected"):
        merge_params(params["visual"], broken, where="converted -> visual")
