"""rmjax Qwen3-VL vs HF PyTorch (fp32, 1 thread) on tiny random checkpoints.

Two variants (``data_pipelines/synthetic_hf.py``: GQA 2:1 + tied head + deepstack [0, 2] vs MHA + untied
head + deepstack [1], different widths/depths/position grids), one converted through
``rmjax.convert.load_hf_qwen3_vl`` and one through the ``launch.convert_hf`` CLI. A batch of
3 with no / left / right padding, several images per sequence and non-square, mixed grids.
Tolerance: max abs error <= 1e-4 on merged vision tokens, every deepstack feature, final
hidden states and logits (valid positions); rope index exactly equal. bf16 compute: relative
error of the logits vs fp32 rmjax <= 3e-2 (measured 1.03e-2 on mha_untied, 1.05e-2 on gqa_tied).
"""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from data_pipelines import synthetic_hf
from rmjax import convert
from rmjax.models.qwen3_vl import Qwen3VisionModel, Qwen3VL, Qwen3VLConfig, get_rope_index, preprocess

TOL = 1e-4


def hf_image_processor():
    """The Qwen3-VL processor settings, with bounds that leave our test sizes un-resized."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    return Qwen2VLImageProcessorPil(
        patch_size=16, temporal_patch_size=2, merge_size=2, image_mean=[0.5] * 3, image_std=[0.5] * 3,
        min_pixels=32 * 32, max_pixels=512 * 512,
    )


@pytest.fixture(scope="module", params=["gqa_tied", "mha_untied"])
def tiny(request, tmp_path_factory):
    """(config, params, torch_model); gqa_tied via load_hf_qwen3_vl, mha_untied via the CLI."""
    tmp = tmp_path_factory.mktemp(request.param)
    hf_dir, torch_model = synthetic_hf.make_tiny_hf_model(tmp, request.param)
    cpu = jax.devices()[:1]
    if request.param == "gqa_tied":
        config, params = convert.load_hf_qwen3_vl(hf_dir)
    else:
        out = tmp / "rmjax"
        subprocess.run([sys.executable, "-m", "launch.convert_hf", "--hf_dir", str(hf_dir), "--out", str(out)],
                       check=True, capture_output=True)
        config, params = convert.load_params(out)
    assert config == Qwen3VLConfig.from_hf_dict(json.loads((hf_dir / "config.json").read_text()))
    params = jax.device_put(params, cpu[0])
    return config, params, torch_model


def make_batch(config, seed=0):
    """3 samples: [64x96, 32x64] images / 1 image left-padded / 1 image right-padded."""
    rng = np.random.default_rng(seed)
    image_sizes = [(64, 96), (32, 64), (64, 96), (32, 32)]
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in image_sizes]
    processed = hf_image_processor()(images=images, return_tensors="np")
    pixel_values, grid = processed["pixel_values"], processed["image_grid_thw"]
    tokens = (grid.prod(-1) // 4).tolist()
    start, end, image = config.vision_start_token_id, config.vision_end_token_id, config.image_token_id

    def text(n):
        return rng.integers(0, 240, n).tolist()

    def img(i):
        return [start] + [image] * tokens[i] + [end]

    samples = [text(3) + img(0) + text(2) + img(1) + text(3), text(2) + img(2) + text(4), img(3) + text(5)]
    length = max(map(len, samples))
    ids = np.zeros((3, length), np.int64)
    mask = np.zeros((3, length), np.int64)
    for row, sample in enumerate(samples):
        lo = length - len(sample) if row == 1 else 0  # row 1 left-padded, row 2 right-padded
        ids[row, lo:lo + len(sample)] = sample
        mask[row, lo:lo + len(sample)] = 1
    return ids, mask, pixel_values, grid, images


def hf_forward(torch_model, ids, mask, pixel_values, grid):
    mm_types = torch.tensor((ids == torch_model.config.image_token_id).astype(np.int64))
    with torch.no_grad():
        vision = torch_model.model.visual(torch.tensor(pixel_values), grid_thw=torch.tensor(grid))
        out = torch_model(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask),
                          pixel_values=torch.tensor(pixel_values), image_grid_thw=torch.tensor(grid),
                          mm_token_type_ids=mm_types, output_hidden_states=True)
    return vision, out


def rmjax_forward(config, params, ids, mask, pixel_values, grid, **kwargs):
    model = Qwen3VL(config)
    position_ids, _ = get_rope_index(ids, grid, mask, config)
    forward = jax.jit(lambda p, i, v, m, pos: model.apply({"params": p}, i, v, grid, m, position_ids=pos,
                                                          **kwargs))
    return forward(params, jnp.asarray(ids), jnp.asarray(pixel_values), jnp.asarray(mask), jnp.asarray(position_ids))


def flatten_images(per_image):
    """Output image layout (stacked array or per-image tuple) -> ``[T_img, D]`` NumPy."""
    if isinstance(per_image, tuple):
        return np.concatenate([np.asarray(x) for x in per_image])
    return np.asarray(per_image).reshape(-1, per_image.shape[-1])


def test_rope_index_equals_hf(tiny):
    config, _, torch_model = tiny
    ids, mask, _, grid, _ = make_batch(config)
    for attention_mask in (mask, None):
        batch_ids = ids if attention_mask is not None else ids[:1]
        batch_grid = grid if attention_mask is not None else grid[:2]
        mm_types = torch.tensor((batch_ids == config.image_token_id).astype(np.int64))
        hf_pos, hf_deltas = torch_model.model.get_rope_index(
            torch.tensor(batch_ids), mm_types, image_grid_thw=torch.tensor(batch_grid),
            attention_mask=None if attention_mask is None else torch.tensor(attention_mask))
        pos, deltas = get_rope_index(batch_ids, batch_grid, attention_mask, config)
        np.testing.assert_array_equal(pos, hf_pos.numpy())
        np.testing.assert_array_equal(deltas, hf_deltas.numpy())
    # Text only (HF's loop without images).
    text_ids = np.array([[1, 2, 3, 4], [0, 0, 5, 6]])
    text_mask = np.array([[1, 1, 1, 1], [0, 0, 1, 1]])
    hf_pos, _ = torch_model.model.get_rope_index(torch.tensor(text_ids), torch.zeros(2, 4, dtype=torch.long),
                                                 attention_mask=torch.tensor(text_mask))
    np.testing.assert_array_equal(get_rope_index(text_ids, None, text_mask, config)[0], hf_pos.numpy())


@pytest.fixture(scope="module")
def forward(tiny):
    """HF and rmjax fp32 outputs on ``make_batch`` (computed once per variant)."""
    config, params, torch_model = tiny
    ids, mask, pixel_values, grid, _ = make_batch(config)
    hf_vision, hf_out = hf_forward(torch_model, ids, mask, pixel_values, grid)
    out = rmjax_forward(config, params, ids, mask, pixel_values, grid)
    return mask, hf_vision, hf_out, out


def test_forward_matches_hf(forward):
    mask, hf_vision, hf_out, out = forward

    assert isinstance(out.image_embeds, tuple) and len(out.image_embeds) == 4  # mixed grids: per image
    np.testing.assert_allclose(flatten_images(out.image_embeds), hf_vision.pooler_output.numpy(), atol=TOL, rtol=0)
    assert len(out.deepstack_features) == len(hf_vision.deepstack_features) >= 1
    for ours, theirs in zip(out.deepstack_features, hf_vision.deepstack_features, strict=True):
        np.testing.assert_allclose(flatten_images(ours), theirs.numpy(), atol=TOL, rtol=0)
    valid = mask.astype(bool)
    hidden = np.asarray(out.hidden_states)[valid]
    np.testing.assert_allclose(hidden, hf_out.hidden_states[-1].numpy()[valid], atol=TOL, rtol=0)
    np.testing.assert_allclose(np.asarray(out.logits)[valid], hf_out.logits.numpy()[valid], atol=TOL, rtol=0)
    assert np.abs(hf_out.logits.numpy()).max() > 1.0  # the comparison is not vacuous


def test_images_path_matches_hf(tiny):
    """``images=[B, N, H, W, 3]`` (JAX preprocessing) vs HF processor + HF model."""
    config, params, torch_model = tiny
    if config.tie_word_embeddings is False:
        pytest.skip("one variant is enough for the images path (keeps CI time down)")
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, (2, 2, 64, 96, 3), dtype=np.uint8)
    processed = hf_image_processor()(images=list(images.reshape(-1, 64, 96, 3)), return_tensors="np")
    image = [config.vision_start_token_id] + [config.image_token_id] * 6 + [config.vision_end_token_id]
    ids = np.array([[7] + image + [8, 9] + image + [10]] * 2)
    ids[1, -1] = 11
    mask = np.ones_like(ids)
    _, hf_out = hf_forward(torch_model, ids, mask, processed["pixel_values"], processed["image_grid_thw"])
    model = Qwen3VL(config)
    position_ids, _ = get_rope_index(ids, processed["image_grid_thw"], None, config)
    forward = jax.jit(lambda p, i, x, pos: model.apply({"params": p}, i, images=x, position_ids=pos))
    out = forward(params, jnp.asarray(ids), images, position_ids)
    assert out.image_embeds.shape == (4, 6, config.text.hidden_size)  # one grid: stacked
    np.testing.assert_allclose(np.asarray(out.logits), hf_out.logits.numpy(), atol=TOL, rtol=0)


@pytest.mark.parametrize("size", [(64, 96), (128, 128)])
def test_preprocess_equals_hf_processor(size):
    config = Qwen3VLConfig.from_hf_dict(synthetic_hf.tiny_hf_config_dict("gqa_tied"))
    image = np.random.default_rng(2).integers(0, 256, (*size, 3), dtype=np.uint8)
    processed = hf_image_processor()(images=[image], return_tensors="np")
    patches, (h, w) = preprocess.images_to_patches(image, config.vision)
    assert [[1, h, w]] == processed["image_grid_thw"].tolist()
    np.testing.assert_allclose(np.asarray(patches), processed["pixel_values"], atol=1e-6, rtol=0)
    raster = preprocess.from_merge_block_order(patches, 2, (h, w))
    np.testing.assert_array_equal(np.asarray(preprocess.to_merge_block_order(raster, 2)), np.asarray(patches))


def test_vision_model_alone_and_token_mask(tiny):
    """``Qwen3VisionModel`` over ``params['visual']`` equals HF's tower; a token mask equals
    feeding a patch whose embedding is the mask embedding."""
    config, params, torch_model = tiny
    vision = Qwen3VisionModel(config.vision)
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (3, 64, 96, 3), dtype=np.uint8)
    patches, grid_hw = preprocess.images_to_patches(images, config.vision)
    apply = jax.jit(lambda p, x, m, e: vision.apply({"params": p}, x, grid_hw, token_mask=m, mask_embedding=e))
    no_mask = np.zeros(patches.shape[:2], bool)
    dim = config.vision.hidden_size
    merged, deepstack = apply(params["visual"], patches, no_mask, jnp.zeros(dim))
    hf_grid = np.array([[1, *grid_hw]] * 3)
    with torch.no_grad():
        hf = torch_model.model.visual(torch.tensor(np.asarray(patches).reshape(-1, patches.shape[-1])),
                                      grid_thw=torch.tensor(hf_grid))
    np.testing.assert_allclose(np.asarray(merged).reshape(-1, merged.shape[-1]), hf.pooler_output.numpy(),
                               atol=TOL, rtol=0)
    assert merged.shape == (3, grid_hw[0] * grid_hw[1] // 4, config.text.hidden_size)

    token_mask = rng.random(patches.shape[:2]) < 0.3
    replacement = patches[0, 0]
    embed = params["visual"]["patch_embed"]
    mask_embedding = replacement @ embed["kernel"] + embed["bias"]
    masked, _ = apply(params["visual"], patches, token_mask, mask_embedding)
    replaced = jnp.where(token_mask[..., None], replacement, patches)
    expected, _ = apply(params["visual"], replaced, no_mask, jnp.zeros(dim))
    np.testing.assert_allclose(np.asarray(masked), np.asarray(expected), atol=1e-5, rtol=0)
    assert np.abs(np.asarray(masked) - np.asarray(merged)).max() > 1e-2  # the mask changes the output


def test_token_embedding_override_and_hidden_only(tiny):
    """Overriding one token id's row equals editing that row of the (HF-checked) table;
    ``compute_logits=False`` gives the same hidden states without logits."""
    config, params, _ = tiny
    ids = jnp.array([[3, 4, 200, 5, 200], [200, 1, 2, 3, 4]])
    row = jnp.asarray(np.random.default_rng(4).normal(size=config.text.hidden_size), jnp.float32)
    model = Qwen3VL(config)
    overridden = jax.jit(lambda p, r: model.apply({"params": p}, ids, token_embedding_overrides={200: r},
                                                  compute_logits=False))(params, row)
    assert overridden.logits is None
    table = params["language_model"]["embed_tokens"]["embedding"]
    edited = {**params, "language_model": {**params["language_model"],
                                           "embed_tokens": {"embedding": table.at[200].set(row)}}}
    reference = jax.jit(lambda p: model.apply({"params": p}, ids, compute_logits=False))(edited)
    np.testing.assert_allclose(np.asarray(overridden.hidden_states), np.asarray(reference.hidden_states),
                               atol=1e-6, rtol=0)
    assert np.abs(np.asarray(table[200]) - np.asarray(row)).max() > 0.5  # the override is a real change


def test_bf16_compute_relative_error(tiny, forward):
    """bf16 compute (fp32 params, norms and softmax) stays within 3e-2 relative L2 of fp32."""
    config, params, _ = tiny
    if config.tie_word_embeddings:
        pytest.skip("one (the smaller) variant is enough for the bf16 bound (keeps CI time down)")
    ids, mask, pixel_values, grid, _ = make_batch(config)
    full = forward[3]
    half = rmjax_forward(config.replace(dtype="bfloat16"), params, ids, mask, pixel_values, grid)
    assert half.logits.dtype == jnp.bfloat16
    valid = mask.astype(bool)
    reference = np.asarray(full.logits)[valid]
    error = np.asarray(half.logits.astype(jnp.float32))[valid] - reference
    relative = np.linalg.norm(error) / np.linalg.norm(reference)
    print(f"bf16 logits relative L2 error vs fp32: {relative:.2e}")
    assert 0 < relative < 3e-2, relative
