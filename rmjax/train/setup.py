"""What every training run builds before its loop: mesh, optimizer, state and batch shardings.

    mesh = setup.make_mesh(config.mesh, config.num_devices)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        run = setup.make_setup(init_params, rng, config.optim, config.total_steps, mesh, rules)
        run.abstract_state()           # the restore target of a checkpoint
        run.train_step(loss_fn)        # jitted, state donated
        run.eval_step(loss_fn)         # jitted (params, batch, rng) -> metrics

``init_params(rng)`` returns the boxed params (``nn.with_logical_partitioning``); only its
shapes are traced here (``jax.eval_shape``), nothing is allocated.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax

from rmjax import sharding
from rmjax.train import optim, state, step


@dataclasses.dataclass(frozen=True)
class Setup:
    """Mesh, rules, optimizer and the shardings of the state and of a batch."""

    mesh: jax.sharding.Mesh
    rules: tuple
    optimizer: optim.Optimizer
    abstract_params: Any
    shardings: state.TrainState
    batch_sharding: jax.sharding.NamedSharding

    def abstract_state(self) -> state.TrainState:
        """``ShapeDtypeStruct``s (with shardings) of the whole TrainState."""
        return state.abstract_train_state(self.abstract_params, self.optimizer.tx, self.shardings)

    def train_step(self, loss_fn: step.LossFn):
        return step.make_train_step(loss_fn, self.optimizer, self.shardings, self.batch_sharding)

    def eval_step(self, loss_fn: step.LossFn):
        return step.make_eval_step(loss_fn, self.shardings, self.batch_sharding)


def make_mesh(mesh_config: Mapping[str, int], num_devices: int = 0) -> jax.sharding.Mesh:
    """The (data, fsdp, tensor) mesh over the first ``num_devices`` devices (0: all)."""
    devices = jax.devices()[:num_devices] if num_devices else jax.devices()
    return sharding.make_mesh(dict(mesh_config), devices=devices)


def make_setup(init_params: Callable[[jax.Array], Any], rng: jax.Array, optim_config, total_steps: int,
               mesh: jax.sharding.Mesh, rules) -> Setup:
    """Abstract params of ``init_params(rng)`` -> optimizer (``config.optim``) -> shardings."""
    abstract_params = jax.eval_shape(init_params, rng)
    optimizer = optim.make_optimizer(optim_config, abstract_params, total_steps)
    return Setup(mesh=mesh, rules=rules, optimizer=optimizer, abstract_params=abstract_params,
                 shardings=state.state_shardings(abstract_params, optimizer.tx, mesh, rules),
                 batch_sharding=step.batch_sharding(mesh, rules))
