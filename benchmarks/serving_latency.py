"""Per-step latency of the streaming monitor vs recomputing the whole window, same bundle and frames.

``StreamingMonitor`` runs one ``stream_step`` per step: both towers on the new frame, C_phi on
its pair (j - delta, j), the cached window shifted on the device and the decoder over the
cached tokens for the final readout (its last layer computes that one row; the instruction
block's keys and values are cached per session, so it runs over the positions after it);
``WindowMonitor`` runs the monitor's one-shot forward over all H + delta frames every step
(``window_step``). Both are fed the same random episode, interleaved step by step after a
warm-up (compilation excluded), and every step's outputs are compared (max abs difference
printed). Prints p50 / p95 per step, the ratio, the same for the process CPU time per step
(all threads: the cost, which other processes' load does not lengthen as it does the latency),
and a per-step cost breakdown: the ``stream_step`` device call timed inside the very steps
timed (the bundle's jitted call, blocked until ready), the host overhead of each of those steps
(its latency minus its device call: frame checks, prompt lookup, dispatch, outputs to the host,
the answer dict), ``stream_step``'s floating-point operations (XLA's cost analysis) and the rate
the device call reaches (what bounds the latency on a given machine: the step at its peak
rate), and the pieces of ``stream_step`` jitted alone (new-frame encoding, C_phi,
decoder pass for the final readout with the instruction block cached, as ``stream_step`` runs
it, and recomputed, with their ratio, and for all H readouts), timed round-robin with the whole
``stream_step`` and ``window_step`` so that one load hits them all (jitted alone they cost more
than fused in the one step: attribution, not a bound). Then the bound on the ratio this design
allows with zero host overhead (window time over the device call), the number of XLA
compilations during the timed steps (must be 0) and the float types in the exported
``stream_step`` (the bundle's dtype).

  OMP_NUM_THREADS=1 python benchmarks/serving_latency.py [--bundle BUNDLE [--reference_bundle OLD]] [--steps 100]
      [--image_size 128] [--window 8] [--delta 4]

Without ``--bundle`` it exports the ``configs/monitor.py:tiny`` monitor with random params and a random
stage-1 branch (``rmjax.serve.untrained``; default 128 px, H = 8, delta = 4, 2 cameras) into a
temporary directory (the pieces need the model: only with this default). ~4-6 minutes on this
loaded 2-core CPU, a minute of it compiling.

``--mode concurrency`` (many robots at once): steps/s and per-step p50 / p95 over HTTP at 1, 4
and 16 concurrent sessions, steps of different sessions batched into one device call vs one call
at a time under a global lock (the service before batching). Both services run in this process
over one bundle (the same compiled functions), on 127.0.0.1; every session is a keep-alive
client thread posting raw frames as fast as it gets answers, for ``--seconds``. Prints a table
with the ratio batched / lock. With ``--soak S`` it then soaks the batched service with 16
sessions coming and going for S seconds and prints errors and the process RSS before/after.
Client threads share the GIL with the server: compare the ratio, not the absolute numbers.

  OMP_NUM_THREADS=1 python benchmarks/serving_latency.py --mode concurrency --image_size 64 \
      --window 4 --delta 2 [--seconds 10] [--sessions 1,4,16] [--max_wait_ms 2] [--soak 60]
"""

from __future__ import annotations

import argparse
import base64
import http.client
import json
import os
import pathlib
import re
import sys
import tempfile
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

from configs import pretrain as pretrain_configs  # noqa: E402
from configs import monitor as monitor_configs  # noqa: E402
from rmjax.serve import StreamingMonitor, WindowMonitor, load_bundle, steps  # noqa: E402
from rmjax.serve.http import ServiceLimits, make_server  # noqa: E402
from rmjax.serve.untrained import export_random_bundle, random_monitor  # noqa: E402

