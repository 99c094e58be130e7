"""Table II of the closed-loop trials: failure events, detection, false triggers, recovery (pure).

Per trial the runner records ``truth`` ([T] 0/1 per control step: 1 while the task, continued
by the nominal skill chain without any recovery, can no longer be completed — the simulator's
ground truth, never shown to the orchestrator), the control steps at which the orchestrator
raised an alarm, and whether the task was completed. Definitions:

  * failure event: a maximal run of ``truth == 1`` (runs closer than ``merge_gap`` steps are one
    event); it ends when ``truth`` returns to 0 (cleared) or at the end of the trial;
  * detected: an alarm in ``[start - early_tolerance, end)``; its delay is ``max(0, alarm - start)``
    control steps (Table II gives the median over the detected events: an alarm that comes only
    long after the failure began counts as detected too);
  * false recovery trigger: an alarm outside every event's detection window;
  * recovery success: a detected event that was cleared (and, for the trial's last event, the
    task was completed);
  * task completion: the simulator's success at the end of the trial;
  * false completion: a trial the monitor's completion rule ended (``graph.Orchestrator.declared_complete``)
    that the simulator does not call a success: the monitor stopped the graph on a task not done
    (a failure it did not see, or a recovery that did not work) before any later alarm could act.

A shadow trial (``graph.ShadowAlarm``: the monitor drives the edges, its alarms are never acted
on) becomes calibration episodes with ``shadow_episodes``, so that an operating point can be
chosen (``rmjax.evaluation.calibration.calibrate``) on trials of the closed loop itself rather
than on the offline validation split.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from rmjax import metrics
from rmjax.evaluation import calibration

ROW_COUNTS = ("failure_events", "failures_detected", "false_recovery_triggers", "recovery_success",
              "task_completion", "false_completions", "trials")


@dataclasses.dataclass(frozen=True)
class FailureEvent:
    """Control steps ``[start, end)`` of a failure; ``detected_at``: the first alarm in its window."""

    start: int
    end: int
    detected_at: int | None
    recovered: bool


@dataclasses.dataclass(frozen=True)
class TrialScore:
    """``declared_complete``: the monitor's completion rule ended the trial (module docstring)."""

    events: tuple[FailureEvent, ...]
    false_alarms: tuple[int, ...]
    success: bool
    declared_complete: bool = False


def failure_runs(truth: Sequence[int], merge_gap: int = 2) -> list[tuple[int, int]]:
    """``[T]`` 0/1 -> ``[(start, end)]`` runs of 1, runs separated by fewer than ``merge_gap`` zeros merged."""
    truth = np.asarray(truth, bool)
    padded = np.r_[False, truth, False]
    starts = np.nonzero(padded[1:] & ~padded[:-1])[0]
    ends = np.nonzero(~padded[1:] & padded[:-1])[0]
    runs: list[tuple[int, int]] = []
    for start, end in zip(starts.tolist(), ends.tolist()):
        if runs and start - runs[-1][1] < merge_gap:
            runs[-1] = (runs[-1][0], end)
        else:
            runs.append((start, end))
    return runs


def score_trial(truth: Sequence[int], alarms: Iterable[int], success: bool, *, declared_complete: bool = False,
                merge_gap: int = 2, early_tolerance: int = 2) -> TrialScore:
    """One trial's events, detections and false alarms (module docstring)."""
    truth = np.asarray(truth)
    alarms = sorted(int(a) for a in alarms)
    runs = failure_runs(truth, merge_gap)
    events, matched = [], set()
    for index, (start, end) in enumerate(runs):
        hits = [a for a in alarms if start - early_tolerance <= a < end]
        matched.update(hits)
        cleared = end < len(truth)
        last = index == len(runs) - 1
        events.append(FailureEvent(start, end, hits[0] if hits else None,
                                   bool(hits) and cleared and (success or not last)))
    return TrialScore(tuple(events), tuple(a for a in alarms if a not in matched), bool(success),
                      bool(declared_complete))


