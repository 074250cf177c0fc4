"""The space-time cost volume a planner searches: per future step and cell, the risk of meeting an
object (the tracker's predicted occupancy, grown by the robot's radius) and, where a taught route
exists, the risk of losing localisation (the envelope).

All grids are in the robot's current frame (rows against X, columns along Y, the robot at the
sensor cell; docs/conventions.md). Slice t of the volume is the prediction t + 1 steps ahead with
zero future ego-motion: the frame stays fixed in the world at the current pose, so the prediction
does not depend on the plan and one volume serves every candidate path.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage
from scipy.stats import norm

__all__ = ["CostVolume", "inflate", "collision_risk", "localisation_failure", "build"]


def _check_grids(x, name: str, ndim: int) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim != ndim:
        dims = "(T, H, W)" if ndim == 3 else "(H, W)"
        raise ValueError(f"{name} must have shape {dims}, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return x


def inflate(grid, radius: int) -> np.ndarray:
    """Grow every cell's value over a disc of `radius` cells (a max filter): a robot of that
    radius whose centre is in a cell overlaps anything within the disc. grid `(..., H, W)`."""
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 0:
        raise ValueError(f"radius must be an integer >= 0 cells, got {radius!r}")
    grid = np.asarray(grid, np.float64)
    if radius == 0:
        return grid.copy()
    r = np.arange(-radius, radius + 1)
    disc = (r[:, None] ** 2 + r[None, :] ** 2) <= radius ** 2 + 1e-9
    footprint = disc.reshape((1,) * (grid.ndim - 2) + disc.shape)
    return ndimage.maximum_filter(grid, footprint=footprint, mode="constant", cval=0.0)


def collision_risk(mean, spread=None, beta: float = 0.0) -> np.ndarray:
    """Occupancy risk `clip(mean + beta * spread, 0, 1)`, `(T, H, W)`: beta = 0 plans on the mean
    prediction; beta > 0 is risk-averse, paying for the ensemble's disagreement as well."""
    mean = _check_grids(mean, "mean", 3)
    if not (np.isfinite(beta) and beta >= 0):
        raise ValueError(f"beta must be a finite number >= 0, got {beta}")
    if mean.size and (mean.min() < 0 or mean.max() > 1):
        raise ValueError(f"mean must be probabilities in [0, 1], got [{mean.min():g}, "
                         f"{mean.max():g}]")
    if spread is None or beta == 0:
        return mean
    spread = _check_grids(spread, "spread", 3)
    if spread.shape != mean.shape:
        raise ValueError(f"spread must have the shape of mean {mean.shape}, got {spread.shape}")
    return np.clip(mean + beta * spread, 0.0, 1.0)


def localisation_failure(mean, std, threshold: float = 25.0, target: str = "sqrt",
                         off_route: float = 1.0) -> np.ndarray:
    """P(matched landmarks < threshold) under the GP's Gaussian predictive distribution, in the
    space the GP was fitted in: with the sqrt target the event is sqrt(count) < sqrt(threshold)
    (below 5 for 25), which is not the same probability as thresholding a squared-back mean.

    Args:
      mean, std: `(...)` predictive mean and standard deviation of the fitted target (for a new
        observation, i.e. with the noise), NaN where the cell is off the taught corridor.
      target: 'sqrt' (GP on sqrt(count), gpenv's default) or 'count'.
      off_route: the value of cells without a prediction (1: assume localisation fails there).
    """
    if target not in ("sqrt", "count"):
        raise ValueError(f"target must be 'sqrt' or 'count', got {target!r}")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0 matched landmarks, got {threshold}")
    mean, std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
    if mean.shape != std.shape:
        raise ValueError(f"mean and std must share one shape, got {mean.shape} and {std.shape}")
    level = np.sqrt(threshold) if target == "sqrt" else threshold
    with np.errstate(invalid="ignore", divide="ignore"):
        p = norm.cdf((level - mean) / np.maximum(std, 1e-9))
    return np.where(np.isfinite(mean) & np.isfinite(std), p, off_route)


@dataclasses.dataclass(frozen=True)
class CostVolume:
    """What the planner pays per arrival in a cell at a future step."""

    collision: np.ndarray  # (T, H, W) float64 in [0, 1], inflated occupancy risk
    envelope: np.ndarray  # (H, W) float64 in [0, 1], localisation failure probability (0: none)

    @property
    def horizon(self) -> int:
        return self.collision.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        return self.collision.shape[1:]


def build(mean, spread=None, *, beta: float = 0.0, robot_radius: int = 1,
          envelope=None) -> CostVolume:
    """The cost volume from a tracker's prediction `mean (T, H, W)` (optional ensemble `spread`),
    grown by `robot_radius` cells, and an optional envelope failure map `(H, W)`."""
    risk = inflate(collision_risk(mean, spread, beta), robot_radius)
    if envelope is None:
        env = np.zeros(risk.shape[1:])
    else:
        env = _check_grids(envelope, "envelope", 2)
        if env.shape != risk.shape[1:]:
            raise ValueError(f"envelope must have shape (H, W) = {risk.shape[1:]}, got {env.shape}")
    return CostVolume(risk, env)
