"""Failure detection per failure type of evaluations on the Meta-World benchmark.

    python -m data_pipelines.metaworld.breakdown EVAL_DIR [EVAL_DIR ...] [--preset paper] \
        [--seed 0] [--out FILE.md]

Each EVAL_DIR is a ``launch.evaluate --out`` directory: ``report.json`` (its operating point)
and ``predictions.csv``. The benchmark's episodes are a pure function of (preset, seed), so the
injected failure type of every episode id comes from ``generate.plan_corpora``; the alarms
are the report's rule (``rmjax.evaluation.calibration.episode_alarms``: k of n, and the phase-progress
and stillness alarms where the point has them) and the counts
those of ``rmjax.metrics.failure_detection``, per type. An injected fault that the labels never
call a failure (a transient, action noise the task survives) counts as a nominal episode:
its alarms are false alarms.

Prints (and with ``--out`` writes) a Markdown table: one row per failure type, per evaluation
"detected / failed episodes, mean delay" and "false alarms / nominal episodes".
"""

from __future__ import annotations

import argparse
import collections
import os
from collections.abc import Mapping, Sequence

from data_pipelines.metaworld import generate
from rmjax import metrics
from rmjax.evaluation import calibration
from rmjax.evaluation import report as report_lib


def failure_types(preset: str, seed: int = 0) -> dict[str, str]:
    """Episode id -> injected failure type, over every labelled split of the benchmark."""
    plans = generate.plan_corpora(preset, seed)
    return {spec.episode_id: spec.failure_type for corpus in ("monitor", "test")
            for specs in plans[corpus].values() for spec in specs}


def detection_by_type(episodes: Sequence[metrics.EpisodePredictions], operating_point: Mapping,
                      types: Mapping[str, str]) -> dict[str, dict[str, float]]:
    """failure type -> ``metrics.failure_detection`` of its episodes under the operating point
    (``episodes`` ids must all be in ``types``)."""
    unknown = sorted({e.episode_id for e in episodes} - set(types))
    if unknown:
        raise ValueError(f"episodes {unknown[:3]} are not in the benchmark plan (another preset or seed?)")
    calibration.check_gate_inputs(episodes, operating_point, "detection_by_type")
    grouped = collections.defaultdict(list)
    for episode in episodes:
        grouped[types[episode.episode_id]].append(episode)
    return {kind: metrics.failure_detection(group, [calibration.episode_alarms(e, operating_point) for e in group],
                                            warn=False)
            for kind, group in sorted(grouped.items())}


def _cell(values: Mapping[str, float]) -> str:
    parts = []
    if values["num_failure_episodes"]:
        detected = round(values["failure_detection_recall"] * values["num_failure_episodes"] / 100)
        delay = values["failure_detection_delay"]
        parts.append(f"{detected}/{values['num_failure_episodes']} detected"
                     + (f", delay {delay:.1f}" if detected else ""))
    if values["num_nominal_episodes"]:
        false_alarms = round(values["false_alarms_per_nominal_episode"] * values["num_nominal_episodes"])
        parts.append(f"{false_alarms} FA / {values['num_nominal_episodes']} nominal")
    return "; ".join(parts)


def breakdown_markdown(columns: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """A Markdown table: a row per failure type, a column per evaluation (name -> detection_by_type)."""
    kinds = sorted({kind for table in columns.values() for kind in table})
    lines = ["| failure type | " + " | ".join(columns) + " |", "| --- |" + " --- |" * len(columns)]
    for kind in kinds:
        cells = [_cell(table[kind]) if kind in table else "--" for table in columns.values()]
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def breakdown_dirs(eval_dirs: Sequence[str], preset: str, seed: int = 0) -> str:
    """The Markdown table of ``eval_dirs`` (launch.evaluate outputs), named by their run folders."""
    types = failure_types(preset, seed)
    columns = {}
    for eval_dir in eval_dirs:
        loaded = report_lib.load_report(os.path.join(eval_dir, report_lib.REPORT_FILE))
        episodes = report_lib.read_predictions_csv(os.path.join(eval_dir, report_lib.PREDICTIONS_FILE))
        name = os.path.basename(os.path.normpath(eval_dir))
        name = os.path.basename(os.path.dirname(os.path.normpath(eval_dir))) if name == "eval" else name
        columns[name] = detection_by_type(episodes, loaded["operating_point"], types)
    return breakdown_markdown(columns)


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("eval_dirs", nargs="+", help="launch.evaluate --out directories")
    parser.add_argument("--preset", choices=sorted(generate.PRESETS), default="paper")
    parser.add_argument("--seed", type=int, default=0, help="the benchmark's --seed")
    parser.add_argument("--out", default=None, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    table = breakdown_dirs(args.eval_dirs, args.preset, args.seed)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table)
    print(table, end="")
    return table


if __name__ == "__main__":
    main()
