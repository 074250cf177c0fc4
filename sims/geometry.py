"""SE(2) poses and grid geometry shared by the simulators.

Frames follow docs/conventions.md: X forward, Y right, yaw positive clockwise seen from above,
and a pose `(x, y, theta)` maps a point `p` of its own frame to `R(theta) p + (x, y)` in the
parent frame. On a grid X points up (decreasing row) and Y right (increasing column).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np


def wrap_angle(a):
    """Wraps angles to [-pi, pi)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def rotation(theta):
    """Rotation matrices `(..., 2, 2)` acting on `(x, y)` column vectors."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def to_parent(pose, points):
    """Points `(..., 2)` given in the frame of `pose (3,)` -> coordinates in the parent frame."""
    return points @ rotation(pose[2]).T + pose[:2]


def to_local(pose, points):
    """Points `(..., 2)` in the parent frame -> coordinates in the frame of `pose (3,)`."""
    return (points - pose[:2]) @ rotation(pose[2])


def compose(a, b):
    """`T_ac = T_ab T_bc`: pose `b (3,)` given in frame `a (3,)` -> pose in the parent of `a`."""
    return jnp.concatenate([to_parent(a, b[:2]), wrap_angle(a[2:] + b[2:])])


def inverse(pose):
    """The parent frame's pose `(3,)` expressed in the frame of `pose (3,)`."""
    return jnp.concatenate([to_local(pose, jnp.zeros(2, pose.dtype)), wrap_angle(-pose[2:])])


def relative(prev, cur):
    """`T_{prev,cur}`: the pose `cur (3,)` expressed in the frame of `prev (3,)` (both world)."""
    return compose(inverse(prev), cur)


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """A metric grid `(height, width)`; hashable so it can decide array shapes under jit."""

    height: int
    width: int
    cell_size: float = 1.0
    """Side of one square cell, metres (or world units)."""
    origin: tuple[float, float] | None = None
    """`(c_i, c_j)`, the (fractional) cell holding the sensor origin; None = the grid centre."""

    @property
    def centre(self) -> tuple[float, float]:
        if self.origin is not None:
            return self.origin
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
