r"""Replays a recorded episode through a bundle's streaming monitor: timeline plot + CSV.

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m launch.replay --bundle=BUNDLE \
        --episode=RLDS_DIR[:split[index]] --out=DIR
    python -m launch.replay --bundle=BUNDLE --videos=front=a.mp4,wrist=b.mp4 \
        --instruction="pick up the block" --out=DIR

``--episode`` reads one episode of an rmjax RLDS dataset (default split ``test``, index 0),
with its labels (another RLDS layout with ``--spec=SPEC.json``); ``--videos`` one video file
per bundle camera (no labels). Writes
``DIR/predictions.csv`` (the evaluator's columns, one row per timestep),
``DIR/latency.csv`` (per-step latency), ``DIR/timelines/<episode>.png`` (the evaluator's
timeline plot) and prints the p50 / p95 step latency.
"""

from __future__ import annotations

import csv
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from rmjax import logs, paths  # noqa: E402
from rmjax.evaluation import plots, report  # noqa: E402
from rmjax.serve import StreamingMonitor, load_bundle  # noqa: E402
from rmjax.serve.replay import parse_episode_arg, read_rlds_episode, read_videos, replay_episode  # noqa: E402

FLAGS = flags.FLAGS

def define_flags():
    """The command-line flags (defined only when run as a script, so modules import side by side)."""
    flags.DEFINE_string("bundle", None, "Bundle directory (python -m launch.export).")
    flags.DEFINE_string("episode", None, "RLDS_DIR[:split[index]], e.g. DATA/monitor/1.0.0:test[3].")
    flags.DEFINE_string("spec", None, "DatasetSpec JSON of --episode's dataset when it is not in the rmjax layout "
                        "(python -m data_pipelines.ingest.dataset_specs; its cameras named as the bundle's).")
    flags.DEFINE_list("videos", [], "camera=path.mp4,... one video per bundle camera.")
    flags.DEFINE_string("instruction", None, "Task instruction (with --videos).")
    flags.DEFINE_string("out", None, "Output directory.")
    flags.DEFINE_float("threshold", 0.5, "p_fail alarm threshold drawn in the plot.")


def replay(bundle, out_dir: str, *, episode: str | None = None, videos=(), instruction: str | None = None,
           threshold: float = 0.5, spec: str | None = None) -> dict:
    """Runs the replay (module docstring) with ``bundle`` (a path or a loaded ``Bundle``); returns
    ``{"predictions", "latency", "timeline", "p50_ms", "p95_ms"}``."""
    if bool(episode) == bool(videos):
        raise app.UsageError("pass exactly one of --episode and --videos")
    pairs = [item.split("=", 1) for item in videos]
    if any(len(pair) != 2 for pair in pairs):
        raise app.UsageError(f"--videos must be camera=path,...; got {list(videos)}")
    if videos and not instruction:
        raise app.UsageError("--videos needs --instruction")
    monitor = StreamingMonitor(load_bundle(bundle) if isinstance(bundle, str) else bundle)
    if episode:
        dataset_dir, split, index = parse_episode_arg(episode)
        recorded = read_rlds_episode(dataset_dir, split, index, monitor.bundle.cameras, spec)
    else:
        recorded = read_videos(dict(pairs), instruction)
    result, latencies = replay_episode(monitor, recorded)
    directory = paths.as_path(out_dir, "--out")
    directory.mkdir(parents=True, exist_ok=True)
    outputs = {
        "predictions": report.write_predictions_csv(str(directory / report.PREDICTIONS_FILE), [result]),
        "timeline": plots.plot_timeline(result, str(directory / "timelines" /
                                                    (plots.safe_filename(result.episode_id) + ".png")),
                                        threshold=threshold),
        "latency": str(directory / "latency.csv"),
    }
    with paths.as_path(outputs["latency"]).open("w") as f:  # csv's "\r\n" rows pass through on POSIX
        writer = csv.writer(f)
        writer.writerow(["t", "latency_ms"])
        writer.writerows([t, f"{value:.3f}"] for t, value in enumerate(latencies))
    outputs["p50_ms"], outputs["p95_ms"] = (float(np.percentile(latencies, q)) for q in (50, 95))
    return outputs


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if not FLAGS.bundle or not FLAGS.out:
        raise app.UsageError("--bundle and --out are required")
    paths.exit_unless_writable(FLAGS.out, "--out")
    logs.setup(FLAGS.out)
    outputs = replay(FLAGS.bundle, FLAGS.out, episode=FLAGS.episode, videos=FLAGS.videos,
                     instruction=FLAGS.instruction, threshold=FLAGS.threshold, spec=FLAGS.spec)
    for key in ("predictions", "latency", "timeline"):
        print(f"{key}: {outputs[key]}")
    print(f"step latency p50 {outputs['p50_ms']:.2f} ms, p95 {outputs['p95_ms']:.2f} ms")


if __name__ == "__main__":
    define_flags()
    app.run(main)
