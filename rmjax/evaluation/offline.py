"""One offline evaluation end to end: held-out split -> predictions -> report, CSV and plots.

``calibrate_monitor(predict_fn, validation_config)`` chooses a run's operating point on its
validation split (what ``python -m launch.calibrate`` stores in the run).
``evaluate_split(predict_fn, data_config, out_dir)`` is what ``python -m launch.evaluate``
runs once it has built the monitor's ``predict_fn`` from a checkpoint; tests call it with a
fake predictor. ``rescore_evaluation(eval_dir, out_dir, operating_point)`` scores its files
again at another operating point without the monitor (``launch.evaluate --rescore``). It writes
into ``out_dir``::

  report.json       the paper's metrics (percent), counts, the operating point, provenance and
                    the phase confusion counts (``phase_confusion``: ``phases``, ``counts``
                    [true][predicted] over labelled steps)
  predictions.csv   one row per (episode, t)
  confusion_matrix.png  the phase confusion matrix
  detection_curve.png   failure-detection recall vs false alarms per nominal episode as the
                    threshold of the operating point's k-of-n rule sweeps, the point marked
  timelines/<episode>.png   one timeline per episode

``diagnose_run(run_dir, out_dir)`` draws the confusion matrix, p_fail around the failures'
onsets (``failure_onset.png``) and the learning curves (``learning_curves.png``, from the run's
``metrics.jsonl``) again from files alone, an evaluated run's ``predictions.csv`` (and the
validation predictions its operating point was chosen on, ``calibration_predictions.csv``) and
its training metrics, and returns the phase accuracy by part and the onset profiles (``python
-m launch.evaluate --diagnose``, for runs collected under ``docs/results``).

The failure-detection metrics are those of the alarm at the run's operating point
(``operating_point.json``, ``rmjax.evaluation.calibration``; chosen on the validation split);
a run without one is evaluated with the plain ``p_fail >= threshold`` alarm (k = n = 1).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from rmjax import metrics, paths
from rmjax.data.config import DataConfig
from rmjax.data.pipeline import make_eval_iterator
from rmjax.data.schema import PHASES
from rmjax.evaluation import calibration, plots, report, runner
from rmjax.evaluation import progress as progress_lib
from rmjax.train import metrics_writer

TIMELINES_DIR = "timelines"
CURVE_FILE = "detection_curve.png"
CONFUSION_FILE = "confusion_matrix.png"
LEARNING_CURVES_FILE = "learning_curves.png"
ONSET_PROFILE_FILE = "failure_onset.png"
# What diagnose_run reads in a run directory besides its test predictions: the validation
# predictions its operating point was chosen on (rmjax.runs.calibrate_run writes them).
CALIBRATION_PREDICTIONS_FILE = "calibration_predictions.csv"
HELD_OUT_PREDICTIONS_FILE = "held_out_predictions.csv"  # the held-out nominal runs that set the thresholds


def eval_data_config(base: DataConfig, *, dataset_dir: str, split: str, batch_size: int | None = None,
                     spec=None) -> DataConfig:
    """The training run's data config pointed at the held-out split: same window, delta,
    cameras and image size; one ordered pass, no pairs, no augmentation, no label budget.
    ``spec`` (a DatasetSpec, dict or JSON path) maps ``dataset_dir``'s keys; default: the
    training data's spec (none after a mixture: the rmjax layout)."""
    if not spec:
        spec = None if base.mixture else base.spec
    return base.held_out(split, dataset_dir=dataset_dir, spec=spec, mixture=(),
                         batch_size=batch_size or base.batch_size)


def run_validation_data_config(config, *, batch_size: int | None = None) -> DataConfig:
    """The validation split a stage-2 run names (``config.data`` on ``config.eval_split``), as
    one ordered pass with the run's window, delta, cameras and image size (``DataConfig.held_out``)."""
    data = DataConfig.from_dict(config.data)
    if not data.members:
        raise ValueError("the run's config.data names no dataset (dataset_dir or mixture) to calibrate on")
    return data.held_out(config.eval_split, **({"batch_size": int(batch_size)} if batch_size else {}))


