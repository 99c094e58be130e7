r"""The paper's offline study (Table I) on the Meta-World benchmark, as a big_vision sweep.

    python -m launch.sweep --sweep=configs/study.py --workdir=runs/study \
        --var=data=runs/metaworld --var=stage1=runs/pretrain [--run]

``data`` is the ``--out`` of ``python -m data_pipelines.metaworld.generate --preset paper``
(``monitor/1.0.0`` with the nested label budgets "13" and "25" episodes per task, and the
held-out ``test/1.0.0``); ``stage1`` is the stage-1 pre-training workdir RoboMonitor starts
from (its ``export/``). Add ``--var=variant=qwen3vl_4b`` for the paper's scale (default: ``tiny``, which runs
on CPU).

Runs (10): {RoboMonitor (stage-1 init + Temporal SFT), Qwen3-VL + Temporal SFT} x budgets
{13, 25} x seeds {0, 1}, and Qwen3-VL + Pointwise SFT at the small budget only (as the paper)
x seeds {0, 1}. Each is ``launch.sft --config=configs/sft.py:<variant>`` plus the
``config.*`` overrides of its point; ``launch.sweep`` then evaluates each on the test set and
writes Table I (``ROOT/table1.md``).
"""

from __future__ import annotations

SFT_CONFIG = "configs/sft.py:{variant}"
EVAL_DATA = "{data}/test/1.0.0"
DEFAULT_VARS = {"variant": "tiny"}  # --var defaults

BUDGETS = ("13", "25")
POINTWISE_BUDGETS = ("13",)
SEEDS = (0, 1)

# config.* overrides of configs/sft.py per method (paper "Baselines").
# configs/sft.py's method_name(config) reads the method back from exactly these two keys.
METHODS = {
    "robomonitor": {"config.init.pretrained_branch": "{stage1}/export", "config.loss.pointwise": False},
    "qwen_temporal": {"config.init.pretrained_branch": "", "config.loss.pointwise": False},
    "qwen_pointwise": {"config.init.pretrained_branch": "", "config.loss.pointwise": True},
}


def _method(hyper, name: str, budgets):
    return hyper.product([
        hyper.fixed("method", name),
        *(hyper.fixed(key, value) for key, value in METHODS[name].items()),
        hyper.fixed("config.data.path", "{data}/monitor/1.0.0"),
        hyper.sweep("config.data.label_budget", budgets),
        hyper.sweep("config.seed", SEEDS),
    ])


def get_hyper(hyper):
    """The 10 points of the study (see the module docstring)."""
    return hyper.chainit([
        _method(hyper, "robomonitor", BUDGETS),
        _method(hyper, "qwen_temporal", BUDGETS),
        _method(hyper, "qwen_pointwise", POINTWISE_BUDGETS),
    ])


def run_labels(point) -> dict:
    """Method, budget and seed of a point (they name its run directory and Table I row)."""
    return {"method": point["method"], "budget": point["config.data.label_budget"], "seed": point["config.seed"]}
