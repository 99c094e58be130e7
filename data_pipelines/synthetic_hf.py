"""Tiny random Hugging Face Qwen3-VL checkpoints for tests and benchmarks (no network, fp32).

``make_tiny_hf_model(tmp_path, variant)`` builds a ``Qwen3VLForConditionalGeneration`` from
a config dict (``Qwen3VLConfig()`` defaults are a much larger model), re-draws every weight
at unit-ish scale so norms, biases and deep layers all matter numerically, and saves it with
``save_pretrained`` (safetensors + config.json). The variants differ in GQA ratio, tied vs
untied LM head, deepstack indexes, hidden sizes and position-embedding grid:

  ``gqa_tied``    vision depth 3 / hidden 32, deepstack [0, 2]; text 3 layers / hidden 48,
                  4 q heads / 2 kv heads, tied LM head, mrope_section [4, 2, 2] (new
                  ``rope_parameters`` form).
  ``mha_untied``  vision depth 2 / hidden 64, deepstack [1]; text 2 layers / hidden 64,
                  4 q heads / 4 kv heads, untied LM head, mrope_section [2, 1, 1] (old
                  ``rope_scaling`` form + ``rope_theta``).
  ``bench``       the benchmark size: vision depth 4 / hidden 256; text 4 layers / hidden 512.

All variants use the real patch geometry (patch 16, temporal patch 2, merge 2), so images
whose sides are multiples of 32 work. Special token ids live inside the tiny vocabulary:
``TINY_TOKEN_IDS``.
"""

from __future__ import annotations

import copy
import math
import pathlib

import flax.linen as nn
import jax
import numpy as np

from rmjax.models.qwen3_vl.model import init_variables

TINY_TOKEN_IDS = {
    "image_token_id": 250,
    "video_token_id": 251,
    "vision_start_token_id": 252,
    "vision_end_token_id": 253,
}
TINY_VOCAB = 256

_VARIANTS = {
    "gqa_tied": {
        "vision_config": {
            "depth": 3,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "out_hidden_size": 48,
            "num_position_embeddings": 64,
            "deepstack_visual_indexes": [0, 2],
        },
        "text_config": {
            "hidden_size": 48,
            "intermediate_size": 96,
            "num_hidden_layers": 3,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 10000.0,
                "mrope_section": [4, 2, 2],
                "mrope_interleaved": True,
            },
        },
        "tie_word_embeddings": True,
    },
    "mha_untied": {
        "vision_config": {
            "depth": 2,
            "hidden_size": 64,
            "intermediate_size": 96,
            "num_heads": 4,
            "out_hidden_size": 64,
            "num_position_embeddings": 36,
            "deepstack_visual_indexes": [1],
        },
        "text_config": {
            "hidden_size": 64,
            "intermediate_size": 80,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 4,
            "head_dim": 8,
            "rope_theta": 5000.0,
            "rope_scaling": {"rope_type": "default", "mrope_section": [2, 1, 1], "mrope_interleaved": True},
        },
        "tie_word_embeddings": False,
    },
    "bench": {
        "vision_config": {
            "depth": 4,
            "hidden_size": 256,
            "intermediate_size": 1024,
            "num_heads": 4,
            "out_hidden_size": 512,
            "num_position_embeddings": 256,
            "deepstack_visual_indexes": [1, 3],
        },
        "text_config": {
            "hidden_size": 512,
            "intermediate_size": 1536,
            "num_hidden_layers": 4,
            "num_attention_heads": 8,
            "num_key_value_heads": 2,
            "head_dim": 64,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 1000000.0,
                "mrope_section": [12, 10, 10],
                "mrope_interleaved": True,
            },
        },
        "tie_word_embeddings": True,
    },
}

VARIANTS = tuple(_VARIANTS)


