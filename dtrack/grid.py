"""Metric grids: shape, cell size and the cell that holds the sensor, shared by the scan
rasteriser, the filter's warp and the simulators.

On a grid X (forward) points up, decreasing the row, and Y (right) increases the column; a cell's
centre is `x = (c_i - i) s`, `y = (j - c_j) s` for the sensor cell `(c_i, c_j)` (docs/conventions.md).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

__all__ = ["GridConfig", "cell_centres", "points_to_cells"]


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """A metric grid `(height, width)`; hashable so it can decide array shapes under jit."""

    height: int
    width: int
    cell_size: float = 1.0
    """Side of one square cell, metres (or world units)."""
    origin: tuple[float, float] | None = None
    """`(c_i, c_j)`, the (fractional) cell holding the sensor origin; None = the grid centre."""

    def __post_init__(self):
        if int(self.height) < 1 or int(self.width) < 1:
            raise ValueError(f"GridConfig: height and width must be >= 1, got "
                             f"({self.height}, {self.width})")
        if not (np.isfinite(self.cell_size) and self.cell_size > 0):
            raise ValueError(f"GridConfig: cell_size must be a positive finite number of metres, "
                             f"got {self.cell_size}")
        if self.origin is not None and (len(self.origin) != 2
                                        or not np.all(np.isfinite(self.origin))):
            raise ValueError(f"GridConfig: origin must be a finite (c_i, c_j) cell, got "
                             f"{self.origin}")

    @property
    def centre(self) -> tuple[float, float]:
        """`(c_i, c_j)` of the sensor: `origin`, or the grid centre when it is None."""
        if self.origin is not None:
            return (float(self.origin[0]), float(self.origin[1]))
        return ((self.height - 1) / 2.0, (self.width - 1) / 2.0)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)


def cell_centres(grid: GridConfig) -> np.ndarray:
    """Metric `(x, y)` of every cell centre, `(H, W, 2)` float32 (a static NumPy constant)."""
    c_i, c_j = grid.centre
    i, j = np.meshgrid(np.arange(grid.height), np.arange(grid.width), indexing="ij")
    xy = np.stack([(c_i - i) * grid.cell_size, (j - c_j) * grid.cell_size], -1)
    return xy.astype(np.float32)


def points_to_cells(grid: GridConfig, points):
    """Metric points `(..., 2)` -> fractional `(i, j)` cell coordinates `(..., 2)`."""
    c_i, c_j = grid.centre
    return jnp.stack(
        [c_i - points[..., 0] / grid.cell_size, c_j + points[..., 1] / grid.cell_size], -1
    )
