r"""Stage-2 Temporal SFT configs of the causal monitor (paper "Causal Monitor Fine-Tuning").

Run (CPU, ``tiny``: a few minutes for 150 steps on this 2-core machine)::

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.monitor \
        --config=configs/monitor.py:tiny,data_path=DATA/monitor/1.0.0 --workdir=/tmp/monitor_tiny \
        [--config.init.pretrained_branch=PRETRAIN_WORKDIR/export] [--config.data.label_budget=2]

The method of a run follows from what it starts from and ``loss.pointwise``
(``rmjax.models.monitor.method_name``, with the stage-1 export's document; no separate switch):

  ``robomonitor``       ``init.pretrained_branch`` (stage-1 tower + frozen branch + fusion),
                        Temporal SFT; ``robomonitor_noinv`` / ``_nomask`` from an ablated stage 1.
  ``qwen_temporal``     the VLM from ``init.hf_dir`` / ``orbax_path``, or its stand-in here:
                        ``init.vision_tower`` = the generic pre-training's export (stage 1 with
                        ``objectives=mask``); Temporal SFT (every readout + consistency terms).
  ``qwen_pointwise``    the same, ``loss.pointwise=True`` (final readout only).
  ``robomonitor_nofusion``  ``init.vision_tower`` = a predictive stage-1 export, no branch.
  ``random_temporal``   nothing loaded (random tower and decoder).

Variants (``--config=configs/monitor.py:VARIANT,key=value``):

  ``tiny``        the random tiny Qwen3-VL of ``configs/pretrain.py`` (vision tower + a 2-layer
                  decoder), byte-level tokenizer, H=4 window, 64 px, the cameras of the stage-1
                  tiny config. Needs ``data_path`` (the tiny Meta-World ``monitor/1.0.0`` or a
                  synthetic RLDS set with ``train`` / ``validation`` splits).
  ``small``       the stage-1 small tower (configs/pretrain.py) + a 3-layer decoder of width 192
                  (3x tiny), byte-level tokenizer (64 tokens: the Meta-World instructions are
                  52-59 bytes), H=8, delta 4, 128 px, the Meta-World cameras ``corner4``,
                  ``behindGripper``; RoboMonitor's fusion residuals under dropout 0.5 in training
                  (``model.fusion_dropout``, from 2026-12-24; the study's committed RoboMonitor
                  runs predate it); LoRA rank 16, batch 8, 800 steps, validation at the last
                  one (every 800 steps of a longer run; at steps 400 and 800 before 2026-12-23).
                  Cost, measured on 2 idle cores (2026-12-20, 25 episodes per task):
                  0.53 s/step without the frozen branch (~7 min of steps), 0.9 s/step with it
                  (RoboMonitor: the whole run, both validation passes over the 40 validation
                  episodes included, took 914 s); calibration 153 s. Since each tower encodes
                  each distinct frame of a batch once (``rmjax.data.distinct``; ordered passes
                  2.1x, training batches of pairs 1.16x): a ``qwen_temporal`` run 621-623 s in
                  all from a cold compilation cache (2026-12-22), calibration ~50 s; 3 compiled
                  train-step shapes (RoboMonitor 4) since the capacities form a fixed ladder
                  (``rmjax.data.distinct.training_capacities``). With decoded frames kept
                  (``DataConfig.frame_cache_mb``): 670 s against 811-866 s for the code before,
                  on the slower machine of 2026-12-23 afternoon; with XLA's temporaries kept
                  mapped (``rmjax.host_memory``) 645 s against 807 s, RoboMonitor 890 s against
                  1023 s, that evening; RoboMonitor with its frozen branch precomputed
                  (``precompute_branch``) 795 s; validating once, at the end: 738 s (the
                  baseline 589 s); on the machine of 2026-12-24, 627 s (the baseline 568 s).
  ``qwen3vl_4b``  the paper's scale: Qwen3-VL-4B from ``init.hf_dir`` (weights + tokenizer) or
                  ``init.orbax_path`` (``launch.convert_hf`` output: its tokenizer copy is found
                  beside it; else set ``init.tokenizer_dir``: without a tokenizer it stops), visual
                  + language LoRA rank 16, H=8, 3 cameras at 224 px, bf16, remat, mesh fsdp over 8
                  GPUs. Not run here.

Arguments: ``pointwise``, ``pretrained_branch``, ``data_path``, ``budget``, ``seed``,
``total_steps``, ``batch_size``, ``lr``, ``hf_dir``. The best checkpoint (kept under
``WORKDIR/best``) is the one with the highest validation phase accuracy of the final readout
(``best_metric``), over the ``eval_split`` windows.
"""

