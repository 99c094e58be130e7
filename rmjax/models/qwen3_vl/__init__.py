"""Qwen3-VL in Flax linen: config, vision tower, text decoder, rope index, preprocessing.

Public API::

    Qwen3VLConfig.from_hf_dict(d) / .to_hf_dict()
    Qwen3VL(config).apply({"params": params}, input_ids, pixel_values, image_grid_thw,
                          attention_mask, *, images=None, position_ids=None,
                          token_embedding_overrides=None, compute_logits=True) -> Qwen3VLOutput
    Qwen3VisionModel(vision_config, dtype, param_dtype, remat, lora).apply(
        {"params": params["visual"]}, patches, grid_hw, token_mask=None, mask_embedding=None)
    get_rope_index(input_ids, image_grid_thw, attention_mask, config)
    init_variables(config, rng) -> {"params": boxed}   (jax.eval_shape it for shapes/axes)
    preprocess.images_to_patches / to_merge_block_order / from_merge_block_order
"""

from rmjax.models.qwen3_vl import preprocess
from rmjax.models.qwen3_vl.config import Qwen3VLConfig, Qwen3VLTextConfig, Qwen3VLVisionConfig
from rmjax.models.qwen3_vl.model import Qwen3VL, Qwen3VLOutput, dummy_inputs, init_variables
from rmjax.models.qwen3_vl.rope_index import get_rope_index
from rmjax.models.qwen3_vl.text import Qwen3TextModel
from rmjax.models.qwen3_vl.vision import Qwen3VisionModel

__all__ = [
    "Qwen3VL", "Qwen3VLConfig", "Qwen3VLOutput", "Qwen3VLTextConfig", "Qwen3VLVisionConfig",
    "Qwen3TextModel", "Qwen3VisionModel", "dummy_inputs", "get_rope_index", "init_variables", "preprocess",
]
