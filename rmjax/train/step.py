"""The jitted train and eval steps, and turning host batches into global arrays.

``loss_fn(params, batch, rng) -> (loss, metrics)`` is the only model-specific piece; the
steps are shared by both stages. Frozen parameters enter ``loss_fn`` under
``jax.lax.stop_gradient``, so their gradients are exactly zero (and XLA prunes their
backward pass); only trainable leaves are updated, frozen ones come back bit-identical.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec

from rmjax import sharding
from rmjax.train.optim import Optimizer
from rmjax.train.state import TrainState

# The train step's metric that is 1.0 when every other metric of the step is finite.
FINITE_METRIC = "finite"

LossFn = Callable[[Any, Any, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


def batch_sharding(mesh, rules=None) -> NamedSharding:
    """Leading (batch) axis split as the rules map ``act_batch`` (default over data x fsdp)."""
    return sharding.logical_to_sharding(PartitionSpec("act_batch"), mesh, rules)


def shard_batch(batch, sharding_of_batch: NamedSharding):
    """Host batch (this process's rows) -> global ``jax.Array``s laid out by ``sharding_of_batch``.

    Args:
      batch: tree of arrays ``[B_local, ...]``; B_local = global batch / process count.
      sharding_of_batch: from ``batch_sharding``.
    """
    local_shards = local_batch_shards(sharding_of_batch)

    def to_global(path, leaf):
        leaf = np.asarray(leaf)
        if leaf.dtype.kind in "OUS":
            raise ValueError(
                f"batch[{sharding.path_str(path)!r}] has dtype {leaf.dtype}: only numeric arrays "
                "can go to devices (tokenize strings in the input pipeline)"
            )
        if leaf.ndim == 0 or leaf.shape[0] % local_shards:
            raise ValueError(
                f"batch[{sharding.path_str(path)!r}] has shape {leaf.shape}: its leading (batch) "
                f"axis must be divisible by the {local_shards} batch shards of this process"
            )
        return jax.make_array_from_process_local_data(sharding_of_batch, leaf)

    return jax.tree_util.tree_map_with_path(to_global, batch)


def local_batch_shards(sharding_of_batch: NamedSharding) -> int:
    """Shards of the batch axis on this process (a host batch's rows must divide by it)."""
    mesh_shape = sharding_of_batch.mesh.shape
    num_shards = int(np.prod([mesh_shape[axis] for axis in _batch_axes(sharding_of_batch)]))
    return max(1, num_shards // jax.process_count())


def _batch_axes(sharding_of_batch: NamedSharding) -> tuple[str, ...]:
    spec = sharding_of_batch.spec
    first = spec[0] if len(spec) else None
    if first is None:
        return ()
    return (first,) if isinstance(first, str) else tuple(first)


def value_and_trainable_grad(loss_fn: LossFn, params, trainable_mask, batch, rng):
    """``((loss, metrics), grads)`` with frozen leaves under ``stop_gradient`` (grad exactly 0)."""

    def loss_of_params(params):
        params = jax.tree.map(
            lambda leaf, trains: leaf if trains else jax.lax.stop_gradient(leaf), params, trainable_mask
        )
        return loss_fn(params, batch, rng)

    return jax.value_and_grad(loss_of_params, has_aux=True)(params)


def _trainable_leaves(tree, trainable_mask) -> list:
    leaves, trains = jax.tree.leaves(tree), jax.tree.leaves(trainable_mask)
    return [leaf for leaf, trained in zip(leaves, trains) if trained]


def make_train_step(
    loss_fn: LossFn,
    optimizer: Optimizer,
    state_shardings: TrainState,
    batch_sharding: NamedSharding,
):
    """A jitted ``(state, batch) -> (state, metrics)`` with explicit shardings, state donated.

    ``metrics`` holds ``loss_fn``'s metrics plus ``loss``, ``grad_norm`` (global norm of the
    trainable gradients, before clipping), ``learning_rate`` (of this update) and ``finite``
    (1.0 when every other metric is finite), replicated. A non-finite step applies no update:
    params and optimizer state come back unchanged (only ``step`` and ``rng`` advance), so a
    NaN never enters the state; the loop decides whether to stop or to skip on (``finite``).
    """

    def train_step(state: TrainState, batch):
        rng, step_rng = jax.random.split(state.rng)
        (loss, metrics), grads = value_and_trainable_grad(
            loss_fn, state.params, optimizer.trainable_mask, batch, step_rng
        )
        updates, opt_state = optimizer.tx.update(grads, state.opt_state, state.params)
        params = jax.tree.map(
            lambda param, update, trains: optax.apply_updates(param, update) if trains else param,
            state.params,
            updates,
            optimizer.trainable_mask,
        )
        metrics = {
            **metrics,
            "loss": loss,
            "grad_norm": optax.tree.norm(_trainable_leaves(grads, optimizer.trainable_mask)),
            "learning_rate": optimizer.schedule(state.step),
        }
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(value)) for value in metrics.values()]))
        updated = state.replace(step=state.step + 1, params=params, opt_state=opt_state, rng=rng)
        unchanged = state.replace(step=state.step + 1, rng=rng)
        new_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), updated, unchanged)
        return new_state, {**metrics, FINITE_METRIC: finite.astype(jnp.float32)}

    return jax.jit(
        train_step,
        in_shardings=(state_shardings, batch_sharding),
        out_shardings=(state_shardings, sharding.replicated(batch_sharding.mesh)),
        donate_argnums=(0,),
    )


def make_eval_step(loss_fn: LossFn, state_shardings: TrainState, batch_sharding: NamedSharding):
    """A jitted ``(params, batch, rng) -> metrics`` (no gradients); metrics include ``loss``."""
    replicated = sharding.replicated(batch_sharding.mesh)

    def eval_step(params, batch, rng):
        loss, metrics = loss_fn(params, batch, rng)
        return {**metrics, "loss": loss}

    return jax.jit(
        eval_step,
        in_shardings=(state_shardings.params, batch_sharding, replicated),
        out_shardings=replicated,
    )


def mean_eval_metrics(eval_step, params, batches, rng, prefix: str, place: Callable[[Any], Any] | None = None
                      ) -> dict:
    """``{prefix + name: mean}`` of ``eval_step(params, batch, rng)`` over ``batches``.

    ``batches``: any iterable, read once; already sharded, or host batches that ``place`` (e.g.
    ``shard_batch`` for a sharding) puts on the devices one at a time: each is placed only
    after the previous step has finished, so one batch is on the devices at a time, however
    many are evaluated. The sums run in batch order either way (the same numbers)."""
    totals: dict = {}
    count, previous = 0, None
    for batch in batches:
        if place is not None:
            jax.block_until_ready(previous)  # the previous step's batch is freed before this one is placed
            batch = place(batch)
        previous = eval_step(params, batch, rng)
        del batch
        for name, value in previous.items():
            totals[name] = totals.get(name, 0.0) + value
        count += 1
    if not count:
        raise ValueError("mean_eval_metrics: no evaluation batches")
    return {f"{prefix}{name}": value / count for name, value in totals.items()}
