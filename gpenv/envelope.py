"""Localisation envelopes from a taught route (thesis chapter 3): a route's repeat frames as GP
samples (x = [appearance, cross-track error, curvature], y = RANSAC inliers), the GP target
transform for inlier counts and its inverse, the fit of one envelope model, and the "localised"
classification's F1 at a match threshold.

    data = envelope.route_data("A", taught, repeats, vocab, use_idf=False)
    fitted = envelope.fit_envelope("bow", data)                  # sqrt(inliers), zero mean
    mean, std = envelope.to_counts(*gp_prediction, target="sqrt")  # back in matches

`route_data` reads a taught route and its repeats through their attributes only (see its
docstring), so any recorder of teach-and-repeat runs can feed it.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from gpenv import features
from gpenv.fit import fit
from gpenv.gp import FittedGP, condition
from gpenv.kernels import Blocks, GPParams

BLOCK_NAMES = {"bow": ("bow", "d", "c"), "dap": ("s", "d", "c"), "no_appearance": ("d", "c")}
"""The length-scale blocks of each model's inputs (`features.envelope_inputs`)."""


@dataclasses.dataclass(frozen=True)
class RouteData:
    """GP-ready samples of one route (n repeat frames, N keyframes, K words)."""

    name: str
    path: features.PathSpline  # spline through the keyframe positions
    keyframe_s: np.ndarray  # (N,) arc length of keyframes on `path`
    keyframe_bow: np.ndarray  # (N, K)
    n_landmarks: np.ndarray  # (N,) landmarks per keyframe
    xy: np.ndarray  # (n, 2) repeat positions
    offset: np.ndarray  # (n,) commanded offset of the frame's run
    s: np.ndarray  # (n,) arc length of the projection on `path`
    d: np.ndarray  # (n,) signed cross-track error, metres right +
    c: np.ndarray  # (n,) curvature at s, 1/m
    keyframe: np.ndarray  # (n,) nearest keyframe along the path
    y: np.ndarray  # (n,) RANSAC inliers against the keyframe

    def subset(self, mask: np.ndarray) -> "RouteData":
        per_frame = ("xy", "offset", "s", "d", "c", "keyframe", "y")
        return dataclasses.replace(self, **{k: getattr(self, k)[mask] for k in per_frame})

    def inputs(self, model: str) -> tuple[np.ndarray, tuple[int, ...]]:
        """GP inputs `(n, D)` and block sizes of `model` (`features.envelope_inputs`)."""
        return features.envelope_inputs(model, d=self.d, c=self.c,
                                        bow=self.keyframe_bow[self.keyframe], s=self.s)


def route_data(name: str, taught, repeats, vocab: features.Vocabulary, use_idf: bool) -> RouteData:
    """The GP samples of every repeat frame of a route.

    taught: `.poses (N, 3)` keyframe poses, `.descriptors_of(k)` ORB descriptors of keyframe k,
      `.n_landmarks (N,)`, `len(taught) == N`.
    repeats: runs, each with `.poses (n, 3)`, `.s (n,)`, `.offset` (its commanded lateral offset)
      and `.n_inliers (n,)` (RANSAC inliers against the nearest keyframe).
    """
    path = features.PathSpline.fit(taught.poses[:, :2])
    kf_s, _ = path.project(taught.poses[:, :2])
    bow = np.stack([features.bow_vector(vocab, taught.descriptors_of(k), use_idf=use_idf)
                    for k in range(len(taught))])
    xy = np.concatenate([r.poses[:, :2] for r in repeats])
    s, d = path.project(xy)
    keyframe = np.argmin(np.abs(s[:, None] - kf_s[None]), 1)
    return RouteData(name, path, kf_s, bow, taught.n_landmarks, xy,
                     np.concatenate([np.full(len(r.s), r.offset) for r in repeats]), s, d,
                     path.curvature(s), keyframe,
                     np.concatenate([r.n_inliers for r in repeats]).astype(float))


def f1_score(y_true: np.ndarray, y_pred: np.ndarray, threshold: float) -> dict[str, float]:
    """Precision, recall and F1 of the class "localised" (y >= threshold) for predicted values."""
    t, p = np.asarray(y_true) >= threshold, np.asarray(y_pred) >= threshold
    if t.shape != p.shape:
        raise ValueError(f"y_true and y_pred must have one shape, got {t.shape} and {p.shape}")
    tp, fp, fn = np.sum(t & p), np.sum(~t & p), np.sum(t & ~p)
    return {"precision": float(tp / max(tp + fp, 1)), "recall": float(tp / max(tp + fn, 1)),
            "f1": float(2 * tp / max(2 * tp + fp + fn, 1))}