def collect_split(predict_fn: runner.PredictFn, data_config: DataConfig, *, strip_frames: int = runner.STRIP_FRAMES,
                  progress: bool = True) -> tuple[list[runner.EpisodeResult], int]:
    """``(every episode of data_config's split through predict_fn, the number of skipped episodes)``
    (``runner.collect_episodes``; ``strip_frames`` frames kept per episode for the timelines)."""
    iterator = make_eval_iterator(data_config)
    if iterator.report.num_skipped:
        logging.warning("evaluation split: %s", iterator.report.summary())
    lengths = dict(zip(iterator.table.episode_ids, iterator.table.num_steps.tolist()))
    results = runner.collect_episodes(iterator, predict_fn, episode_lengths=lengths, strip_frames=strip_frames,
                                      progress=progress)
    return results, iterator.report.num_skipped


def choose_operating_point(episodes, *, held_out_episodes=None, threshold_on: str | None = None,
                           target_false_alarms_per_episode: float = calibration.DEFAULT_TARGET_FALSE_ALARMS,
                           grid=calibration.DEFAULT_GRID,
                           target_premature_per_episode: float = calibration.DEFAULT_TARGET_PREMATURE,
                           phase_progress: bool = True, stillness: bool = True,
                           command_grid=calibration.DEFAULT_COMMAND_GRID) -> dict[str, Any]:
    """The operating point of a monitor's validation predictions ``episodes`` (``calibration.calibrate``),
    with its completion rule under ``completion`` (``calibration.calibrate_completion``).
    ``held_out_episodes``: held-out nominal runs that set the alarm's thresholds (``threshold_on``
    names them; the completion rule stays the validation split's). ``phase_progress``: the
    phase-progress alarm is a candidate too, over the phase order of the episodes' own nominal
    labels (``rmjax.evaluation.progress``); ``stillness``: the stillness alarm over the frames'
    changes (``rmjax.evaluation.motion``), under each motion gate of ``command_grid`` where every
    episode carries the arm's commands (``calibration.choose_motion_gate``)."""
    episodes = list(episodes)
    held_out_episodes = None if held_out_episodes is None else list(held_out_episodes)
    phase_ranks = progress_lib.phase_ranks(episodes) if phase_progress else None

    def choose(min_command: float) -> dict[str, Any]:
        held_out_arguments = {}
        if held_out_episodes is not None:
            held_out_arguments = {"conformal_episodes": calibration.gated_episodes(held_out_episodes, min_command),
                                  **({"threshold_on": threshold_on} if threshold_on else {})}
        return calibration.calibrate(calibration.gated_episodes(episodes, min_command), grid=grid,
                                     target_false_alarms_per_episode=target_false_alarms_per_episode,
                                     phase_ranks=phase_ranks,
                                     still_grid=calibration.DEFAULT_STILL_GRID if stillness else (),
                                     **held_out_arguments)

    with_commands = all(e.arm_command is not None for e in episodes + (held_out_episodes or []))
    gated = stillness and with_commands and len(command_grid) > 1
    point = calibration.choose_motion_gate(choose, command_grid) if gated else choose(0.0)
    point["completion"] = calibration.calibrate_completion(episodes,
                                                           target_premature_per_episode=target_premature_per_episode)
    return point