def shadow_episodes(p_fail: Sequence[float], score: TrialScore, trial_id: str = "", *,
                    early_tolerance: int = 2, pred_phase: Sequence[int] | None = None,
                    frame_change: Sequence[float | None] | None = None,
                    instruction: str = "") -> list[metrics.EpisodePredictions]:
    """A shadow trial's p_fail [T] and its score -> its calibration episodes: cut at its failure
    events (``calibration.episodes_cut_at_events``), each detectable from ``early_tolerance``
    steps before its start as in ``score_trial``; an alarm before a window would have been a
    false recovery trigger. ``pred_phase`` (indices into PHASES), ``frame_change`` (None: a
    first frame) and ``instruction`` go with the pieces where given (the phase-progress and
    stillness alarms are then calibrated on the trials too)."""
    change = None if frame_change is None else [math.inf if value is None else value for value in frame_change]
    return calibration.episodes_cut_at_events(p_fail, [(event.start, event.end) for event in score.events],
                                              trial_id, early_tolerance=early_tolerance, pred_phase=pred_phase,
                                              frame_change=change, instruction=instruction)


def table_row(scores: Sequence[TrialScore]) -> dict[str, float | int | None]:
    """Counts over trials (``ROW_COUNTS``) and ``median_detection_delay`` (control steps; None
    without a detected event)."""
    events = [event for score in scores for event in score.events]
    delays = [max(0, event.detected_at - event.start) for event in events if event.detected_at is not None]
    return {"failure_events": len(events),
            "failures_detected": sum(event.detected_at is not None for event in events),
            "false_recovery_triggers": sum(len(score.false_alarms) for score in scores),
            "recovery_success": sum(event.recovered for event in events),
            "task_completion": sum(score.success for score in scores),
            "false_completions": sum(score.declared_complete and not score.success for score in scores),
            "trials": len(scores),
            "median_detection_delay": float(np.median(delays)) if delays else None}


def latency_summary(latencies_ms: Sequence[float], control_period_ms: float) -> dict[str, float]:
    """p50 / p95 of the monitor's per-step latency and the control period, in ms."""
    if len(latencies_ms) == 0:
        raise ValueError("no monitor latencies to summarise")
    p50, p95 = np.percentile(np.asarray(latencies_ms, np.float64), [50, 95])
    return {"latency_p50_ms": round(float(p50), 2), "latency_p95_ms": round(float(p95), 2),
            "control_period_ms": round(float(control_period_ms), 2)}


def _fraction(numerator: int, denominator: int) -> str:
    if denominator == 0:
        return f"{numerator}/0 (-)"
    return f"{numerator}/{denominator} ({100.0 * numerator / denominator:.1f}%)"


ROW_TITLES = {"open_loop": "Open loop (no monitor)", "rmjax": "rmjax monitor", "oracle": "Oracle (ground truth)",
              "shadow": "rmjax monitor in shadow (alarms not acted on)"}


def table_markdown(rows: Mapping[str, Mapping[str, float]]) -> str:
    """Table II as Markdown: one column per row of ``rows`` (open_loop / rmjax / oracle)."""
    names = list(rows)
    header = "| | " + " | ".join(ROW_TITLES.get(name, name) for name in names) + " |"
    lines = [header, "|---" * (len(names) + 1) + "|"]

    def line(title, cell):
        lines.append(f"| {title} | " + " | ".join(cell(rows[name]) for name in names) + " |")

    line("Failure events", lambda r: str(r["failure_events"]))
    line("Failures detected", lambda r: _fraction(r["failures_detected"], r["failure_events"]))
    line("Detection delay, median (control steps)",
         lambda r: "-" if r.get("median_detection_delay") is None else f"{r['median_detection_delay']:g}")
    line("False recovery triggers", lambda r: str(r["false_recovery_triggers"]))
    line("Recovery success", lambda r: _fraction(r["recovery_success"], r["failure_events"]))
    line("Task completion", lambda r: _fraction(r["task_completion"], r["trials"]))
    line("False completions (declared done by the monitor, not completed)",
         lambda r: str(r["false_completions"]) if "false_completions" in r else "-")
    line("Monitor latency p50 / p95", lambda r: (f"{r['latency_p50_ms']:.1f} / {r['latency_p95_ms']:.1f} ms"
                                                 if "latency_p50_ms" in r else "-"))
    line("Control period", lambda r: f"{r['control_period_ms']:.1f} ms" if "control_period_ms" in r else "-")
    return "\n".join(lines) + "\n"
