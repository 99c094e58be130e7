r"""Offline evaluation of a fine-tuned monitor on the held-out benchmark, and Table I over runs.

One run (paper "Offline Evaluation": the monitor runs causally over every window; the final
readout of the window ending at t is the prediction at t)::

  python -m launch.evaluate --checkpoint=SFT_WORKDIR --data=TEST_RLDS_DIR --out=DIR \
      [--split=test] [--spec=SPEC.json] [--threshold=0.5] [--batch_size=N] \
      [--method=robomonitor --budget=13 --seed=0]

``--checkpoint`` is a ``launch.monitor`` workdir (its best-by-validation params are used), its
``best/``, or one of its step directories (``best/<step>``, ``checkpoints/<step>``; ``rmjax.runs.resolve``). Writes ``DIR/report.json`` (metrics in percent, counts,
the phase confusion counts, provenance), ``DIR/predictions.csv``, ``DIR/detection_curve.png``,
``DIR/confusion_matrix.png``, ``DIR/learning_curves.png`` (the run's ``metrics.jsonl``) and
``DIR/timelines/<episode>.png``, and prints the metrics. The failure-detection metrics use the
run's ``operating_point.json`` (``python -m launch.calibrate``); ``--threshold`` only without one. ``--method/--budget/--seed`` label the run for Table I (default: read from the
training config).

Table I over runs (rows: budget x method, mean +- std over seeds, best mean in bold)::

  python -m launch.evaluate --table --out=DIR RUN_EVAL_DIR [RUN_EVAL_DIR ...]

reads each ``RUN_EVAL_DIR/report.json`` and writes ``DIR/table1.md`` (also printed).

An evaluated run scored again at its run's operating point as it is now (after ``launch.calibrate
--from_predictions``, e.g. for another false-alarm budget), from its files alone, in seconds::

  python -m launch.evaluate --rescore --out=DIR RUN_EVAL_DIR [--checkpoint=RUN]

reads ``RUN_EVAL_DIR/report.json`` and ``predictions.csv`` and the ``operating_point.json`` of
``--checkpoint`` (default: the run the report names) and writes ``DIR/report.json``,
``predictions.csv``, ``detection_curve.png`` and ``confusion_matrix.png`` (``DIR`` may be
``RUN_EVAL_DIR``; ``offline.rescore_evaluation``).

Where the errors are, from evaluated runs' files alone (``predictions.csv``, ``metrics.jsonl``;
e.g. the runs collected under ``docs/results/study``)::

  python -m launch.evaluate --diagnose --out=DIR RUN_DIR [RUN_DIR ...]

writes ``DIR/<RUN_DIR name>/confusion_matrix.png``, ``failure_onset.png`` and
``learning_curves.png`` (whichever the run's files allow; none with ``--noplots``),
``DIR/phase_accuracy_by_part.md``: per run, the phase accuracy on nominal episodes, on failure
episodes before and from the onset, and near / away from a true phase change
(``rmjax.metrics.phase_accuracy_by_part``), and ``DIR/failure_onset.md``: per run and split
(test; validation where the run holds ``calibration_predictions.csv``) how p_fail moves at the
failures' onsets against the nominal episodes' largest p_fail
(``rmjax.metrics.failure_onset_profile``), both also printed.
"""

from __future__ import annotations

import os
import sys

from absl import app, flags, logging

from rmjax import logs, paths, runs
from rmjax.data.config import DataConfig
from rmjax.evaluation import offline, report
from rmjax.train import metrics_writer

