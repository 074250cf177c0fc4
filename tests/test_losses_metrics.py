"""Golden values and invariances of the masked loss and the tracking scores."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import losses, metrics

# Hand-built 3x3 frame: rows are (prediction, truth) per cell.
#   prob   = [[.9, .8, .2],      target = [[1, 0, 0],      mask = [[1, 1, 1],
#             [.7, .1, .6],                [1, 1, 0],              [1, 1, 0],
#             [.0, .9, .3]]                [0, 1, 1]]              [1, 0, 1]]
# Visible cells: (0,0) TP, (0,1) FP, (0,2) TN, (1,0) TP, (1,1) FN, (2,0) TN, (2,2) FN.
# Invisible (1,2) would be FP and (2,1) TP if they counted.
PROB = np.array([[0.9, 0.8, 0.2], [0.7, 0.1, 0.6], [0.0, 0.9, 0.3]], np.float32)
TARGET = np.array([[1, 0, 0], [1, 1, 0], [0, 1, 1]], np.float32)
MASK = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 1]], np.float32)


def naive_bce(logits, target, mask):
    p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    bce = -(target * np.log(p) + (1 - target) * np.log(1 - p))
    return bce[mask > 0].sum() / max(mask.sum(), 1)


# ---------------------------------------------------------------- losses


def test_masked_bce_matches_naive_numpy():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(2, 4, 5, 5)).astype(np.float32) * 3
    target = (rng.random(logits.shape) < 0.3).astype(np.float32)
    mask = (rng.random(logits.shape) < 0.6).astype(np.float32)
    got = losses.masked_bce(logits, target, mask)
    assert got.shape == () and got.dtype == jnp.float32
    np.testing.assert_allclose(got, naive_bce(logits, target, mask), rtol=1e-5)


def test_masked_bce_golden_value():
    # One visible cell, logit 0: loss is log 2 whatever the target; the invisible one is ignored.
    got = losses.masked_bce(jnp.array([0.0, 5.0]), jnp.array([1.0, 0.0]), jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(got, np.log(2.0), rtol=1e-6)


def test_masked_bce_ignores_targets_on_invisible_cells():
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(6, 6)).astype(np.float32)
    target = (rng.random((6, 6)) < 0.5).astype(np.float32)
    mask = (rng.random((6, 6)) < 0.5).astype(np.float32)
    changed = np.where(mask > 0, target, 1.0 - target)
    poisoned = np.where(mask > 0, target, np.nan)
    base = losses.masked_bce(logits, target, mask)
    assert losses.masked_bce(logits, changed, mask) == base
    assert losses.masked_bce(logits, poisoned, mask) == base
    grad = jax.grad(losses.masked_bce)(jnp.asarray(logits), jnp.asarray(poisoned), mask)
    assert np.all(np.isfinite(grad)) and np.all(grad[mask == 0] == 0)


def test_masked_bce_finite_at_extreme_logits():
    logits = jnp.array([1e4, -1e4, 1e4, -1e4, 80.0, -120.0])
    target = jnp.array([1.0, 0.0, 0.0, 1.0, 1.0, 0.0])
    mask = jnp.ones(6)
    value, grad = jax.value_and_grad(losses.masked_bce)(logits, target, mask)
    # Two right answers cost ~0, two confident wrong answers cost 1e4 each.
    np.testing.assert_allclose(value, 2e4 / 6, rtol=1e-6)
    np.testing.assert_allclose(grad, np.array([0, 0, 1, -1, 0, 0]) / 6, atol=1e-7)


def test_masked_bce_no_visible_cell_is_zero():
    value, grad = jax.value_and_grad(losses.masked_bce)(jnp.ones((3, 3)), jnp.ones((3, 3)),
                                                        jnp.zeros((3, 3)))
    assert value == 0 and np.all(grad == 0)


def test_masked_bce_per_example():
    rng = np.random.default_rng(2)
    logits = rng.normal(size=(3, 2, 4, 4)).astype(np.float32)
    target = (rng.random(logits.shape) < 0.4).astype(np.float32)
    mask = (rng.random(logits.shape) < 0.5).astype(np.float32)
    got = losses.masked_bce_per_example(logits, target, mask)
    assert got.shape == (3,)
    want = [naive_bce(logits[b], target[b], mask[b]) for b in range(3)]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    two = losses.masked_bce_per_example(logits, target, mask, n_batch_dims=2)
    assert two.shape == (3, 2)


def test_masked_bce_shape_mismatch_raises():
    with pytest.raises(ValueError, match="same shape"):
        losses.masked_bce(jnp.zeros((2, 3)), jnp.zeros((2, 3)), jnp.zeros((3,)))


# ---------------------------------------------------------------- metrics


def test_frame_scores_golden_3x3():
    s = metrics.frame_scores(PROB, TARGET, MASK)
    assert (int(s.tp), int(s.fp), int(s.fn)) == (2, 1, 2)
    np.testing.assert_allclose(s.precision, 2 / 3, rtol=1e-6)
    np.testing.assert_allclose(s.recall, 2 / 4, rtol=1e-6)
    np.testing.assert_allclose(s.f1, 2 * 2 / (2 * 2 + 1 + 2), rtol=1e-6)  # 4/7
    assert s.tp.dtype == jnp.int32 and s.f1.dtype == jnp.float32


def test_frame_scores_tp2_fp1_fn1_is_two_thirds():
    prob = np.array([[1, 1, 1], [0, 0, 0], [0, 0, 0]], np.float32)
    target = np.array([[1, 1, 0], [1, 0, 0], [0, 0, 0]], np.float32)
    s = metrics.frame_scores(prob, target, np.ones((3, 3)))
    assert (int(s.tp), int(s.fp), int(s.fn)) == (2, 1, 1)
    np.testing.assert_allclose(s.f1, 2 / 3, rtol=1e-6)


def test_frame_scores_ignore_invisible_cells():
    base = metrics.frame_scores(PROB, TARGET, MASK)
    rng = np.random.default_rng(3)
    scrambled_prob = np.where(MASK > 0, PROB, rng.random((3, 3)))
    scrambled_target = np.where(MASK > 0, TARGET, 1 - TARGET)
    other = metrics.frame_scores(scrambled_prob, scrambled_target, MASK)
    for a, b in zip(base, other):
        np.testing.assert_array_equal(a, b)
    # With everything visible the two invisible cells (one FP, one TP) count again.
    full = metrics.frame_scores(PROB, TARGET, np.ones((3, 3)))
    assert (int(full.tp), int(full.fp), int(full.fn)) == (3, 2, 2)


def test_empty_frame_convention():
    zeros = np.zeros((3, 3), np.float32)
    s = metrics.frame_scores(zeros, zeros, np.ones((3, 3)))
    assert float(s.f1) == 0.0 and float(s.precision) == 0.0 and float(s.recall) == 0.0
    assert float(metrics.frame_scores(zeros, zeros, np.ones((3, 3)), empty_f1=1.0).f1) == 1.0
    # Only predicted cells, or only occupied cells: F1 is a genuine 0, not the empty value.
    only_pred = metrics.frame_scores(np.ones((3, 3)), zeros, np.ones((3, 3)), empty_f1=1.0)
    only_true = metrics.frame_scores(zeros, np.ones((3, 3)), np.ones((3, 3)), empty_f1=1.0)
    assert float(only_pred.f1) == 0.0 and float(only_true.f1) == 0.0
    # Occupied cells that are all invisible make an empty frame too.
    hidden = metrics.frame_scores(zeros, TARGET, np.zeros((3, 3)), empty_f1=1.0)
    assert float(hidden.f1) == 1.0


def test_frame_scores_leading_dims_and_jit():
    prob = np.stack([PROB, np.zeros_like(PROB)])[None].repeat(2, 0)  # (2, 2, 3, 3)
    target = np.stack([TARGET, np.zeros_like(TARGET)])[None].repeat(2, 0)
    mask = np.ones_like(prob)
    s = jax.jit(metrics.frame_scores)(prob, target, mask)
    assert all(field.shape == (2, 2) for field in s)
    np.testing.assert_allclose(s.f1[:, 0], 2 * 3 / (2 * 3 + 2 + 2), rtol=1e-6)
    np.testing.assert_array_equal(s.f1[:, 1], 0.0)


def test_frame_scores_threshold_is_strict():
    prob = np.full((2, 2), 0.5, np.float32)
    s = metrics.frame_scores(prob, np.ones((2, 2)), np.ones((2, 2)))
    assert int(s.tp) == 0 and int(s.fn) == 4


def test_f1_curve_matches_numpy_ddof1():
    f1 = np.random.default_rng(4).random((7, 5)).astype(np.float32)
    mean, std = metrics.f1_curve(f1)
    assert mean.shape == std.shape == (5,)
    np.testing.assert_allclose(mean, f1.mean(0), rtol=1e-6)
    np.testing.assert_allclose(std, f1.std(0, ddof=1), rtol=1e-5)
    np.testing.assert_allclose(metrics.f1_curve(np.array([[0.0], [1.0]]))[1], np.sqrt(0.5))
    with pytest.raises(ValueError, match=r"\(N, T\)"):
        metrics.f1_curve(np.zeros(4))


def test_tp_fp_fn_image():
    got = metrics.tp_fp_fn_image(PROB, TARGET, MASK)
    want = np.array([[1, 2, 0], [1, 3, 4], [0, 4, 3]])
    np.testing.assert_array_equal(got, want)
    assert got.dtype == jnp.int32
    s = metrics.frame_scores(PROB, TARGET, MASK)
    assert int((got == metrics.TRUE_POSITIVE).sum()) == int(s.tp)
    assert int((got == metrics.FALSE_POSITIVE).sum()) == int(s.fp)
    assert int((got == metrics.FALSE_NEGATIVE).sum()) == int(s.fn)
