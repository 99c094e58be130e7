"""Stage-2 Temporal SFT losses against NumPy float64 loop references (rtol 1e-5, atol 1e-6)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.losses import monitor
from rmjax.losses.monitor import MonitorLossWeights

RTOL, ATOL = 1e-5, 1e-6
B, H, K = 3, 8, 7


def np_log_softmax(logits):
    logits = np.asarray(logits, np.float64)
    shifted = logits - logits.max()
    return shifted - np.log(np.exp(shifted).sum())


def np_sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.float64(x)))


def np_supervised(out, batch, weights):
    """Per-term sum(w * l) / sum(w) over labelled, unpadded readouts, one readout at a time."""
    sums = {"phase": [0.0, 0.0], "fail": [0.0, 0.0], "comp": [0.0, 0.0]}
    for b in range(B):
        for j in range(H):
            if not (batch["label_mask"][b, j] and batch["pad_mask"][b, j]):
                continue
            final = j == H - 1
            if weights.pointwise and not final:
                continue
            w_pf = 1.0 if final else weights.context_weight
            w_comp = 1.0 if final else weights.comp_context_weight
            y = batch["phase"][b, j]
            class_w = 1.0 if weights.phase_class_weights is None else weights.phase_class_weights[y]
            nll = -np_log_softmax(out["phase_logits"][b, j])[y]
            sums["phase"][0] += w_pf * class_w * nll
            sums["phase"][1] += w_pf * class_w
            p, f = np_sigmoid(out["fail_logits"][b, j]), batch["failure"][b, j]
            bce_fail = -(weights.fail_pos_weight * f * np.log(p) + (1 - f) * np.log(1 - p))
            sums["fail"][0] += w_pf * bce_fail
            sums["fail"][1] += w_pf
            q, c = np_sigmoid(out["comp_logits"][b, j]), batch["completion"][b, j]
            sums["comp"][0] += w_comp * -(c * np.log(q) + (1 - c) * np.log(1 - q))
            sums["comp"][1] += w_comp
    terms = {name: (s / n if n else 0.0) for name, (s, n) in sums.items()}
    total = (weights.lambda_phase * terms["phase"] + weights.lambda_fail * terms["fail"]
             + weights.lambda_comp * terms["comp"])
    return total, terms


def np_within(phase_logits, label_mask, pad_mask, kappa, earlier_logits=None):
    """MS-TCN smoothing; ``earlier_logits`` (default: the same logits) supplies frame j-1."""
    earlier_logits = phase_logits if earlier_logits is None else earlier_logits
    total, pairs = 0.0, 0
    for b in range(phase_logits.shape[0]):
        for j in range(1, phase_logits.shape[1]):
            ok = label_mask[b, j] and label_mask[b, j - 1] and pad_mask[b, j] and pad_mask[b, j - 1]
            if not ok:
                continue
            delta = np_log_softmax(phase_logits[b, j]) - np_log_softmax(earlier_logits[b, j - 1])
            total += np.minimum(delta**2, kappa**2).sum()
            pairs += 1
    return total / (pairs * phase_logits.shape[-1]) if pairs else 0.0


def np_overlap(phase_a, fail_a, phase_b, fail_b, index_a, index_b, mask, beta):
    total, count = 0.0, 0
    for b in range(index_a.shape[0]):
        for o in range(index_a.shape[1]):
            if not mask[b, o]:
                continue
            log_pa = np_log_softmax(phase_a[b, index_a[b, o]])
            log_pb = np_log_softmax(phase_b[b, index_b[b, o]])
            kl_ab = np.sum(np.exp(log_pa) * (log_pa - log_pb))
            kl_ba = np.sum(np.exp(log_pb) * (log_pb - log_pa))
            fail_diff = np_sigmoid(fail_a[b, index_a[b, o]]) - np_sigmoid(fail_b[b, index_b[b, o]])
            total += 0.5 * kl_ab + 0.5 * kl_ba + beta * fail_diff**2
            count += 1
    return total / count if count else 0.0


def make_window_batch(seed=0):
    rng = np.random.default_rng(seed)
    out = {
        "phase_logits": (rng.normal(size=(B, H, K)) * 2).astype(np.float32),
        "fail_logits": (rng.normal(size=(B, H)) * 2).astype(np.float32),
        "comp_logits": (rng.normal(size=(B, H)) * 2).astype(np.float32),
    }
    pad_mask = np.ones((B, H), bool)
    pad_mask[1, :3] = False                      # window 1 starts 3 steps before the episode
    label_mask = rng.random((B, H)) < 0.75
    label_mask[:, -1] = True
    label_mask[2, -1] = False                    # a window whose final step is unlabelled
    batch = {
        "phase": rng.integers(0, K, size=(B, H)).astype(np.int32),
        "failure": (rng.random((B, H)) < 0.3).astype(np.int32),
        "completion": (rng.random((B, H)) < 0.4).astype(np.float32),
        "label_mask": label_mask,
        "pad_mask": pad_mask,
    }
    batch["phase"][~label_mask] = -1              # garbage at unlabelled steps must not matter
    return out, batch


WEIGHT_CASES = [
    MonitorLossWeights(),
    MonitorLossWeights(context_weight=0.2, comp_context_weight=0.6, fail_pos_weight=5.0,
                       phase_class_weights=(1.0, 2.0, 0.5, 1.0, 3.0, 0.0, 1.5),
                       lambda_phase=0.7, lambda_fail=1.3, lambda_comp=0.4),
    MonitorLossWeights(pointwise=True, fail_pos_weight=3.0),
]


@pytest.mark.parametrize("weights", WEIGHT_CASES, ids=["default", "weighted", "pointwise"])
def test_supervised_loss_matches_numpy(weights):
    out, batch = make_window_batch()

    @jax.jit
    def run(out, batch):
        return monitor.supervised_loss(
            out["phase_logits"], out["fail_logits"], out["comp_logits"], batch["phase"],
            batch["failure"], batch["completion"], batch["label_mask"], batch["pad_mask"], weights)

    total, terms = run(out, batch)
    want_total, want_terms = np_supervised(out, batch, weights)
    np.testing.assert_allclose(float(total), want_total, rtol=RTOL, atol=ATOL)
    for name in ("phase", "fail", "comp"):
        np.testing.assert_allclose(float(terms[f"loss_{name}"]), want_terms[name],
                                   rtol=RTOL, atol=ATOL)


def test_readout_weights_positions():
    label_mask = np.array([[True, True, False, True], [True, True, True, True]])
    pad_mask = np.array([[True, True, True, True], [False, True, True, True]])
    np.testing.assert_array_equal(
        np.asarray(monitor.readout_weights(label_mask, pad_mask, 0.25)),
        [[0.25, 0.25, 0.0, 1.0], [0.0, 0.25, 0.25, 1.0]])
    np.testing.assert_array_equal(
        np.asarray(monitor.readout_weights(label_mask, pad_mask, 0.25, pointwise=True)),
        [[0, 0, 0, 1], [0, 0, 0, 1]])


def test_unlabelled_and_padded_steps_do_not_matter():
    out, batch = make_window_batch(1)
    weights = MonitorLossWeights()
    base, _ = monitor.monitor_objective(out, batch, weights)
    ignored = ~(batch["label_mask"] & batch["pad_mask"])
    changed_out = {key: value.copy() for key, value in out.items()}
    changed_out["phase_logits"][ignored] += 50.0 * np.arange(K)
    changed_out["fail_logits"][ignored] = 30.0
    changed_batch = dict(batch, failure=np.where(ignored, 1, batch["failure"]),
                         phase=np.where(ignored, 99, batch["phase"]))
    changed, _ = monitor.monitor_objective(changed_out, changed_batch, weights)
    np.testing.assert_allclose(float(changed), float(base), rtol=1e-6)


def test_within_window_loss_matches_numpy():
    out, batch = make_window_batch(2)
    args = (out["phase_logits"], batch["label_mask"], batch["pad_mask"])
    for kappa in (0.5, 4.0):   # 0.5 truncates many entries, 4.0 few
        got = jax.jit(monitor.within_window_loss, static_argnames="kappa")(*args, kappa=kappa)
        np.testing.assert_allclose(float(got), np_within(*args, kappa), rtol=RTOL, atol=ATOL)


def test_within_window_loss_detaches_the_earlier_frame():
    out, batch = make_window_batch(3)
    logits, label_mask, pad_mask = out["phase_logits"], batch["label_mask"], batch["pad_mask"]
    kappa = 1.5
    grad = np.asarray(jax.grad(monitor.within_window_loss)(logits, label_mask, pad_mask, kappa))
    # Two steps: only the later frame receives gradient.
    two_steps = np.ones((B, 2), bool)
    grad_two = np.asarray(jax.grad(monitor.within_window_loss)(logits[:, :2], two_steps,
                                                               two_steps, kappa))
    np.testing.assert_array_equal(grad_two[:, 0], 0.0)
    assert np.all(np.abs(grad_two[:, 1]).sum(-1) > 0)
    # Full window: matches central differences of the reference with frame j-1 held fixed.
    frozen = logits.astype(np.float64)
    for index in [(0, 4, 2), (0, 7, 0), (1, 5, 6), (2, 3, 3)]:
        step = 1e-4
        plus, minus = frozen.copy(), frozen.copy()
        plus[index] += step
        minus[index] -= step
        numeric = (np_within(plus, label_mask, pad_mask, kappa, earlier_logits=frozen)
                   - np_within(minus, label_mask, pad_mask, kappa, earlier_logits=frozen)) / (2 * step)
        np.testing.assert_allclose(grad[index], numeric, rtol=1e-3, atol=1e-6)
    # Without the stop-gradient, the gradient would differ.
    def undetached(x):
        log_probs = jax.nn.log_softmax(x, -1)
        pairs = (label_mask & pad_mask)[:, 1:] & (label_mask & pad_mask)[:, :-1]
        per_pair = jnp.minimum(jnp.square(log_probs[:, 1:] - log_probs[:, :-1]), kappa**2).mean(-1)
        return jnp.sum(per_pair * pairs) / pairs.sum()
    assert np.abs(np.asarray(jax.grad(undetached)(logits)) - grad).max() > 1e-3


def make_overlap(seed=4, num_shared=7):
    rng = np.random.default_rng(seed)
    phase_a, phase_b = (rng.normal(size=(2, B, H, K)) * 2).astype(np.float32)
    fail_a, fail_b = (rng.normal(size=(2, B, H)) * 2).astype(np.float32)
    shift = np.array([[1], [2], [4]])             # window b starts `shift` steps after a
    index_a = shift + np.arange(num_shared)[None]
    index_b = index_a - shift
    mask = index_a < H
    index_a = np.where(mask, index_a, 99)         # out-of-range garbage on padding entries
    index_b = np.where(mask, index_b, -7)
    return phase_a, fail_a, phase_b, fail_b, index_a.astype(np.int32), index_b.astype(np.int32), mask


def test_overlap_loss_matches_numpy_and_has_finite_gradients():
    args = make_overlap()
    assert not args[-1].all()                     # some padding entries exist
    got = jax.jit(monitor.overlap_loss)(*args, 0.7)
    np.testing.assert_allclose(float(got), np_overlap(*args, 0.7), rtol=RTOL, atol=ATOL)
    grads = jax.grad(monitor.overlap_loss, argnums=(0, 1, 2, 3))(*args, 0.7)
    for grad in grads:
        assert np.all(np.isfinite(np.asarray(grad)))
        assert np.abs(np.asarray(grad)).sum() > 0   # both windows are trained
    # Identical windows at the shared steps: zero loss.
    phase_a, fail_a, _, _, index_a, _, mask = args
    np.testing.assert_allclose(
        float(monitor.overlap_loss(phase_a, fail_a, phase_a, fail_a, index_a, index_a, mask, 0.7)),
        0.0, atol=1e-7)


def test_monitor_objective_combines_terms_and_pairs_windows():
    out, batch = make_window_batch(5)
    _, _, _, _, index_a, index_b, mask = make_overlap(6)
    partner = np.array([2, 0, 1], np.int32)
    batch = dict(batch, overlap_partner=partner, overlap_index=index_a,
                 overlap_partner_index=index_b, overlap_mask=mask)
    weights = MonitorLossWeights(lambda_within=0.3, lambda_overlap=0.2, beta=0.5, kappa=2.0)
    total, metrics = jax.jit(monitor.monitor_objective, static_argnums=2)(out, batch, weights)
    sup, _ = np_supervised(out, batch, weights)
    within = np_within(out["phase_logits"], batch["label_mask"], batch["pad_mask"], 2.0)
    overlap = np_overlap(out["phase_logits"], out["fail_logits"], out["phase_logits"][partner],
                         out["fail_logits"][partner], index_a, index_b, mask, 0.5)
    np.testing.assert_allclose(float(total), sup + 0.3 * within + 0.2 * overlap, rtol=RTOL, atol=ATOL)
    for key, want in (("loss_sup", sup), ("loss_within", within), ("loss_overlap", overlap)):
        np.testing.assert_allclose(float(metrics[key]), want, rtol=RTOL, atol=ATOL)
    assert float(metrics["loss"]) == float(total)
    # Pointwise SFT: final readout only, consistency terms out of the objective.
    pointwise = dataclasses.replace(weights, pointwise=True)
    total_pw, metrics_pw = monitor.monitor_objective(out, batch, pointwise)
    np.testing.assert_allclose(float(total_pw), np_supervised(out, batch, pointwise)[0],
                               rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(float(metrics_pw["loss_within"]), within, rtol=RTOL, atol=ATOL)
    # No pairing keys: no overlap term.
    plain = {k: v for k, v in batch.items() if not k.startswith("overlap")}
    total_plain, metrics_plain = monitor.monitor_objective(out, plain, weights)
    assert "loss_overlap" not in metrics_plain
    np.testing.assert_allclose(float(total_plain), sup + 0.3 * within, rtol=RTOL, atol=ATOL)


def test_all_false_masks_give_zero_loss_and_finite_zero_gradients():
    out, batch = make_window_batch(7)
    _, _, _, _, index_a, index_b, _ = make_overlap(8)
    empty = np.zeros((B, H), bool)
    batch = dict(batch, label_mask=empty, overlap_partner=np.array([1, 2, 0], np.int32),
                 overlap_index=index_a, overlap_partner_index=index_b,
                 overlap_mask=np.zeros(index_a.shape, bool))
    (total, metrics), grads = jax.value_and_grad(monitor.monitor_objective, has_aux=True)(
        out, batch, MonitorLossWeights())
    assert float(total) == 0.0
    assert all(float(value) == 0.0 for value in metrics.values())
    for grad in jax.tree.leaves(grads):
        np.testing.assert_array_equal(np.asarray(grad), 0.0)


def test_bad_inputs_raise_clear_errors():
    out, batch = make_window_batch()
    with pytest.raises(KeyError, match="pad_mask"):
        monitor.monitor_objective(out, {k: v for k, v in batch.items() if k != "pad_mask"})
    with pytest.raises(ValueError, match="fail_logits"):
        monitor.monitor_objective(dict(out, fail_logits=out["fail_logits"][:, :4]), batch)
    with pytest.raises(ValueError, match="label_mask: expected a bool"):
        monitor.monitor_objective(out, dict(batch, label_mask=batch["label_mask"].astype(int)))
    with pytest.raises(KeyError, match="overlap pairing needs all"):
        monitor.monitor_objective(out, dict(batch, overlap_mask=np.ones((B, 2), bool)))
    with pytest.raises(ValueError, match="class_weights"):
        monitor.monitor_objective(out, batch, MonitorLossWeights(phase_class_weights=(1.0,) * 3))
    with pytest.raises(ValueError, match="context_weight"):
        MonitorLossWeights(context_weight=-0.1)