def calibrate_monitor(predict_fn: runner.PredictFn, data_config: DataConfig, *, progress: bool = False,
                      predictions_path: str | os.PathLike | None = None,
                      conformal_config: DataConfig | None = None,
                      conformal_predictions_path: str | os.PathLike | None = None, **choice) -> dict[str, Any]:
    """The operating point (``choose_operating_point``, whose keyword arguments ``choice`` takes)
    of a monitor on the validation split ``data_config`` (never ``test``); its ``provenance``
    names the data and split. ``predictions_path``: the validation predictions it was chosen on
    are written there too (``report.write_predictions_csv``; ``calibrate_from_predictions``
    chooses again from them). ``conformal_config``: a held-out split of nominal runs (e.g. the
    benchmark's ``calibration`` corpus) on which the alarm's threshold is set
    (``calibration.calibrate``, module docstring); its predictions go to
    ``conformal_predictions_path`` and ``provenance.threshold_on`` names it. ``progress``: a
    progress bar."""
    if "test" in (data_config.split, conformal_config and conformal_config.split):
        raise ValueError("calibration reads the validation and calibration splits, never the test split "
                         "(got split 'test')")
    results, _ = collect_split(predict_fn, data_config, strip_frames=0, progress=progress)
    if predictions_path is not None:
        report.write_predictions_csv(predictions_path, results)
    held_out = None
    if conformal_config is not None:
        held_out_results, _ = collect_split(predict_fn, conformal_config, strip_frames=0, progress=progress)
        if conformal_predictions_path is not None:
            report.write_predictions_csv(conformal_predictions_path, held_out_results)
        held_out = [result.predictions for result in held_out_results]
    point = choose_operating_point([result.predictions for result in results], held_out_episodes=held_out,
                                   threshold_on=conformal_config and f"{conformal_config.split} split", **choice)
    point["provenance"] = {"data": data_config.data_name, "split": data_config.split}
    if conformal_config is not None:
        point["provenance"]["threshold_on"] = {"data": conformal_config.dataset_dir, "split": conformal_config.split}
    return point


def calibrate_from_predictions(predictions_path: str | os.PathLike, *,
                               held_out_predictions_path: str | os.PathLike | None = None,
                               threshold_on: str | None = None, **choice) -> dict[str, Any]:
    """``calibrate_monitor``'s choice again from the predictions it wrote (``predictions_path``,
    and ``held_out_predictions_path`` where held-out runs set the thresholds), without running
    the monitor: seconds instead of a pass over the splits, e.g. for another false-alarm budget.
    The CSV keeps 6 decimals, so thresholds may move by up to 5e-7. ``provenance.predictions``
    names the files."""
    held_out = report.read_predictions_csv(held_out_predictions_path) if held_out_predictions_path else None
    point = choose_operating_point(report.read_predictions_csv(predictions_path), held_out_episodes=held_out,
                                   threshold_on=threshold_on, **choice)
    point["provenance"] = {"predictions": os.fspath(predictions_path)}
    if held_out_predictions_path:
        point["provenance"]["held_out_predictions"] = os.fspath(held_out_predictions_path)
    return point


@dataclasses.dataclass
class EvaluationOutput:
    """What ``evaluate_split`` wrote: the report dict and the files' paths."""

    report: dict[str, Any]
    report_path: str
    predictions_path: str
    timeline_paths: list[str]
    curve_path: str | None = None
    confusion_path: str | None = None


def evaluate_split(
    predict_fn: runner.PredictFn,
    data_config: DataConfig,
    out_dir: str | os.PathLike,
    *,
    threshold: float = 0.5,
    operating_point: Mapping[str, Any] | None = None,
    provenance: Mapping[str, Any] | None = None,
    plot: bool = True,
    progress: bool = True,
) -> EvaluationOutput:
    """Runs the monitor causally over every window of ``data_config``'s split and writes the results.

    Args:
      predict_fn: eval batch -> ``phase_probs [B, H, K], p_fail [B, H], p_comp [B, H]``.
      data_config: the held-out split (see ``eval_data_config``).
      out_dir: created if missing; existing files of the same names are replaced.
      threshold: the plain alarm's p_fail threshold (k = n = 1) when there is no operating point.
      operating_point: the run's ``operating_point.json`` dict (``calibration.calibrate``): its
        k-of-n rule gives the alarms of the failure-detection metrics and the plots; its
        completion rule, where it has one, the ``calibration.COMPLETION_KEYS`` metrics.
      provenance: checkpoint, step, config, method, budget, seed (stored in report.json).
      plot: write the detection curve and one timeline PNG per episode.
    """
    if operating_point is None:
        operating_point = {"threshold": float(threshold), "k": 1, "n": 1, "chosen_on": "threshold argument"}
    results, num_skipped = collect_split(predict_fn, data_config, progress=progress)
    episodes = [result.predictions for result in results]
    full_provenance = {"data": data_config.data_name, "split": data_config.split, "window": data_config.window,
                       **(provenance or {})}
    built = score_episodes(episodes, operating_point, full_provenance,
                           counts={"num_windows": sum(result.num_steps for result in results),
                                   "num_skipped_episodes": num_skipped})
    out_dir = paths.as_path(out_dir, "out_dir")
    out_dir.mkdir(parents=True, exist_ok=True)
    report_path = report.write_report(str(out_dir / report.REPORT_FILE), built)
    predictions_path = report.write_predictions_csv(str(out_dir / report.PREDICTIONS_FILE), results)
    curve_path = confusion_path = None
    timeline_paths = []
    if plot:
        curve_path, confusion_path = write_report_plots(episodes, built, operating_point, out_dir)
        timeline_paths = plots.plot_timelines(results, out_dir / TIMELINES_DIR,
                                              threshold=calibration.as_rule(operating_point).threshold,
                                              cameras=data_config.camera_names)
    logging.info("wrote %s, %s and %d timelines", report_path, predictions_path, len(timeline_paths))
    return EvaluationOutput(built, report_path, predictions_path, timeline_paths, curve_path, confusion_path)


