"""What an evaluation writes (report.json, predictions.csv) and Table I over a set of runs.

``report.json`` is flat: the metric names of ``rmjax.metrics.compute_report`` as keys (rates
in percent, the delay in steps, false alarms per nominal episode as a count), the episode
and step counts, ``threshold``, ``operating_point`` (the alarm rule of the failure-detection
metrics: threshold, k, n and how it was chosen, without the calibration's candidate list) and
``provenance`` (checkpoint, step, config, method, budget, seed), and two breakdowns of the
phase errors: ``phase_confusion`` (``phases``, ``counts`` [true][predicted]) and
``phase_accuracy_by_part`` (``rmjax.metrics.phase_accuracy_by_part``). NaN (a metric with
nothing to average) is written as JSON ``null`` and read back as NaN.

``table_markdown(reports)`` lays runs out as the paper's Table I: one row per (label budget,
method), columns Phase Accuracy, Phase Macro Recall, Completion AP, Failure AP, Spurious
Switch Rate; each cell is the mean +- sample standard deviation (ddof=1) over the seeds of
that row ("93.09 ± 0.29"; a single seed shows its value alone); the best mean of each budget
is bold (the lowest for the switch rate; ties, at the printed precision, are all bold); a
metric undefined for every seed shows "--".
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from rmjax import paths
from rmjax.data.schema import PHASE_TO_INDEX, PHASES
from rmjax.evaluation import calibration
from rmjax.evaluation.runner import EpisodeResult
from rmjax.metrics import ACCURACY_PARTS, EpisodePredictions, failure_onset

REPORT_FILE = "report.json"
PREDICTIONS_FILE = "predictions.csv"
PREDICTION_COLUMNS = ("episode", "t", "true_phase", "pred_phase", "p_fail", "true_fail", "p_comp", "true_comp",
                      "label_mask", "instruction", "frame_change", "arm_command")
# Absent from files written before they existed: instruction read as "", frame_change and
# arm_command as None.
OPTIONAL_COLUMNS = ("instruction", "frame_change", "arm_command")
TABLE_FILE = "table1.md"

# (report key, Table I column header); the switch rate is the one where lower is better.
TABLE_COLUMNS = (
    ("phase_accuracy", "Phase Accuracy"),
    ("phase_macro_recall", "Phase Macro Recall"),
    ("completion_ap", "Completion AP"),
    ("failure_ap", "Failure AP"),
    ("spurious_switch_rate", "Spurious Switch Rate ↓"),
)
LOWER_IS_BETTER = frozenset({"spurious_switch_rate"})
# Methods of the study in the paper's row order, with their Table I names (the stage-1
# ablations and the random-init reference after them; rmjax.models.monitor.method_name).
METHOD_NAMES = {
    "robomonitor": "RoboMonitor (Ours)",
    "qwen_temporal": "Qwen3-VL + Temporal SFT",
    "qwen_pointwise": "Qwen3-VL + Pointwise SFT",
    "random_temporal": "Random init + Temporal SFT",
    "robomonitor_nofusion": "RoboMonitor w/o fusion branch",
    "robomonitor_noinv": "RoboMonitor w/o inverse dynamics",
    "robomonitor_nomask": "RoboMonitor w/o masked present",
}
MISSING = "--"


# ----------------------------------------------------------------------------- report.json


def _nan_to_none(value):
    if isinstance(value, Mapping):
        return {key: _nan_to_none(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(item) for item in value]
    if isinstance(value, (float, np.floating)):
        return None if math.isnan(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def build_report(metric_values: Mapping[str, float], *, threshold: float,
                 provenance: Mapping[str, Any], operating_point: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``compute_report``'s dict + ``threshold`` + ``operating_point`` + ``provenance`` (one flat dict)."""
    report = dict(metric_values)
    report["threshold"] = float(threshold)
    if operating_point is not None:
        report["operating_point"] = {key: value for key, value in operating_point.items() if key != "candidates"}
    report["provenance"] = dict(provenance)
    return report


def write_report(path: str | os.PathLike, report: Mapping[str, Any]) -> str:
    """Writes ``report`` as JSON (NaN -> null); returns the path."""
    text = json.dumps(_nan_to_none(report), indent=1, allow_nan=False) + "\n"
    target = paths.as_path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text)
    return os.fspath(path)