def guess_params(x: np.ndarray, y: np.ndarray, sizes: tuple[int, ...]) -> GPParams:
    """Median pairwise distance per block, signal std the rms of y, noise a third of it (no fit)."""
    sub = x[:: max(1, len(x) // 200)]
    ls, start = [], 0
    for size in sizes:
        blk = sub[:, start:start + size]
        dist = np.sqrt(np.sum((blk[:, None] - blk[None]) ** 2, -1))
        ls.append(float(np.median(dist[dist > 0])) if np.any(dist > 0) else 1.0)
        start += size
    scale = float(np.sqrt(np.mean(y**2))) or 1.0
    return GPParams(np.array(ls), np.float64(scale), np.float64(scale / 3))


def target_transform(y: np.ndarray, target: str) -> np.ndarray:
    """What the GP is fitted to: `sqrt(y)` for target "sqrt", `y` itself for "count".

    Why sqrt: the inlier count is a count whose spread across repeats grows with its level. On the
    quick data, at one keyframe the 7 repeats of Route A differ by a median std of 5 matches where
    the mean is below 15 and by 22 where it is above 100, while the std of sqrt(y) stays within
    0.6-1.3 at every level (the variance-stabilising transform of Poisson-like counts). A GP has
    one noise variance, so fitted to y it spends it on the facades' large counts and treats the
    differences near the 25-match threshold as noise; on sqrt(y) the scale is even. The thesis fits
    y directly; `target="count"` does that.
    """
    if target == "sqrt":
        return np.sqrt(np.maximum(y, 0.0))
    if target == "count":
        return np.asarray(y, np.float64)
    raise ValueError(f"target must be 'sqrt' or 'count', got {target!r}")


def to_counts(mean: np.ndarray, std: np.ndarray, target: str) -> tuple[np.ndarray, np.ndarray]:
    """Predictive mean `(Q,)` and std `(Q,)` of the GP in matches.

    For "sqrt" the GP predicts z = sqrt(y) ~ N(mean, std^2); the point prediction is the median
    max(mean, 0)^2 (so y >= 25 exactly when the predicted z >= 5), and the std is that of z^2,
    sqrt(4 mean^2 std^2 + 2 std^4).
    """
    if target == "count":
        return mean, std
    return np.maximum(mean, 0.0) ** 2, np.sqrt(4 * mean**2 * std**2 + 2 * std**4)


def fit_envelope(model: str, train: RouteData, *, target: str = "sqrt",
                 kernel: str = "matern32", prior_mean: str = "zero", optimise: bool = True,
                 restarts: int = 8, seed: int = 0, max_train: int = 500) -> FittedGP:
    """The Matern GP of one envelope model (`BLOCK_NAMES`), fitted on `train`'s transformed
    targets (`target_transform`); a seeded subset of `max_train` frames beyond that. Zero prior
    mean (the thesis) or a constant one; `optimise=False` conditions at `guess_params` instead
    of maximising the marginal likelihood."""
    if model not in BLOCK_NAMES:
        raise ValueError(f"model must be one of {sorted(BLOCK_NAMES)}, got {model!r}")
    if prior_mean not in ("zero", "constant"):
        raise ValueError(f"prior_mean must be 'zero' or 'constant', got {prior_mean!r}")
    x, sizes = train.inputs(model)
    y = target_transform(train.y, target)
    if len(y) > max_train:
        keep = np.sort(np.random.default_rng(seed).choice(len(y), max_train, replace=False))
        x, y = x[keep], y[keep]
    blocks = Blocks(sizes, BLOCK_NAMES[model])
    normalise = "std" if prior_mean == "zero" else "mean_std"
    if not optimise:
        return condition(guess_params(x, y, sizes), x, y, blocks, kernel=kernel,
                         normalise=normalise)
    return fit(x, y, blocks, kernel=kernel, restarts=restarts, seed=seed, normalise=normalise)


__all__ = ["BLOCK_NAMES", "RouteData", "route_data", "f1_score", "guess_params",
           "target_transform", "to_counts", "fit_envelope"]
