"""Calibration scores: hand-computed reliability bins, ECE of calibrated and overconfident
synthetic predictors, NLL against the formula, and temperature scaling recovering a known T."""
import numpy as np
import pytest

from dtrack import calibration as cal


def test_reliability_golden_bins():
    # Two bins: [0, .5) holds 0.1, 0.2 (one occupied), [.5, 1] holds 0.9 and 1.0 (both occupied).
    prob = np.array([[0.1, 0.2, 0.9, 1.0]])
    target = np.array([[0.0, 1.0, 1.0, 1.0]])
    r = cal.reliability(prob, target, np.ones_like(prob), n_bins=2)
    np.testing.assert_allclose(r.count, [2, 2])
    np.testing.assert_allclose(r.confidence, [0.15, 0.95])
    np.testing.assert_allclose(r.frequency, [0.5, 1.0])
    assert r.ece == pytest.approx((2 * 0.35 + 2 * 0.05) / 4)


def test_mask_and_occupied_only_select_cells():
    prob = np.array([[0.05, 0.05, 0.7, 0.05]])
    target = np.array([[0.0, 0.0, 1.0, 1.0]])
    mask = np.array([[1.0, 0.0, 1.0, 1.0]])
    # occupied-or-predicted keeps cells 2 (p .7, occupied) and 3 (occupied, p .05)
    r = cal.reliability(prob, target, mask, n_bins=15, occupied_only=True)
    assert r.count.sum() == 2
    assert r.ece == pytest.approx((0.3 + 0.95) / 2)
    assert cal.reliability(prob, target, mask).count.sum() == 3


def _synthetic(n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(size=(1, n))
    y = (rng.uniform(size=p.shape) < p).astype(float)
    return p, y


def test_calibrated_predictor_has_near_zero_ece_and_overconfident_more():
    p, y = _synthetic()
    mask = np.ones_like(p)
    assert cal.ece(p, y, mask) < 0.01
    z = cal.prob_to_logit(p)
    over = 1 / (1 + np.exp(-3 * z))  # logits tripled: overconfident
    assert cal.ece(over, y, mask) > 0.1


def test_temperature_scaling_recovers_known_temperature_and_reduces_ece():
    p, y = _synthetic(seed=1)
    mask = np.ones_like(p)
    z_over = 3 * cal.prob_to_logit(p)
    t = cal.fit_temperature(z_over, y, mask)
    assert t == pytest.approx(3.0, rel=0.03)
    before = cal.ece(1 / (1 + np.exp(-z_over)), y, mask)
    after = cal.ece(1 / (1 + np.exp(-z_over / t)), y, mask)
    assert after < 0.2 * before


def test_nll_matches_formula():
    z = np.array([[0.0, 2.0, -1.0]])
    y = np.array([[1.0, 0.0, 0.0]])
    want = np.mean([np.log(2), np.log1p(np.exp(2.0)), np.log1p(np.exp(-1.0))])
    assert cal.nll(z, y, np.ones_like(z)) == pytest.approx(want, rel=1e-6)


def test_horizons_and_report_score_blanked_steps_only():
    np.testing.assert_array_equal(cal.horizons([True, True, False, False, True, False]),
                                  [0, 0, 1, 2, 0, 1])
    rng = np.random.default_rng(2)
    target = (rng.uniform(size=(2, 4, 3, 3)) < 0.3).astype(float)
    logits = np.where(target > 0, 5.0, -5.0)
    logits[:, 0] = -logits[:, 0]  # shown step: wrong on purpose, must not be scored
    out = cal.report(logits, target, np.ones_like(target), [True, False, False, False])
    assert set(out) == {"ece", "ece_occupied", "nll", "ece_h1", "ece_h2", "ece_h3"}
    p = 1 / (1 + np.exp(-5.0))
    assert out["ece"] == pytest.approx(1 - p, rel=1e-6)
    assert out["ece_h2"] == pytest.approx(1 - p, rel=1e-6)


def test_errors_name_the_argument():
    with pytest.raises(ValueError, match="prob must lie in"):
        cal.ece(np.array([1.5]), np.array([1.0]), np.array([1.0]))
    with pytest.raises(ValueError, match="share one shape"):
        cal.ece(np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="n_bins"):
        cal.reliability(np.zeros(3), np.zeros(3), np.ones(3), n_bins=0)
    with pytest.raises(ValueError, match="shown must have shape"):
        cal.report(np.zeros((1, 3, 2, 2)), np.zeros((1, 3, 2, 2)), np.ones((1, 3, 2, 2)),
                   [True, False])