from __future__ import annotations

import ml_collections

from configs import common
from configs import pretrain as pretrain_configs
from rmjax.data.config import DataConfig
from rmjax.losses.monitor import MonitorLossWeights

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
# ``small``'s SFT steps at batch 8: ~7 min on 2 idle cores (module docstring).
SMALL_STEPS = 800


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """The config of ``variant`` (``tiny`` or ``qwen3vl_4b``), see the module docstring."""
    arg = common.parse_arg(
        arg, variant="tiny", pointwise=False, pretrained_branch="", vision_tower="", data_path="", budget="",
        seed=0, total_steps=0, batch_size=0, lr=0.0, hf_dir="",
    )
    if arg.variant not in pretrain_configs.VARIANTS:
        raise ValueError(f"configs/monitor.py: unknown variant {arg.variant!r}; known: "
                         f"{', '.join(pretrain_configs.VARIANTS)}")

    def pick(tiny, small, big):
        return {"tiny": tiny, "small": small, "qwen3vl_4b": big}[arg.variant]

    tiny = arg.variant == "tiny"
    cpu = arg.variant != "qwen3vl_4b"
    stage1 = pretrain_configs.get_config(arg.variant)  # shared model / mesh / data defaults

    config = ml_collections.ConfigDict()
    config.variant = arg.variant
    config.seed = arg.seed
    config.total_steps = arg.total_steps or pick(150, SMALL_STEPS, 8_000)
    config.batch_size = arg.batch_size or pick(8, 8, 64)
    config.log_every = pick(10, 25, 50)
    # small: once, at step 800 (it beat step 400 on validation in all 18 runs of the study, and a
    # pass over the validation split costs ~45 s of the 10-minute budget).
    config.eval_every = pick(50, SMALL_STEPS, 500)
    config.eval_batches = 0  # 0: the whole validation split
    config.checkpoint_every = pick(50, 100, 500)
    config.keep_checkpoints = 2
    config.best_metric = "val_phase_accuracy"   # maximised; its checkpoint is kept in best/
    config.num_devices = 0  # 0: all of jax.devices()
    config.tensorboard = True
    config.progress = True
    config.on_non_finite = "stop"  # or "skip": skip (and count) a step with a NaN/inf loss or gradient
    # RoboMonitor: the frozen branch's H_j, z_j computed once per timestep of the training and
    # validation episodes before step 0 (rmjax.models.branch_context), not in every step; needs
    # data.augment=False and the tables in host memory (~25 kB per timestep at small).
    config.precompute_branch = cpu

    config.mesh = stage1.mesh
    config.sharding = stage1.sharding

    # Qwen3-VL: the stage-1 tower with a 2-layer (tiny) / 4-layer (small) decoder, or the 4B release.
    qwen = stage1.qwen.to_dict()
    if tiny:
        qwen["text_config"] = dict(qwen["text_config"], num_hidden_layers=2)
    config.qwen = ml_collections.ConfigDict(qwen)
    config.dtype = stage1.dtype
    config.remat = stage1.remat
    config.attention_impl = stage1.attention_impl
    config.lora = ml_collections.ConfigDict(
        {"rank": pick(4, 16, 16), "alpha": pick(8.0, 32.0, 32.0), "targets": list(LORA_TARGETS)})
    config.init = ml_collections.ConfigDict({
        "hf_dir": arg.hf_dir,          # HF Qwen3-VL checkpoint (weights; tokenizer unless tokenizer_dir)
        "orbax_path": "",              # or rmjax.convert.save_params output
        "tokenizer_dir": "",           # HF tokenizer files (prompt.tokenizer="hf"); default: hf_dir, else
                                       # orbax_path when launch.convert_hf copied them there
        "pretrained_branch": arg.pretrained_branch,   # stage-1 WORKDIR/export (RoboMonitor)
        "vision_tower": arg.vision_tower,   # a stage-1 export's E_theta for the VLM's tower only (no branch)
    })

    # Monitor heads / fusion (rmjax.models.monitor.MonitorConfig) and the prompt.
    # rmjax.models.monitor.MonitorConfig's own fields; its sizes (cameras, window H, delta) and
    # use_branch follow config.data and config.init.
    # fusion_dropout (RoboMonitor only): small 0.5, chosen on the validation split of two seeds at 25
    # episodes per task (phase accuracy 0.828 -> 0.841 and 0.821 -> 0.854, detection at 0.1 false
    # alarms per nominal episode 75 -> 85 % and 40 -> 70 %; 0.8 at seed 1: 0.847, 65 %;
    # docs/results/study/fusion_dropout_2026-12-24/). tiny (the demo) and the 4B release keep 0.
    # fuse_fail (RoboMonitor only): True everywhere (the paper's fused failure path). False (F_fail
    # reads the readout r) validated better at 25 episodes per task on both seeds (failure AP 42.6 ->
    # 48.7 and 32.8 -> 44.7, detection at 0.1 false alarms per nominal episode 85 -> 90 % and 70 -> 75 %)
    # and worse at 13 on both (detection 50 -> 40 % and 75 -> 55 %, failure AP 32.0 -> 31.8 and
    # 29.1 -> 27.3): not adopted (docs/results/study/fail_unfused_2026-12-24/).
    config.model = ml_collections.ConfigDict({"fusion_heads": pick(2, 4, 8), "adapter_hidden": 0,
                                               "detach_fail": False, "fusion_dropout": pick(0.0, 0.5, 0.0),
                                               "fuse_fail": True})
    # tokenizer: "byte" (tiny/small: random decoders, no tokenizer files) or "hf" (the 4B release's
    # tokenizer, from init.tokenizer_dir / hf_dir / orbax_path: rmjax.models.monitor.tokenizer_source;
    # none of them is an error naming the flag to set).
    config.prompt = ml_collections.ConfigDict({"max_instruction_tokens": pick(64, 64, 48),
                                               "tokenizer": pick("byte", "byte", "hf")})

    # Data: rmjax.data.config.DataConfig of the training split (every field, under its own name);
    # validation reads ``eval_split`` of the same dataset in order (DataConfig.held_out).
    config.eval_split = "validation"
    config.data = common.section(
        DataConfig,
        dataset_dir=arg.data_path,
        spec="",      # SPEC.json: the keys of a foreign RLDS dataset (data_pipelines.ingest.dataset_specs)
        mixture=[],   # or [{dataset_dir, spec, weight}, ...] instead of dataset_dir + spec
        split="train",
        cameras=list(stage1.data.cameras),
        image_size=stage1.data.image_size,
        window=pick(4, 8, 8),
        context_delta=stage1.data.context_delta,
        batch_size=config.get_ref("batch_size"),
        seed=config.get_ref("seed"),
        label_budget=arg.budget or None,   # a name in label_budgets.json (None = every episode)
        pairs=True,                        # overlapping window pairs for L_overlap
        augment=not cpu,
        normalize=False,                   # the monitor reads no state or action
        num_parallel_calls=2,
    )

    # rmjax.losses.monitor.MonitorLossWeights fields.
    config.loss = common.section(MonitorLossWeights, **dict(
        lambda_phase=1.0, lambda_fail=1.0, lambda_comp=1.0, context_weight=0.5, comp_context_weight=1.0,
        fail_pos_weight=2.0, lambda_within=0.15, kappa=4.0, lambda_overlap=0.1, beta=1.0,
        pointwise=arg.pointwise,
    ))

    config.optim = ml_collections.ConfigDict(dict(
        lr=arg.lr or pick(3e-3, 2e-3, 1e-4),
        warmup_steps=min(pick(10, 30, 200), config.total_steps // 4),
        end_lr_factor=0.05,
        b1=0.9, b2=0.999, eps=1e-8,
        weight_decay=0.0 if cpu else 0.01,
        clip_norm=1.0,
        trainable=list(TRAINABLE),
        trainable_with_branch=list(TRAINABLE_WITH_BRANCH),
    ))
    return config
