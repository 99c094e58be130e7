"""Helpers shared by the stage-1 and stage-2 losses: shape checks and NaN-safe masked means.

Every loss in ``rmjax.losses`` reduces a per-element loss with a boolean mask or a float
weight. ``masked_mean`` / ``weighted_mean`` return exactly 0 (with zero, finite gradients)
when nothing is selected, instead of 0/0 = NaN.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp


def check_shape(name: str, array, expected: Sequence[int | None]) -> None:
    """Raises ValueError naming ``name`` unless ``array.shape`` matches ``expected``.

    ``None`` in ``expected`` matches any size. Shapes are static under ``jax.jit``, so this
    check runs at trace time and costs nothing at run time.
    """
    shape = tuple(jnp.shape(array))
    expected = tuple(expected)
    if len(shape) != len(expected) or any(
        want is not None and got != want for got, want in zip(shape, expected)
    ):
        pretty = tuple("*" if want is None else want for want in expected)
        raise ValueError(f"{name}: expected shape {pretty}, got {shape}")


def check_bool(name: str, array) -> None:
    """Raises ValueError unless ``array`` is boolean (masks must not be silently 0/1 floats)."""
    if jnp.asarray(array).dtype != jnp.bool_:
        raise ValueError(f"{name}: expected a bool mask, got dtype {jnp.asarray(array).dtype}")


def weighted_mean(values: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
    """sum(w * v) / sum(w), and 0 where sum(w) == 0; ``weights`` broadcast to ``values``.

    Elements with zero weight are replaced by 0 before the product, so a non-finite value
    there (e.g. from garbage at a padded position) never reaches the result or its gradient.
    """
    weights = jnp.broadcast_to(weights.astype(jnp.float32), values.shape)
    safe_values = jnp.where(weights > 0, values, 0.0)
    total_weight = jnp.sum(weights)
    return jnp.sum(weights * safe_values) / jnp.where(total_weight > 0, total_weight, 1.0)


def masked_mean(values: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Mean of ``values`` over the True entries of ``mask`` (broadcast); 0 if there are none."""
    return weighted_mean(values, mask.astype(jnp.float32))
