"""Stage-1 ``objectives``: the generic visual pre-training (masked present only) and the
ablations build only their modules, never read what they do not use, train exactly their
modules, and export a tower that starts stage 1 / stage 2 (``load_vision_tower``)."""

import dataclasses

import jax
import numpy as np
import pytest

from configs import pretrain as pretrain_configs
from rmjax.lora import merge_lora
from rmjax.models import pretrain
from rmjax.train import optim
from rmjax.tree import unboxed

B = 2


TRAINABLE = {  # LoRA + the modules of each objective
    "future": [r"context_encoder/.*", r"predictor/.*"],
    "inv": [r"context_encoder/.*", r"inverse_dynamics/.*"],
    "mask": [r"patch_mask_embedding", r"masked_decoder/.*"],
}


def _config(objectives: str):
    """configs/pretrain.py's tiny config (one layer per module) with ``objectives``."""
    names = objectives.split("+")
    config = pretrain_configs.get_config("tiny")
    config.model.objectives = names
    config.optim.trainable = sorted({r"visual/.*/lora_(a|b)", *(r for n in names for r in TRAINABLE[n])})
    config.qwen.vision_config.depth = 1
    config.model.context_layers = 1
    config.model.predictor_layers = 1
    return config


def _batch(config, seed=0):
    model_config = config.model
    rng = np.random.default_rng(seed)
    size = config.data.image_size
    images = lambda: rng.integers(0, 256, (B, 2, model_config.num_cameras, size, size, 3), dtype=np.uint8)  # noqa: E731
    tau = np.array([2, model_config.tau_max], np.int32)
    return {
        "context_images": images(), "future_images": images(),
        "state": rng.normal(size=(B, model_config.state_dim)).astype(np.float32),
        "actions": rng.normal(size=(B, model_config.tau_max, model_config.action_dim)).astype(np.float32),
        "action_mask": np.arange(model_config.tau_max)[None, :] < tau[:, None],
        "tau": tau,
    }


def _model_and_params(config, batch):
    model, qwen_config = pretrain.model_from_config(config)
    params = unboxed(pretrain.init_params(model, jax.random.PRNGKey(0), batch))
    return model, qwen_config, params


def test_objectives_are_checked():
    fields = pretrain_configs.get_config("tiny").model.to_dict()
    assert pretrain.PretrainConfig.from_dict({**fields, "objectives": ["mask", "future"]}).objectives == (
        "mask", "future")
    with pytest.raises(ValueError, match="objectives must be distinct names"):
        pretrain.PretrainConfig.from_dict({**fields, "objectives": ["mask", "pixels"]})
    with pytest.raises(ValueError, match="objectives must be distinct names"):
        pretrain.PretrainConfig.from_dict({**fields, "objectives": ["mask", "mask"]})
    with pytest.raises(ValueError, match="objectives must be distinct names"):
        pretrain.PretrainConfig.from_dict({**fields, "objectives": []})


def test_generic_pretraining_reads_only_the_present_frames():
    config = _config("mask")
    batch = _batch(config)
    model, qwen_config, params = _model_and_params(config, {"context_images": batch["context_images"]})
    assert set(params) == {"visual", "patch_mask_embedding", "masked_decoder"}
    # The optimizer trains exactly the LoRA and the masked-present modules (no regex matches nothing).
    mask = optim.trainable_mask(params, config.optim.trainable)
    assert all(jax.tree.leaves(mask["masked_decoder"])) and mask["patch_mask_embedding"]
    rng = jax.random.PRNGKey(3)
    loss, metrics = pretrain.pretrain_loss(params, batch, rng, model)
    assert set(metrics) == {"loss", "loss_mask", "masked_fraction"}
    assert float(loss) == pytest.approx(config.model.lambda_mask * float(metrics["loss_mask"]))
    # Neither state, commands, tau nor the future frames enter: only the present frames.
    present_only, _ = pretrain.pretrain_loss(params, {"context_images": batch["context_images"]}, rng, model)
    other = _batch(config, seed=1)
    other["context_images"] = batch["context_images"]
    changed, _ = pretrain.pretrain_loss(params, other, rng, model)
    assert float(present_only) == float(loss) == float(changed)


def test_ablations_drop_their_module_and_term():
    config = _config("future+mask")
    batch = _batch(config)
    model, _, params = _model_and_params(config, batch)
    assert "inverse_dynamics" not in params and {"context_encoder", "predictor", "masked_decoder"} <= set(params)
    _, metrics = pretrain.pretrain_loss(params, batch, jax.random.PRNGKey(0), model)
    assert {"loss_future", "loss_mask"} <= set(metrics) and "loss_inv" not in metrics
    optim.trainable_mask(params, config.optim.trainable)  # every regex matches

    config = _config("future+inv")
    model, _, params = _model_and_params(config, batch)
    assert "masked_decoder" not in params and "patch_mask_embedding" not in params
    loss, metrics = pretrain.pretrain_loss(params, batch, jax.random.PRNGKey(0), model)
    assert set(metrics) == {"loss", "loss_future", "loss_inv"}
    assert float(loss) == pytest.approx(float(metrics["loss_future"]) + float(metrics["loss_inv"]), rel=1e-6)


def test_generic_export_is_a_vision_tower_not_a_branch(tmp_path):
    config = _config("mask")
    batch = {"context_images": _batch(config)["context_images"]}
    model, qwen_config, params = _model_and_params(config, batch)
    # Non-zero LoRA B, so the merged tower differs from the base.
    params = jax.tree_util.tree_map_with_path(
        lambda path, leaf: leaf + 0.1 if str(path[-1]).find("lora_b") >= 0 else leaf, params)
    export = pretrain.export_pretrained_branch(str(tmp_path / "export"), params, model, qwen_config,
                                               metadata={"cameras": list(config.data.cameras)})
    branch = pretrain.load_pretrained_branch(export)
    assert not branch.has_context and branch.model.config.objectives == ("mask",)
    tower = pretrain.load_vision_tower(export, qwen_config.vision)
    expected = merge_lora(params["visual"], qwen_config.lora)
    for got, want in zip(jax.tree.leaves(tower), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="differs from the model's"):
        pretrain.load_vision_tower(export, dataclasses.replace(qwen_config.vision, hidden_size=64))
