r"""The paper's offline study (Table I, the Temporal SFT ablation, the stage-1 ablations) on the
Meta-World benchmark, as a big_vision sweep with its own stage-1 runs.

    python -m launch.sweep --sweep=configs/study.py --workdir=runs/study --var=data=DATA [--run]

``DATA`` is the ``--out`` of ``python -m data_pipelines.metaworld.generate --preset paper
--cameras corner4,behindGripper``: ``pretrain/1.0.0`` (unlabelled, with actions and state),
``monitor/1.0.0`` (labelled, nested label budgets "13" and "25" episodes per task, a
validation split) and the held-out ``test/1.0.0`` (66 episodes). ``--var=variant=tiny`` runs
the same study at the tiny scale (minutes; for checking the machinery), ``qwen3vl_4b`` at the
paper's (GPUs). Default: ``small``, sized for a 2-core CPU (see configs/pretrain.py and
configs/monitor.py for the measured costs).

No pre-trained Qwen3-VL can be loaded here, so the generic VLM the baselines start from is a
stand-in trained on the same unlabelled frames WITHOUT actions or state: stage 1 with the
masked-present objective only (``stage1_generic``). Stage-1 runs (``ROOT/stage1_<name>``):

  generic   objectives=mask, from a random tower: the "Qwen3-VL" tower of every baseline
  full      objectives=future+inv+mask, from the generic tower: RoboMonitor's stage 1
  noinv     objectives=future+mask, from the generic tower (ablation: no inverse dynamics)
  nomask    objectives=future+inv, from the generic tower (ablation: no masked present)

Runs (``ROOT/<method>_b<budget>_s<seed>``; the method name is what
``rmjax.models.monitor.method_name`` derives from the run's config and stage-1 export), in
this order so that partial results answer the main questions first:

  per seed in (0, 1):
    robomonitor (branch of ``full``, Temporal SFT) at 13 and 25 episodes per task
    qwen_temporal (tower of ``generic``, Temporal SFT) at 13 and 25
    qwen_pointwise (tower of ``generic``, Pointwise SFT) at 13
    random_temporal (random tower, Temporal SFT) at 13: the fourth reference
  per seed in (0, 1), at 13: robomonitor_nofusion (tower of ``full``, no frozen branch /
    fusion), robomonitor_noinv (branch of ``noinv``), robomonitor_nomask (branch of ``nomask``)

Each run trains (``launch.monitor``), calibrates its alarm on the validation split with the
thresholds set on the held-out calibration corpus (``launch.calibrate --conformal_data``) and
is evaluated on the test split (``launch.evaluate``); Table I goes
to ``ROOT/table1.md``. Nothing here is tuned on the test split.
"""

from __future__ import annotations

import importlib.util

MONITOR_CONFIG = "configs/monitor.py:{variant}"
EVAL_DATA = "{data}/test/1.0.0"
DEFAULT_VARS = {"variant": "small"}  # --var defaults

# Each run's alarm is calibrated on the validation split (launch.calibrate -> operating_point.json)
# before its evaluation; a checkout without that launcher evaluates at the fixed threshold.
CALIBRATE = importlib.util.find_spec("launch.calibrate") is not None
# The candidate alarms' thresholds are set on the benchmark's held-out nominal runs (generate's
# calibration corpus: 80, against the validation split's 20), validation chooses among them.
CONFORMAL_DATA = "{data}/calibration/1.0.0"

# The Meta-World benchmark's cameras and robot state (hand xyz + gripper), for every variant.
CAMERAS = ["corner4", "behindGripper"]
STATE_DIM = 4

BUDGETS = ("13", "25")
SMALL_BUDGET = ("13",)
SEEDS = (0, 1)


def _stage1(objectives: str, **overrides) -> dict:
    return {"config": f"configs/pretrain.py:{{variant}},objectives={objectives}",
            "config.data.dataset_dir": "{data}/pretrain/1.0.0", "config.data.cameras": CAMERAS,
            "config.model.state_dim": STATE_DIM, **overrides}


# Stage-1 runs; ``{stage1_NAME}`` is the export of run NAME (launch.sweep runs it first).
STAGE1_RUNS = {
    "generic": _stage1("mask"),
    "full": _stage1("future+inv+mask", **{"config.init.vision_tower": "{stage1_generic}"}),
    "noinv": _stage1("future+mask", **{"config.init.vision_tower": "{stage1_generic}"}),
    "nomask": _stage1("future+inv", **{"config.init.vision_tower": "{stage1_generic}"}),
}

# config.* overrides of configs/monitor.py per method (paper "Baselines"); method_name(config,
# the export's document) reads the method back from them.
METHODS = {
    "robomonitor": {"config.init.pretrained_branch": "{stage1_full}", "config.loss.pointwise": False},
    "qwen_temporal": {"config.init.vision_tower": "{stage1_generic}", "config.loss.pointwise": False},
    "qwen_pointwise": {"config.init.vision_tower": "{stage1_generic}", "config.loss.pointwise": True},
    "random_temporal": {"config.loss.pointwise": False},
    "robomonitor_nofusion": {"config.init.vision_tower": "{stage1_full}", "config.loss.pointwise": False},
    "robomonitor_noinv": {"config.init.pretrained_branch": "{stage1_noinv}", "config.loss.pointwise": False},
    "robomonitor_nomask": {"config.init.pretrained_branch": "{stage1_nomask}", "config.loss.pointwise": False},
}
MAIN = (("robomonitor", BUDGETS), ("qwen_temporal", BUDGETS), ("qwen_pointwise", SMALL_BUDGET),
        ("random_temporal", SMALL_BUDGET))
ABLATIONS = (("robomonitor_nofusion", SMALL_BUDGET), ("robomonitor_noinv", SMALL_BUDGET),
             ("robomonitor_nomask", SMALL_BUDGET))


def _method(hyper, name: str, budgets, seed: int):
    return hyper.product([
        hyper.fixed("method", name),
        *(hyper.fixed(key, value) for key, value in METHODS[name].items()),
        hyper.fixed("config.data.dataset_dir", "{data}/monitor/1.0.0"),
        hyper.fixed("config.data.cameras", CAMERAS),
        hyper.sweep("config.data.label_budget", budgets),
        hyper.fixed("config.seed", seed),
    ])


def get_hyper(hyper):
    """The 18 points of the study, in the order of the module docstring."""
    return hyper.chainit([_method(hyper, name, budgets, seed)
                          for group in (MAIN, ABLATIONS) for seed in SEEDS for name, budgets in group])


def run_labels(point) -> dict:
    """Method, budget and seed of a point (they name its run directory and Table I row)."""
    return {"method": point["method"], "budget": point["config.data.label_budget"], "seed": point["config.seed"]}
