"""The Temporal SFT train step with each distinct frame of a batch encoded once vs every frame.

A batch of B / 2 overlapping window pairs (``sampling.sft_epoch``: shift s in 1..H-1) lists
B * H window frames and holds ``B * H / 2 + sum(s)`` or fewer distinct ones; ``launch.monitor``
gives each tower those at the smallest of a few fixed capacities that holds the batch's count
(``rmjax.data.distinct.training_capacities``, ``ordered=False``). This runs the jitted train
step every training run builds (``rmjax.train.setup``: optimizer, shardings, state donated)
both ways on the same batches of the SFT iterator, alternating which goes first batch by
batch, after compiling every shape (compilation timed apart). Prints the s/step of each and
their ratio, the distinct window frames per batch, the capacities compiled (both towers' with
the frozen branch) and the largest difference of the loss.

With a RoboMonitor ``--run`` (a frozen branch) next: the train step with the branch on each
batch's distinct frames vs its context gathered from a table built once over the training
split (``rmjax.models.branch_context``, what ``launch.monitor`` does with ``precompute_branch``),
interleaved on the same batches: s/step of each, their ratio, the table's build time and the
steps after which it has paid for itself, and the largest difference of the loss; and the
table's build from the training windows (H + D frames a row) vs from windows of one frame
(``launch.monitor``'s pass: the table reads each row's newest frame), alternated twice.

Then the malloc comparison: the distinct-frame train step under the malloc settings ``import
rmjax`` makes (``rmjax.host_memory``: on a CPU host one heap that keeps freed memory, so XLA's
per-step temporaries stop being mapped and faulted in anew) vs glibc's defaults
(``RMJAX_HOST_MALLOC=glibc``), each in a fresh process, ``--malloc-rounds`` interleaved rounds:
s/step, process CPU s/step, page faults per step (the least of the rounds) and the ratios.

  OMP_NUM_THREADS=1 python benchmarks/sft_step.py [--run RUN] [--steps 20] [--malloc-rounds 2]

Without ``--run``: the ``configs/monitor.py:small`` Qwen3-VL baseline (128 px, H = 8, delta = 4,
2 cameras, batch 8) on a synthetic training split of 12 episodes in a temporary directory.
With it: that stage-2 run's config and training data (random params: the time does not depend
on them).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import pathlib
import resource
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402

from configs import monitor as monitor_configs  # noqa: E402
from data_pipelines.synthetic import make_synthetic_episodes, write_synthetic_dataset  # noqa: E402
from rmjax import host_memory, runs, sharding  # noqa: E402
from rmjax.data.config import DataConfig  # noqa: E402
from rmjax.data.distinct import BRANCH_FRAME_KEYS, WINDOW_FRAME_KEYS, with_distinct_frames  # noqa: E402
from rmjax.data.pipeline import make_eval_iterator, make_sft_iterator  # noqa: E402
from rmjax.losses.monitor import MonitorLossWeights  # noqa: E402
from rmjax.models import branch_context, monitor  # noqa: E402
from rmjax.train import optim, setup, state, step  # noqa: E402
from rmjax.tree import unboxed  # noqa: E402


def synthetic_config(directory: str) -> ml_collections.ConfigDict:
    """``configs/monitor.py:small`` on a synthetic training split written to ``directory``."""
    config = monitor_configs.get_config("small")
    cameras, size = tuple(config.data.cameras), int(config.data.image_size)
    episodes = make_synthetic_episodes(12, T=(30, 60), cameras=cameras, image_size=size, seed=0)
    config.data.dataset_dir = write_synthetic_dataset(directory, splits={"train": episodes}, cameras=cameras,
                                                      image_size=size)
    config.data.label_budget = None
    return config


def sft_batches(run_dir: str | None, steps: int, directory: str):
    """``(config, model, training DataConfig, steps device batches, their host batches)`` of the run
    at ``run_dir``, or of the synthetic ``small`` baseline written to ``directory``."""
    config = (ml_collections.ConfigDict(json.loads((pathlib.Path(run_dir) / "config.json").read_text()))
              if run_dir else synthetic_config(directory))
    document = runs.read_monitor_run(run_dir).branch_document if run_dir else None
    model, encoder = monitor.monitor_from_config(config, document)
    train_config = dataclasses.replace(DataConfig.from_dict(config.data), augment=False)
    iterator = make_sft_iterator(train_config)
    hosts = [next(iterator) for _ in range(steps)]
    return config, model, train_config, [encoder.device_batch(host) for host in hosts], hosts


def train_step_and_state(config, model, example_batch):
    """``(mesh, setup.TrainSetup, jitted train step, initial train state)`` with random params."""
    mesh = setup.make_mesh(config.mesh, 1)
    rules = sharding.rules_from_config(config.sharding.rules)
    example = {key: value[:1] for key, value in example_batch.items() if key in monitor.MODEL_INPUT_KEYS}
    with jax.set_mesh(mesh):
        run = setup.make_setup(lambda key: monitor.init_monitor_params(model, key, example), jax.random.PRNGKey(0),
                               optim.with_branch_trainable(config.optim, model.config.use_branch), 1000, mesh, rules)
        train_step = run.train_step(monitor.make_loss_fn(model, MonitorLossWeights.from_dict(config.loss), rules))
        params = jax.jit(lambda key: unboxed(monitor.init_monitor_params(model, key, example)),
                         out_shardings=run.shardings.params)(jax.random.PRNGKey(0))
        initial = state.train_state_from_params(params, run.optimizer.tx, jax.random.PRNGKey(1), run.shardings)
    return mesh, run, train_step, initial


def capacity_key(batch, model, rows: int, frames_per_row: int) -> tuple[int, ...]:
    """The tower capacities of a batch (the compiled shape it needs): slots of the VLM tower's
    entries, and of the frozen tower's with the branch (every frame where a batch has none)."""
    capacity_keys = [(WINDOW_FRAME_KEYS[0], rows * model.config.window)] + (
        [(BRANCH_FRAME_KEYS[0], rows * frames_per_row)] if model.config.use_branch else [])
    return tuple(len(batch[source]) if source in batch else every for source, every in capacity_keys)


