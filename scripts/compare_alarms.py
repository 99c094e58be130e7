"""Held-out failure detection of a run's calibrated alarm against the p_fail rule alone.

    python scripts/compare_alarms.py RUN [RUN ...]

Each RUN is a stage-2 run directory calibrated by ``launch.calibrate`` (``operating_point.json``
with its candidate list) and evaluated by ``launch.evaluate --out=RUN/eval``
(``eval/predictions.csv``, with the instruction column). For each run it prints, as a Markdown
table row, the test-split detection of (a) the chosen point, (b) the point that
``launch.calibrate --nostillness`` chooses (the best candidate without the stillness alarm under
the calibration's own ranking; "--" where it needs phase ranks the point does not hold) and (c)
the one of ``--nophase_progress --nostillness`` (the p_fail rule alone). All were chosen on the
validation split only.
Last column, a diagnostic that looks at the test split: the best recall any p_fail rule (every
k of n of the grid, every threshold) reaches on the test episodes within the false alarms per
nominal episode that (a) raises there, an upper bound for p_fail rules at that rate.
"""

from __future__ import annotations

import json
import pathlib
import sys

from rmjax import metrics
from rmjax.evaluation import calibration, report


def detection(episodes, point) -> str:
    found = metrics.failure_detection(episodes, [calibration.episode_alarms(e, point) for e in episodes], warn=False)
    return (f"{found['failure_detection_recall']:.1f} % at {found['false_alarms_per_nominal_episode']:.2f} FA, "
            f"delay {found['failure_detection_delay']:.1f}")


def best_p_fail_recall(episodes, false_alarms: float) -> float:
    """The highest recall of any k-of-n p_fail rule over ``episodes`` within ``false_alarms``."""
    best = 0.0
    for k, n in calibration.DEFAULT_GRID:
        curve = calibration.detection_curve(episodes, k, n)
        within = curve["false_alarms_per_nominal_episode"] <= false_alarms + 1e-9
        best = max(best, float(curve["failure_detection_recall"][within].max()))
    return best


def best_point(point, keep) -> dict | None:
    """The point ``launch.calibrate`` chooses among the candidates that ``keep`` admits (its own
    ranking; JSON null back to NaN, no flag = feasible), or None when it needs phase ranks that
    ``point`` does not carry (only a point with a progress section holds them)."""
    admitted = [dict(c) for c in point["candidates"] if keep(c)]
    for candidate in admitted:
        candidate.update({key: float("nan") if candidate[key] is None else candidate[key]
                          for key in calibration.DETECTION_KEYS}, feasible=candidate.get("feasible", True))
    best = min(admitted, key=calibration.candidate_ranking)
    chosen = {"threshold": best["threshold"], "k": best["k"], "n": best["n"]}
    if best.get("regress_steps") is not None:
        if "progress" not in point:
            return None
        chosen["progress"] = dict(point["progress"], regress_steps=best["regress_steps"])
    if best.get("still_steps") is not None:
        chosen["stillness"] = {"still_steps": best["still_steps"], "tolerance": best["still_tolerance"]}
    return chosen


def main(run_dirs: list[str]) -> None:
    print("| run | (a) chosen on validation | its test detection | (b) without stillness | its test detection | "
          "(c) p_fail rule alone | its test detection | best p_fail rule on test at (a)'s false alarms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for run_dir in map(pathlib.Path, run_dirs):
        point = json.loads((run_dir / "operating_point.json").read_text())
        episodes = report.read_predictions_csv(run_dir / "eval" / report.PREDICTIONS_FILE)
        cells = [f"`{run_dir.name}`", calibration.describe_alarm(point), detection(episodes, point)]
        for keep in (lambda c: c.get("still_steps") is None,
                     lambda c: c.get("regress_steps") is None and c.get("still_steps") is None):
            variant = best_point(point, keep)
            cells += ["--", "--"] if variant is None else [calibration.describe_alarm(variant),
                                                          detection(episodes, variant)]
        chosen = metrics.failure_detection(episodes, [calibration.episode_alarms(e, point) for e in episodes],
                                           warn=False)
        cells.append(f"{best_p_fail_recall(episodes, chosen['false_alarms_per_nominal_episode']):.1f} %")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