def load_report(path: str | os.PathLike) -> dict[str, Any]:
    """A report.json (or the run directory holding ``REPORT_FILE``); null metrics become NaN."""
    source = paths.as_path(path)
    if source.is_dir():
        source = source / REPORT_FILE
    path = str(source)
    if not source.exists():
        raise FileNotFoundError(f"{path} does not exist (run `python -m launch.evaluate` on that run first)")
    with source.open() as f:
        report = json.load(f)
    if not isinstance(report, dict) or not isinstance(report.get("provenance"), dict):
        raise ValueError(f"{path}: not an rmjax report (expected a JSON object with a 'provenance' object)")
    for key, _ in TABLE_COLUMNS:
        if key not in report:
            raise ValueError(f"{path}: lacks the metric {key!r}")
        report[key] = float("nan") if report[key] is None else float(report[key])
    report["provenance"]["path"] = path
    return report


def write_predictions_csv(path: str | os.PathLike, results: Iterable[EpisodeResult]) -> str:
    """One row per (episode, t): true/predicted phase (names), labels, p_fail, p_comp, the
    instruction, the frame change and the arm's command behind the frame (exact, ``inf`` at t = 0;
    empty where the episode has none)."""
    target = paths.as_path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with target.open("w") as f:  # csv's "\r\n" rows pass through (no newline translation on POSIX)
        writer = csv.writer(f)
        writer.writerow(PREDICTION_COLUMNS)
        for result in results:
            e = result.predictions
            exact = {name: [""] * result.num_steps if getattr(e, name) is None else
                     [repr(float(value)) for value in getattr(e, name)] for name in ("frame_change", "arm_command")}
            for t in range(result.num_steps):
                writer.writerow([result.episode_id, t, PHASES[e.true_phase[t]], PHASES[e.pred_phase[t]],
                                 f"{e.p_fail[t]:.6f}", int(e.true_fail[t]), f"{e.p_comp[t]:.6f}",
                                 int(e.true_comp[t]), int(e.label_mask[t]), result.instruction,
                                 exact["frame_change"][t], exact["arm_command"][t]])
    return os.fspath(path)


def read_predictions_csv(path: str | os.PathLike) -> list[EpisodePredictions]:
    """The episodes of a ``write_predictions_csv`` file, in file order (``is_nominal`` as the
    evaluator sets it: no labelled failure step). An unknown phase name or a missing column is
    an error naming the file and row."""
    rows_by_episode: dict[str, list[dict]] = {}
    with paths.as_path(path).open() as f:
        reader = csv.DictReader(f)
        missing = set(PREDICTION_COLUMNS) - set(OPTIONAL_COLUMNS) - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"{path}: lacks the columns {sorted(missing)}")
        for row in reader:
            rows_by_episode.setdefault(row["episode"], []).append(row)
    episodes = []
    for episode_id, rows in rows_by_episode.items():
        try:
            phase = {name: np.asarray([PHASE_TO_INDEX[row[name]] for row in rows]) for name in ("true_phase", "pred_phase")}
        except KeyError as error:
            raise ValueError(f"{path}: episode {episode_id!r} has the unknown phase {error.args[0]!r}") from None
        column = lambda name, dtype: np.asarray([row[name] for row in rows], dtype)  # noqa: E731
        if not np.array_equal(column("t", np.int64), np.arange(len(rows))):
            raise ValueError(f"{path}: episode {episode_id!r}: its rows must be t = 0, 1, ... in order")
        true_fail = column("true_fail", np.int64)
        label_mask = column("label_mask", np.int64).astype(bool)
        episodes.append(EpisodePredictions(
            true_phase=phase["true_phase"], pred_phase=phase["pred_phase"], p_fail=column("p_fail", np.float64),
            true_fail=true_fail, p_comp=column("p_comp", np.float64), true_comp=column("true_comp", np.int64),
            label_mask=label_mask, is_nominal=failure_onset(true_fail, label_mask) is None, episode_id=episode_id,
            instruction=rows[0].get("instruction") or "",
            **{name: column(name, np.float64) if all(row.get(name) for row in rows) else None
               for name in ("frame_change", "arm_command")}))
    return episodes


