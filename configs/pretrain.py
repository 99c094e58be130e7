r"""Stage-1 predictive pre-training configs (paper section "Predictive Robot Pre-training").

Run (CPU: ``tiny`` takes ~0.25 s/step at batch 8 after ~40 s of compilation here)::

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.pretrain \
        --config=configs/pretrain.py:tiny --workdir=/tmp/pretrain_tiny \
        [--config.total_steps=20] [--config.data.dataset_dir=/path/to/rlds] \
        [--config.data.spec=SPEC.json: another RLDS layout, e.g. Open X-Embodiment] \
        [--config.data.mixture="[{'dataset_dir': A, 'spec': A.json, 'weight': 2}, {'dataset_dir': B}]"]

Variants (``--config=configs/pretrain.py:VARIANT,key=value``):

  ``tiny``        random tiny Qwen3-VL vision tower (depth 2, hidden 32, patch 8), 64 px
                  images, 2 cameras (``front``, ``wrist``: the synthetic RLDS of
                  tests/data_utils.py; set ``data.cameras`` for the tiny Meta-World set),
                  heads of width 32. One CPU device or the 8 simulated ones.
  ``small``       sized for 2 CPU cores on the paper preset of the Meta-World benchmark (the
                  Qwen3-VL-shaped tower of ``SMALL_QWEN3_VL``: depth 3, hidden 96 = 3x tiny,
                  patch 16 at 128 px -> 16 merged tokens per image; LoRA rank 16), its cameras
                  ``corner4``, ``behindGripper`` and 4-D state, delta 4, tau up to 8, heads of
                  width 96, batch 16. Steps: 2000 for the generic pre-training
                  (``objectives=mask``), 1500 otherwise. Cost, measured 2026-12-20 on 2 cores
                  (AMD EPYC): generic 2000 steps in 6 min (0.14-0.18 s/step, alone on the
                  machine); full objectives 0.78 s/step alone (~20 min for 1500 steps; the
                  study's run took 28.5 min with the test suite and the demo beside it).
  ``qwen3vl_4b``  the paper's scale: Qwen3-VL-4B vision tower (415M params) + visual LoRA
                  (rank 16 on qkv/proj/MLP of every block) from ``init.hf_dir`` (a local HF
                  checkpoint directory) or ``init.orbax_path``, 3 cameras at 224 px, bf16
                  compute, remat, batch 256 on 8 H100s (mesh data=1, fsdp=8) or a TPU slice
                  (set ``mesh.fsdp`` / ``mesh.data`` to the slice). Not run here; a test builds
                  it with ``jax.eval_shape``.

Arguments: ``total_steps``, ``batch_size``, ``lr``, ``data_path``, ``hf_dir``, ``objectives``
(``+``-joined subset of ``future``, ``inv``, ``mask``; sets ``model.objectives`` and the trainable
modules: ``objectives=mask`` is the generic visual pre-training, without actions or state, the
baselines' stand-in for a pre-trained VLM), ``vision_tower`` (``init.vision_tower``: start the
tower from a stage-1 export, e.g. the generic one; its LoRA is merged and a fresh LoRA trains,
so E_0 is that tower).
"""

from __future__ import annotations

import json
import pathlib

import ml_collections

from configs import common
from rmjax.data.config import DataConfig
from rmjax.sharding import DEFAULT_RULES

# Vision blocks' projections adapted by LoRA (paths of the Qwen3-VL param tree).
VISION_LORA_TARGETS = (
    r"visual/blocks_\d+/attn/(qkv|proj)",
    r"visual/blocks_\d+/mlp/linear_fc(1|2)",
)
# Everything else (the Qwen3-VL base weights) is frozen. The modules of each objective
# (rmjax.models.pretrain.PretrainConfig.objectives) train when it is on.
TRAINABLE = (r"visual/.*/lora_(a|b)",)
TRAINABLE_PER_OBJECTIVE = {
    "future": (r"context_encoder/.*", r"predictor/.*"),
    "inv": (r"context_encoder/.*", r"inverse_dynamics/.*"),
    "mask": (r"patch_mask_embedding", r"masked_decoder/.*"),
}
OBJECTIVES = tuple(TRAINABLE_PER_OBJECTIVE)  # = rmjax.models.pretrain.OBJECTIVES
# The ``objectives=`` argument: "+"-joined names ("mask" = the generic visual pre-training).
OBJECTIVE_SEPARATOR = "+"


