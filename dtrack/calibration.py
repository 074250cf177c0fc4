"""Calibration of predicted occupancy: reliability diagrams, expected calibration error, negative
log-likelihood and temperature scaling, counted on visible cells like the training loss.

A predicted probability p is calibrated when, among the cells predicted p, a fraction p is
occupied. The reliability diagram bins the predictions into 15 equal-width bins of p and compares
each bin's mean prediction with its observed frequency; the expected calibration error (ECE) is
the cell-weighted mean gap. About 98% of the cells are free and predicted near 0, which makes any
ECE small, so `ece_occupied` also scores the cells that are occupied or predicted occupied
(p > 0.5) only.
Temperature scaling divides the logits by one scalar T > 0 fitted on validation cells by NLL; it
changes the confidence, never the ranking, so F1 at threshold 0.5 moves only where p crosses 0.5.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dtrack.losses import bce_with_logits

__all__ = ["Reliability", "reliability", "ece", "nll", "fit_temperature", "horizons",
           "report", "prob_to_logit"]

N_BINS = 15
_EPS = 1e-6  # clip of probabilities turned back into logits (float32 keeps 1 - 1e-6 distinct)


class Reliability(NamedTuple):
    """One reliability diagram; every field is `(n_bins,)` float64."""

    edges: np.ndarray  # (n_bins + 1,) bin edges on [0, 1]
    count: np.ndarray  # cells whose prediction falls in the bin
    confidence: np.ndarray  # mean predicted probability of the bin, NaN where empty
    frequency: np.ndarray  # fraction of those cells that are occupied, NaN where empty

    @property
    def ece(self) -> float:
        """Cell-weighted mean of |frequency - confidence| over the non-empty bins."""
        full = self.count > 0
        total = self.count.sum()
        if total == 0:
            return float("nan")
        gap = np.abs(self.frequency[full] - self.confidence[full])
        return float(np.sum(self.count[full] * gap) / total)


def _check(prob, target, mask, name: str = "prob") -> tuple[np.ndarray, ...]:
    shapes = {name: np.shape(prob), "target": np.shape(target), "mask": np.shape(mask)}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"{name}, target and mask must share one shape (..., H, W), got {shapes}")
    arrays = [np.asarray(a, np.float64) for a in (prob, target, mask)]
    for label, a in zip(shapes, arrays):
        if not np.isfinite(a).all():
            raise ValueError(f"{label} contains NaN or infinite values")
    if name == "prob" and arrays[0].size and (arrays[0].min() < 0 or arrays[0].max() > 1):
        raise ValueError(f"prob must lie in [0, 1], got min {arrays[0].min():g}, "
                         f"max {arrays[0].max():g}")
    return tuple(arrays)


def reliability(prob, target, mask, n_bins: int = N_BINS, occupied_only: bool = False
                ) -> Reliability:
    """The reliability diagram of `prob` against binary `target` on cells where `mask` is set.

    Args:
      prob: `(..., H, W)` predicted occupancy probabilities in [0, 1].
      target: `(...)` same shape, observed occupancy (> 0.5 counts as occupied).
      mask: `(...)` same shape, > 0.5 where the cell is scored (visible).
      n_bins: equal-width bins on [0, 1]; a prediction of exactly 1 falls in the last bin.
      occupied_only: score only the cells that are occupied or predicted occupied (p > 0.5).
    """
    if isinstance(n_bins, bool) or not isinstance(n_bins, (int, np.integer)) or n_bins < 1:
        raise ValueError(f"n_bins must be an integer >= 1, got {n_bins!r}")
    p, t, m = _check(prob, target, mask)
    keep = m > 0.5
    if occupied_only:
        keep &= (t > 0.5) | (p > 0.5)
    p, t = p[keep], (t[keep] > 0.5).astype(np.float64)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    idx = np.clip(np.floor(p * n_bins).astype(np.int64), 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        confidence = np.bincount(idx, p, n_bins) / count
        frequency = np.bincount(idx, t, n_bins) / count
    return Reliability(edges, count, confidence, frequency)


def ece(prob, target, mask, n_bins: int = N_BINS, occupied_only: bool = False) -> float:
    """Expected calibration error of `reliability(...)` (0 is perfectly calibrated)."""
    return reliability(prob, target, mask, n_bins, occupied_only).ece


def nll(logits, target, mask) -> float:
    """Mean binary cross-entropy (nats per cell) of `logits (..., H, W)` on the masked cells."""
    z, t, m = _check(logits, target, mask, "logits")
    keep = m > 0.5
    if not keep.any():
        return float("nan")
    return float(np.mean(np.asarray(bce_with_logits(z[keep], (t[keep] > 0.5).astype(z.dtype)))))


def prob_to_logit(prob) -> np.ndarray:
    """`log(p / (1 - p))` with p clipped to [1e-6, 1 - 1e-6]: the logit of an ensemble's mean."""
    p = np.clip(np.asarray(prob, np.float64), _EPS, 1 - _EPS)
    return np.log(p) - np.log1p(-p)


