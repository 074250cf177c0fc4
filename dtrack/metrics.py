"""Tracking scores of occupancy predictions: per-frame precision, recall and F1 on visible cells.

The thesis scores a predicted frame by the F1 of its occupied cells at threshold 0.5, counted only
on cells the sensor saw, then plots mean and one sample standard deviation per time step over the
test sequences (eqs 5.4-5.5). A frame with no true and no predicted occupied cell has an undefined
F1; the thesis counts it as 0, which lowers the mean. That choice is the `empty_f1` argument here.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

# Classes of `tp_fp_fn_image`.
TRUE_NEGATIVE = 0
TRUE_POSITIVE = 1
FALSE_POSITIVE = 2
FALSE_NEGATIVE = 3
INVISIBLE = 4


class FrameScores(NamedTuple):
    """Scores of each frame; every field has the leading shape `(...)` of the input."""

    tp: jax.Array  # (...) int32, visible cells predicted and truly occupied
    fp: jax.Array  # (...) int32, visible cells predicted occupied but free
    fn: jax.Array  # (...) int32, visible cells occupied but not predicted
    precision: jax.Array  # (...) float32, tp / (tp + fp), 0 where nothing is predicted
    recall: jax.Array  # (...) float32, tp / (tp + fn), 0 where nothing is occupied
    f1: jax.Array  # (...) float32, 2 tp / (2 tp + fp + fn), `empty_f1` where that is 0 / 0


def _classify(prob, target, mask, threshold):
    shapes = {"prob": jnp.shape(prob), "target": jnp.shape(target), "mask": jnp.shape(mask)}
    if len(set(shapes.values())) != 1 or jnp.ndim(prob) < 2:
        raise ValueError(f"prob, target and mask must share one shape (..., H, W), got {shapes}")
    visible = jnp.asarray(mask, jnp.float32) > 0.5  # bool, int or float inputs alike
    pred = jnp.asarray(prob, jnp.float32) > threshold
    true = jnp.asarray(target, jnp.float32) > 0.5
    return visible & pred & true, visible & pred & ~true, visible & ~pred & true, visible


def _count(cells):
    return jnp.sum(cells, axis=(-2, -1), dtype=jnp.int32)


def _ratio(num, den, undefined):
    """`num / den`, and `undefined` where `den` is 0 (without a 0/0 anywhere in the graph)."""
    num = num.astype(jnp.float32)
    den = den.astype(jnp.float32)
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), jnp.float32(undefined))


def frame_scores(
    prob: jax.Array,
    target: jax.Array,
    mask: jax.Array,
    threshold: float = 0.5,
    *,
    empty_f1: float = 0.0,
) -> FrameScores:
    """Precision, recall and F1 of occupied cells per frame, on visible cells only.

    A cell is predicted occupied where `prob > threshold`, truly occupied where `target > 0.5`
    and visible where `mask > 0.5`; invisible cells count nowhere.

    Undefined ratios: precision is 0 for a frame with no predicted cell and recall 0 for a frame
    with no occupied cell. F1 `= 2 tp / (2 tp + fp + fn)` is undefined only when the frame has no
    occupied and no predicted cell; it is then `empty_f1`, 0 by default as in the thesis (such
    frames lower the mean F1). Pass `empty_f1=1.0` to count them as perfect, or `jnp.nan` to drop
    them later with `nanmean`.

    Args:
      prob: `(..., H, W)` float, predicted occupancy probability.
      target: `(..., H, W)` in {0, 1}, true occupancy.
      mask: `(..., H, W)` in {0, 1}, visibility.
      threshold: decision threshold on `prob`.
      empty_f1: F1 given to a frame with no true and no predicted occupied cell.

    Returns:
      `FrameScores` with fields of shape `(...)`.
    """
    tp, fp, fn = (_count(c) for c in _classify(prob, target, mask, threshold)[:3])
    return FrameScores(
        tp=tp,
        fp=fp,
        fn=fn,
        precision=_ratio(tp, tp + fp, 0.0),
        recall=_ratio(tp, tp + fn, 0.0),
        f1=_ratio(2 * tp, 2 * tp + fp + fn, empty_f1),
    )


def f1_curve(f1: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean and sample standard deviation of per-frame F1 over sequences (thesis eqs 5.4-5.5).

    Args:
      f1: `(N, T)` F1 of frame `t` of test sequence `n`.

    Returns:
      `(mean, std)`, both `(T,)` float32; `std` uses `ddof=1` (divides by `N - 1`), so it is NaN
      when `N == 1`.
    """
    f1 = jnp.asarray(f1, jnp.float32)
    if f1.ndim != 2 or f1.shape[0] < 1:
        raise ValueError(f"f1 must have shape (N, T) with N >= 1, got {f1.shape}")
    return jnp.mean(f1, axis=0), jnp.std(f1, axis=0, ddof=1)


def tp_fp_fn_image(
    prob: jax.Array, target: jax.Array, mask: jax.Array, threshold: float = 0.5
) -> jax.Array:
    """Class of every cell for qualitative figures, with the decisions of `frame_scores`.

    Args:
      prob, target, mask: `(..., H, W)` as in `frame_scores`.
      threshold: decision threshold on `prob`.

    Returns:
      `(..., H, W)` int32: `TRUE_NEGATIVE` (0), `TRUE_POSITIVE` (1), `FALSE_POSITIVE` (2),
      `FALSE_NEGATIVE` (3), `INVISIBLE` (4).
    """
    tp, fp, fn, visible = _classify(prob, target, mask, threshold)
    classes = jnp.select(
        [~visible, tp, fp, fn],
        [INVISIBLE, TRUE_POSITIVE, FALSE_POSITIVE, FALSE_NEGATIVE],
        default=TRUE_NEGATIVE,
    )
    return classes.astype(jnp.int32)
