"""Stage-1 (predictive pre-training) losses, paper equations 4-6.

    l_feat(y_hat, y) = |LN(y_hat) - LN(y)|_1 / d            (eq. 4, LN without affine)
    L_future = l_feat averaged over valid tokens of the target cameras and examples
    L_inv    = Huber(a_hat, a) averaged over valid command entries
    L_mask   = l_feat averaged over the masked present-frame locations only
    L_pre    = L_future + lambda_inv L_inv + lambda_mask L_mask   (eq. 6)

Averaging order: every token-level loss here is ONE global masked mean over all valid
(example, camera, token) triples, so an example with more valid tokens weighs more. This is
the plain reading of "averaging over valid spatial tokens, target cameras and training
examples", keeps the loss independent of how the batch is split over devices (a sum and a
count, both reduced globally), and equals the per-example mean whenever every example has
the same number of valid tokens (the usual case: fixed resolution, all cameras present).

All functions are pure, jit-able and computed in float32 whatever the input dtype; they return
0 with zero (finite) gradients when the mask selects nothing.
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import optax

from rmjax.losses.common import check_bool, check_shape, masked_mean

# Keys of the ``terms`` dict of ``pretrain_objective`` and the metric names they produce.
FUTURE, INVERSE, MASKED = "future", "inv", "mask"


def layer_norm_no_affine(x: jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
    """(x - mean) / sqrt(var + eps) over the last axis, no scale or bias.

    x: [..., D] any float dtype -> [..., D] float32.
    """
    x = x.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps)


def feature_distance(pred: jnp.ndarray, target: jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
    """l_feat per token (eq. 4): mean_d |LN(pred) - LN(stop_gradient(target))|.

    pred, target: [..., D]  ->  [...] float32. The target never receives a gradient.
    """
    target = jax.lax.stop_gradient(target)
    diff = layer_norm_no_affine(pred, eps) - layer_norm_no_affine(target, eps)
    return jnp.mean(jnp.abs(diff), axis=-1)


def feature_prediction_loss(
    pred: jnp.ndarray, target: jnp.ndarray, valid: jnp.ndarray, eps: float = 1e-6
) -> jnp.ndarray:
    """L_future: l_feat averaged over the valid target tokens (global masked mean).

    pred:   [B, C, N, D] predicted E_0 tokens of o_{t+tau} (C target cameras, N tokens each)
    target: [B, C, N, D] E_0(o_{t+tau}); stop_gradient is applied here
    valid:  [B, C, N] bool, False at padded tokens / missing cameras
    Returns a float32 scalar. Any number of leading axes works as long as
    ``valid.shape == pred.shape[:-1]``.
    """
    check_shape("feature_prediction_loss: target", target, pred.shape)
    check_shape("feature_prediction_loss: valid", valid, pred.shape[:-1])
    check_bool("feature_prediction_loss: valid", valid)
    return masked_mean(feature_distance(pred, target, eps), valid)


def masked_prediction_loss(
    pred: jnp.ndarray, target: jnp.ndarray, token_mask: jnp.ndarray, eps: float = 1e-6
) -> jnp.ndarray:
    """L_mask: l_feat only at the masked present-frame locations.

    pred:       [B, C, N, D] decoder predictions of E_0(o_t) at every location (only the
                masked ones count)
    target:     [B, C, N, D] E_0 of the unmasked o_t; stop_gradient is applied here
    token_mask: [B, C, N] bool, True where the patch was replaced by the mask token (and is a
                real, unpadded token)
    """
    check_shape("masked_prediction_loss: target", target, pred.shape)
    check_shape("masked_prediction_loss: token_mask", token_mask, pred.shape[:-1])
    check_bool("masked_prediction_loss: token_mask", token_mask)
    return masked_mean(feature_distance(pred, target, eps), token_mask)


def inverse_dynamics_loss(
    pred_actions: jnp.ndarray, actions: jnp.ndarray, valid: jnp.ndarray, delta: float = 1.0
) -> jnp.ndarray:
    """L_inv: Huber(pred - actions) averaged over valid command entries.

    pred_actions: [B, T, A] I_omega(z_{t+tau} - z_t, tau) for the T = tau steps
    actions:      [B, T, A] recorded commands a_{t:t+tau}
    valid:        [B, T] bool (per timestep, broadcast over A) or [B, T, A] bool (per entry)
    Huber: 0.5 x^2 for |x| <= delta, delta (|x| - delta / 2) beyond. The mean is over
    valid entries, i.e. sum / (number of valid timesteps * A) for a per-timestep mask.
    """
    check_shape("inverse_dynamics_loss: actions", actions, pred_actions.shape)
    check_bool("inverse_dynamics_loss: valid", valid)
    if valid.shape == pred_actions.shape[:-1]:
        valid = valid[..., None]
    else:
        check_shape("inverse_dynamics_loss: valid", valid, pred_actions.shape)
    per_entry = optax.huber_loss(
        pred_actions.astype(jnp.float32), actions.astype(jnp.float32), delta=delta
    )
    return masked_mean(per_entry, valid)


def pretrain_objective(
    terms: Mapping[str, jnp.ndarray], lambda_inv: float, lambda_mask: float
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """L_pre = L_future + lambda_inv L_inv + lambda_mask L_mask (eq. 6).

    terms: {"future": L_future, "inv": L_inv, "mask": L_mask} scalars, a non-empty subset:
           an objective left out is disabled (its lambda is then ignored), e.g. {"mask"} alone
           is the generic visual pre-training.
    Returns (total, metrics) with metrics {"loss", "loss_future", "loss_inv", "loss_mask"}
    (only the terms given), ready for metrics.jsonl.
    """
    unknown = set(terms) - {FUTURE, INVERSE, MASKED}
    if unknown:
        raise ValueError(
            f"pretrain_objective: unknown terms {sorted(unknown)}; "
            f"expected keys among {[FUTURE, INVERSE, MASKED]}"
        )
    if not terms:
        raise ValueError("pretrain_objective: terms is empty; give at least one of "
                         f"{[FUTURE, INVERSE, MASKED]}")
    weights = {FUTURE: 1.0, INVERSE: lambda_inv, MASKED: lambda_mask}
    total = sum(weights[name] * terms[name] for name in (FUTURE, INVERSE, MASKED) if name in terms)
    metrics = {"loss": total}
    metrics.update({f"loss_{name}": value for name, value in terms.items()})
    return total, metrics