PIECE_ROUNDS = 30   # round-robin calls of each piece of the breakdown


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", choices=("streaming", "concurrency"), default="streaming",
                        help="streaming vs window recompute, or batched vs global-lock sessions over HTTP")
    parser.add_argument("--sessions", default="1,4,16", help="concurrency: concurrent sessions per run")
    parser.add_argument("--seconds", type=float, default=10.0, help="concurrency: length of each run")
    parser.add_argument("--steps_per_session", type=int, default=2000, help="concurrency: steps per client")
    parser.add_argument("--max_wait_ms", type=float, default=2.0, help="concurrency: longest batching wait")
    parser.add_argument("--soak", type=float, default=0.0, help="concurrency: then soak this many seconds")
    parser.add_argument("--bundle", default="", help="bundle to time (default: export the tiny random monitor)")
    parser.add_argument("--reference_bundle", default="", help="streaming: also time this bundle's streaming step, "
                        "interleaved (e.g. the same run exported by an earlier rmjax), and compare its outputs")
    parser.add_argument("--steps", type=int, default=100, help="timed steps per monitor (>= 20; the p95 of 100 "
                        "steps lies between the 5th and 6th slowest)")
    parser.add_argument("--warmup_steps", type=int, default=5, help="untimed steps first (both monitors)")
    parser.add_argument("--image_size", type=int, default=128, help="tiny bundle: frame side (multiple of 16)")
    parser.add_argument("--window", type=int, default=8, help="tiny bundle: H")
    parser.add_argument("--delta", type=int, default=4, help="tiny bundle: context delta")
    args = parser.parse_args()
    if args.steps < 20:
        parser.error("--steps must be >= 20 (for a p95)")
    return args


def random_tiny_bundle(out_dir: str, image_size: int, window: int, delta: int):
    """``configs/monitor.py:tiny`` at ``image_size``/``window``/``delta`` with random params and the
    heads of ``configs/pretrain.py:tiny`` as its stage-1 branch, exported to ``out_dir``;
    returns ``(path, the RandomMonitor)``."""
    config = monitor_configs.get_config("tiny")
    config.data.image_size, config.data.window, config.data.context_delta = image_size, window, delta
    config.prompt.max_instruction_tokens = 64
    config.init.pretrained_branch = "random stage-1 branch (benchmarks/serving_latency.py)"
    untrained = random_monitor(config, pretrain_configs.get_config("tiny").model.to_dict())
    return export_random_bundle(out_dir, untrained), untrained


def interleaved_ms(functions: dict, count: int) -> dict[str, np.ndarray]:
    """``{name: [count] wall ms}`` of each ``functions[name]()`` (blocked until ready) after one
    untimed call each, called round-robin so that the machine's load changes hit them all alike."""
    for function in functions.values():
        jax.block_until_ready(function())
    times = {name: [] for name in functions}
    for _ in range(count):
        for name, function in functions.items():
            start = time.perf_counter()
            jax.block_until_ready(function())
            times[name].append(1000.0 * (time.perf_counter() - start))
    return {name: np.asarray(values) for name, values in times.items()}


CACHED_DECODER = "decoder pass (final readout; stream_step's)"   # the instruction block's KV cached
UNCACHED_DECODER = "  the same, instruction block recomputed"


def breakdown(bundle, untrained, monitor) -> dict[str, np.ndarray]:
    """The pieces of one ``stream_step`` (ms per round), each jitted alone on the shapes of one
    step (from the training model), with the bundle's whole ``stream_step`` and ``window_step``,
    timed round-robin (``interleaved_ms``)."""
    model, params = steps.merged_monitor(untrained.model, untrained.params)
    apply = lambda method, **kw: jax.jit(  # noqa: E731
        lambda p, *x: model.apply({"params": p}, *x, method=method, **kw))
    state = monitor._state
    frame = np.zeros((1, len(bundle.cameras), *bundle.image_hw, 3), np.uint8)
    prompt = tuple(x[None] for x in monitor._prompts[bundle.window])
    tokens = jax.tree.map(lambda x: x[None], state)
    encode, pair, decode = apply("encode_frame"), apply("encode_pair"), apply("readouts_from_tokens", final_only=True)
    decode_all = apply("readouts_from_tokens")
    decode_cached = jax.jit(lambda p, cache, *x: model.apply({"params": p}, *x, method="readouts_from_tokens",
                                                             final_only=True, instruction_cache=cache))
    readouts = [tokens["vlm_tokens"], tokens["vlm_deepstack"], *prompt]
    pieces = {"new-frame encoding (both towers)": lambda: encode(params, frame)}
    if bundle.use_branch:
        branch = tokens["branch_history"][:, 0]
        pieces["C_phi pair"] = lambda: pair(params, branch, branch)
    pieces[CACHED_DECODER] = lambda: decode_cached(params, tokens["instruction_kv"], *readouts)
    pieces[UNCACHED_DECODER] = lambda: decode(params, *readouts)
    pieces["decoder pass (all H readouts)"] = lambda: decode_all(params, *readouts)
    pieces["whole stream_step (same loop)"] = lambda: bundle.step_batch([state], frame, np.zeros(1, bool), prompt)
    window = np.zeros((1, bundle.window + bundle.context_delta, *frame.shape[1:]), np.uint8)
    pieces["window_step (same loop)"] = lambda: bundle.window_batch(window, prompt)
    return interleaved_ms(pieces, PIECE_ROUNDS)


