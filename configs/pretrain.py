r"""Stage-1 predictive pre-training configs (paper section "Predictive Robot Pre-training").

Run (CPU: ``tiny`` takes ~0.25 s/step at batch 8 after ~40 s of compilation here)::

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.pretrain \
        --config=configs/pretrain.py:tiny --workdir=/tmp/pretrain_tiny \
        [--config.total_steps=20] [--config.data.path=/path/to/rlds]

Variants (``--config=configs/pretrain.py:VARIANT,key=value``):

  ``tiny``        random tiny Qwen3-VL vision tower (depth 2, hidden 32, patch 8), 64 px
                  images, 2 cameras (``front``, ``wrist``: the synthetic RLDS of
                  tests/data_utils.py; set ``data.cameras`` for the tiny Meta-World set),
                  heads of width 32. One CPU device or the 8 simulated ones.
  ``qwen3vl_4b``  the paper's scale: Qwen3-VL-4B vision tower (415M params) + visual LoRA
                  (rank 16 on qkv/proj/MLP of every block) from ``init.hf_dir`` (a local HF
                  checkpoint directory) or ``init.orbax_path``, 3 cameras at 224 px, bf16
                  compute, remat, batch 256 on 8 H100s (mesh data=1, fsdp=8) or a TPU slice
                  (set ``mesh.fsdp`` / ``mesh.data`` to the slice). Not run here; a test builds
                  it with ``jax.eval_shape``.

Arguments: ``total_steps``, ``batch_size``, ``lr``, ``data_path``, ``hf_dir``.
"""

from __future__ import annotations

import json
import pathlib

import ml_collections

from configs import common
from rmjax.sharding import DEFAULT_RULES

# Vision blocks' projections adapted by LoRA (paths of the Qwen3-VL param tree).
VISION_LORA_TARGETS = (
    r"visual/blocks_\d+/attn/(qkv|proj)",
    r"visual/blocks_\d+/mlp/linear_fc(1|2)",
)
# Everything else (the Qwen3-VL base weights) is frozen.
TRAINABLE = (
    r"visual/.*/lora_(a|b)",
    r"patch_mask_embedding",
    r"context_encoder/.*",
    r"predictor/.*",
    r"inverse_dynamics/.*",
    r"masked_decoder/.*",
)

# Tiny random Qwen3-VL (HF config.json layout). Only the vision tower is built; the text part
# is there because a Qwen3-VL config needs one (out_hidden_size == text hidden_size).
TINY_QWEN3_VL = {
    "model_type": "qwen3_vl",
    "vision_config": {
        "depth": 2, "hidden_size": 32, "intermediate_size": 64, "num_heads": 2,
        "patch_size": 8, "temporal_patch_size": 2, "spatial_merge_size": 2, "in_channels": 3,
        "out_hidden_size": 64, "num_position_embeddings": 64, "deepstack_visual_indexes": [],
        "hidden_act": "gelu_pytorch_tanh",
    },
    "text_config": {
        "vocab_size": 256, "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 1,
        "num_attention_heads": 2, "num_key_value_heads": 1, "head_dim": 32,
        "rope_scaling": {"rope_type": "default", "mrope_section": [8, 4, 4],
                         "mrope_interleaved": True},
        "rope_theta": 10000.0,
    },
    "image_token_id": 250, "video_token_id": 251, "vision_start_token_id": 252,
    "vision_end_token_id": 253, "tie_word_embeddings": True,
}