def tiny_hf_config_dict(variant: str) -> dict:
    """The full HF ``config.json``-style dict of a tiny variant (a fresh copy)."""
    if variant not in _VARIANTS:
        raise ValueError(f"unknown tiny Qwen3-VL variant {variant!r}; known: {VARIANTS}")
    spec = copy.deepcopy(_VARIANTS[variant])
    vision = {
        "model_type": "qwen3_vl",
        "hidden_act": "gelu_pytorch_tanh",
        "in_channels": 3,
        "patch_size": 16,
        "spatial_merge_size": 2,
        "temporal_patch_size": 2,
        **spec["vision_config"],
    }
    text = {
        "model_type": "qwen3_vl_text",
        "vocab_size": TINY_VOCAB,
        "hidden_act": "silu",
        "rms_norm_eps": 1e-6,
        "attention_bias": False,
        "attention_dropout": 0.0,
        "max_position_embeddings": 4096,
        "tie_word_embeddings": spec["tie_word_embeddings"],
        **spec["text_config"],
    }
    return {
        "model_type": "qwen3_vl",
        "architectures": ["Qwen3VLForConditionalGeneration"],
        "vision_config": vision,
        "text_config": text,
        "tie_word_embeddings": spec["tie_word_embeddings"],
        **TINY_TOKEN_IDS,
    }


def _redraw_weights(model, seed: int) -> None:
    """Re-draws every parameter at a scale where each one affects the outputs.

    Linear/conv weights ~ N(0, 1/fan_in), biases ~ N(0, 0.1^2), norm scales ~ 1 + N(0, 0.1^2),
    norm biases ~ N(0, 0.1^2), embeddings ~ N(0, 1). Tied weights are drawn once.
    """
    import torch  # optional heavy dependency (the [dev] extra), as transformers below

    generator = torch.Generator().manual_seed(seed)
    seen = set()
    with torch.no_grad():
        for name, param in model.named_parameters(remove_duplicate=True):
            if id(param) in seen:
                continue
            seen.add(id(param))
            noise = torch.randn(param.shape, generator=generator, dtype=torch.float32)
            is_norm = "norm" in name
            if name.endswith("bias"):
                param.copy_(0.1 * noise)
            elif is_norm:
                param.copy_(1.0 + 0.1 * noise)
            elif "embed_tokens" in name or "pos_embed" in name:
                param.copy_(noise)
            else:  # linear / conv weight [out, in, ...]
                fan_in = math.prod(param.shape[1:])
                param.copy_(noise / math.sqrt(fan_in))


def make_tiny_hf_config(variant: str):
    """``transformers.Qwen3VLConfig`` of a tiny variant."""
    from transformers import Qwen3VLConfig  # optional heavy dependency (the [dev] extra)

    return Qwen3VLConfig(**tiny_hf_config_dict(variant))


def make_tiny_hf_model(tmp_path, variant: str, *, seed: int = 0, attn_implementation: str = "eager"):
    """Builds, randomises and saves a tiny fp32 HF Qwen3-VL.

    Args:
      tmp_path: directory under which ``hf_<variant>/`` is written.
      variant: one of ``VARIANTS``.
      seed: torch seed for the weights.
      attn_implementation: HF attention backend (eager is the plainest reference).

    Returns:
      ``(hf_dir, torch_model)``: the ``save_pretrained`` directory (``pathlib.Path``) and the
      model in eval mode, fp32, on CPU.
    """
    # Optional heavy dependencies (the [dev] extra): torch and transformers' model code.
    import torch
    from transformers import Qwen3VLForConditionalGeneration

    config = make_tiny_hf_config(variant)
    config._attn_implementation = attn_implementation
    torch.manual_seed(seed)
    model = Qwen3VLForConditionalGeneration(config).to(torch.float32).eval()
    _redraw_weights(model, seed)
    hf_dir = pathlib.Path(tmp_path) / f"hf_{variant}"
    model.save_pretrained(hf_dir, safe_serialization=True)
    return hf_dir, model


def random_rmjax_params(config, seed: int = 0):
    """Random rmjax params for a ``Qwen3VLConfig`` without running (or compiling) ``init``.

    Shapes come from ``jax.eval_shape`` of the model's init (cheap: tracing only); values
    are drawn in NumPy like ``_redraw_weights``. Returns ``(boxed_abstract, params)`` where
    ``boxed_abstract`` keeps the ``nn.Partitioned`` logical names for sharding.
    """
    abstract = jax.eval_shape(lambda: init_variables(config, jax.random.key(0)))["params"]
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = "/".join(str(getattr(k, "key", k)) for k in path)
        noise = rng.standard_normal(leaf.shape)
        if name.endswith("bias"):
            value = 0.1 * noise
        elif "norm" in name:
            value = 1.0 + 0.1 * noise
        elif name.endswith("embedding"):
            value = noise
        else:
            value = noise / np.sqrt(leaf.shape[0])
        return value.astype(np.float32)

    return abstract, jax.tree_util.tree_map_with_path(draw, nn.unbox(abstract))