def trainable_regexes(objectives) -> list[str]:
    """``config.optim.trainable`` for ``objectives``: the LoRA + their modules, each once."""
    regexes = list(TRAINABLE)
    for name in objectives:
        regexes += [regex for regex in TRAINABLE_PER_OBJECTIVE[name] if regex not in regexes]
    return regexes


def parse_objectives(text: str) -> tuple[str, ...]:
    """``"future+inv+mask"`` -> ``("future", "inv", "mask")`` (in ``OBJECTIVES`` order)."""
    names = [name.strip() for name in text.split(OBJECTIVE_SEPARATOR) if name.strip()]
    unknown = sorted(set(names) - set(OBJECTIVES))
    if not names or unknown:
        raise ValueError(f"configs/pretrain.py: objectives={text!r}: expected names among {OBJECTIVES} "
                         f"joined by {OBJECTIVE_SEPARATOR!r}")
    return tuple(name for name in OBJECTIVES if name in names)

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

# The ``small`` tower and decoder: 3x tiny's widths (vision 96, text 192), depth 3, 128 px /
# patch 16 -> 8x8 patches, 16 merged tokens per image (the text part is built in stage 2 only).
SMALL_QWEN3_VL = {
    **TINY_QWEN3_VL,
    "vision_config": {
        **TINY_QWEN3_VL["vision_config"],
        "depth": 3, "hidden_size": 96, "intermediate_size": 192, "num_heads": 4, "patch_size": 16,
        "out_hidden_size": 192,
    },
    "text_config": {
        **TINY_QWEN3_VL["text_config"],
        "hidden_size": 192, "intermediate_size": 384, "num_hidden_layers": 3,
        "num_attention_heads": 3, "num_key_value_heads": 1, "head_dim": 64,
        "rope_scaling": {"rope_type": "default", "mrope_section": [16, 8, 8], "mrope_interleaved": True},
    },
}

# Qwen3-VL-4B-Instruct: the release's config.json, kept verbatim beside this file.
QWEN3_VL_4B_CONFIG_FILE = pathlib.Path(__file__).with_name("qwen3_vl_4b_config.json")
QWEN3_VL_4B = json.loads(QWEN3_VL_4B_CONFIG_FILE.read_text())

# The Meta-World benchmark's two cameras (data_pipelines/metaworld: --cameras corner4,behindGripper).
METAWORLD_CAMERAS = ("corner4", "behindGripper")
# ``small``'s step counts {generic (objectives=mask): ..., otherwise: ...} at batch 16 (see the
# module docstring for how they were sized).
SMALL_STEPS = {True: 2000, False: 1500}


