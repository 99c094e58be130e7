"""A toy model trained by the real loop (``rmjax.train.loop``): the machinery tests' fixture.

The tests import ``get_config``, ``make_mesh``, ``build``, ``toy_batch``, ``make_loss_fn`` and
``train``, and also run this file as a subprocess (to kill it). Run by hand:

    OMP_NUM_THREADS=1 python tests/toy_run.py --workdir=/tmp/toy \
        --config.total_steps=12 --config.checkpoint_every=4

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

if __package__ in (None, ""):  # run as a script: make `rmjax` importable from the checkout
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from rmjax import sharding  # noqa: E402
from rmjax.train import distributed, loop, setup, state, step  # noqa: E402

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
    config.checkpoint_every = 4
    config.keep_checkpoints = 2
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


class ToyData:
    """``toy_batch(0), toy_batch(1), ...`` with the position ``{"next_batch": i}``."""

    def __init__(self, batch_size: int, seed: int):
        self.batch_size, self.seed, self.next_batch = batch_size, seed, 0

    def __next__(self):
        batch = toy_batch(self.next_batch, self.batch_size, self.seed)
        self.next_batch += 1
        return batch

    def get_state(self) -> dict:
        return {"next_batch": self.next_batch}

    def set_state(self, data_state: dict) -> None:
        self.next_batch = int(data_state["next_batch"])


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
class Toy:
    """The toy model, its ``init_params(rng)``, the seed's key and the training set-up."""

    model: ToyMLP
    init_params: Callable
    rng: jax.Array
    run: setup.Setup


def make_mesh(config: ml_collections.ConfigDict) -> jax.sharding.Mesh:
    return setup.make_mesh(config.mesh, config.num_devices)


def build(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh) -> Toy:
    """Model and set-up; call under ``jax.set_mesh(mesh)`` + logical rules."""
    model = ToyMLP(hidden=config.hidden, dropout=config.dropout)
    example = toy_batch(0, config.batch_size, config.seed)

    def init_params(rng):
        return model.init(rng, example["inputs"], train=False)["params"]

    rng = jax.random.PRNGKey(config.seed)
    run = setup.make_setup(init_params, rng, config.optim, config.total_steps, mesh,
                           sharding.rules_from_config(config.sharding_rules))
    return Toy(model, init_params, rng, run)


def train(config: ml_collections.ConfigDict, workdir: str) -> state.TrainState:
    """``rmjax.train.loop.train`` on the toy, resuming from ``workdir``; returns the final state."""
    distributed.maybe_initialize_distributed()
    mesh = make_mesh(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(sharding.rules_from_config(config.sharding_rules)):
        toy = build(config, mesh)
        eval_step = toy.run.eval_step(make_loss_fn(toy.model, train=False))
        eval_batch = step.shard_batch(toy_batch(0, config.batch_size, config.seed, held_out=True),
                                            toy.run.batch_sharding)
        result = loop.train(
            workdir, toy.run, loop.LoopConfig.from_config(config),
            loss_fn=make_loss_fn(toy.model, train=True), data=ToyData(config.batch_size, config.seed),
            init_state=lambda: state.init_train_state(toy.init_params, toy.run.optimizer.tx, toy.rng,
                                                      toy.run.shardings),
            evaluate=lambda params: {f"eval_{name}": value
                                     for name, value in eval_step(params, eval_batch, toy.rng).items()},
            after_step=lambda *_: time.sleep(config.step_sleep_s),
        )
    return result.state


def main(argv):
    del argv
    logging.getLogger().setLevel(logging.INFO)
    train(FLAGS.config, FLAGS.workdir)


FLAGS = flags.FLAGS

if __name__ == "__main__":
    config_flags.DEFINE_config_dict("config", get_config())
    flags.DEFINE_string("workdir", None, "run directory", required=True)
    app.run(main)