def score_episodes(episodes, operating_point: Mapping[str, Any], provenance: Mapping[str, Any], *,
                   counts: Mapping[str, int]) -> dict[str, Any]:
    """The report of an evaluated split's predictions ``episodes``: ``metrics.compute_report`` with
    the alarms of ``operating_point``'s rule (and its completion rule's metrics, where it has
    one), ``counts`` (num_windows, num_skipped_episodes), the phase confusion counts
    (``phases``, ``counts`` [true][predicted] over labelled steps), the phase accuracy by part
    and ``provenance``."""
    calibration.check_gate_inputs(episodes, operating_point, "score_episodes")
    values = metrics.compute_report(episodes, alarms=[calibration.episode_alarms(e, operating_point) for e in episodes])
    if operating_point.get("completion"):
        values.update(calibration.completion_metrics(episodes, operating_point["completion"]))
    values.update(counts)
    built = report.build_report(values, threshold=calibration.as_rule(operating_point).threshold,
                                provenance=provenance, operating_point=operating_point)
    built["phase_confusion"] = {"phases": list(PHASES), "counts": metrics.phase_confusion(episodes, len(PHASES)).tolist()}
    built["phase_accuracy_by_part"] = metrics.phase_accuracy_by_part(episodes)
    return built


def write_report_plots(episodes, built: Mapping[str, Any], point: Mapping[str, Any], out_dir) -> tuple[str, str]:
    """``(detection_curve.png, confusion_matrix.png)`` of a report ``built`` by ``score_episodes``
    from ``episodes`` at the operating point ``point``, in ``out_dir``: recall vs false alarms as
    the threshold of its k-of-n rule sweeps (its other alarm parts held), the point marked; the
    phase confusion."""
    rule = calibration.as_rule(point)
    curve = calibration.detection_curve(episodes, rule.k, rule.n, forced=calibration.forced_alarms(episodes, point))
    curve_path = plots.plot_detection_curve(curve, built, point, str(paths.as_path(out_dir) / CURVE_FILE))
    confusion_path = plots.plot_confusion(np.asarray(built["phase_confusion"]["counts"]), PHASES,
                                          str(paths.as_path(out_dir) / CONFUSION_FILE),
                                          title=str(built["provenance"].get("method", "")))
    return curve_path, confusion_path