def compile_every_shape(train_step, train_state, placed, model) -> dict[tuple[int, ...], float]:
    """Runs ``train_step`` once on a copy of ``train_state`` for the first batch of each capacity
    key in ``placed`` (compiling it); the seconds each took, by key."""
    rows, frames_per_row = placed[0]["frames"].shape[:2]
    seconds = {}
    for batch in placed:
        key = capacity_key(batch, model, rows, frames_per_row)
        if key not in seconds:
            start = time.perf_counter()
            jax.block_until_ready(train_step(jax.tree.map(lambda leaf: leaf.copy(), train_state), batch))
            seconds[key] = time.perf_counter() - start
    return seconds


def interleaved_steps(mesh, run, train_step, initial, kinds: dict[str, list], model):
    """``kinds``' batches (``{kind: host-side device batches}``, one list per kind, equally long)
    placed, every shape of each compiled, then one step of each kind per batch, the order
    alternating: ``(seconds per kind, losses per kind, compile seconds by capacity key per kind)``."""
    with jax.set_mesh(mesh):
        placed = {kind: [step.shard_batch(batch, run.batch_sharding) for batch in kinds[kind]] for kind in kinds}
        states = {kind: jax.tree.map(lambda leaf: leaf.copy(), initial) for kind in kinds}
        shapes = {kind: compile_every_shape(train_step, initial, placed[kind], model) for kind in kinds}
        seconds = {kind: 0.0 for kind in kinds}
        losses = {kind: [] for kind in kinds}
        for i in range(len(next(iter(kinds.values())))):
            for kind in (list(kinds) if i % 2 else list(kinds)[::-1]):
                start = time.perf_counter()
                states[kind], metrics = train_step(states[kind], placed[kind][i])
                losses[kind].append(float(jax.block_until_ready(metrics["loss"])))
                seconds[kind] += time.perf_counter() - start
    return seconds, losses, shapes


