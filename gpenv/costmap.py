"""The localisation envelope as a 2D cost map around a taught route, the form a planner consumes.

Every cell centre within `max_offset` of the taught path is projected onto it (arc length s, signed
cross-track d); its inputs are the bag-of-words of the keyframe nearest along the path, d and the
path curvature c(s) (or s instead of the bag-of-words for the DAP model), and the fitted model's
predictive mean and standard deviation of the number of matched landmarks fill the map. Cells off
the corridor, or beyond the route's ends, are NaN.

Grid geometry (world frame x east, y north, metres): row 0 is the northern edge and rows grow
southwards, columns grow eastwards, like an image of the map with north up. Cell (i, j) has centre
`(origin[0] + j * cell_size, origin[1] - i * cell_size)`, so `origin` is the centre of cell (0, 0).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
from scipy.stats import norm

from gpenv.features import PathSpline, envelope_inputs


@dataclasses.dataclass(frozen=True)
class CostMap:
    """Predicted matches on a regular grid (H rows, W columns)."""

    mean: np.ndarray  # (H, W) float64 predicted number of matched landmarks, NaN off the corridor
    std: np.ndarray  # (H, W) float64 predictive standard deviation, same units
    origin: tuple[float, float]  # world (x, y) of the centre of cell (0, 0), metres
    cell_size: float  # metres
    frame: str = "world"  # name of the frame of `origin` (x east, y north)

    def __post_init__(self):
        if self.mean.ndim != 2 or self.mean.shape != self.std.shape:
            raise ValueError(f"mean and std must be (H, W) arrays of one shape, got {self.mean.shape} "
                             f"and {self.std.shape}")
        if not self.cell_size > 0:
            raise ValueError(f"cell_size must be > 0 metres, got {self.cell_size}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.mean.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top) cell edges in metres, for `imshow(..., extent=...)`."""
        h, w = self.shape
        half = self.cell_size / 2
        x0, y0 = self.origin
        return (x0 - half, x0 + (w - 1) * self.cell_size + half, y0 - (h - 1) * self.cell_size - half, y0 + half)

    def cell_centres(self) -> np.ndarray:
        """World (x, y) of every cell centre, `(H, W, 2)`."""
        h, w = self.shape
        i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        return np.stack([self.origin[0] + j * self.cell_size, self.origin[1] - i * self.cell_size], -1)

    def to_cell(self, points: np.ndarray) -> np.ndarray:
        """Integer (i, j) `(n, 2)` of the cells holding world points `(n, 2)` (may fall outside)."""
        pts = np.asarray(points, np.float64).reshape(-1, 2)
        j = np.round((pts[:, 0] - self.origin[0]) / self.cell_size).astype(np.int64)
        i = np.round((self.origin[1] - pts[:, 1]) / self.cell_size).astype(np.int64)
        return np.stack([i, j], -1)

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std `(n,)` at world points `(n, 2)`; NaN outside the grid."""
        ij = self.to_cell(points)
        h, w = self.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < h) & (ij[:, 1] >= 0) & (ij[:, 1] < w)
        mean, std = np.full(len(ij), np.nan), np.full(len(ij), np.nan)
        mean[inside] = self.mean[ij[inside, 0], ij[inside, 1]]
        std[inside] = self.std[ij[inside, 0], ij[inside, 1]]
        return mean, std

    def failure_probability(self, threshold: float = 25.0) -> np.ndarray:
        """P(matches < threshold) per cell `(H, W)` under the Gaussian prediction: a cost in [0, 1]."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return norm.cdf((threshold - self.mean) / np.maximum(self.std, 1e-9))


def envelope_costmap(predict: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], path: PathSpline,
                     keyframe_s: np.ndarray, *, model: str = "bow", keyframe_bow: np.ndarray | None = None,
                     cell_size: float = 0.25, max_offset: float = 1.5, frame: str = "world") -> CostMap:
    """Predicts the envelope on a grid covering the corridor |d| <= max_offset around `path`.

    Args:
      predict: maps GP inputs `(Q, D)` to predictive (mean, std) `(Q,)` each, e.g. a closure over
        `gpenv.predict`.
      path: the taught path.
      keyframe_s: `(N,)` arc lengths of the keyframes along `path`.
      model: 'bow', 'dap' or 'no_appearance' (see `features.envelope_inputs`).
      keyframe_bow: `(N, K)` bag-of-words of each keyframe, needed by 'bow'.
      cell_size, max_offset: metres.
    """
    keyframe_s = np.asarray(keyframe_s, np.float64)
    if keyframe_s.ndim != 1 or len(keyframe_s) < 1:
        raise ValueError(f"keyframe_s must be a non-empty (N,) array, got shape {keyframe_s.shape}")
    if model == "bow" and (keyframe_bow is None or np.shape(keyframe_bow)[0] != len(keyframe_s)):
        raise ValueError(f"model 'bow' needs keyframe_bow of shape (N={len(keyframe_s)}, K), got "
                         f"{None if keyframe_bow is None else np.shape(keyframe_bow)}")
    if not cell_size > 0 or not max_offset > 0:
        raise ValueError(f"cell_size and max_offset must be > 0 metres, got {cell_size}, {max_offset}")
    # cell centres on multiples of cell_size, so maps of one cell size share a lattice
    lo = np.floor((path.dense_xy.min(0) - max_offset) / cell_size - 1) * cell_size
    hi = np.ceil((path.dense_xy.max(0) + max_offset) / cell_size + 1) * cell_size
    w, h = (np.round((hi - lo) / cell_size).astype(int) + 1)
    origin = (float(lo[0]), float(hi[1]))
    grid = CostMap(np.full((h, w), np.nan), np.full((h, w), np.nan), origin, float(cell_size), frame)
    centres = grid.cell_centres().reshape(-1, 2)
    s, d = path.project(centres)
    along = np.sum((centres - path.position(s)) * path.tangent(s), 1)
    keep = (np.abs(d) <= max_offset) & (np.abs(along) <= cell_size / 2)
    s, d = s[keep], d[keep]
    nearest = np.argmin(np.abs(s[:, None] - keyframe_s[None]), 1)
    bow = None if keyframe_bow is None else np.asarray(keyframe_bow)[nearest]
    x, _ = envelope_inputs(model, d=d, c=path.curvature(s), bow=bow, s=s)
    mean, std = predict(x)
    grid.mean.reshape(-1)[keep] = mean
    grid.std.reshape(-1)[keep] = std
    return grid
