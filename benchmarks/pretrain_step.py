r"""Stage-1 train-step speed of the ``tiny`` config on 1 and 8 (simulated) CPU devices.

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m benchmarks.pretrain_step [--steps=10]

Each device count runs in its own subprocess (``XLA_FLAGS`` must be set before JAX is
imported) with the same random batch (``--batch_size``, default 8) through the set-up every
training run uses (``rmjax.train.setup``: optimizer, shardings, the jitted train step). Prints per run: compile time,
median step time, examples/s, XLA's FLOPs per example (``compiled.cost_analysis()``, per
device for the SPMD program, so x devices for the whole step) and the ratio of the two runs.

MFU, as a GPU run would report it::

    MFU = flops_per_example * examples_per_s / (num_devices * peak_flops_per_device)

printed with an H100's dense bf16 peak (989 TFLOP/s) as the example. On this CPU the
absolute MFU is meaningless; the FLOP count is the number a GPU run would reuse.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# Each device count runs this module in its own process with XLA_FLAGS already set (see _child).
import flax.linen as nn
import jax
import numpy as np

from configs import pretrain as pretrain_configs
from rmjax import sharding
from rmjax.models import pretrain
from rmjax.train import setup, state, step

H100_BF16_PEAK_FLOPS = 989e12
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def mfu(flops_per_example: float, examples_per_s: float, num_devices: int,
        peak_flops_per_device: float = H100_BF16_PEAK_FLOPS) -> float:
    """Model FLOPs utilisation of a run (0-1)."""
    return flops_per_example * examples_per_s / (num_devices * peak_flops_per_device)


def _random_batch(config, batch_size: int):
    rng = np.random.default_rng(0)
    model, data = config.model, config.data
    shape = (batch_size, 2, model.num_cameras, data.image_size, data.image_size, 3)
    tau = rng.integers(1, model.tau_max + 1, batch_size).astype(np.int32)
    return {
        "context_images": rng.integers(0, 256, shape, dtype=np.uint8),
        "future_images": rng.integers(0, 256, shape, dtype=np.uint8),
        "state": rng.normal(size=(batch_size, model.state_dim)).astype(np.float32),
        "actions": rng.normal(size=(batch_size, model.tau_max, model.action_dim)).astype(np.float32),
        "action_mask": np.arange(model.tau_max)[None] < tau[:, None],
        "tau": tau,
    }


def measure(num_devices: int, steps: int, batch_size: int) -> dict:
    """Runs in the child process: compile + ``steps`` timed train steps on ``num_devices``."""
    config = pretrain_configs.get_config(f"tiny,batch_size={batch_size}")
    config.optim.warmup_steps = 1
    mesh = sharding.make_mesh({"data": -1} if num_devices == 1 else {"data": 2, "fsdp": num_devices // 2},
                              devices=jax.devices()[:num_devices])
    rules = sharding.rules_from_config(config.sharding.rules)
    host_batch = _random_batch(config, batch_size)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        model, _ = pretrain.model_from_config(config)
        init_params = lambda rng: pretrain.init_params(model, rng, host_batch)  # noqa: E731
        rng = jax.random.PRNGKey(config.seed)
        run = setup.make_setup(init_params, rng, config.optim, config.total_steps, mesh, rules)
        train_state = state.init_train_state(init_params, run.optimizer.tx, rng, run.shardings)
        train_step = run.train_step(pretrain.make_loss_fn(model, rules))
        batch = step.shard_batch(host_batch, run.batch_sharding)
        start = time.perf_counter()
        compiled = train_step.lower(train_state, batch).compile()
        compile_s = time.perf_counter() - start
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops_per_device = float(cost.get("flops", float("nan")))
        train_state, metrics = compiled(train_state, batch)  # warm-up
        jax.block_until_ready(metrics)
        times = []
        for _ in range(steps):
            start = time.perf_counter()
            train_state, metrics = compiled(train_state, batch)
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - start)
    step_s = float(np.median(times))
    flops_per_example = flops_per_device * num_devices / batch_size
    return {
        "devices": num_devices,
        "batch_size": batch_size,
        "compile_s": compile_s,
        "step_s": step_s,
        "examples_per_s": batch_size / step_s,
        "flops_per_example": flops_per_example,
        "loss": float(metrics["loss"]),
    }


def _child(num_devices: int, steps: int, batch_size: int) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={num_devices}",
               OMP_NUM_THREADS="1", TF_CPP_MIN_LOG_LEVEL="2", PYTHONPATH=REPO)
    output = subprocess.run(
        [sys.executable, "-m", "benchmarks.pretrain_step", "--child", str(num_devices),
         f"--steps={steps}", f"--batch_size={batch_size}"],
        cwd=REPO, env=env, check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(output.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--child", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.child, args.steps, args.batch_size)))
        return
    results = [_child(n, args.steps, args.batch_size) for n in (1, 8)]
    print(f"stage-1 train step, tiny config, batch {args.batch_size}, median of {args.steps} steps")
    for r in results:
        print(f"  {r['devices']} device(s): compile {r['compile_s']:.1f} s, step {r['step_s'] * 1e3:.1f} ms, "
              f"{r['examples_per_s']:.1f} examples/s, {r['flops_per_example'] / 1e9:.3f} GFLOP/example "
              f"(XLA cost analysis), loss {r['loss']:.4f}")
        print(f"    MFU if this ran on {r['devices']} H100(s) (989 TFLOP/s bf16): "
              f"{r['flops_per_example']:.3e} * {r['examples_per_s']:.2f} / ({r['devices']} * 9.89e14) = "
              f"{mfu(r['flops_per_example'], r['examples_per_s'], r['devices']):.2e}")
    one, eight = results
    print(f"  ratio 8-device / 1-device step time: {eight['step_s'] / one['step_s']:.2f}x "
          f"(8 simulated devices share this machine's 2 cores)")


if __name__ == "__main__":
    main()