def max_loss_difference(losses: dict[str, list[float]]) -> float:
    return max(abs(a - b) for a, b in zip(*losses.values()))


def compare_distinct(run_dir: str | None, steps: int) -> None:
    """The train step on each batch's distinct frames vs every frame, interleaved."""
    with tempfile.TemporaryDirectory() as directory:
        config, model, train_config, batches, _ = sft_batches(run_dir, steps, directory)
    mesh, run, train_step, initial = train_step_and_state(config, model, batches[0])
    rows, frames_per_row = batches[0]["frames"].shape[:2]
    kinds = {"every frame": batches,
             "distinct frames": [with_distinct_frames(batch, model.config.context_delta, model.config.use_branch,
                                                      ordered=False) for batch in batches]}
    seconds, losses, shapes = interleaved_steps(mesh, run, train_step, initial, kinds, model)
    window = model.config.window
    used = [len(set(batch[WINDOW_FRAME_KEYS[1]].ravel().tolist())) if WINDOW_FRAME_KEYS[1] in batch else rows * window
            for batch in kinds["distinct frames"]]
    sources = [WINDOW_FRAME_KEYS[0]] + ([BRANCH_FRAME_KEYS[0]] if model.config.use_branch else [])
    every = capacity_key({}, model, rows, frames_per_row)
    print(f"{steps} steps of {rows} windows x {window} window frames ({train_config.dataset_dir}); "
          f"{jax.devices()[0].platform}, use_branch {model.config.use_branch}")
    print(f"distinct window frames per batch: mean {np.mean(used):.1f} of {rows * window} (min {min(used)}, "
          f"max {max(used)}); capacities compiled: "
          + ", ".join(f"{'/'.join(map(str, key))} ({seconds_:.1f} s)"
                      for key, seconds_ in sorted(shapes["distinct frames"].items()))
          + f" (slots of the {' / '.join(sources)} tower entries; every frame = {' / '.join(map(str, every))})")
    for kind, total in seconds.items():
        print(f"{kind:>16}: {total / steps:.3f} s/step")
    print(f"ratio distinct / every: {seconds['every frame'] / seconds['distinct frames']:.2f}x the steps/s; "
          f"max abs difference of the loss over the steps {max_loss_difference(losses):.2e}")


def compare_branch_table(run_dir: str, steps: int) -> None:
    """RoboMonitor's train step with its frozen branch on each batch's distinct frames vs the
    branch's context from a table of the training split, interleaved (module docstring)."""
    with tempfile.TemporaryDirectory() as directory:
        config, model, train_config, batches, hosts = sft_batches(run_dir, steps, directory)
    mesh, run, train_step, initial = train_step_and_state(config, model, batches[0])
    branch = monitor.frozen_branch_leaves(initial.params)

    def build_table(**window):
        start = time.perf_counter()
        ordered_pass = make_eval_iterator(train_config.held_out(train_config.split, label_budget=train_config.label_budget,
                                                                **window))
        built = branch_context.build_branch_context(model, branch, ordered_pass, name="training split", progress=False)
        ordered_pass.close()
        return built, time.perf_counter() - start

    # The table from the training windows' own frames (H + D per row) vs from windows of one frame
    # (launch.monitor's: the table reads each row's newest frame only), alternated, the least of two.
    windows = {"training windows": {}, "windows of one frame": branch_context.TABLE_PASS_WINDOW}
    builds = {kind: [] for kind in windows}
    for _ in range(2):
        for kind, window in windows.items():
            table, seconds_taken = build_table(**window)
            builds[kind].append((seconds_taken, table))
    (reference_seconds, reference), (build, table) = (min(builds[kind], key=lambda pair: pair[0]) for kind in windows)
    same = max(float(np.max(np.abs(a - b))) for a, b in ((reference.context_tokens, table.context_tokens),
                                                          (reference.summary, table.summary)))
    print(f"branch table of {len(table.summary)} timesteps: {reference_seconds:.1f} s from the training windows, "
          f"{build:.1f} s from windows of one frame ({reference_seconds / build:.2f}x; max abs difference {same:.1e})")
    delta = model.config.context_delta
    kinds = {"branch on frames": [with_distinct_frames(batch, delta, True, ordered=False) for batch in batches],
             "branch table": [{**with_distinct_frames(batch, delta, False, ordered=False), **table.batch_entries(host)}
                              for batch, host in zip(batches, hosts)]}
    seconds, losses, _ = interleaved_steps(mesh, run, train_step, initial, kinds, model)
    for kind, total in seconds.items():
        print(f"{kind:>16}: {total / steps:.3f} s/step")
    saved = (seconds["branch on frames"] - seconds["branch table"]) / steps
    payback = f"paid back after {build / saved:.0f} steps" if saved > 0 else "never paid back"
    print(f"ratio table / frames: {seconds['branch on frames'] / seconds['branch table']:.2f}x the steps/s; table of "
          f"{len(table.summary)} timesteps built in {build:.1f} s (decoding included), {payback}; max abs "
          f"difference of the loss over the steps {max_loss_difference(losses):.2e}")


