"""A toy training run that drives ``rmjax.train`` exactly as the launch scripts do.

The tests import ``get_config``, ``make_mesh``, ``setup``, ``toy_batch``, ``make_loss_fn``
and ``train``, and also run this file as a subprocess (to kill it). Run by hand:

    OMP_NUM_THREADS=1 python tests/_toy_train.py --workdir=/tmp/toy \
        --config.total_steps=12 --config.save_every=4

Each step's batch is a pure function of its index, so the data position is one integer.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import time
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import flax.linen as nn  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402

if __package__ in (None, ""):  # run as a script: make `rmjax` importable from the checkout
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from rmjax import sharding  # noqa: E402
from rmjax.train import checkpoint, distributed, metrics_writer, optim, state, step  # noqa: E402

FLAGS = flags.FLAGS
INPUT_DIM = 16
OUTPUT_DIM = 8


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.total_steps = 12
    config.batch_size = 8
    config.hidden = 32
    config.dropout = 0.1
    config.num_devices = 1  # the first N of jax.devices()
    config.mesh = ml_collections.ConfigDict({"data": 1, "fsdp": 1, "tensor": 1})
    config.sharding_rules = ml_collections.FieldReference(None, field_type=list)
    config.log_every = 1
    config.eval_every = 4
    config.save_every = 4
    config.keep = 2
    config.async_save = True
    config.tensorboard = False
    config.progress = False
    config.step_sleep_s = 0.0  # lets a test kill the run between steps
    config.optim = ml_collections.ConfigDict(
        {
            "lr": 1e-2,
            "warmup_steps": 2,
            "end_lr_factor": 0.1,
            "weight_decay": 1e-3,
            "clip_norm": 1.0,
            # `frozen_embed` stays at its initial value (a stand-in for E_0 / a frozen tower).
            "trainable": ["hidden/.*", "norm/.*", "head/.*"],
        }
    )
    return config


def _dense(features: int, axes: tuple[str, str], name: str) -> nn.Dense:
    return nn.Dense(
        features,
        kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(), axes),
        bias_init=nn.with_logical_partitioning(nn.initializers.normal(0.1), axes[1:]),
        name=name,
    )


class ToyMLP(nn.Module):
    """inputs: [B, INPUT_DIM] float32 -> predictions [B, OUTPUT_DIM] float32."""

    hidden: int = 32
    dropout: float = 0.1

    @nn.compact
    def __call__(self, inputs, *, train: bool):
        features = nn.gelu(_dense(self.hidden, ("patch", "mlp"), "frozen_embed")(inputs))
        features = nn.with_logical_constraint(features, ("act_batch", "act_mlp"))
        features = nn.gelu(_dense(self.hidden, ("mlp", "embed"), "hidden")(features))
        features = nn.LayerNorm(
            scale_init=nn.with_logical_partitioning(nn.initializers.ones, ("norm",)),
            bias_init=nn.with_logical_partitioning(nn.initializers.zeros, ("norm",)),
            name="norm",
        )(features)
        features = nn.Dropout(self.dropout, deterministic=not train)(features)
        features = nn.with_logical_constraint(features, ("act_batch", "act_embed"))
        return _dense(OUTPUT_DIM, ("embed", "vocab"), "head")(features)


def toy_batch(index: int, batch_size: int, seed: int = 0, held_out: bool = False) -> dict[str, np.ndarray]:
    """Batch number ``index``: inputs [B, INPUT_DIM], targets [B, OUTPUT_DIM], float32."""
    mixing = np.random.default_rng(seed).normal(size=(INPUT_DIM, OUTPUT_DIM)).astype(np.float32)
    inputs = np.random.default_rng([seed, int(held_out), index]).normal(size=(batch_size, INPUT_DIM)).astype(np.float32)
    return {"inputs": inputs, "targets": np.sin(inputs @ mixing)}


def make_loss_fn(model: ToyMLP, train: bool):
    """(params, batch, rng) -> (loss, {"mse", "l1"}); loss = mse + 0.1 * l1."""

    def loss_fn(params, batch, rng):
        predictions = model.apply({"params": params}, batch["inputs"], train=train, rngs={"dropout": rng})
        error = predictions - batch["targets"]
        mse = jnp.mean(jnp.square(error))
        l1 = jnp.mean(jnp.abs(error))
        return mse + 0.1 * l1, {"mse": mse, "l1": l1}

    return loss_fn


@dataclasses.dataclass
class Setup:
    """What a launch script builds before its loop (the tests reuse it)."""

    mesh: jax.sharding.Mesh
    rules: tuple
    model: ToyMLP
    init_params: Callable
    rng: jax.Array
    optimizer: optim.Optimizer
    abstract_params: object
    shardings: state.TrainState
    batch_sharding: jax.sharding.NamedSharding


def make_mesh(config: ml_collections.ConfigDict) -> jax.sharding.Mesh:
    return sharding.make_mesh(dict(config.mesh), devices=jax.devices()[: config.num_devices])


def setup(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh) -> Setup:
    """Model, optimizer and shardings; call under ``jax.set_mesh(mesh)`` + logical rules."""
    rules = sharding.rules_from_config(config.sharding_rules)
    model = ToyMLP(hidden=config.hidden, dropout=config.dropout)
    example = toy_batch(0, config.batch_size, config.seed)

    def init_params(rng):
        return model.init(rng, example["inputs"], train=False)["params"]

    rng = jax.random.PRNGKey(config.seed)
    abstract_params = jax.eval_shape(init_params, rng)
    optimizer = optim.make_optimizer(config.optim, abstract_params, config.total_steps)
    return Setup(
        mesh=mesh,
        rules=rules,
        model=model,
        init_params=init_params,
        rng=rng,
        optimizer=optimizer,
        abstract_params=abstract_params,
        shardings=state.state_shardings(abstract_params, optimizer.tx, mesh, rules),
        batch_sharding=step.batch_sharding(mesh, rules),
    )


def train(config: ml_collections.ConfigDict, workdir: str) -> state.TrainState:
    """The whole loop, resuming from ``workdir`` if it holds a checkpoint; returns the final state."""
    distributed.maybe_initialize_distributed()
    mesh = make_mesh(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding_rules)):
        run = setup(config, mesh)
        ckpt = checkpoint.Checkpointer(
            workdir, save_every=config.save_every, keep=config.keep, async_save=config.async_save
        )
        restored = ckpt.restore_latest(
            state.abstract_train_state(run.abstract_params, run.optimizer.tx, run.shardings)
        )
        if restored is None:
            train_state = state.init_train_state(run.init_params, run.optimizer.tx, run.rng, run.shardings)
            data_state = {"next_batch": 0}
        else:
            train_state, data_state = restored
        current_step = int(train_state.step)

        train_step = step.make_train_step(
            make_loss_fn(run.model, train=True), run.optimizer, run.shardings, run.batch_sharding
        )
        eval_step = step.make_eval_step(make_loss_fn(run.model, train=False), run.shardings, run.batch_sharding)
        eval_batch = step.shard_batch(
            toy_batch(0, config.batch_size, config.seed, held_out=True), run.batch_sharding
        )
        writer = metrics_writer.MetricsWriter(
            workdir,
            total_steps=config.total_steps,
            batch_size=config.batch_size,
            resume_step=current_step,
            tensorboard=config.tensorboard,
            progress=config.progress,
        )
        while current_step < config.total_steps:
            batch = step.shard_batch(
                toy_batch(data_state["next_batch"], config.batch_size, config.seed), run.batch_sharding
            )
            train_state, metrics = train_step(train_state, batch)
            current_step += 1
            data_state = {"next_batch": data_state["next_batch"] + 1}
            if current_step % config.eval_every == 0:
                eval_metrics = eval_step(train_state.params, eval_batch, run.rng)
                metrics = {**metrics, **{f"eval_{k}": v for k, v in eval_metrics.items()}}
            if current_step % config.log_every == 0:
                writer.write(current_step, metrics)
            if ckpt.should_stop(current_step):
                ckpt.save(current_step, train_state, data_state, force=True)
                logging.warning("stopping at step %d after a preemption request", current_step)
                break
            ckpt.save(current_step, train_state, data_state)
            time.sleep(config.step_sleep_s)
        else:
            ckpt.save(current_step, train_state, data_state, force=True)
        ckpt.wait_until_finished()
        ckpt.close()
        writer.close()
    return train_state


def main(argv):
    del argv
    logging.getLogger().setLevel(logging.INFO)
    train(FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
    config_flags.DEFINE_config_dict("config", get_config())
    flags.DEFINE_string("workdir", None, "run directory", required=True)
    app.run(main)