class DeviceCallTimer:
    """Stands in for a bundle's jitted ``stream_step`` (``Bundle._stream``) and records the wall
    time of each call, blocked until its outputs are ready (``step_batch`` reads them at once)."""

    def __init__(self, function):
        self.function, self.ms = function, []

    def __call__(self, *args):
        start = time.perf_counter()
        result = jax.block_until_ready(self.function(*args))
        self.ms.append(1000.0 * (time.perf_counter() - start))
        return result


class CompileCounter:
    """Counts XLA backend compilations while ``counting`` (``jax.monitoring`` events)."""

    def __init__(self):
        self.counting, self.count = False, 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        if self.counting and event == "/jax/core/compile/backend_compile_duration":
            self.count += 1


def float_types(exported) -> list[str]:
    """The float element types of an exported function's StableHLO (e.g. ``['f32']``)."""
    return sorted(set(re.findall(r"\b(bf16|f16|f32|f64)\b", exported.mlir_module())))


def stream_step_flops(bundle) -> float:
    """XLA's count of floating-point operations in one streaming step of one session (the cost
    analysis of the bundle's own jitted call, the one ``StreamingMonitor`` runs, at B = 1)."""
    frames = np.zeros((1, len(bundle.cameras), *bundle.image_hw, 3), np.uint8)
    lowered = bundle._stream.lower(bundle.params, (bundle.initial_state,), frames, np.ones(1, bool),
                                   *bundle.blank_prompts(1))
    cost = lowered.compile().cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"])


def frame_body(bundle, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    frames = {camera: rng.integers(0, 256, (*bundle.image_hw, 3), dtype=np.uint8) for camera in bundle.cameras}
    return json.dumps({"frames": {camera: {"data": base64.b64encode(frame.tobytes()).decode(),
                                           "shape": list(frame.shape), "dtype": "uint8"}
                                  for camera, frame in frames.items()}}).encode()


def call(connection, method, path, body=None):
    connection.request(method, path, body, {"Content-Type": "application/json"})
    response = connection.getresponse()
    return response.status, json.loads(response.read())


def drive(server, sessions: int, seconds: float, max_steps: int, bodies, churn: bool = False) -> dict:
    """``sessions`` keep-alive clients stepping for ``seconds`` -> steps/s, latencies, errors."""
    port = server.server_address[1]
    latencies, errors, lock = [], [], threading.Lock()
    deadline = time.monotonic() + seconds
    barrier = threading.Barrier(sessions)

    def client(index):
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        mine = []
        try:
            barrier.wait(timeout=60)
            while time.monotonic() < deadline:
                status, created = call(connection, "POST", "/sessions", json.dumps({"instruction": f"task {index}"}))
                if status != 201:
                    raise RuntimeError(f"create: {status} {created}")
                sid = created["session_id"]
                for step in range(max_steps if not churn else 20 + index % 7):
                    if time.monotonic() >= deadline:
                        break
                    start = time.perf_counter()
                    status, answer = call(connection, "POST", f"/sessions/{sid}/frames", bodies[(index + step) % 4])
                    if status != 200:
                        raise RuntimeError(f"step: {status} {answer}")
                    mine.append(1000.0 * (time.perf_counter() - start))
                call(connection, "DELETE", f"/sessions/{sid}")
                if not churn:
                    break
        except Exception as error:  # counted and reported
            errors.append(f"{type(error).__name__}: {error}")
        finally:
            connection.close()
            with lock:
                latencies.extend(mine)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(sessions)]
    start = time.monotonic()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=seconds + 120)
    wall = time.monotonic() - start
    return {"steps_per_s": len(latencies) / wall, "p50": float(np.percentile(latencies, 50)) if latencies else 0.0,
            "p95": float(np.percentile(latencies, 95)) if latencies else 0.0, "steps": len(latencies),
            "errors": errors}


