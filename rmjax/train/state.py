"""The train state (step, params, optimizer state, RNG) and its shardings on a mesh.

Parameter shardings come from the params' logical partitioning (``nn.Partitioned`` boxes
from ``nn.with_logical_partitioning``) through the rules table of ``rmjax.sharding``; the
optimizer state is sharded like the parameters it tracks (Adam moments live with their
parameter's shards), its other leaves (counts) are replicated.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from rmjax import sharding
from rmjax.tree import unboxed


@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs besides the data position.

    Attributes:
      step: [] int32, number of optimizer updates applied so far.
      params: the (unboxed) parameter tree.
      opt_state: the optax state; frozen parameters have no moments (``MaskedNode``).
      rng: [2] uint32 raw PRNG key, split once per train step.
    """

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array

    @classmethod
    def create(cls, params, tx: optax.GradientTransformation, rng: jax.Array) -> "TrainState":
        """A step-0 state for ``params`` (unboxed). Call inside ``jax.jit`` to place shards."""
        return cls(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rng=rng)


def state_shardings(abstract_params, tx: optax.GradientTransformation, mesh, rules=None):
    """Derives the ``NamedSharding`` of every leaf of the ``TrainState``.

    Args:
      abstract_params: the params tree with ``nn.Partitioned`` leaves (e.g. from
        ``jax.eval_shape(model.init, ...)["params"]``); unnamed leaves are replicated.
      tx: the optimizer (its state structure is traced abstractly, nothing is allocated).
      mesh: the device mesh (``rmjax.sharding.make_mesh``).
      rules: logical-axis rules table (default ``rmjax.sharding.DEFAULT_RULES``).
    Returns:
      A ``TrainState`` whose leaves are ``NamedSharding``s.
    """
    params_shardings = sharding.param_shardings(abstract_params, mesh, rules)
    replicated = sharding.replicated(mesh)
    abstract_opt_state = jax.eval_shape(tx.init, unboxed(abstract_params))
    opt_shardings = optax.tree_map_params(
        tx,
        # Frozen leaves hold an empty ``MaskedNode`` (no moments): keep it as it is.
        lambda moment, param_sharding: (
            moment if isinstance(moment, optax.MaskedNode) else param_sharding
        ),
        abstract_opt_state,
        params_shardings,
        transform_non_params=lambda _: replicated,
        is_leaf=lambda leaf: isinstance(leaf, optax.MaskedNode),
    )
    return TrainState(
        step=replicated, params=params_shardings, opt_state=opt_shardings, rng=replicated
    )


def init_train_state(
    init_params: Callable[[jax.Array], Any],
    tx: optax.GradientTransformation,
    rng: jax.Array,
    shardings: TrainState,
) -> TrainState:
    """Initialises params and optimizer state directly into their shards (no host copy).

    Args:
      init_params: ``rng -> params`` (boxed or unboxed), e.g.
        ``lambda r: model.init(r, *example)["params"]``.
      tx: the optimizer.
      rng: [2] uint32 key; split into the params key and the state's training key.
      shardings: from ``state_shardings``.
    """

    def init(rng):
        params_rng, train_rng = jax.random.split(rng)
        return TrainState.create(nn.meta.unbox(init_params(params_rng)), tx, train_rng)

    return jax.jit(init, in_shardings=shardings.rng, out_shardings=shardings)(rng)


def train_state_from_params(
    params, tx: optax.GradientTransformation, rng: jax.Array, shardings: TrainState
) -> TrainState:
    """A step-0 state around given params (e.g. a converted Qwen3-VL checkpoint).

    Host (NumPy) leaves are placed shard by shard with ``jax.make_array_from_callback``, so
    each process only transfers its own shards and no device ever holds a full copy.
    """

    def place(leaf, leaf_sharding):
        if isinstance(leaf, jax.Array):
            return leaf
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, leaf_sharding, lambda index: host[index])

    params = jax.tree.map(place, params, shardings.params)
    return jax.jit(
        lambda params, rng: TrainState.create(params, tx, rng),
        in_shardings=(shardings.params, shardings.rng),
        out_shardings=shardings,
    )(params, rng)


def abstract_train_state(
    abstract_params, tx: optax.GradientTransformation, shardings: TrainState
) -> TrainState:
    """The restore target of a checkpoint: ``ShapeDtypeStruct``s carrying their shardings.

    Args:
      abstract_params: params with ``nn.Partitioned`` leaves, as for ``state_shardings``.
      tx: the optimizer.
      shardings: from ``state_shardings``.
    """
    abstract_state = jax.eval_shape(
        lambda params: TrainState.create(params, tx, jax.random.PRNGKey(0)),
        unboxed(abstract_params),
    )
    return jax.tree.map(
        lambda leaf, leaf_sharding: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=leaf_sharding),
        abstract_state,
        shardings,
    )
