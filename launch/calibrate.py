r"""Chooses a stage-2 run's operating point (alarm and completion rules) on the validation split, stores it.

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.calibrate --checkpoint=RUN \
        [--target_false_alarms=0.1] [--target_premature=0.05] [--max_n=4] [--batch_size=N] \
        [--nophase_progress] [--nostillness] [--conformal_data=DATA/calibration/1.0.0]

Runs RUN's best-by-validation monitor over every step of the validation split its
``config.json`` names (``config.data.dataset_dir`` + ``config.eval_split``; never the test
split), chooses the alarm "at least k of the last n steps have p_fail >= threshold" for the
false-alarm budget (``rmjax.evaluation.calibration``: a split-conformal threshold on the
nominal validation episodes per (k, n), then the (k, n) with the best validation
failure-detection recall), optionally OR'ed with the phase-progress alarm "the predicted phase
has been back below the task's phase reached for m steps" (``rmjax.evaluation.progress``; the
phase order of each instruction from the validation split's nominal labels; chosen only where it
raises the validation recall within the budget; ``--nophase_progress``: without it), and the
stillness alarm "the input frames have not changed for m steps" (``rmjax.evaluation.motion``:
a jammed arm; ``--nostillness``: without it), and the completion rule "done once p_comp >= threshold for `steps`
steps in a row" for the budget of premature completions (``calibrate_completion``: what the
closed-loop orchestrator ends a task on), and writes ``RUN/operating_point.json``, which
``launch.evaluate``, ``launch.export`` (the serving bundle) and the streaming monitor use.
Prints the point.

With ``--conformal_data`` (the benchmark's ``calibration`` corpus: nominal runs no choice has
seen, ``data_pipelines.metaworld.generate``) those held-out runs set every candidate alarm's
threshold, on four times the nominal runs of the validation split, which then chooses among the
candidates by recall (``rmjax.evaluation.calibration``); the completion rule stays the
validation split's.

With ``--from_predictions`` the monitor does not run: the point is chosen again from the
predictions RUN's last calibration wrote (``calibration_predictions.csv``, and
``held_out_predictions.csv`` where that point's thresholds were set on held-out runs;
``rmjax.runs.recalibrate_run``), in seconds, e.g. for another ``--target_false_alarms``; then
``python -m launch.evaluate --rescore`` gives the test metrics at it from an evaluation's
predictions.
"""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

from rmjax import logs, paths, runs  # noqa: E402
from rmjax.evaluation import calibration  # noqa: E402

FLAGS = flags.FLAGS


def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("checkpoint", None, "Stage-2 run directory (launch.monitor workdir).")
    flags.DEFINE_float("target_false_alarms", calibration.DEFAULT_TARGET_FALSE_ALARMS,
                       "False-alarm budget per nominal episode (alpha of the conformal bound).")
    flags.DEFINE_float("target_premature", calibration.DEFAULT_TARGET_PREMATURE,
                       "Completion rule: budget of 'done' declared before the task is complete, per episode.")
    flags.DEFINE_integer("max_n", 4, "Debounce windows tried: every (k, n) with 1 <= k <= n <= max_n.")
    flags.DEFINE_integer("batch_size", 0, "Evaluation batch size (0: the run's).")
    flags.DEFINE_bool("phase_progress", True, "Try the phase-progress alarm (OR'ed with the p_fail rule) too.")
    flags.DEFINE_bool("stillness", True, "Try the stillness alarm (frames unchanged for m steps, OR'ed) too.")
    flags.DEFINE_string("conformal_data", None, "Dataset directory of held-out nominal runs whose split "
                        "--conformal_split sets the candidate alarms' thresholds, the validation split "
                        "choosing among them (e.g. <generate --out>/calibration/1.0.0); default: the "
                        "validation split sets them.")
    flags.DEFINE_string("conformal_split", "calibration", "Split of --conformal_data.")
    flags.DEFINE_bool("from_predictions", False, "Choose again from the predictions RUN's last calibration wrote, "
                      "without running the monitor (the held-out runs too, where they set its thresholds).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.checkpoint:
        raise app.UsageError("--checkpoint is required (a stage-2 run directory)")
    if FLAGS.max_n < 1:
        raise app.UsageError(f"--max_n must be >= 1, got {FLAGS.max_n}")
    paths.exit_unless_writable(FLAGS.checkpoint, "--checkpoint")
    logs.setup(FLAGS.checkpoint)
    choice = {"grid": tuple((k, n) for n in range(1, FLAGS.max_n + 1) for k in range(1, n + 1)),
              "target_false_alarms_per_episode": FLAGS.target_false_alarms,
              "target_premature_per_episode": FLAGS.target_premature,
              "phase_progress": FLAGS.phase_progress, "stillness": FLAGS.stillness}
    if FLAGS.from_predictions:
        if FLAGS.conformal_data or FLAGS.batch_size:
            raise app.UsageError("--from_predictions reads the predictions the last calibration wrote (its held-out "
                                 "runs' too): it takes neither --conformal_data nor --batch_size")
        try:
            point = runs.recalibrate_run(FLAGS.checkpoint, **choice)
        except (FileNotFoundError, ValueError) as error:   # no files of a calibration, or stale ones
            sys.exit(f"FATAL: --checkpoint={FLAGS.checkpoint} --from_predictions: {error}")
    else:
        point = runs.calibrate_run(FLAGS.checkpoint, batch_size=FLAGS.batch_size or None, progress=True,
                                   conformal_data=FLAGS.conformal_data, conformal_split=FLAGS.conformal_split,
                                   **choice)
    print(calibration.summary(point))
    print(json.dumps({key: point[key] for key in ("threshold", "k", "n", "conformal_bound")}))
    print(f"operating point: {paths.as_path(runs.resolve(FLAGS.checkpoint).workdir) / runs.OPERATING_POINT_FILE}")


if __name__ == "__main__":
    define_flags()
    app.run(main)