def concurrency(args):
    """The concurrency mode (module docstring)."""
    counts = [int(n) for n in args.sessions.split(",")]
    with tempfile.TemporaryDirectory() as scratch:
        path = args.bundle or random_tiny_bundle(os.path.join(scratch, "bundle"), args.image_size, args.window,
                                                     args.delta)[0]
        bundle = load_bundle(path, batch_sizes=tuple(sorted({1, 2, 4, 8, 16} | set(counts))))
        limits = ServiceLimits(workers=max(32, 2 * max(counts)))
        start = time.perf_counter()
        servers = {"batched": make_server(bundle, "127.0.0.1", 0, limits=limits, max_wait_ms=args.max_wait_ms),
                   "global lock": make_server(bundle, "127.0.0.1", 0, limits=limits, batching=False)}
        print(f"compiled batch sizes {bundle.batch_sizes} in {time.perf_counter() - start:.1f} s; frames "
              f"{bundle.image_hw}, H={bundle.window}, {len(bundle.cameras)} cameras; {args.seconds:.0f} s per run")
        threads = [threading.Thread(target=server.serve_forever, daemon=True) for server in servers.values()]
        for thread in threads:
            thread.start()
        bodies = [frame_body(bundle, seed) for seed in range(4)]
        results = {}
        for count in counts:
            for name, server in servers.items():   # the two modes back to back at each count
                results[name, count] = drive(server, count, args.seconds, args.steps_per_session, bodies)
        print(f"{'sessions':>8} | {'mode':<12} | {'steps/s':>8} | {'p50 ms':>8} | {'p95 ms':>8} | errors")
        for count in counts:
            for name in servers:
                result = results[name, count]
                print(f"{count:>8} | {name:<12} | {result['steps_per_s']:8.1f} | {result['p50']:8.2f} | "
                      f"{result['p95']:8.2f} | {len(result['errors'])}")
            batched, locked = results["batched", count], results["global lock", count]
            print(f"{count:>8} | {'ratio':<12} | {batched['steps_per_s'] / max(locked['steps_per_s'], 1e-9):7.2f}x | "
                  f"{batched['p50'] / max(locked['p50'], 1e-9):7.2f}x | {batched['p95'] / max(locked['p95'], 1e-9):7.2f}x |")
        if args.soak > 0:
            process = psutil.Process()
            before = process.memory_info().rss / 2**20
            soak = drive(servers["batched"], 16, args.soak, 10**9, bodies, churn=True)
            after = process.memory_info().rss / 2**20
            print(f"soak {args.soak:.0f} s, 16 sessions coming and going: {soak['steps']} steps "
                  f"({soak['steps_per_s']:.1f}/s, p50 {soak['p50']:.2f} ms, p95 {soak['p95']:.2f} ms), errors "
                  f"{len(soak['errors'])}, RSS {before:.0f} -> {after:.0f} MiB")
        for server in servers.values():
            server.graceful_shutdown(timeout=30)
        for result in results.values():
            for error in result["errors"][:3]:
                print("error:", error)