# Every metric of one report with its unit, in the order ``summary_markdown`` prints them.
SUMMARY_METRICS = (
    ("phase_accuracy", "%"), ("phase_macro_recall", "%"), ("completion_ap", "%"), ("failure_ap", "%"),
    ("spurious_switch_rate", "%"), ("edit_score", "%"), ("f1@10", "%"), ("f1@25", "%"), ("f1@50", "%"),
    ("failure_detection_recall", "%"), ("failure_detection_delay", "steps"),
    ("false_alarms_per_nominal_episode", "per episode"), ("false_alarm_episode_rate", "%"),
)
# The completion rule's metrics (``calibration.COMPLETION_KEYS``), printed when a report has them.
COMPLETION_SUMMARY = (("completion_recall", "%"), ("completion_delay", "steps"),
                      ("premature_per_episode", "per episode"), ("premature_episode_rate", "%"))


def _chosen(rule: Mapping[str, Any]) -> str:
    """Where a calibrated rule was chosen, and its threshold set where that was elsewhere."""
    chosen_on, threshold_on = rule.get("chosen_on", "?"), rule.get("threshold_on")
    return f"chosen on {chosen_on}" + (f", threshold set on the {threshold_on}"
                                       if threshold_on and threshold_on != chosen_on else "")


def summary_markdown(report_values: Mapping[str, Any]) -> str:
    """One run's metrics as a two-column Markdown table (NaN / missing as "--")."""
    lines = ["| metric | value |", "| --- | ---: |"]
    shown_completion = tuple(item for item in COMPLETION_SUMMARY if item[0] in report_values)
    for key, unit in SUMMARY_METRICS + shown_completion:
        value = report_values.get(key)
        shown = MISSING if value is None or not np.isfinite(value) else f"{value:.2f} {unit}"
        lines.append(f"| {key} | {shown} |")
    counts = ", ".join(f"{key[4:]}={report_values[key]}" for key in report_values if key.startswith("num_"))
    point = report_values.get("operating_point")
    if point:
        lines += ["", f"alarm (operating point, {_chosen(point)}): {calibration.describe_alarm(point)}"]
        if point.get("completion"):
            completion = point["completion"]
            lines.append(f"done (completion rule, {_chosen(completion)}): p_comp >= "
                         f"{completion['threshold']:.4f} for {completion['steps']} steps in a row")
    return "\n".join(lines) + (f"\n\n{counts}\n" if counts else "\n")


