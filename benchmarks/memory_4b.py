r"""Per-device memory of the 4B training steps (stage 1 and stage 2) on the configured 8-way mesh.

    OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 python -m benchmarks.memory_4b [--stage 1|2|both]

Builds each stage as its launcher does (``pretrain.model_from_config`` / ``monitor.monitor_from_config``
with a stage-1 branch document, ``rmjax.train.setup.make_setup``, the loss of each stage), with
abstract parameters only (``jax.eval_shape``: nothing is allocated), lowers and compiles the
jitted train step (state donated) for the global batch of ``configs/pretrain.py:qwen3vl_4b``
/ ``configs/monitor.py:qwen3vl_4b`` on 8 simulated CPU devices, and prints XLA's
``compiled.memory_analysis()`` per device:

  arguments (train state + this device's batch shard), outputs, of which aliased (the donated
  state), temporaries (activations, gradients, optimizer update), and the peak estimate
  arguments + outputs - aliased + temporaries

with the ratio to an 80 GB H100 (79.6 GiB; the 0.92 memory fraction of docs/launching.md
leaves 73.2 GiB to XLA). The CPU backend's buffer assignment stands in for the GPU's (other
fusions, no cuDNN attention), so read the numbers as an estimate, not a guarantee.
Measured here (2 shared, heavily loaded cores; nice 5): stage 1 (batch 256) lowered in 184 s and
compiled in 1145 s (289 s of CPU, 2.0 GiB RSS): per device arguments 0.43 GiB, temporaries 285 GiB,
peak 286 GiB = 3.6 H100s; stage 2 (batch 64) 272 s + 3461 s: arguments 2.73 GiB, temporaries
339 GiB, peak 342 GiB = 4.3 H100s. Neither fits as configured by the CPU backend's account.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# 8 simulated devices: XLA reads the flag when jax initialises its backends.
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from configs import monitor as monitor_configs  # noqa: E402
from configs import pretrain as pretrain_configs  # noqa: E402
from rmjax import sharding  # noqa: E402
from rmjax.data.validation import image_hw  # noqa: E402
from rmjax.losses.monitor import MonitorLossWeights  # noqa: E402
from rmjax.models import monitor, pretrain  # noqa: E402
from rmjax.train import optim, setup  # noqa: E402

H100_BYTES = 79.6 * 2**30   # an 80 GB H100's device memory
MEMORY_FRACTION = 0.92      # XLA_PYTHON_CLIENT_MEM_FRACTION in docs/launching.md
NUM_DEVICES = 8


def _abstract(arrays: dict, batch_size: int, batch_sharding) -> dict:
    """Host arrays of any batch size -> ``ShapeDtypeStruct``s of the global batch, batch-sharded."""
    return {key: jax.ShapeDtypeStruct((batch_size, *np.shape(value)[1:]), np.asarray(value).dtype,
                                      sharding=batch_sharding) for key, value in arrays.items()}


def pretrain_step(variant: str):
    """(lowered-and-compiled stage-1 step, global batch size, config)."""
    config = pretrain_configs.get_config(variant)
    model, data = config.model, config.data
    cameras, (height, width) = len(data.cameras), image_hw(data.image_size)
    example = {
        "context_images": np.zeros((1, 2, cameras, height, width, 3), np.uint8),
        "future_images": np.zeros((1, 2, cameras, height, width, 3), np.uint8),
        "state": np.zeros((1, model.state_dim), np.float32),
        "actions": np.zeros((1, model.tau_max, model.action_dim), np.float32),
        "action_mask": np.ones((1, model.tau_max), bool),
        "tau": np.ones((1,), np.int32),
    }
    mesh = setup.make_mesh(config.mesh, NUM_DEVICES)
    rules = sharding.rules_from_config(config.sharding.rules)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        stage1, _ = pretrain.model_from_config(config)
        run = setup.make_setup(lambda rng: pretrain.init_params(stage1, rng, example), jax.random.PRNGKey(0),
                               config.optim, config.total_steps, mesh, rules)
        train_step = run.train_step(pretrain.make_loss_fn(stage1, rules))
        batch = _abstract(example, config.batch_size, run.batch_sharding)
        return _compile(train_step, run.abstract_state(), batch), config.batch_size, config


def monitor_step(variant: str):
    """(lowered-and-compiled stage-2 RoboMonitor step, with the stage-1 branch; batch size; config)."""
    config = monitor_configs.get_config(variant)
    # The token ids do not change the step's memory: no tokenizer files needed (the layout's
    # length comes from the prompt and image sizes, the readout id stays inside the table).
    config.prompt.tokenizer = "byte"
    stage1_config = pretrain_configs.get_config(variant)
    stage1_model, qwen_config = pretrain.model_from_config(stage1_config)
    branch_document = {"qwen3_vl": qwen_config.to_hf_dict(), "pretrain": stage1_model.config.to_dict()}
    model, encoder = monitor.monitor_from_config(config, branch_document)
    window, delta, cameras = model.config.window, model.config.context_delta, model.config.num_cameras
    height, width = image_hw(config.data.image_size)
    rows = 2  # one window pair, the layout of make_sft_iterator's batches
    pipeline_batch = {
        "frames": np.zeros((rows, window + delta, cameras, height, width, 3), np.uint8),
        "frame_pad_mask": np.ones((rows, window + delta), bool),
        "pad_mask": np.ones((rows, window), bool),
        **{key: np.zeros((rows, window), np.int32) for key in ("phase", "failure", "completion", "timestep")},
        "label_mask": np.ones((rows, window), bool),
        "instruction": np.array([b"pick up the object"] * rows),
        "episode_id": np.array([b"episode"] * rows),
        "valid": np.ones((rows,), bool),
        "overlap_partner": np.array([1, 0], np.int32),
        "overlap_index": np.zeros((rows, window - 1), np.int32),
        "overlap_partner_index": np.zeros((rows, window - 1), np.int32),
        "overlap_mask": np.zeros((rows, window - 1), bool),
    }
    device_batch = encoder.device_batch(pipeline_batch)
    example = {key: jnp.asarray(value[:1]) for key, value in device_batch.items() if key in monitor.MODEL_INPUT_KEYS}
    mesh = setup.make_mesh(config.mesh, NUM_DEVICES)
    rules = sharding.rules_from_config(config.sharding.rules)
    optim_config = optim.with_branch_trainable(config.optim, use_branch=True)  # fusion trainable too
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        run = setup.make_setup(lambda key: monitor.init_monitor_params(model, key, example), jax.random.PRNGKey(0),
                               optim_config, config.total_steps, mesh, rules)
        train_step = run.train_step(monitor.make_loss_fn(model, MonitorLossWeights.from_dict(config.loss), rules))
        batch = _abstract(device_batch, config.batch_size, run.batch_sharding)
        return _compile(train_step, run.abstract_state(), batch), config.batch_size, config


def _compile(train_step, abstract_state, batch):
    start = time.perf_counter()
    lowered = train_step.lower(abstract_state, batch)
    lowered_s = time.perf_counter() - start
    compiled = lowered.compile()
    return compiled, lowered_s, time.perf_counter() - start - lowered_s


def report(name: str, compiled, lowered_s: float, compile_s: float, batch_size: int) -> None:
    stats = compiled.memory_analysis()
    gib = 2.0**30
    arguments, outputs = stats.argument_size_in_bytes, stats.output_size_in_bytes
    aliased, temporaries = stats.alias_size_in_bytes, stats.temp_size_in_bytes
    peak = arguments + outputs - aliased + temporaries
    budget = H100_BYTES * MEMORY_FRACTION
    print(f"{name}: global batch {batch_size} on {NUM_DEVICES} devices, lowered in {lowered_s:.1f} s, "
          f"compiled in {compile_s:.1f} s (CPU)")
    print(f"  per device: arguments {arguments / gib:.2f} GiB, outputs {outputs / gib:.2f} GiB "
          f"(aliased {aliased / gib:.2f}), temporaries {temporaries / gib:.2f} GiB, "
          f"code {stats.generated_code_size_in_bytes / gib:.3f} GiB")
    print(f"  peak estimate {peak / gib:.2f} GiB = {peak / H100_BYTES:.2f} of an 80 GB H100 "
          f"({H100_BYTES / gib:.1f} GiB), {peak / budget:.2f} of the {budget / gib:.1f} GiB XLA gets at memory "
          f"fraction {MEMORY_FRACTION}: {'fits' if peak <= budget else 'does NOT fit'}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=("1", "2", "both"), default="both")
    parser.add_argument("--variant", default="qwen3vl_4b", help="config variant of both stages")
    args = parser.parse_args()
    print(f"{jax.device_count()} {jax.devices()[0].platform} devices (simulated)")
    if args.stage in ("1", "both"):
        (compiled, lowered_s, compile_s), batch_size, _ = pretrain_step(args.variant)
        report(f"stage 1 (predictive pre-training, {args.variant})", compiled, lowered_s, compile_s, batch_size)
    if args.stage in ("2", "both"):
        (compiled, lowered_s, compile_s), batch_size, _ = monitor_step(args.variant)
        report(f"stage 2 (RoboMonitor Temporal SFT, {args.variant})", compiled, lowered_s, compile_s, batch_size)


if __name__ == "__main__":
    main()