def main():
    args = parse_args()
    if args.mode == "concurrency":
        return concurrency(args)
    with tempfile.TemporaryDirectory() as scratch:
        path, untrained = args.bundle, None
        if not path:
            path, untrained = random_tiny_bundle(os.path.join(scratch, "bundle"), args.image_size, args.window,
                                                 args.delta)
        bundle = load_bundle(path, batch_sizes=(1,))
        start = time.perf_counter()
        monitors = {"streaming": StreamingMonitor(bundle), "window": WindowMonitor(bundle)}
        if args.reference_bundle:
            monitors["reference"] = StreamingMonitor(load_bundle(args.reference_bundle, batch_sizes=(1,)))
        compile_s = time.perf_counter() - start
        rng = np.random.default_rng(0)
        total = args.warmup_steps + args.steps
        frames = [{camera: rng.integers(0, 256, (*bundle.image_hw, 3), dtype=np.uint8) for camera in bundle.cameras}
                  for _ in range(total)]
        for monitor in monitors.values():
            monitor.reset("pick up the block and place it on the goal")
        latencies, cpu_ms = {name: [] for name in monitors}, {name: [] for name in monitors}
        device, host, compiles = DeviceCallTimer(bundle._stream), [], CompileCounter()
        bundle._stream = device
        max_diff = 0.0
        for t, frame in enumerate(frames):
            compiles.counting = t >= args.warmup_steps
            outputs = {}
            for name, monitor in monitors.items():
                start = time.process_time()
                outputs[name] = monitor.step(frame)
                if t >= args.warmup_steps:
                    cpu_ms[name].append(1000.0 * (time.process_time() - start))
                    latencies[name].append(outputs[name]["latency_ms"])
            if t >= args.warmup_steps:
                host.append(outputs["streaming"]["latency_ms"] - device.ms[-1])
            stream = outputs["streaming"]
            for other in (outputs[name] for name in outputs if name != "streaming"):
                max_diff = max(max_diff, float(np.max(np.abs(np.subtract(stream["phase_probs"], other["phase_probs"])))),
                               abs(stream["p_fail"] - other["p_fail"]), abs(stream["p_comp"] - other["p_comp"]))
        compiles.counting = False
        bundle._stream = device.function
        device_ms = device.ms[-args.steps:]
        pieces = breakdown(bundle, untrained, monitors["streaming"]) if untrained is not None else {}
        flops = stream_step_flops(bundle)

    print(f"bundle: {args.bundle or 'tiny random (configs/monitor.py:tiny)'}  cameras {list(bundle.cameras)}  "
          f"frames {bundle.image_hw}  H={bundle.window}  delta={bundle.context_delta}  device {jax.devices()[0]}  "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"compile (warm-up of both monitors): {compile_s:.1f} s; {args.steps} timed steps after "
          f"{args.warmup_steps} untimed; XLA compilations during the timed steps: {compiles.count}; float types "
          f"in the exported stream_step: {float_types(bundle.exported['stream_step'])}")
    percentiles = lambda values: (float(np.percentile(values, 50)), float(np.percentile(values, 95)))  # noqa: E731
    stats = {name: percentiles(values) for name, values in latencies.items()}
    for name, (p50, p95) in stats.items():
        print(f"  {name:<10} p50 {p50:8.2f} ms   p95 {p95:8.2f} ms")
    for name in [name for name in stats if name != "streaming"]:
        print(f"ratio {name} / streaming: p50 {stats[name][0] / stats['streaming'][0]:.2f}x   "
              f"p95 {stats[name][1] / stats['streaming'][1]:.2f}x")
    cpu = {name: percentiles(values) for name, values in cpu_ms.items()}
    print(f"CPU time per step (this process, all threads; what other processes' load does not lengthen): "
          f"streaming p50 {cpu['streaming'][0]:.2f} / p95 {cpu['streaming'][1]:.2f} ms, window p50 "
          f"{cpu['window'][0]:.2f} / p95 {cpu['window'][1]:.2f} ms, ratio p50 "
          f"{cpu['window'][0] / cpu['streaming'][0]:.2f}x   p95 {cpu['window'][1] / cpu['streaming'][1]:.2f}x")
    print(f"max |streaming - {' or '.join(name for name in monitors if name != 'streaming')}| over all outputs "
          f"and steps: {max_diff:.2e}")
    print("per-step cost breakdown of the streaming step (p50 / p95 ms):")
    call, overhead = percentiles(device_ms), percentiles(host)
    print(f"  {'stream_step device call, in the timed steps':<50} {call[0]:8.2f}   {call[1]:8.2f}")
    print(f"  {'host overhead (step - its device call)':<50} {overhead[0]:8.2f}   {overhead[1]:8.2f}")
    print(f"  stream_step: {flops / 1e9:.3f} GFLOP per call (XLA cost analysis, B = 1): {flops / call[0] / 1e6:.1f} "
          f"GFLOP/s at the device call's p50; at R GFLOP/s a step takes at least {flops / 1e6:.0f} / R ms")
    if pieces:
        print(f"  its pieces, each jitted alone, round-robin with the whole steps ({PIECE_ROUNDS} rounds; "
              "share of encoding + C_phi + final-readout decoder at p50):")
        parts = [name for name in pieces if name.startswith(("new-frame", "C_phi")) or name == CACHED_DECODER]
        total = sum(np.percentile(pieces[name], 50) for name in parts)
        for name, values in pieces.items():
            share = f"  {100 * np.percentile(values, 50) / total:3.0f}%" if name in parts else ""
            print(f"    {name:<48} {np.percentile(values, 50):8.2f}   {np.percentile(values, 95):8.2f}{share}")
        cached, uncached = (np.percentile(pieces[name], 50) for name in (CACHED_DECODER, UNCACHED_DECODER))
        print(f"  instruction-block cache: the final-readout decoder pass {uncached / cached:.2f}x as fast at p50 "
              f"({cached:.2f} vs {uncached:.2f} ms)")
    window = stats["window"]
    print(f"bound of this design with zero host overhead (window / device call): p50 {window[0] / call[0]:.2f}x   "
          f"p95 {window[1] / call[1]:.2f}x; the decoder re-reads the whole window every step (a sliding window "
          "shifts every position and, under causal attention, every retained token attended to the dropped "
          "frame: only the frames' encodings and the instruction block's keys and values, which precede every "
          "image, are cacheable, not the decoder's KV of the image tokens)")


if __name__ == "__main__":
    main()
