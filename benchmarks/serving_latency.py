"""Per-step latency of the streaming monitor vs recomputing the whole window, same bundle and frames.

``StreamingMonitor`` encodes each new frame once (both towers) and C_phi once per timestep,
then runs the LLM pass over cached tokens; ``WindowMonitor`` runs the monitor's one-shot
forward over all H + delta frames every step (``window_step``). Both are fed the same random
episode, interleaved step by step after a warm-up (compilation excluded), and every step's
outputs are compared (max abs difference printed). Prints p50 / p95 per step and the ratio.

  OMP_NUM_THREADS=1 python benchmarks/serving_latency.py [--bundle BUNDLE] [--steps 60]
      [--image_size 64] [--window 4] [--delta 2]

Without ``--bundle`` it exports the ``configs/monitor.py:tiny`` monitor with random params and a random
stage-1 branch (``rmjax.serve.untrained``; 64 px, H = 4, delta = 2, 2 cameras) into a temporary
directory. ~1-2 minutes on this
2-core CPU, most of it compiling.
"""

from __future__ import annotations

import argparse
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

from configs import pretrain as pretrain_configs  # noqa: E402
from configs import monitor as monitor_configs  # noqa: E402
from rmjax.serve import StreamingMonitor, WindowMonitor, load_bundle  # noqa: E402
from rmjax.serve.untrained import export_random_bundle, random_monitor  # noqa: E402


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", default="", help="bundle to time (default: export the tiny random monitor)")
    parser.add_argument("--steps", type=int, default=60, help="timed steps per monitor (>= 20)")
    parser.add_argument("--warmup_steps", type=int, default=5, help="untimed steps first (both monitors)")
    parser.add_argument("--image_size", type=int, default=64, help="tiny bundle: frame side (multiple of 16)")
    parser.add_argument("--window", type=int, default=4, help="tiny bundle: H")
    parser.add_argument("--delta", type=int, default=2, help="tiny bundle: context delta")
    args = parser.parse_args()
    if args.steps < 20:
        parser.error("--steps must be >= 20 (for a p95)")
    return args


def random_tiny_bundle(out_dir: str, image_size: int, window: int, delta: int) -> str:
    """``configs/monitor.py:tiny`` at ``image_size``/``window``/``delta`` with random params and the
    heads of ``configs/pretrain.py:tiny`` as its stage-1 branch, exported to ``out_dir``."""
    config = monitor_configs.get_config("tiny")
    config.data.image_size, config.data.window, config.data.context_delta = image_size, window, delta
    config.prompt.max_instruction_tokens = 64
    config.init.pretrained_branch = "random stage-1 branch (benchmarks/serving_latency.py)"
    untrained = random_monitor(config, pretrain_configs.get_config("tiny").model.to_dict())
    return export_random_bundle(out_dir, untrained)


def main():
    args = parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        path = args.bundle
        if not path:
            path = random_tiny_bundle(os.path.join(scratch, "bundle"), args.image_size, args.window, args.delta)
        bundle = load_bundle(path)
        start = time.perf_counter()
        monitors = {"streaming": StreamingMonitor(bundle), "window": WindowMonitor(bundle)}
        compile_s = time.perf_counter() - start
        rng = np.random.default_rng(0)
        total = args.warmup_steps + args.steps
        frames = [{camera: rng.integers(0, 256, (*bundle.image_hw, 3), dtype=np.uint8) for camera in bundle.cameras}
                  for _ in range(total)]
        for monitor in monitors.values():
            monitor.reset("pick up the block and place it on the goal")
        latencies = {name: [] for name in monitors}
        max_diff = 0.0
        for t, frame in enumerate(frames):
            outputs = {name: monitor.step(frame) for name, monitor in monitors.items()}
            if t >= args.warmup_steps:
                for name, output in outputs.items():
                    latencies[name].append(output["latency_ms"])
            stream, window = outputs["streaming"], outputs["window"]
            max_diff = max(max_diff, float(np.max(np.abs(np.subtract(stream["phase_probs"], window["phase_probs"])))),
                           abs(stream["p_fail"] - window["p_fail"]), abs(stream["p_comp"] - window["p_comp"]))

    print(f"bundle: {args.bundle or 'tiny random (configs/monitor.py:tiny)'}  cameras {list(bundle.cameras)}  "
          f"frames {bundle.image_hw}  H={bundle.window}  delta={bundle.context_delta}  device {jax.devices()[0]}")
    print(f"compile (warm-up of both monitors): {compile_s:.1f} s; {args.steps} timed steps after "
          f"{args.warmup_steps} untimed")
    stats = {name: (float(np.percentile(values, 50)), float(np.percentile(values, 95)))
             for name, values in latencies.items()}
    for name, (p50, p95) in stats.items():
        print(f"  {name:<10} p50 {p50:8.2f} ms   p95 {p95:8.2f} ms")
    print(f"ratio window / streaming: p50 {stats['window'][0] / stats['streaming'][0]:.2f}x   "
          f"p95 {stats['window'][1] / stats['streaming'][1]:.2f}x")
    print(f"max |streaming - window| over all outputs and steps: {max_diff:.2e}")


if __name__ == "__main__":
    main()