# Qwen3-VL-4B-Instruct: the release's config.json, kept verbatim beside this file.
QWEN3_VL_4B_CONFIG_FILE = pathlib.Path(__file__).with_name("qwen3_vl_4b_config.json")
QWEN3_VL_4B = json.loads(QWEN3_VL_4B_CONFIG_FILE.read_text())


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """The config of ``variant`` (``tiny`` or ``qwen3vl_4b``), see the module docstring."""
    arg = common.parse_arg(
        arg, variant="tiny", total_steps=0, batch_size=0, lr=0.0, data_path="", hf_dir=""
    )
    if arg.variant not in ("tiny", "qwen3vl_4b"):
        raise ValueError(f"configs/pretrain.py: unknown variant {arg.variant!r}; "
                         "known: tiny, qwen3vl_4b")
    tiny = arg.variant == "tiny"
    config = ml_collections.ConfigDict()
    config.variant = arg.variant
    config.seed = 0
    config.total_steps = arg.total_steps or (200 if tiny else 60_000)
    config.batch_size = arg.batch_size or (8 if tiny else 256)
    config.log_every = 10 if tiny else 50
    config.eval_every = 50 if tiny else 2_000
    config.eval_batches = 2 if tiny else 50
    config.checkpoint_every = 50 if tiny else 1_000
    config.keep_checkpoints = 3
    config.tensorboard = True
    config.progress = True
    config.num_devices = 0  # use the first N devices (0: all)

    # Device mesh (data, fsdp, tensor); -1 takes the remaining devices.
    config.mesh = ml_collections.ConfigDict({"data": -1, "fsdp": 1, "tensor": 1} if tiny
                                            else {"data": 1, "fsdp": -1, "tensor": 1})
    config.sharding = ml_collections.ConfigDict()
    config.sharding.rules = [list(rule) for rule in DEFAULT_RULES]

    # Qwen3-VL vision tower (E_theta / E_0) and its LoRA.
    config.qwen = ml_collections.ConfigDict(TINY_QWEN3_VL if tiny else QWEN3_VL_4B)
    config.dtype = "float32" if tiny else "bfloat16"
    config.remat = not tiny
    config.lora = ml_collections.ConfigDict(
        {"rank": 4 if tiny else 16, "alpha": 8.0 if tiny else 32.0,
         "targets": list(VISION_LORA_TARGETS)}
    )
    config.init = ml_collections.ConfigDict({"hf_dir": arg.hf_dir, "orbax_path": ""})

    # Stage-1 heads (rmjax.models.pretrain.PretrainConfig); cameras/dims follow the data.
    num_cameras = 2 if tiny else 3
    # state_dim: 8 = the synthetic test data; 4 = the Meta-World benchmark's robot state (hand
    # xyz + gripper opening). Set it to your robot's state size for other data.
    config.model = ml_collections.ConfigDict(dict(
        num_cameras=num_cameras, state_dim=8 if tiny else 4, action_dim=4, tau_max=4 if tiny else 16,
        width=32 if tiny else 1024, num_heads=2 if tiny else 16, mlp_dim=64 if tiny else 4096,
        context_layers=2 if tiny else 4,
        predictor_width=32 if tiny else 512, predictor_heads=2 if tiny else 8,
        predictor_layers=2 if tiny else 6, decoder_layers=1 if tiny else 2,
        inverse_hidden=64 if tiny else 1024,
        mask_num_blocks=2 if tiny else 4, mask_max_block=2 if tiny else 3,
        lambda_inv=1.0, lambda_mask=1.0, huber_delta=1.0, dtype=config.dtype,
    ))

    # Data (rmjax.data pre-training examples).
    config.data = ml_collections.ConfigDict(dict(
        path=arg.data_path,
        train_split="train",
        eval_split="validation",
        cameras=["front", "wrist"] if tiny else ["corner", "corner4", "behindGripper"],
        image_size=64 if tiny else 224,
        delta=2 if tiny else 4,
        tau_min=1,
    ))

    # AdamW, linear warm-up + cosine decay, global-norm clipping; only TRAINABLE updates.
    config.optim = ml_collections.ConfigDict(dict(
        lr=arg.lr or (1e-3 if tiny else 1.5e-4),
        warmup_steps=10 if tiny else 2_000,
        end_lr_factor=0.01,
        b1=0.9, b2=0.95 if not tiny else 0.999, eps=1e-8,
        weight_decay=0.05,
        clip_norm=1.0,
        trainable=list(TRAINABLE),
    ))
    return config