VARIANTS = ("tiny", "small", "qwen3vl_4b")


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """The config of ``variant`` (``tiny``, ``small`` or ``qwen3vl_4b``), see the module docstring."""
    arg = common.parse_arg(
        arg, variant="tiny", total_steps=0, batch_size=0, lr=0.0, data_path="", hf_dir="",
        objectives=OBJECTIVE_SEPARATOR.join(OBJECTIVES), vision_tower="",
    )
    if arg.variant not in VARIANTS:
        raise ValueError(f"configs/pretrain.py: unknown variant {arg.variant!r}; known: {', '.join(VARIANTS)}")
    objectives = parse_objectives(arg.objectives)

    def pick(tiny, small, big):
        return {"tiny": tiny, "small": small, "qwen3vl_4b": big}[arg.variant]

    cpu = arg.variant != "qwen3vl_4b"
    config = ml_collections.ConfigDict()
    config.variant = arg.variant
    config.seed = 0
    config.total_steps = arg.total_steps or pick(200, SMALL_STEPS[objectives == ("mask",)], 60_000)
    config.batch_size = arg.batch_size or pick(8, 16, 256)
    config.log_every = pick(10, 25, 50)
    config.eval_every = pick(50, 500, 2_000)
    config.eval_batches = pick(2, 4, 50)
    config.checkpoint_every = pick(50, 250, 1_000)
    config.keep_checkpoints = 3
    config.tensorboard = True
    config.progress = True
    config.on_non_finite = "stop"  # or "skip": skip (and count) a step with a NaN/inf loss or gradient
    config.num_devices = 0  # use the first N devices (0: all)

    # Device mesh (data, fsdp, tensor); -1 takes the remaining devices.
    config.mesh = ml_collections.ConfigDict({"data": -1, "fsdp": 1, "tensor": 1} if cpu
                                            else {"data": 1, "fsdp": -1, "tensor": 1})
    config.sharding = ml_collections.ConfigDict()
    config.sharding.rules = [list(rule) for rule in DEFAULT_RULES]

    # Qwen3-VL vision tower (E_theta / E_0) and its LoRA.
    config.qwen = ml_collections.ConfigDict(pick(TINY_QWEN3_VL, SMALL_QWEN3_VL, QWEN3_VL_4B))
    config.dtype = "float32" if cpu else "bfloat16"
    config.remat = not cpu
    config.attention_impl = "xla"  # or "cudnn" on NVIDIA GPUs (Qwen3VLConfig.attention_impl)
    config.lora = ml_collections.ConfigDict(
        {"rank": pick(4, 16, 16), "alpha": pick(8.0, 32.0, 32.0), "targets": list(VISION_LORA_TARGETS)}
    )
    # The tower's start: a Qwen3-VL checkpoint (hf_dir / orbax_path) or ``vision_tower``, a
    # stage-1 export (WORKDIR/export) such as the generic pre-training's; empty: random.
    config.init = ml_collections.ConfigDict(
        {"hf_dir": arg.hf_dir, "orbax_path": "", "vision_tower": arg.vision_tower})

    # Stage-1 heads (rmjax.models.pretrain.PretrainConfig); cameras/dims follow the data.
    num_cameras = pick(2, 2, 3)
    # state_dim: 8 = the synthetic test data; 4 = the Meta-World benchmark's robot state (hand
    # xyz + gripper opening). Set it to your robot's state size for other data.
    config.model = ml_collections.ConfigDict(dict(
        num_cameras=num_cameras, state_dim=pick(8, 4, 4), action_dim=4, tau_max=pick(4, 8, 16),
        width=pick(32, 96, 1024), num_heads=pick(2, 4, 16), mlp_dim=pick(64, 192, 4096),
        context_layers=pick(2, 2, 4),
        predictor_width=pick(32, 96, 512), predictor_heads=pick(2, 4, 8),
        predictor_layers=pick(2, 2, 6), decoder_layers=pick(1, 1, 2),
        inverse_hidden=pick(64, 192, 1024),
        mask_num_blocks=pick(2, 2, 4), mask_max_block=pick(2, 2, 3),
        lambda_inv=1.0, lambda_mask=1.0, huber_delta=1.0, dtype=config.dtype,
        objectives=list(objectives),
    ))

    # Data: rmjax.data.config.DataConfig of the training split (every field, under its own name);
    # the held-out evaluation loss reads ``eval_split`` of the same dataset.
    config.eval_split = "validation"
    config.data = common.section(
        DataConfig,
        dataset_dir=arg.data_path,
        spec="",      # SPEC.json: the keys of a foreign RLDS dataset (data_pipelines.ingest.dataset_specs)
        mixture=[],   # or [{dataset_dir, spec, weight}, ...] instead of dataset_dir + spec
        split="train",
        cameras=pick(["front", "wrist"], list(METAWORLD_CAMERAS), ["corner", "corner4", "behindGripper"]),
        image_size=pick(64, 128, 224),
        context_delta=pick(2, 4, 4),
        tau_min=1,
        tau_max=config.model.get_ref("tau_max"),
        batch_size=config.get_ref("batch_size"),
        seed=config.get_ref("seed"),
    )

    # AdamW, linear warm-up + cosine decay, global-norm clipping; only the trainable regexes update.
    config.optim = ml_collections.ConfigDict(dict(
        lr=arg.lr or pick(1e-3, 1e-3, 1.5e-4),
        warmup_steps=pick(10, 50, 2_000),
        end_lr_factor=0.01,
        b1=0.9, b2=pick(0.999, 0.999, 0.95), eps=1e-8,
        weight_decay=0.05,
        clip_norm=1.0,
        trainable=trainable_regexes(objectives),
    ))
    return config