@jax.jit
def _nll_of_log_t(log_t, z, t, w):
    return jnp.sum(w * bce_with_logits(z * jnp.exp(-log_t), t)) / jnp.sum(w)


def fit_temperature(logits, target, mask, bounds: tuple[float, float] = (0.05, 20.0),
                    iterations: int = 60) -> float:
    """The temperature T minimising the NLL of `logits / T` on the masked cells.

    The NLL is convex in 1 / T, hence unimodal in log T: a golden-section search on log T over
    `bounds` finds it to ~1e-6 relative precision in 60 iterations without tuning a step size.
    """
    lo, hi = bounds
    if not 0 < lo < hi < np.inf:
        raise ValueError(f"bounds must satisfy 0 < low < high < inf, got {bounds}")
    z, t, m = _check(logits, target, mask, "logits")
    keep = m > 0.5
    if not keep.any():
        raise ValueError("mask selects no cell: nothing to fit the temperature on")
    args = (jnp.asarray(z[keep], jnp.float32), jnp.asarray(t[keep] > 0.5, jnp.float32),
            jnp.ones(int(keep.sum()), jnp.float32))
    f = lambda x: float(_nll_of_log_t(jnp.float32(x), *args))
    a, b = np.log(lo), np.log(hi)
    golden = (np.sqrt(5.0) - 1) / 2
    c, d = b - golden * (b - a), a + golden * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iterations):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - golden * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + golden * (b - a)
            fd = f(d)
    return float(np.exp((a + b) / 2))


def horizons(shown) -> np.ndarray:
    """Steps since the last shown input, `(T,)` int: 0 where `shown (T,)` is True, h at the h-th
    blanked step after it, and 0 for blanked steps before any input (never scored)."""
    shown = np.asarray(shown, bool)
    if shown.ndim != 1:
        raise ValueError(f"shown must be a (T,) bool schedule, got shape {shown.shape}")
    out, last = np.zeros(len(shown), np.int64), None
    for i, s in enumerate(shown):
        last = i if s else last
        out[i] = 0 if last is None else i - last
    return out


def report(logits, target, visibility, shown, temperature: float = 1.0, n_bins: int = N_BINS
           ) -> dict[str, float]:
    """Calibration scores of a tracker on the visible cells of its blanked steps.

    Args:
      logits: `(N, T, H, W)` occupancy logits (an ensemble: `prob_to_logit` of its mean).
      target, visibility: `(N, T, H, W)` observed occupancy and visibility.
      shown: `(T,)` bool, the inputs the tracker saw; only steps where it is False are scored.
      temperature: T > 0 dividing the logits (1 = as predicted).

    Returns:
      `ece`, `ece_occupied`, `nll` over every blanked step, and `ece_h<h>` for each horizon h
      (steps since the last input) present in the schedule.
    """
    z = np.asarray(logits, np.float64)
    if z.ndim != 4:
        raise ValueError(f"logits must be (N, T, H, W), got shape {z.shape}")
    shown = np.asarray(shown, bool)
    if shown.shape != (z.shape[1],):
        raise ValueError(f"shown must have shape (T,) = ({z.shape[1]},), got {shown.shape}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    z = z / temperature
    h = horizons(shown)
    scored = (~shown) & (h > 0)
    mask = np.asarray(visibility, np.float64) * scored[None, :, None, None]
    prob = 1.0 / (1.0 + np.exp(-z))
    out = {"ece": ece(prob, target, mask, n_bins),
           "ece_occupied": ece(prob, target, mask, n_bins, occupied_only=True),
           "nll": nll(z, target, mask)}
    for k in sorted(set(h[scored].tolist())):
        at = mask * (h == k)[None, :, None, None]
        out[f"ece_h{k}"] = ece(prob, target, at, n_bins)
    return out
