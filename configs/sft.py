r"""Stage-2 Temporal SFT configs of the causal monitor (paper "Causal Monitor Fine-Tuning").

Run (CPU, ``tiny``: a few minutes for 150 steps on this 2-core machine)::

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.sft \
        --config=configs/sft.py:tiny,data_path=DATA/monitor/1.0.0 --workdir=/tmp/sft_tiny \
        [--config.init.pretrained_branch=PRETRAIN_WORKDIR/export] [--config.data.label_budget=2]

The method of a run follows from two keys (no separate switch to keep in sync):

  ``robomonitor``     ``init.pretrained_branch`` set (stage-1 init + frozen branch + fusion)
                      and ``loss.pointwise=False``: Temporal SFT.
  ``qwen_temporal``   no branch, Temporal SFT (every labelled readout + consistency terms).
  ``qwen_pointwise``  no branch, ``loss.pointwise=True`` (final readout only).

Variants (``--config=configs/sft.py:VARIANT,key=value``):

  ``tiny``        the random tiny Qwen3-VL of ``configs/pretrain.py`` (vision tower + a 2-layer
                  decoder), byte-level tokenizer, H=4 window, 64 px, the cameras of the stage-1
                  tiny config. Needs ``data_path`` (the tiny Meta-World ``monitor/1.0.0`` or a
                  synthetic RLDS set with ``train`` / ``validation`` splits).
  ``qwen3vl_4b``  the paper's scale: Qwen3-VL-4B from ``init.hf_dir`` (weights + tokenizer) or
                  ``init.orbax_path``, visual + language LoRA rank 16, H=8, 3 cameras at 224 px,
                  bf16, remat, mesh fsdp over 8 GPUs. Not run here.

Arguments: ``pointwise``, ``pretrained_branch``, ``data_path``, ``budget``, ``seed``,
``total_steps``, ``batch_size``, ``lr``, ``hf_dir``. The best checkpoint (kept under
``WORKDIR/best``) is the one with the highest validation phase accuracy of the final readout
(``best_metric``), over the ``data.val_split`` windows.
"""

from __future__ import annotations

import ml_collections

from configs import common
from configs import pretrain as pretrain_configs

# The stage-2 LoRA: the stage-1 vision targets plus every decoder projection.
TEXT_LORA_TARGETS = (
    r"language_model/layers_\d+/self_attn/(q|k|v|o)_proj",
    r"language_model/layers_\d+/mlp/(gate|up|down)_proj",
)
LORA_TARGETS = pretrain_configs.VISION_LORA_TARGETS + TEXT_LORA_TARGETS
# Heads, visual + language LoRA and the readout embedding train; all else is frozen.
TRAINABLE = (
    r"vlm/.*/lora_(a|b)",
    r"readout_embedding",
    r"(phase|comp|fail)_head/.*",
)
# Trained as well when the stage-1 branch is present (RoboMonitor).
TRAINABLE_WITH_BRANCH = (r"fusion_(prog|fail)/.*",)
METHODS = ("robomonitor", "qwen_temporal", "qwen_pointwise")


def method_name(config) -> str:
    """The study method a config runs (see the module docstring)."""
    if config.init.pretrained_branch:
        return "robomonitor"
    return "qwen_pointwise" if config.loss.pointwise else "qwen_temporal"


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """The config of ``variant`` (``tiny`` or ``qwen3vl_4b``), see the module docstring."""
    arg = common.parse_arg(
        arg, variant="tiny", pointwise=False, pretrained_branch="", data_path="", budget="", seed=0,
        total_steps=0, batch_size=0, lr=0.0, hf_dir="",
    )
    if arg.variant not in ("tiny", "qwen3vl_4b"):
        raise ValueError(f"configs/sft.py: unknown variant {arg.variant!r}; known: tiny, qwen3vl_4b")
    tiny = arg.variant == "tiny"
    stage1 = pretrain_configs.get_config(arg.variant)  # shared model / mesh / data defaults

    config = ml_collections.ConfigDict()
    config.variant = arg.variant
    config.seed = arg.seed
    config.total_steps = arg.total_steps or (150 if tiny else 8_000)
    config.batch_size = arg.batch_size or (8 if tiny else 64)
    config.log_every = 10 if tiny else 50
    config.eval_every = 50 if tiny else 500
    config.eval_batches = 0  # 0: the whole validation split
    config.checkpoint_every = 50 if tiny else 500
    config.keep_checkpoints = 2
    config.best_metric = "val_phase_accuracy"   # maximised; its checkpoint is kept in best/
    config.num_devices = 0  # 0: all of jax.devices()
    config.tensorboard = True
    config.progress = True

    config.mesh = stage1.mesh
    config.sharding = stage1.sharding

    # Qwen3-VL: the stage-1 tiny tower with a 2-layer decoder, or the 4B release.
    qwen = stage1.qwen.to_dict()
    if tiny:
        qwen["text_config"] = dict(qwen["text_config"], num_hidden_layers=2)
    config.qwen = ml_collections.ConfigDict(qwen)
    config.dtype = stage1.dtype
    config.remat = stage1.remat
    config.lora = ml_collections.ConfigDict(
        {"rank": 4 if tiny else 16, "alpha": 8.0 if tiny else 32.0, "targets": list(LORA_TARGETS)})
    config.init = ml_collections.ConfigDict({
        "hf_dir": arg.hf_dir,          # HF Qwen3-VL checkpoint (weights; tokenizer unless tokenizer_dir)
        "orbax_path": "",              # or rmjax.convert.save_params output
        "tokenizer_dir": "",           # default: hf_dir; empty for tiny: byte-level fallback
        "pretrained_branch": arg.pretrained_branch,   # stage-1 WORKDIR/export (RoboMonitor)
    })

    # Monitor heads / fusion (rmjax.models.monitor.MonitorConfig) and the prompt.
    config.model = ml_collections.ConfigDict({
        "fusion_heads": 2 if tiny else 8,
        "adapter_hidden": 0,
        "max_instruction_tokens": 64 if tiny else 48,
    })

    config.data = ml_collections.ConfigDict(dict(
        path=arg.data_path,
        train_split="train",
        val_split="validation",
        cameras=list(stage1.data.cameras),
        image_size=stage1.data.image_size,
        window=4 if tiny else 8,
        delta=stage1.data.delta,
        label_budget=arg.budget,       # a name in label_budgets.json ("" = every episode)
        pairs=True,                    # overlapping window pairs for L_overlap
        augment=not tiny,
        num_parallel_calls=2,
    ))

    # rmjax.losses.monitor.MonitorLossWeights fields.
    config.loss = ml_collections.ConfigDict(dict(
        lambda_phase=1.0, lambda_fail=1.0, lambda_comp=1.0, context_weight=0.5, comp_context_weight=1.0,
        fail_pos_weight=2.0, lambda_within=0.15, kappa=4.0, lambda_overlap=0.1, beta=1.0,
        pointwise=arg.pointwise,
    ))

    config.optim = ml_collections.ConfigDict(dict(
        lr=arg.lr or (3e-3 if tiny else 1e-4),
        warmup_steps=min(10 if tiny else 200, config.total_steps // 4),
        end_lr_factor=0.05,
        b1=0.9, b2=0.999, eps=1e-8,
        weight_decay=0.0 if tiny else 0.01,
        clip_norm=1.0,
        trainable=list(TRAINABLE),
        trainable_with_branch=list(TRAINABLE_WITH_BRANCH),
    ))
    return config