def malloc_steps(run_dir: str | None, steps: int) -> dict[str, float]:
    """Seconds, process CPU seconds (all threads) and page faults per distinct-frame train step,
    every shape compiled first; run in a fresh process (``compare_malloc``)."""
    with tempfile.TemporaryDirectory() as directory:
        config, model, _, batches, _ = sft_batches(run_dir, steps, directory)
    mesh, run, train_step, train_state = train_step_and_state(config, model, batches[0])
    with jax.set_mesh(mesh):
        placed = [step.shard_batch(with_distinct_frames(batch, model.config.context_delta, model.config.use_branch,
                                                        ordered=False), run.batch_sharding) for batch in batches]
        compile_every_shape(train_step, train_state, placed, model)
        faults, cpu, start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.process_time(), time.perf_counter()
        for batch in placed:
            train_state, metrics = train_step(train_state, batch)
        jax.block_until_ready(metrics["loss"])
        wall = time.perf_counter() - start
    return {"s/step": wall / steps, "CPU s/step": (time.process_time() - cpu) / steps,
            "page faults/step": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / steps}


def compare_malloc(run_dir: str | None, steps: int, rounds: int) -> None:
    """The distinct-frame train step under ``import rmjax``'s malloc settings vs glibc's defaults
    (``rmjax.host_memory``), each in a fresh process, ``rounds`` interleaved rounds; each figure
    the least of its rounds (these VMs' speed moves 10-20 % between runs)."""
    spawn = multiprocessing.get_context("spawn")
    results: dict[str, dict[str, float]] = {}
    for _ in range(rounds):
        for choice in ("glibc", "auto"):
            with host_memory.for_new_processes(choice), spawn.Pool(1) as pool:
                measured = pool.apply(malloc_steps, (run_dir, steps))
            best = results.setdefault(choice, measured)
            results[choice] = {name: min(value, best[name]) for name, value in measured.items()}
    reference = results["glibc"]
    for choice, label in (("glibc", "glibc's defaults"), ("auto", "rmjax.host_memory")):
        print(f"malloc, {label:>17}: " + ", ".join(
            f"{name} {value:.3f}" if value < 100 else f"{name} {value:.0f}" for name, value in results[choice].items())
              + (f" (least of {rounds} rounds)" if choice == "glibc" else
                 f"; ratio {reference['s/step'] / results['auto']['s/step']:.2f}x the steps/s, "
                 f"{reference['CPU s/step'] / results['auto']['CPU s/step']:.2f}x less CPU"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="a stage-2 run directory (its config.json and training data)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps of each kind")
    parser.add_argument("--malloc-rounds", type=int, default=2,
                        help="rounds of the malloc comparison (a fresh process per setting; 0 skips it)")
    args = parser.parse_args()
    compare_distinct(args.run, args.steps)
    if args.run and runs.read_monitor_run(args.run).branch_document is not None:
        compare_branch_table(args.run, args.steps)
    if args.malloc_rounds:
        compare_malloc(args.run, args.steps, args.malloc_rounds)


if __name__ == "__main__":
    main()