FLAGS = flags.FLAGS
ACCURACY_BY_PART_FILE = "phase_accuracy_by_part.md"
ONSET_PROFILE_TABLE_FILE = "failure_onset.md"


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("checkpoint", None, "launch.monitor workdir, or one step directory inside it.")
    flags.DEFINE_string("data", None, "Held-out RLDS dataset directory (e.g. <generate --out>/test/1.0.0).")
    flags.DEFINE_string("split", "test", "Split of --data to evaluate.")
    flags.DEFINE_string("spec", None, "DatasetSpec JSON of --data when it is not in the rmjax layout "
                        "(python -m data_pipelines.ingest.dataset_specs; default: the training data's spec).")
    flags.DEFINE_string("out", None, "Output directory.")
    flags.DEFINE_float("threshold", 0.5, "p_fail alarm threshold when the run has no operating_point.json.")
    flags.DEFINE_integer("batch_size", 0, "Evaluation batch size (0: the training config's).")
    flags.DEFINE_string("method", None, "Table I method label (default: from the training config).")
    flags.DEFINE_string("budget", None, "Table I label budget (default: the training config's data.label_budget).")
    flags.DEFINE_string("seed", None, "Table I seed label (default: the training config's seed).")
    flags.DEFINE_bool("plots", True, "Write one timeline PNG per episode (with --diagnose: the figures).")
    flags.DEFINE_bool("table", False, "Build Table I from the report.json of the run directories given as arguments.")
    flags.DEFINE_bool("rescore", False, "Score the evaluated run directory given as argument again at the operating "
                      "point of --checkpoint (default: its own run), into --out, without running the monitor.")
    flags.DEFINE_bool("diagnose", False, "Confusion matrix, learning curves and phase accuracy by part of the run "
                      "directories given as arguments (predictions.csv, metrics.jsonl), into --out.")


def write_table(run_dirs, out_dir: str) -> str:
    """Table I over ``run_dirs`` (each holding a report.json) -> ``out_dir/table1.md``; returns the path."""
    if not run_dirs:
        raise app.UsageError("--table needs at least one run directory (holding report.json)")
    table = report.table_markdown([report.load_report(path) for path in run_dirs])
    path = paths.as_path(out_dir, "--out") / report.TABLE_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(table)
    print(table)
    print(f"Table I: {path}")
    return str(path)


def diagnose(run_dirs, out_dir: str) -> str:
    """``offline.diagnose_run`` of every run directory into ``out_dir/<its name>``, the phase
    accuracy by part of those with predictions in ``out_dir/ACCURACY_BY_PART_FILE`` and their
    onset profiles in ``out_dir/ONSET_PROFILE_TABLE_FILE``; returns the first table's path."""
    if not run_dirs:
        raise app.UsageError("--diagnose needs at least one run directory (holding predictions.csv or metrics.jsonl)")
    by_part, profiles = {}, {}
    for run_dir in run_dirs:
        name = paths.as_path(run_dir).name
        found = offline.diagnose_run(run_dir, paths.as_path(out_dir, "--out") / name, plot=FLAGS.plots)
        print("\n".join(found.paths))
        if found.accuracy_by_part is not None:
            by_part[name] = found.accuracy_by_part
        profiles.update({f"{name}, {split}": profile for split, profile in found.onset_profiles.items()})
    tables = ((ACCURACY_BY_PART_FILE, report.accuracy_by_part_markdown(by_part), "phase accuracy by part"),
              (ONSET_PROFILE_TABLE_FILE, report.onset_profile_markdown(profiles), "p_fail at the failure onset"))
    for file_name, table, what in tables:
        path = paths.as_path(out_dir) / file_name
        path.write_text(table)
        print(table)
        print(f"{what}: {path}")
    return str(paths.as_path(out_dir) / ACCURACY_BY_PART_FILE)


def rescore(eval_dirs, out_dir: str, checkpoint: str | None):
    """``offline.rescore_evaluation`` of the one evaluated run directory in ``eval_dirs`` at the
    operating point of ``checkpoint`` (default: the run its report names), into ``out_dir``."""
    if len(eval_dirs) != 1:
        raise app.UsageError(f"--rescore takes one evaluated run directory (holding report.json and "
                             f"predictions.csv), got {len(eval_dirs)}")
    eval_dir = eval_dirs[0]
    try:
        run_dir = checkpoint or report.load_report(eval_dir)["provenance"].get("checkpoint")
        if not run_dir:
            raise app.UsageError(f"{eval_dir}/report.json names no checkpoint: give --checkpoint=RUN")
        workdir = runs.resolve(run_dir).workdir
        point = runs.read_operating_point(workdir)
        if point is None:
            raise FileNotFoundError(f"{workdir} has no {runs.OPERATING_POINT_FILE} "
                                    f"(python -m launch.calibrate --checkpoint={workdir})")
        output = offline.rescore_evaluation(eval_dir, out_dir, point, plot=FLAGS.plots,
                                            operating_point_source=str(paths.as_path(workdir) / runs.OPERATING_POINT_FILE))
    except (FileNotFoundError, ValueError) as error:   # missing or mismatched files: no traceback
        sys.exit(f"FATAL: --rescore {eval_dir}: {error}")
    print(report.summary_markdown(output.report))
    print(f"report: {output.report_path}")
    return output


