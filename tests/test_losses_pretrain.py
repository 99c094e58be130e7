"""Stage-1 losses against plain NumPy float64 loop references (fp32 tolerances rtol 1e-5/atol 1e-6)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.losses import pretrain

RTOL, ATOL = 1e-5, 1e-6


def np_layer_norm(vector, eps=1e-6):
    vector = np.asarray(vector, np.float64)
    return (vector - vector.mean()) / np.sqrt(vector.var() + eps)


def np_feature_loss(pred, target, valid):
    """Global mean over valid tokens of mean_d |LN(pred) - LN(target)|, one token at a time."""
    total, count = 0.0, 0
    for index in np.ndindex(*valid.shape):
        if valid[index]:
            total += np.abs(np_layer_norm(pred[index]) - np_layer_norm(target[index])).mean()
            count += 1
    return total / count if count else 0.0


def np_huber_loss(pred, target, valid, delta):
    total, count = 0.0, 0
    for index in np.ndindex(*pred.shape):
        entry_valid = valid[index] if valid.ndim == pred.ndim else valid[index[:-1]]
        if entry_valid:
            error = abs(float(pred[index]) - float(target[index]))
            total += 0.5 * error**2 if error <= delta else delta * (error - 0.5 * delta)
            count += 1
    return total / count if count else 0.0


@pytest.fixture
def tokens():
    rng = np.random.default_rng(0)
    shape = (3, 2, 5, 16)   # [B, C, N, D]
    pred = rng.normal(size=shape).astype(np.float32) * 2 + 0.5
    target = rng.normal(size=shape).astype(np.float32)
    valid = rng.random(shape[:-1]) < 0.6
    valid[0, 0, 0] = True
    return pred, target, valid


def test_layer_norm_no_affine_matches_numpy():
    x = np.random.default_rng(1).normal(size=(4, 7, 32)).astype(np.float32) * 3 + 1
    got = np.asarray(pretrain.layer_norm_no_affine(jnp.asarray(x)))
    want = np.stack([np_layer_norm(row) for row in x.reshape(-1, 32)]).reshape(x.shape)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
    # bf16 inputs are normalised in float32.
    assert pretrain.layer_norm_no_affine(jnp.asarray(x, jnp.bfloat16)).dtype == jnp.float32


def test_feature_prediction_loss_matches_numpy(tokens):
    pred, target, valid = tokens
    got = jax.jit(pretrain.feature_prediction_loss)(pred, target, valid)
    np.testing.assert_allclose(float(got), np_feature_loss(pred, target, valid), rtol=RTOL, atol=ATOL)


def test_feature_prediction_loss_is_a_global_token_mean(tokens):
    """Unequal valid counts per example: global mean over tokens, not a mean of example means."""
    pred, target, _ = tokens
    valid = np.zeros(pred.shape[:-1], bool)
    valid[0, :, :] = True        # 10 tokens in example 0
    valid[1, 0, 0] = True        # 1 token in example 1
    got = float(pretrain.feature_prediction_loss(pred, target, valid))
    per_example = [np_feature_loss(pred[b], target[b], valid[b]) for b in (0, 1)]
    np.testing.assert_allclose(got, (10 * per_example[0] + per_example[1]) / 11, rtol=RTOL)
    assert abs(got - np.mean(per_example)) > 1e-3


def test_feature_prediction_loss_gradients(tokens):
    pred, target, valid = tokens
    grad_pred, grad_target = jax.grad(pretrain.feature_prediction_loss, argnums=(0, 1))(
        pred, target, valid)
    np.testing.assert_array_equal(np.asarray(grad_target), 0.0)   # stop_gradient on the target
    grad_pred = np.asarray(grad_pred)
    np.testing.assert_array_equal(grad_pred[~valid], 0.0)         # invalid tokens get nothing
    assert np.all(np.abs(grad_pred[valid]).sum(-1) > 0)
    # Central differences (float64 reference loss) on a few valid coordinates.
    for index in list(zip(*np.nonzero(valid)))[:4]:
        coordinate = (*index, 3)
        step = 1e-3
        plus, minus = pred.astype(np.float64).copy(), pred.astype(np.float64).copy()
        plus[coordinate] += step
        minus[coordinate] -= step
        numeric = (np_feature_loss(plus, target, valid) - np_feature_loss(minus, target, valid)) / (
            2 * step)
        np.testing.assert_allclose(grad_pred[coordinate], numeric, rtol=1e-3, atol=1e-5)


def test_all_false_mask_gives_zero_loss_and_zero_finite_gradients(tokens):
    pred, target, valid = tokens
    pred[~valid] = 0.0   # padded tokens: constant vectors (zero variance)
    none = np.zeros_like(valid)
    for loss_fn in (pretrain.feature_prediction_loss, pretrain.masked_prediction_loss):
        value, grad = jax.value_and_grad(loss_fn)(pred, target, none)
        assert float(value) == 0.0
        np.testing.assert_array_equal(np.asarray(grad), 0.0)
    actions = np.ones((2, 3, 4), np.float32)
    value, grad = jax.value_and_grad(pretrain.inverse_dynamics_loss)(
        actions, actions * 5, np.zeros((2, 3), bool))
    assert float(value) == 0.0
    np.testing.assert_array_equal(np.asarray(grad), 0.0)


def test_masked_prediction_loss_only_counts_masked_locations(tokens):
    pred, target, token_mask = tokens
    got = float(jax.jit(pretrain.masked_prediction_loss)(pred, target, token_mask))
    np.testing.assert_allclose(got, np_feature_loss(pred, target, token_mask), rtol=RTOL, atol=ATOL)
    changed = pred.copy()
    changed[~token_mask] += 100.0 * np.random.default_rng(2).normal(size=changed[~token_mask].shape)
    assert float(pretrain.masked_prediction_loss(changed, target, token_mask)) == pytest.approx(
        got, rel=1e-6)
    grad_target = jax.grad(pretrain.masked_prediction_loss, argnums=1)(pred, target, token_mask)
    np.testing.assert_array_equal(np.asarray(grad_target), 0.0)


@pytest.mark.parametrize("per_entry", [False, True])
def test_inverse_dynamics_loss_matches_numpy(per_entry):
    rng = np.random.default_rng(3)
    pred = rng.normal(size=(4, 6, 5)).astype(np.float32)
    actions = (rng.normal(size=(4, 6, 5)) * 1.5).astype(np.float32)
    valid = rng.random((4, 6, 5) if per_entry else (4, 6)) < 0.5
    got = jax.jit(pretrain.inverse_dynamics_loss, static_argnames="delta")(
        pred, actions, valid, delta=0.7)
    np.testing.assert_allclose(float(got), np_huber_loss(pred, actions, valid, 0.7),
                               rtol=RTOL, atol=ATOL)
    # Both sides of delta are exercised.
    errors = np.abs(pred - actions)
    assert (errors < 0.7).any() and (errors > 0.7).any()


def test_pretrain_objective_combines_terms():
    terms = {"future": jnp.float32(1.5), "inv": jnp.float32(0.25), "mask": jnp.float32(2.0)}
    total, metrics = pretrain.pretrain_objective(terms, lambda_inv=0.5, lambda_mask=0.1)
    np.testing.assert_allclose(float(total), 1.5 + 0.5 * 0.25 + 0.1 * 2.0, rtol=1e-6)
    assert set(metrics) == {"loss", "loss_future", "loss_inv", "loss_mask"}
    assert float(metrics["loss"]) == float(total)
    total, metrics = pretrain.pretrain_objective({"future": jnp.float32(1.5)}, 0.5, 0.1)
    assert float(total) == 1.5 and set(metrics) == {"loss", "loss_future"}
    with pytest.raises(ValueError, match="unknown terms"):
        pretrain.pretrain_objective({"future": 1.0, "inverse": 1.0}, 0.5, 0.1)
    total, metrics = pretrain.pretrain_objective({"mask": jnp.float32(2.0)}, 0.5, 0.1)
    assert float(total) == pytest.approx(0.2) and set(metrics) == {"loss", "loss_mask"}
    with pytest.raises(ValueError, match="terms is empty"):
        pretrain.pretrain_objective({}, 0.5, 0.1)


def test_bad_shapes_and_dtypes_name_the_argument(tokens):
    pred, target, valid = tokens
    with pytest.raises(ValueError, match="target"):
        pretrain.feature_prediction_loss(pred, target[..., :8], valid)
    with pytest.raises(ValueError, match="valid: expected shape"):
        pretrain.feature_prediction_loss(pred, target, valid[:, :, :3])
    with pytest.raises(ValueError, match="bool"):
        pretrain.feature_prediction_loss(pred, target, valid.astype(np.float32))
    with pytest.raises(ValueError, match="inverse_dynamics_loss: valid"):
        pretrain.inverse_dynamics_loss(pred[..., 0, :], target[..., 0, :], np.ones((3, 4), bool))
