"""The ``small`` variant of both stages builds (shapes only, ``jax.eval_shape``) at the sizes its
docstrings state: 16 merged tokens per 128 px image, widths 3x tiny's, H = 8, a real delta, the
Meta-World cameras and state; RoboMonitor's branch is the small stage-1 tower."""

import jax
import numpy as np

from configs import monitor as monitor_configs
from configs import pretrain as pretrain_configs
from rmjax.models import monitor, pretrain
from rmjax.tree import unboxed


def _stage1_document(config, model, qwen_config):
    return {"qwen3_vl": qwen_config.to_hf_dict(), "pretrain": model.config.to_dict()}


def test_small_stage1_and_monitor_build():
    tiny = pretrain_configs.get_config("tiny")
    config = pretrain_configs.get_config("small")
    vision = config.qwen.vision_config
    assert vision.hidden_size >= 3 * tiny.qwen.vision_config.hidden_size and vision.depth >= 3
    assert (config.data.image_size // vision.patch_size // vision.spatial_merge_size) ** 2 == 16
    assert list(config.data.cameras) == ["corner4", "behindGripper"] and config.model.state_dim == 4
    assert config.data.context_delta == 4
    model, qwen_config = pretrain.model_from_config(config)
    size, cameras = config.data.image_size, len(config.data.cameras)
    example = {
        "context_images": np.zeros((1, 2, cameras, size, size, 3), np.uint8),
        "future_images": np.zeros((1, 2, cameras, size, size, 3), np.uint8),
        "state": np.zeros((1, 4), np.float32), "actions": np.zeros((1, config.model.tau_max, 4), np.float32),
        "action_mask": np.ones((1, config.model.tau_max), bool), "tau": np.ones((1,), np.int32),
    }
    stage1 = jax.eval_shape(lambda rng: unboxed(pretrain.init_params(model, rng, example)), jax.random.PRNGKey(0))
    assert {"visual", "context_encoder", "predictor", "inverse_dynamics", "masked_decoder"} <= set(stage1)

    stage2 = monitor_configs.get_config("small,pretrained_branch=/x/export")
    text = stage2.qwen.text_config
    assert text.hidden_size >= 3 * monitor_configs.get_config("tiny").qwen.text_config.hidden_size
    assert stage2.data.window == 8 and stage2.data.context_delta == 4 and stage2.data.image_size == 128
    assert monitor.method_name(stage2, _stage1_document(config, model, qwen_config)) == "robomonitor"
    monitor_model, _ = monitor.monitor_from_config(stage2, _stage1_document(config, model, qwen_config))
    batch = monitor.example_batch(monitor_model, (size, size))
    params = jax.eval_shape(lambda rng: unboxed(monitor.init_monitor_params(monitor_model, rng, batch)),
                            jax.random.PRNGKey(0))
    assert {"vlm", "branch_visual", "context_encoder", "fusion_prog", "fusion_fail"} <= set(params)
    assert monitor_model.layout.tokens_per_image == 16
