"""Stage-2 (Temporal SFT) losses of the causal monitor, paper equations 10-13.

    L_sup     = lambda_phase L_phase + lambda_fail L_fail + lambda_comp L_comp      (eq. 10)
    L_within  = MS-TCN truncated smoothing of the phase log-probabilities          (eq. 11)
    L_overlap = symmetric KL of phase + beta (p_fail^a - p_fail^b)^2 on shared steps (eq. 12)
    L_mon     = L_sup + lambda_within L_within + lambda_overlap L_overlap           (eq. 13)

Shapes (one window of H readouts per row; K phases):
    phase_logits [B, H, K], fail_logits [B, H], comp_logits [B, H]   (model outputs)
    phase [B, H] int in [0, K) where labelled, failure / completion [B, H] in {0, 1}
    label_mask [B, H] bool (step carries labels), pad_mask [B, H] bool (False at padded steps
    before the episode start). A readout is supervised iff label_mask & pad_mask.

Every term is one weighted mean over the whole batch, sum(w * l) / sum(w), so it does not
depend on how the batch is split over devices; it is 0 (with finite, zero gradients) when
nothing is selected. Everything is computed in float32. Label values at labelled steps
cannot be checked under jit: an out-of-range phase index there gives a wrong loss, so the
data pipeline must guarantee 0 <= phase < K (``rmjax.data.schema.PHASES``).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import jax
import jax.numpy as jnp

from rmjax.config_dataclass import DictConfig
from rmjax.losses.common import check_bool, check_shape, masked_mean, weighted_mean

# Model-output and batch keys read by ``monitor_objective``.
PHASE_LOGITS, FAIL_LOGITS, COMP_LOGITS = "phase_logits", "fail_logits", "comp_logits"
PHASE, FAILURE, COMPLETION = "phase", "failure", "completion"  # = schema.LABEL_KEYS
LABEL_MASK, PAD_MASK = "label_mask", "pad_mask"
OVERLAP_PARTNER = "overlap_partner"              # [B] int: row of the paired window b
OVERLAP_INDEX = "overlap_index"                  # [B, O] int: shared step u, index in this window
OVERLAP_PARTNER_INDEX = "overlap_partner_index"  # [B, O] int: the same step's index in window b
OVERLAP_MASK = "overlap_mask"                    # [B, O] bool: entry is a real shared step


@dataclasses.dataclass(frozen=True)
class MonitorLossWeights(DictConfig):
    """Weights of L_mon. The paper gives no values; the defaults below are ours.

    lambda_phase, lambda_fail, lambda_comp: eq. 10 coefficients (1, 1, 1).
    context_weight: weight of the earlier (j < H-1) phase AND failure readouts; the final
        readout always has weight 1 (default 0.5: "a smaller context weight").
    comp_context_weight: weight of the earlier completion readouts. The paper only mentions
        down-weighting phase and failure, so completion keeps full weight by default (1.0).
    fail_pos_weight: multiplies the positive term of the failure BCE, like torch's
        ``BCEWithLogitsLoss(pos_weight=...)`` (default 2.0; failures are rare).
    phase_class_weights: optional per-class CE weights, length K (None = uniform). As in
        torch's weighted CE the mean is normalised by the summed weights.
    lambda_within, kappa: L_within coefficient and truncation threshold; MS-TCN's values
        (0.15, 4.0).
    lambda_overlap, beta: L_overlap coefficient (0.1) and its failure-term weight (1.0).
    pointwise: Pointwise SFT ablation: only the final readout is supervised and the
        consistency terms are left out of the objective (still reported as metrics).
    """

    lambda_phase: float = 1.0
    lambda_fail: float = 1.0
    lambda_comp: float = 1.0
    context_weight: float = 0.5
    comp_context_weight: float = 1.0
    fail_pos_weight: float = 2.0
    phase_class_weights: tuple[float, ...] | None = None
    lambda_within: float = 0.15
    kappa: float = 4.0
    lambda_overlap: float = 0.1
    beta: float = 1.0
    pointwise: bool = False

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, float | int) and not isinstance(value, bool) and value < 0:
                raise ValueError(f"MonitorLossWeights.{field.name} must be >= 0, got {value}")
        if self.kappa <= 0:
            raise ValueError(f"MonitorLossWeights.kappa must be > 0, got {self.kappa}")
        if self.phase_class_weights is not None:
            class_weights = tuple(float(w) for w in self.phase_class_weights)
            if any(w < 0 for w in class_weights) or not any(w > 0 for w in class_weights):
                raise ValueError(
                    "MonitorLossWeights.phase_class_weights must be >= 0 and not all 0, "
                    f"got {class_weights}"
                )
            object.__setattr__(self, "phase_class_weights", class_weights)


def readout_weights(
    label_mask: jnp.ndarray, pad_mask: jnp.ndarray, context_weight: float, pointwise: bool = False
) -> jnp.ndarray:
    """Position weights of the supervised readouts. [B, H] bool x2 -> [B, H] float32.

    1 at the final readout (index H-1), ``context_weight`` before it (0 if ``pointwise``),
    and 0 wherever the step is unlabelled or padded.
    """
    check_shape("readout_weights: pad_mask", pad_mask, label_mask.shape)
    check_bool("readout_weights: label_mask", label_mask)
    check_bool("readout_weights: pad_mask", pad_mask)
    num_steps = label_mask.shape[-1]
    earlier = 0.0 if pointwise else context_weight
    position = jnp.full((num_steps,), earlier, jnp.float32).at[-1].set(1.0)
    return position * (label_mask & pad_mask)


def phase_cross_entropy(
    phase_logits: jnp.ndarray,
    phase: jnp.ndarray,
    weights: jnp.ndarray,
    class_weights: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Weighted CE: sum(w * cw[y] * nll) / sum(w * cw[y]).

    phase_logits [B, H, K], phase [B, H] int, weights [B, H] float, class_weights [K] or None.
    """
    batch, steps, num_phases = phase_logits.shape
    check_shape("phase_cross_entropy: phase", phase, (batch, steps))
    check_shape("phase_cross_entropy: weights", weights, (batch, steps))
    if not jnp.issubdtype(jnp.asarray(phase).dtype, jnp.integer):
        raise ValueError(f"phase_cross_entropy: phase must be integer, got {phase.dtype}")
    # Unsupervised steps may hold any value; gather at index 0 there so nothing is out of range.
    safe_phase = jnp.where(weights > 0, phase, 0)
    log_probs = jax.nn.log_softmax(phase_logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(log_probs, safe_phase[..., None], axis=-1)[..., 0]
    if class_weights is not None:
        class_weights = jnp.asarray(class_weights, jnp.float32)
        check_shape("phase_cross_entropy: class_weights", class_weights, (num_phases,))
        weights = weights * class_weights[safe_phase]
    return weighted_mean(nll, weights)


def binary_cross_entropy(
    logits: jnp.ndarray, targets: jnp.ndarray, weights: jnp.ndarray, pos_weight: float = 1.0
) -> jnp.ndarray:
    """Weighted BCE-with-logits: sum(w * l) / sum(w), l = -[pw y log s(x) + (1-y) log(1-s(x))].

    logits [B, H], targets [B, H] in [0, 1], weights [B, H]. ``pos_weight`` is torch's
    BCEWithLogitsLoss pos_weight (inside l, not in the normaliser).
    """
    check_shape("binary_cross_entropy: targets", targets, logits.shape)
    check_shape("binary_cross_entropy: weights", weights, logits.shape)
    logits = logits.astype(jnp.float32)
    targets = targets.astype(jnp.float32)
    per_step = pos_weight * targets * jax.nn.softplus(-logits) + (1 - targets) * jax.nn.softplus(
        logits
    )
    return weighted_mean(per_step, weights)


def supervised_loss(
    phase_logits: jnp.ndarray,
    fail_logits: jnp.ndarray,
    comp_logits: jnp.ndarray,
    phase: jnp.ndarray,
    failure: jnp.ndarray,
    completion: jnp.ndarray,
    label_mask: jnp.ndarray,
    pad_mask: jnp.ndarray,
    weights: MonitorLossWeights = MonitorLossWeights(),
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """L_sup (eq. 10) with position, class and positive-failure weights; shapes as above.

    Returns (L_sup, {"loss_phase", "loss_fail", "loss_comp"}).
    """
    batch, steps, _ = phase_logits.shape
    for name, array in (("fail_logits", fail_logits), ("comp_logits", comp_logits),
                        ("label_mask", label_mask), ("pad_mask", pad_mask)):
        check_shape(f"supervised_loss: {name}", array, (batch, steps))
    phase_fail_weights = readout_weights(label_mask, pad_mask, weights.context_weight,
                                         weights.pointwise)
    comp_weights = readout_weights(label_mask, pad_mask, weights.comp_context_weight,
                                   weights.pointwise)
    terms = {
        "loss_phase": phase_cross_entropy(phase_logits, phase, phase_fail_weights,
                                          weights.phase_class_weights),
        "loss_fail": binary_cross_entropy(fail_logits, failure, phase_fail_weights,
                                          weights.fail_pos_weight),
        "loss_comp": binary_cross_entropy(comp_logits, completion, comp_weights),
    }
    total = (weights.lambda_phase * terms["loss_phase"]
             + weights.lambda_fail * terms["loss_fail"]
             + weights.lambda_comp * terms["loss_comp"])
    return total, terms


def within_window_loss(
    phase_logits: jnp.ndarray, label_mask: jnp.ndarray, pad_mask: jnp.ndarray, kappa: float
) -> jnp.ndarray:
    """L_within (eq. 11): mean over pairs A and classes of min(Delta^2, kappa^2).

    Delta_{j,c} = log p_{j,c} - stop_gradient(log p_{j-1,c}): as in MS-TCN the earlier frame
    is detached, so each pair pulls only the later readout towards the earlier one.
    A = pairs (j-1, j) of adjacent steps that are both labelled and unpadded, over the batch.
    phase_logits [B, H, K], label_mask / pad_mask [B, H] bool -> scalar.
    """
    check_shape("within_window_loss: label_mask", label_mask, phase_logits.shape[:-1])
    check_shape("within_window_loss: pad_mask", pad_mask, phase_logits.shape[:-1])
    check_bool("within_window_loss: label_mask", label_mask)
    check_bool("within_window_loss: pad_mask", pad_mask)
    log_probs = jax.nn.log_softmax(phase_logits.astype(jnp.float32), axis=-1)
    delta = log_probs[:, 1:] - jax.lax.stop_gradient(log_probs[:, :-1])   # [B, H-1, K]
    truncated = jnp.minimum(jnp.square(delta), kappa**2)
    supervised = label_mask & pad_mask
    pairs = supervised[:, 1:] & supervised[:, :-1]                       # [B, H-1]
    return masked_mean(jnp.mean(truncated, axis=-1), pairs)


def overlap_loss(
    phase_logits_a: jnp.ndarray,
    fail_logits_a: jnp.ndarray,
    phase_logits_b: jnp.ndarray,
    fail_logits_b: jnp.ndarray,
    index_a: jnp.ndarray,
    index_b: jnp.ndarray,
    overlap_mask: jnp.ndarray,
    beta: float,
) -> jnp.ndarray:
    """L_overlap (eq. 12) between paired windows a and b of the same episode.

    phase_logits_a/_b [B, H, K], fail_logits_a/_b [B, H]; row i of a is paired with row i
    of b. Shared timestamp o of row i sits at index_a[i, o] in window a and index_b[i, o]
    in window b (both [B, O] int in [0, H)); overlap_mask [B, O] bool marks real entries.
    Per shared step: 0.5 KL(p^a || p^b) + 0.5 KL(p^b || p^a) + beta (p_fail^a - p_fail^b)^2,
    averaged over all real entries of the batch. Both windows receive gradients.
    """
    batch, steps, num_phases = phase_logits_a.shape
    check_shape("overlap_loss: phase_logits_b", phase_logits_b, (batch, None, num_phases))
    check_shape("overlap_loss: fail_logits_a", fail_logits_a, (batch, steps))
    check_shape("overlap_loss: fail_logits_b", fail_logits_b, phase_logits_b.shape[:-1])
    check_shape("overlap_loss: index_a", index_a, (batch, None))
    check_shape("overlap_loss: index_b", index_b, index_a.shape)
    check_shape("overlap_loss: overlap_mask", overlap_mask, index_a.shape)
    check_bool("overlap_loss: overlap_mask", overlap_mask)

    def gather(phase_logits, fail_logits, index):
        index = jnp.where(overlap_mask, index, 0)   # padding entries may hold any index
        log_probs = jax.nn.log_softmax(phase_logits.astype(jnp.float32), axis=-1)
        log_probs = jnp.take_along_axis(log_probs, index[..., None], axis=1)      # [B, O, K]
        p_fail = jax.nn.sigmoid(jnp.take_along_axis(fail_logits.astype(jnp.float32), index,
                                                    axis=1))                       # [B, O]
        return log_probs, p_fail

    log_p_a, fail_a = gather(phase_logits_a, fail_logits_a, index_a)
    log_p_b, fail_b = gather(phase_logits_b, fail_logits_b, index_b)
    # 0.5 KL(a||b) + 0.5 KL(b||a) = 0.5 sum_c (p_a - p_b)(log p_a - log p_b).
    symmetric_kl = 0.5 * jnp.sum((jnp.exp(log_p_a) - jnp.exp(log_p_b)) * (log_p_a - log_p_b),
                                 axis=-1)
    return masked_mean(symmetric_kl + beta * jnp.square(fail_a - fail_b), overlap_mask)


def monitor_objective(
    outputs: Mapping[str, jnp.ndarray],
    batch: Mapping[str, jnp.ndarray],
    weights: MonitorLossWeights = MonitorLossWeights(),
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """L_mon = L_sup + lambda_within L_within + lambda_overlap L_overlap (eq. 13).

    outputs: {"phase_logits" [B, H, K], "fail_logits" [B, H], "comp_logits" [B, H]}
    batch:   {"phase", "failure", "completion", "label_mask", "pad_mask"} all [B, H], and
             optionally the window pairing for L_overlap:
             "overlap_partner" [B] int (row j of the batch holding window b for window a =
             row i), "overlap_index" [B, O] and "overlap_partner_index" [B, O] int (the shared
             step's index in window i and in its partner), "overlap_mask" [B, O] bool (False
             for padding entries and for rows without a partner). Without these keys
             L_overlap is absent.
    With ``weights.pointwise`` only the final readout is supervised and L_within / L_overlap
    are left out of the total (they are still returned as metrics).
    Returns (total, {"loss", "loss_sup", "loss_phase", "loss_fail", "loss_comp",
    "loss_within"[, "loss_overlap"]}).
    """
    missing = [key for key in (PHASE_LOGITS, FAIL_LOGITS, COMP_LOGITS) if key not in outputs]
    missing += [key for key in (PHASE, FAILURE, COMPLETION, LABEL_MASK, PAD_MASK)
                if key not in batch]
    if missing:
        raise KeyError(f"monitor_objective: missing keys {missing}")
    phase_logits, fail_logits = outputs[PHASE_LOGITS], outputs[FAIL_LOGITS]
    sup, metrics = supervised_loss(
        phase_logits, fail_logits, outputs[COMP_LOGITS], batch[PHASE], batch[FAILURE],
        batch[COMPLETION], batch[LABEL_MASK], batch[PAD_MASK], weights)
    metrics["loss_sup"] = sup
    metrics["loss_within"] = within_window_loss(phase_logits, batch[LABEL_MASK],
                                                batch[PAD_MASK], weights.kappa)
    consistency = weights.lambda_within * metrics["loss_within"]

    overlap_keys = (OVERLAP_PARTNER, OVERLAP_INDEX, OVERLAP_PARTNER_INDEX, OVERLAP_MASK)
    present = [key in batch for key in overlap_keys]
    if any(present) and not all(present):
        raise KeyError(f"monitor_objective: the overlap pairing needs all of {overlap_keys}, "
                       f"got only {[k for k, p in zip(overlap_keys, present) if p]}")
    if all(present):
        partner = batch[OVERLAP_PARTNER]
        check_shape("monitor_objective: overlap_partner", partner, (phase_logits.shape[0],))
        metrics["loss_overlap"] = overlap_loss(
            phase_logits, fail_logits, phase_logits[partner], fail_logits[partner],
            batch[OVERLAP_INDEX], batch[OVERLAP_PARTNER_INDEX], batch[OVERLAP_MASK],
            weights.beta)
        consistency = consistency + weights.lambda_overlap * metrics["loss_overlap"]

    total = sup if weights.pointwise else sup + consistency
    metrics["loss"] = total
    return total, metrics
