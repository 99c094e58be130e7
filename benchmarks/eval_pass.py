"""An ordered evaluation pass with each distinct frame encoded once vs every frame of every window.

The batches of ``make_eval_iterator`` (consecutive windows: B windows of H + delta frames hold
~B + H + delta distinct ones) go through ``monitor.predict`` jitted once, called two ways on the
same batches, alternating which goes first batch by batch after a warm-up (compilation
excluded): with the batch's distinct frames (``rmjax.data.distinct``: what ``make_predict_fn``,
validation, calibration and evaluation run; the VLM tower's over the window, the frozen
tower's over all H + delta frames) and with every frame. Prints the windows/s of each and
their ratio, the distinct frames per batch and tower, the host time of finding them, the
batches that fell back to every frame (must be 0 on an ordered pass) and the max abs
difference of the outputs.

  OMP_NUM_THREADS=1 python benchmarks/eval_pass.py [--checkpoint RUN [--data DIR]] [--batches 40]

Without ``--checkpoint``: the ``configs/monitor.py:small`` monitor (Qwen3-VL baseline, 128 px,
H = 8, delta = 4, 2 cameras) with random params (``rmjax.serve.untrained``) on a synthetic split
of 12 episodes written to a temporary directory (~30 s on 2 cores). With it: that stage-2
run's best-by-validation monitor on its validation split (or the ``test`` split of ``--data``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from configs import monitor as monitor_configs  # noqa: E402
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset  # noqa: E402
from rmjax import runs  # noqa: E402
from rmjax.data.config import DataConfig  # noqa: E402
from rmjax.data.distinct import BRANCH_FRAME_KEYS, WINDOW_FRAME_KEYS, distinct_inputs  # noqa: E402
from rmjax.data.pipeline import make_eval_iterator  # noqa: E402
from rmjax.evaluation import offline  # noqa: E402
from rmjax.models import monitor  # noqa: E402
from rmjax.serve.untrained import random_monitor  # noqa: E402


def from_run(checkpoint: str, data: str | None):
    """``(model, encoder, params, DataConfig)`` of a trained run: its validation split, or ``data``'s test split."""
    loaded = runs.load_monitor(checkpoint)
    data_config = offline.run_validation_data_config(loaded.config)
    if data:
        data_config = dataclasses.replace(data_config, dataset_dir=data, split="test")
    return loaded.model, loaded.encoder, loaded.params, data_config


def untrained_small(directory: str):
    """``(model, encoder, params, DataConfig)``: the random ``small`` monitor and a synthetic split."""
    config = monitor_configs.get_config("small")
    untrained = random_monitor(config)
    cameras, size = tuple(config.data.cameras), int(config.data.image_size)
    episodes = make_synthetic_episodes(12, T=(20, 40), cameras=cameras, image_size=size, seed=0)
    path = write_synthetic_dataset(directory, splits={"validation": episodes}, cameras=cameras, image_size=size)
    data_config = DataConfig(dataset_dir=path, split="validation", cameras=cameras, image_size=size,
                             window=config.data.window, context_delta=config.data.context_delta,
                             batch_size=config.batch_size, shuffle=False, pairs=False)
    return untrained.model, untrained.encoder, untrained.params, data_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="a stage-2 run (default: the random small monitor)")
    parser.add_argument("--data", help="with --checkpoint: a labelled test split's dataset dir (default: the "
                                       "run's validation split)")
    parser.add_argument("--batches", type=int, default=40, help="timed batches (after one warm-up batch)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as directory:
        model, encoder, params, data_config = (from_run(args.checkpoint, args.data) if args.checkpoint
                                               else untrained_small(directory))
        iterator = make_eval_iterator(data_config)
        batches = [encoder.device_batch(batch) for _, batch in zip(range(args.batches + 1), iterator)]
    inputs = [{key: batch[key] for key in monitor.MODEL_INPUT_KEYS} for batch in batches]
    start = time.perf_counter()
    distinct = [distinct_inputs(batch["frames"], model.config.context_delta, model.config.use_branch, ordered=True)
                for batch in inputs]
    host_ms = 1e3 * (time.perf_counter() - start) / len(inputs)
    forward = jax.jit(lambda params, batch: monitor.predict(params, batch, model))
    calls = {"every frame": lambda i: forward(params, inputs[i]),
             "distinct frames": lambda i: forward(params, {**inputs[i], **distinct[i]})}
    for call in calls.values():
        jax.block_until_ready(call(0))                                    # compiles both
    seconds = {name: 0.0 for name in calls}
    difference = 0.0
    for i in range(1, len(inputs)):
        outputs = {}
        for name in (list(calls) if i % 2 else list(calls)[::-1]):
            start = time.perf_counter()
            outputs[name] = jax.block_until_ready(calls[name](i))
            seconds[name] += time.perf_counter() - start
        difference = max(difference, *(float(np.max(np.abs(outputs["every frame"][key] -
                                                            outputs["distinct frames"][key])))
                                       for key in outputs["every frame"]))
    rows, frames_per_row = inputs[0]["frames"].shape[:2]
    windows = rows * (len(inputs) - 1)
    print(f"{len(inputs) - 1} batches of {rows} windows x {frames_per_row} frames ({data_config.split} split of "
          f"{data_config.dataset_dir}); {jax.devices()[0].platform}")
    towers = {"VLM tower (window)": (WINDOW_FRAME_KEYS, rows * model.config.window)}
    if model.config.use_branch:
        towers["frozen tower (all frames)"] = (BRANCH_FRAME_KEYS, rows * frames_per_row)
    for tower, ((source, index), every) in towers.items():
        used = [len(set(d[index].ravel().tolist())) for d in distinct if source in d]
        print(f"{tower}: distinct frames per batch mean {np.mean(used):.1f} of {every} (capacity "
              f"{len(distinct[0][source]) if source in distinct[0] else '-'}); fell back to every frame: "
              f"{sum(source not in d for d in distinct)} batches")
    print(f"host time to find them {host_ms:.1f} ms per batch")
    for name, total in seconds.items():
        print(f"{name:>16}: {windows / total:8.1f} windows/s ({1e3 * total / (len(inputs) - 1):.1f} ms per batch)")
    print(f"ratio distinct / every: {seconds['every frame'] / seconds['distinct frames']:.2f}x the windows/s; "
          f"max abs difference of the outputs {difference:.2e}")


if __name__ == "__main__":
    main()