def evaluate_checkpoint(checkpoint: str, data: str, out_dir: str):
    """Loads the monitor of ``checkpoint`` (``runs.load_monitor``: a workdir, its best/ or a step
    directory), evaluates it on ``data`` and prints the results."""
    loaded = runs.load_monitor(checkpoint)
    config, workdir = loaded.config, loaded.workdir
    provenance = {"checkpoint": workdir, "step": loaded.step, "config": f"configs/monitor.py:{config.variant}",
                  "method": loaded.method, "budget": config.data.label_budget or "all", "seed": int(config.seed),
                  "best_metric": config.best_metric}
    for key in ("method", "budget", "seed"):
        given = getattr(FLAGS, key)
        if given is not None:
            provenance[key] = int(given) if key == "seed" and given.lstrip("-").isdigit() else given
    if provenance["method"] != loaded.method:
        logging.warning("--method=%s labels a run whose config is %s", provenance["method"], loaded.method)
    logging.info("evaluating %s (step %d, %s) on %s[%s]", workdir, loaded.step, loaded.method, data, FLAGS.split)
    data_config = offline.eval_data_config(DataConfig.from_dict(config.data), dataset_dir=data,
                                           split=FLAGS.split, batch_size=FLAGS.batch_size or None, spec=FLAGS.spec)
    output = offline.evaluate_split(loaded.predict_fn, data_config, out_dir, threshold=FLAGS.threshold,
                                    operating_point=runs.read_operating_point(workdir), provenance=provenance,
                                    plot=FLAGS.plots)
    metrics_path = paths.as_path(workdir) / metrics_writer.METRICS_FILE
    if FLAGS.plots and metrics_path.exists():
        curves = offline.write_learning_curves(metrics_path, paths.as_path(out_dir) / offline.LEARNING_CURVES_FILE,
                                               title=f"{loaded.method} ({workdir})")
        print(f"learning curves: {curves}")
    print(report.summary_markdown(output.report))
    print(f"report: {output.report_path}\npredictions: {output.predictions_path}")
    if output.curve_path:
        print(f"detection curve: {output.curve_path}")
    if output.confusion_path:
        print(f"confusion matrix: {output.confusion_path}")
    if output.timeline_paths:
        print(f"timelines ({len(output.timeline_paths)}): {paths.as_path(output.timeline_paths[0]).parent}/")
        for path in output.timeline_paths:
            print(f"  {path}")
    return output


def main(argv):
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    if not FLAGS.out:
        raise app.UsageError("--out is required")
    paths.exit_unless_writable(FLAGS.out, "--out")
    if FLAGS.table + FLAGS.diagnose + FLAGS.rescore > 1:
        raise app.UsageError("--table, --diagnose and --rescore are three modes: give one")
    # A summary over runs writes no log.txt into --out (often a results folder under docs/).
    logs.setup(None if FLAGS.table or FLAGS.diagnose else FLAGS.out)
    paths.as_path(FLAGS.out).mkdir(parents=True, exist_ok=True)
    if FLAGS.table:
        write_table(argv[1:], FLAGS.out)
        return
    if FLAGS.diagnose:
        diagnose(argv[1:], FLAGS.out)
        return
    if FLAGS.rescore:
        rescore(argv[1:], FLAGS.out, FLAGS.checkpoint)
        return
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]} (run directories go with --table, --diagnose "
                             "or --rescore)")
    if not FLAGS.checkpoint or not FLAGS.data:
        raise app.UsageError("--checkpoint and --data are required (or --table RUN_DIRS...)")
    if not paths.as_path(paths.exit_unless_supported(FLAGS.checkpoint, "--checkpoint")).exists():
        sys.exit(f"--checkpoint {FLAGS.checkpoint} does not exist")
    paths.exit_unless_supported(FLAGS.data, "--data")
    evaluate_checkpoint(FLAGS.checkpoint, FLAGS.data, FLAGS.out)


if __name__ == "__main__":
    define_flags()
    app.run(main)