def accuracy_by_part_markdown(runs: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """One row per run (name -> ``metrics.phase_accuracy_by_part``): the phase accuracy of every
    part, with the part's share of the run's labelled steps."""
    header = "| run | " + " | ".join(part.replace("_", " ") for part in ACCURACY_PARTS) + " |"
    lines = [header, "| --- |" + " ---: |" * len(ACCURACY_PARTS)]
    for name, parts in runs.items():
        total = parts["nominal"]["num_steps"] + parts["failure_before_onset"]["num_steps"] + \
            parts["failure_from_onset"]["num_steps"]
        cells = []
        for part in ACCURACY_PARTS:
            accuracy, steps = parts[part]["phase_accuracy"], parts[part]["num_steps"]
            cells.append(MISSING if not steps else f"{accuracy:.1f} ({100.0 * steps / max(total, 1):.0f} %)")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _mean_over(profile: Mapping[str, Any], first: int, last: int) -> float:
    """Mean of ``failure_mean`` over the offsets first .. last (NaN where none is present)."""
    offsets, means = np.asarray(profile["offsets"]), np.asarray(profile["failure_mean"], float)
    chosen = means[(offsets >= first) & (offsets <= last)]
    chosen = chosen[~np.isnan(chosen)]
    return float(chosen.mean()) if chosen.size else float("nan")


def onset_profile_markdown(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per (run, split) label -> ``metrics.failure_onset_profile``: the failure episodes'
    mean p_fail before the onset, in its first 4 steps and in the rest of the profile, the
    nominal episodes' largest p_fail (median, 90th percentile), and the % of failure episodes
    whose p_fail rises after the onset / exceeds that median."""
    lines = ["| run, split | failure episodes | p_fail before onset | steps 0-3 | steps 4+ | nominal max p_fail: "
             "median | 90th pct | rises after onset | above nominal median |",
             "| --- |" + " ---: |" * 8]

    def number(value, form="{:.2f}"):
        return MISSING if value is None or not np.isfinite(value) else form.format(value)

    for label, profile in rows.items():
        nominal = np.asarray(profile["nominal_max"], float)
        quantile = (lambda q: float(np.quantile(nominal, q))) if nominal.size else (lambda q: None)
        offsets = np.asarray(profile["offsets"])
        cells = [str(int(np.max(profile["failure_count"], initial=0))),
                 number(_mean_over(profile, int(offsets.min()), -1)), number(_mean_over(profile, 0, 3)),
                 number(_mean_over(profile, 4, int(offsets.max()))), number(quantile(0.5)),
                 number(quantile(0.9)), number(profile["rises_after_onset"], "{:.0f} %"),
                 number(profile["above_nominal_median"], "{:.0f} %")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- Table I


def _sort_key(text: str):
    """Numeric budgets in numeric order, then the rest alphabetically."""
    try:
        return (0, float(text), "")
    except ValueError:
        return (1, 0.0, text)


def _method_order(method: str):
    order = list(METHOD_NAMES)
    return (order.index(method), "") if method in order else (len(order), method)


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, sample std (ddof=1; 0 for one value), n) over the finite values; NaN, NaN, 0 if none."""
    finite = np.asarray([v for v in values if v is not None and np.isfinite(v)], np.float64)
    if finite.size == 0:
        return float("nan"), float("nan"), 0
    std = float(np.std(finite, ddof=1)) if finite.size > 1 else 0.0
    return float(np.mean(finite)), std, int(finite.size)


def format_cell(mean: float, std: float, n: int, bold: bool = False) -> str:
    """``"93.09 ± 0.29"`` (n > 1), ``"74.67"`` (n == 1), ``"--"`` (n == 0); ``**...**`` when bold."""
    if n == 0:
        return MISSING
    text = f"{mean:.2f} ± {std:.2f}" if n > 1 else f"{mean:.2f}"
    return f"**{text}**" if bold else text


def group_reports(reports: Iterable[Mapping[str, Any]]) -> dict[tuple[str, str], list[Mapping[str, Any]]]:
    """(budget, method) -> that row's reports (one per seed); a repeated (budget, method, seed) raises."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    seen: dict[tuple[str, str, str], str] = {}
    for report in reports:
        provenance = report.get("provenance", {})
        missing = [key for key in ("method", "budget", "seed") if provenance.get(key) is None]
        if missing:
            raise ValueError(f"report {provenance.get('path', '?')}: provenance lacks {missing}")
        budget, method, seed = str(provenance["budget"]), str(provenance["method"]), str(provenance["seed"])
        where = provenance.get("path", "?")
        if (budget, method, seed) in seen:
            raise ValueError(f"two reports for budget {budget}, method {method}, seed {seed}: "
                             f"{seen[budget, method, seed]} and {where}")
        seen[budget, method, seed] = where
        groups.setdefault((budget, method), []).append(report)
    return groups


def table_markdown(reports: Iterable[Mapping[str, Any]], method_names: Mapping[str, str] | None = None) -> str:
    """Table I in Markdown from report dicts (``load_report``), grouped by budget x method.

    Rows are ordered by budget (numeric) and then method (the paper's order); the budget is
    printed on the first row of its group. See the module docstring for the cell format.
    """
    names = dict(METHOD_NAMES, **(method_names or {}))
    groups = group_reports(reports)
    if not groups:
        raise ValueError("table_markdown: no reports")
    header = ["Label budget", "Method", *(title for _, title in TABLE_COLUMNS), "Seeds"]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---", "---"] + ["---:"] * len(TABLE_COLUMNS)
                                                                     + ["---:"]) + " |"]
    budgets = sorted({budget for budget, _ in groups}, key=_sort_key)
    for budget in budgets:
        methods = sorted((m for b, m in groups if b == budget), key=_method_order)
        stats = {method: {key: mean_std([r[key] for r in groups[budget, method]]) for key, _ in TABLE_COLUMNS}
                 for method in methods}
        best = {}
        for key, _ in TABLE_COLUMNS:
            means = [round(stats[m][key][0], 2) for m in methods if stats[m][key][2]]
            best[key] = (min(means) if key in LOWER_IS_BETTER else max(means)) if means else None
        for index, method in enumerate(methods):
            cells = []
            for key, _ in TABLE_COLUMNS:
                mean, std, count = stats[method][key]
                cells.append(format_cell(mean, std, count, bold=count > 0 and round(mean, 2) == best[key]))
            seeds = len(groups[budget, method])
            lines.append("| " + " | ".join([budget if index == 0 else "", names.get(method, method), *cells,
                                             str(seeds)]) + " |")
    logging.info("Table I over %d runs in %d rows", sum(len(v) for v in groups.values()), len(groups))
    return "\n".join(lines) + "\n"
