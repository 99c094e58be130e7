"""Bad input to Qwen3-VL gets a clear ``ValueError`` naming the problem (no XLA crash, no
silent wrong answer), and the config round-trips through HF's dict form."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipelines import synthetic_hf
from rmjax.models.qwen3_vl import Qwen3VisionModel, Qwen3VL, Qwen3VLConfig, get_rope_index


@pytest.fixture(scope="module")
def tiny():
    config = Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict("mha_untied"))
    _, params = synthetic_hf.random_rmjax_params(config)
    return config, params


def image_inputs(config, image_tokens):
    ids = np.array([[1, config.vision_start_token_id] + [config.image_token_id] * image_tokens
                    + [config.vision_end_token_id]])
    pixel_values = np.zeros((8, config.vision.patch_dim), np.float32)  # one 2x4 grid = 2 merged tokens
    return ids, pixel_values, np.array([[1, 2, 4]])


def test_image_token_count_mismatch(tiny):
    config, params = tiny
    model = Qwen3VL(config)
    ids, pixel_values, grid = image_inputs(config, 3)
    with pytest.raises(ValueError, match=r"hold 3 image tokens .* give 2 merged tokens"):
        model.apply({"params": params}, ids, pixel_values, grid)
    with pytest.raises(ValueError, match=r"image tokens \(id 250\) but no images"):
        model.apply({"params": params}, ids)
    # Under jit the count cannot be checked at trace time: the outputs are NaN, never silently wrong.
    forward = jax.jit(lambda p, i, pos: model.apply({"params": p}, i, pixel_values, grid, position_ids=pos))
    out = forward(params, ids, np.zeros((3, 1, ids.shape[1]), np.int64))
    assert np.isnan(np.asarray(out.logits)).all() and np.isnan(np.asarray(out.hidden_states)).all()
    good_ids, _, _ = image_inputs(config, 2)
    good = forward(params, good_ids, get_rope_index(good_ids, grid, None, config)[0])
    assert np.isfinite(np.asarray(good.logits)).all()


def test_wrong_pixel_and_image_shapes(tiny):
    config, params = tiny
    model = Qwen3VL(config)
    ids, pixel_values, grid = image_inputs(config, 2)
    with pytest.raises(ValueError, match=r"pixel_values must be \[8, 1536\]"):
        model.apply({"params": params}, ids, pixel_values[:, :100], grid)
    with pytest.raises(ValueError, match=r"pixel_values must be \[8, 1536\]"):
        model.apply({"params": params}, ids, pixel_values[:6], grid)
    with pytest.raises(ValueError, match="image_grid_thw must be an int array"):
        model.apply({"params": params}, ids, pixel_values, np.array([1, 2, 4]))
    with pytest.raises(ValueError, match="temporal sizes must be 1"):
        model.apply({"params": params}, ids, pixel_values, np.array([[2, 2, 2]]))
    with pytest.raises(ValueError, match="must be given together"):
        model.apply({"params": params}, ids, pixel_values)
    with pytest.raises(ValueError, match="concrete NumPy int array"):
        jax.jit(lambda g: model.apply({"params": params}, ids, pixel_values, g))(jnp.asarray(grid))
    with pytest.raises(ValueError, match="must be a multiple of 32"):
        model.apply({"params": params}, ids, images=np.zeros((1, 1, 48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match=r"images must be \[B=1, N, H, W, 3\]"):
        model.apply({"params": params}, ids, images=np.zeros((1, 32, 64, 3), np.uint8))
    with pytest.raises(ValueError, match=r"position_ids must be \[3, 1, 5\]"):
        model.apply({"params": params}, ids, pixel_values, grid, position_ids=np.zeros((3, 1, 4), np.int64))
    with pytest.raises(ValueError, match="pass position_ids"):
        jax.jit(lambda i: model.apply({"params": params}, i, pixel_values, grid))(ids)
    vision = Qwen3VisionModel(config.vision)
    with pytest.raises(ValueError, match=r"patches must be \[N, 8, 1536\] for grid_hw \(2, 4\)"):
        vision.apply({"params": params["visual"]}, np.zeros((1, 6, 1536), np.float32), (2, 4))
    with pytest.raises(ValueError, match=r"token_mask needs mask_embedding of shape \(64,\)"):
        vision.apply({"params": params["visual"]}, np.zeros((1, 8, 1536), np.float32), (2, 4),
                     token_mask=np.zeros((1, 8), bool))


def test_rope_index_errors(tiny):
    config, _ = tiny
    ids, _, grid = image_inputs(config, 3)
    with pytest.raises(ValueError, match=r"image-token run of 3 .* does not match image grid \(1, 2, 4\)"):
        get_rope_index(ids, grid, None, config)
    with pytest.raises(ValueError, match="has no image left"):
        get_rope_index(ids, np.zeros((0, 3), np.int64), None, config)
    with pytest.raises(ValueError, match="more images than runs"):
        get_rope_index(image_inputs(config, 2)[0], np.array([[1, 2, 4]] * 2), None, config)


def test_unknown_config_fields():
    base = synthetic_hf.tiny_hf_config_dict("gqa_tied")
    with pytest.raises(ValueError, match=r"unknown fields in config: \['sliding_window'\]"):
        Qwen3VLConfig.from_hf_dict({**base, "sliding_window": 4})
    with pytest.raises(ValueError, match=r"unknown fields in vision_config: \['fullatt_block_indexes'\]"):
        Qwen3VLConfig.from_hf_dict({**base, "vision_config": {**base["vision_config"], "fullatt_block_indexes": [1]}})
    with pytest.raises(ValueError, match=r"unknown fields in text_config: \['moe_experts', 'q_lora_rank'\]"):
        Qwen3VLConfig.from_hf_dict({**base, "text_config": {**base["text_config"], "q_lora_rank": 1,
                                                            "moe_experts": 2}})
    text = base["text_config"]
    with pytest.raises(ValueError, match=r"unknown fields in text_config rope parameters: \['factor'\]"):
        Qwen3VLConfig.from_hf_dict({**base, "text_config": {
            **text, "rope_parameters": {**text["rope_parameters"], "factor": 2.0}}})
    with pytest.raises(ValueError, match="rope_type 'yarn' not supported"):
        Qwen3VLConfig.from_hf_dict({**base, "text_config": {
            **text, "rope_parameters": {**text["rope_parameters"], "rope_type": "yarn"}}})
    with pytest.raises(ValueError, match="mrope_section"):
        Qwen3VLConfig.from_hf_dict({**base, "text_config": {
            **text, "rope_parameters": {**text["rope_parameters"], "mrope_section": [4, 2, 1]}}})
    with pytest.raises(ValueError, match=r"unknown run-time config fields \['dtpye'\]"):
        Qwen3VLConfig.from_hf_dict(base, dtpye="bfloat16")
    # Bookkeeping keys are ignored.
    assert Qwen3VLConfig.from_hf_dict({**base, "transformers_version": "5.27.1", "dtype": "bfloat16",
                                       "initializer_range": 0.02}) == Qwen3VLConfig.from_hf_dict(base)


def test_rope_forms_and_hf_round_trip():
    from transformers import Qwen3VLConfig as HFConfig

    new = synthetic_hf.tiny_hf_config_dict("gqa_tied")
    old = synthetic_hf.tiny_hf_config_dict("gqa_tied")
    rope = old["text_config"].pop("rope_parameters")
    old["text_config"]["rope_theta"] = rope.pop("rope_theta")
    old["text_config"]["rope_scaling"] = rope
    config = Qwen3VLConfig.from_hf_dict(new)
    assert Qwen3VLConfig.from_hf_dict(old) == config
    assert config.text.mrope_section == (4, 2, 2) and config.text.rope_theta == 10000.0
    assert Qwen3VLConfig.from_hf_dict(config.to_hf_dict()) == config
    hf = HFConfig(**config.to_hf_dict())
    assert Qwen3VLConfig.from_hf_dict(hf.to_dict()) == config