def rescore_evaluation(eval_dir: str | os.PathLike, out_dir: str | os.PathLike, operating_point: Mapping[str, Any], *,
                       operating_point_source: str, plot: bool = True) -> EvaluationOutput:
    """An evaluated split (``eval_dir``: ``evaluate_split``'s report.json and predictions.csv) scored
    again at another ``operating_point`` (e.g. the run's, chosen again by ``launch.calibrate
    --from_predictions``) without running the monitor: ``out_dir`` gets report.json (the first
    report's counts and provenance, with ``rescored_from`` and ``operating_point_source``),
    predictions.csv and, with ``plot``, the detection curve and confusion matrix (no timelines:
    the CSV holds no frames). ``out_dir`` may be ``eval_dir``."""
    eval_dir, out_dir = paths.as_path(eval_dir, "eval_dir"), paths.as_path(out_dir, "out_dir")
    first = report.load_report(eval_dir)
    episodes = report.read_predictions_csv(eval_dir / report.PREDICTIONS_FILE)
    missing = [key for key in ("num_windows", "num_skipped_episodes") if key not in first]
    if missing:
        raise ValueError(f"{eval_dir / report.REPORT_FILE}: lacks {missing} (not written by launch.evaluate)")
    provenance = {**{key: value for key, value in first["provenance"].items() if key != "path"},  # load_report's
                  "rescored_from": os.fspath(eval_dir),
                  "operating_point_source": operating_point_source}
    built = score_episodes(episodes, operating_point, provenance,
                           counts={key: int(first[key]) for key in ("num_windows", "num_skipped_episodes")})
    out_dir.mkdir(parents=True, exist_ok=True)
    predictions_path = out_dir / report.PREDICTIONS_FILE
    if predictions_path != eval_dir / report.PREDICTIONS_FILE:
        predictions_path.write_bytes((eval_dir / report.PREDICTIONS_FILE).read_bytes())
    report_path = report.write_report(str(out_dir / report.REPORT_FILE), built)
    curve_path, confusion_path = write_report_plots(episodes, built, operating_point, out_dir) if plot else (None, None)
    return EvaluationOutput(built, report_path, os.fspath(predictions_path), [], curve_path, confusion_path)


def write_learning_curves(metrics_path: str | os.PathLike, out_path: str | os.PathLike, *, title: str = "") -> str:
    """``plots.plot_learning_curves`` of the ``metrics.jsonl`` at ``metrics_path``; returns the PNG's path."""
    return plots.plot_learning_curves(metrics_writer.read_metrics(metrics_path), str(out_path), title=title)


@dataclasses.dataclass
class Diagnosis:
    """What ``diagnose_run`` wrote (PNG paths) and found: the phase accuracy by part (None
    without ``predictions.csv``) and ``metrics.failure_onset_profile`` per split it has
    predictions of (``{"test": ..., "validation": ...}``, whichever exist)."""

    paths: list[str]
    accuracy_by_part: dict[str, dict[str, float]] | None
    onset_profiles: dict[str, dict[str, Any]]


def diagnose_run(run_dir: str | os.PathLike, out_dir: str | os.PathLike, *, plot: bool = True) -> Diagnosis:
    """The confusion matrix and phase accuracy by part (from ``run_dir/predictions.csv``), p_fail
    around the failures' onsets (``failure_onset.png``: the test predictions and, where the run
    holds them, the validation ones of ``calibration_predictions.csv``) and the learning curves
    (from ``run_dir/metrics.jsonl``), whichever ``run_dir`` holds, the figures written into
    ``out_dir`` unless not ``plot`` (a stage-1 run has learning curves only)."""
    run_dir, out_dir = paths.as_path(run_dir, "run_dir"), paths.as_path(out_dir, "out_dir")
    predictions, metrics_path = run_dir / report.PREDICTIONS_FILE, run_dir / metrics_writer.METRICS_FILE
    if not predictions.exists() and not metrics_path.exists():
        raise FileNotFoundError(f"{run_dir} holds neither {report.PREDICTIONS_FILE} nor {metrics_writer.METRICS_FILE}")
    written, by_part, profiles = [], None, {}
    if predictions.exists():
        episodes = report.read_predictions_csv(predictions)
        by_part = metrics.phase_accuracy_by_part(episodes)
        profiles["test"] = metrics.failure_onset_profile(episodes)
        if plot:
            written.append(plots.plot_confusion(metrics.phase_confusion(episodes, len(PHASES)), PHASES,
                                                str(out_dir / CONFUSION_FILE), title=run_dir.name))
    if (run_dir / CALIBRATION_PREDICTIONS_FILE).exists():
        profiles["validation"] = metrics.failure_onset_profile(
            report.read_predictions_csv(run_dir / CALIBRATION_PREDICTIONS_FILE))
    if plot and profiles:
        written.append(plots.plot_onset_profile(profiles, str(out_dir / ONSET_PROFILE_FILE),
                                                title=f"{run_dir.name}: p_fail around the failure onset"))
    if plot and metrics_path.exists():
        written.append(write_learning_curves(metrics_path, out_dir / LEARNING_CURVES_FILE, title=run_dir.name))
    return Diagnosis(written, by_part, profiles)
