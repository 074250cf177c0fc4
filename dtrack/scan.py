"""Laser scans to the filter's input grids: a planar scan (any beam count, field of view, angular
order, range limits and mounting) -> `(H, W, 2)` visibility / occupancy, and a planar scan from a
3-D point cloud. One implementation, used by the robot-side code and by every simulator.

Ranges follow ROS REP-117: a finite reading in `[range_min, range_max]` is a return; `+inf` means
nothing within range (the beam is free up to `range_max`); `-inf` means too close and `NaN` an
invalid reading (the beam observes nothing); a finite reading outside the limits is discarded.

The rule, for a grid whose sensor cell is `grid.centre` and a laser mounted at `cfg.mount` in the
grid's frame (docs/conventions.md):
- **occupied**: every cell that holds the end point of a return (a scatter over beams, so no
  return is lost however the beams and cells line up);
- **visible**: every occupied cell; every cell within the fan whose centre lies in front of the
  return of its nearest beam (the ray traversed it); and the cell that holds the laser;
- everything else (behind a return, outside the field of view, beyond `range_max`) is unobserved.
Beam and cell lookups depend on the configs alone, so they are NumPy constants at trace time.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dtrack import se2
from dtrack.grid import GridConfig, cell_centres

__all__ = ["ScanConfig", "rasterise", "rasterise_labels", "grids", "scan_from_points"]


@dataclasses.dataclass(frozen=True)
class ScanConfig:
    """Beam geometry of a planar laser, in the project's frame (X forward, Y right, bearings
    positive clockwise seen from above); hashable, so it is static under jit.

    Beam `k` points at `angle_min + k * angle_increment` in the laser frame; a negative increment
    is the other angular order. `mount` is the laser's pose `(x, y, yaw)` in the grid's frame
    (metres, radians), the grid's origin being its sensor cell. `ScanConfig.from_ros` takes a
    `sensor_msgs/LaserScan`'s fields (REP-103: counter-clockwise) as they are.
    """

    n_beams: int
    angle_min: float
    """Bearing of beam 0 [rad]."""
    angle_increment: float
    """Bearing step between beams [rad]; either sign."""
    range_min: float = 0.0
    """Shortest valid return [m]."""
    range_max: float = 30.0
    """Longest valid return [m]; `+inf` readings are free up to here."""
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Pose of the laser in the grid frame `(x [m], y [m], yaw [rad])`."""

    def __post_init__(self):
        if not isinstance(self.n_beams, (int, np.integer)) or self.n_beams < 1:
            raise ValueError(f"ScanConfig.n_beams must be an integer >= 1, got {self.n_beams!r}")
        for name in ("angle_min", "angle_increment", "range_min", "range_max"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"ScanConfig.{name} must be finite, got {getattr(self, name)}")
        if self.angle_increment == 0.0 and self.n_beams > 1:
            raise ValueError("ScanConfig.angle_increment must be non-zero for n_beams > 1")
        if abs(self.angle_increment) * (self.n_beams - 1) > 2 * math.pi + 1e-6:
            raise ValueError(f"ScanConfig: {self.n_beams} beams of {self.angle_increment} rad "
                             f"span more than 360 deg")
        if not 0.0 <= self.range_min < self.range_max:
            raise ValueError(f"ScanConfig needs 0 <= range_min < range_max, got "
                             f"[{self.range_min}, {self.range_max}]")
        if len(self.mount) != 3 or not all(math.isfinite(v) for v in self.mount):
            raise ValueError(f"ScanConfig.mount must be a finite (x, y, yaw), got {self.mount}")

    @classmethod
    def uniform(cls, n_beams: int, fov_deg: float, **kw) -> "ScanConfig":
        """`n_beams` evenly spaced over `fov_deg`, both ends included, centred straight ahead
        (the thesis's Hokuyo: `uniform(1081, 270.0)`; a 360 deg lidar: `uniform(1441, 360.0)`)."""
        step = math.radians(fov_deg) / (n_beams - 1) if n_beams > 1 else 0.0
        return cls(n_beams, -math.radians(fov_deg) / 2.0, step, **kw)

    @classmethod
    def from_ros(cls, n_beams: int, angle_min: float, angle_increment: float,
                 range_min: float, range_max: float,
                 mount_ros: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> "ScanConfig":
        """From a LaserScan's fields and the laser's pose in the base frame, all REP-103."""
        mount = tuple(float(v) for v in np.asarray(se2.from_ros(np.asarray(mount_ros, float))))
        return cls(int(n_beams), -float(angle_min), -float(angle_increment), float(range_min),
                   float(range_max), mount)

    @property
    def angles(self) -> np.ndarray:
        """Beam bearings `(n_beams,)` in the laser frame, radians."""
        return (self.angle_min + self.angle_increment * np.arange(self.n_beams)).astype(np.float32)


def _beam_lookup(cfg: ScanConfig, grid: GridConfig):
    """Static per-cell tables: nearest beam `(H, W)` int32, inside the fan, distance from the
    laser `(H, W)` and the laser's own cell `(H, W)` bool."""
    xy = cell_centres(grid).astype(np.float64)
    mount = np.asarray(cfg.mount, np.float64)
    c, s = np.cos(mount[2]), np.sin(mount[2])
    local = (xy - mount[:2]) @ np.array([[c, -s], [s, c]])  # se2.to_local, in float64
    dist = np.hypot(local[..., 0], local[..., 1])
    bearing = np.arctan2(local[..., 1], local[..., 0])
    step = abs(cfg.angle_increment) or 1.0
    sign = 1.0 if cfg.angle_increment >= 0 else -1.0
    turn = np.mod(sign * (bearing - cfg.angle_min), 2 * np.pi) / step  # beams from beam 0
    k = np.round(turn)
    wrapped = np.round(turn - 2 * np.pi / step)  # the same bearing reached the other way round
    in_fov = (k <= cfg.n_beams - 1) | (wrapped >= 0)
    if cfg.n_beams == 1:
        in_fov = np.abs(turn) <= 0.5
    k = np.where(k <= cfg.n_beams - 1, k, 0).astype(np.int32)
    c_i, c_j = grid.centre
    i0, j0 = np.floor(c_i - mount[0] / grid.cell_size + 0.5), np.floor(c_j + mount[1] /
                                                                        grid.cell_size + 0.5)
    own = np.zeros(grid.shape, bool)
    if 0 <= i0 < grid.height and 0 <= j0 < grid.width:
        own[int(i0), int(j0)] = True
    return k, in_fov, dist.astype(np.float32), own


def _end_cells(cfg: ScanConfig, grid: GridConfig, ranges: jax.Array):
    """Flat cell index `(n_beams,)` of every return's end point (H * W where there is none)."""
    valid = (ranges >= cfg.range_min) & (ranges <= cfg.range_max)  # False for NaN and +-inf
    r = jnp.where(valid, ranges, 0.0)
    a = jnp.asarray(cfg.angles) + np.float32(cfg.mount[2])
    x = np.float32(cfg.mount[0]) + r * jnp.cos(a)
    y = np.float32(cfg.mount[1]) + r * jnp.sin(a)
    c_i, c_j = grid.centre
    i = jnp.floor(c_i - x / grid.cell_size + 0.5).astype(jnp.int32)
    j = jnp.floor(c_j + y / grid.cell_size + 0.5).astype(jnp.int32)
    inside = valid & (i >= 0) & (i < grid.height) & (j >= 0) & (j < grid.width)
    return jnp.where(inside, i * grid.width + j, grid.height * grid.width), inside


def _check_ranges(cfg: ScanConfig, ranges) -> jax.Array:
    ranges = jnp.asarray(ranges)
    if ranges.shape != (cfg.n_beams,):
        raise ValueError(f"ranges must have shape ({cfg.n_beams},) = (n_beams,) of the "
                         f"ScanConfig, got {ranges.shape}; vmap for batches")
    return ranges.astype(jnp.float32)


def rasterise(cfg: ScanConfig, grid: GridConfig, ranges) -> tuple[jax.Array, jax.Array]:
    """One scan -> `(visibility, occupancy)`, each `(H, W)` float32 in {0, 1} (module rule).

    Args:
      cfg: beam geometry, range limits and mounting (static).
      grid: grid shape, cell size and sensor cell (static).
      ranges: `(n_beams,)` metres, REP-117 values allowed (+inf, -inf, NaN).
    Jittable and vmappable over `ranges`.
    """
    ranges = _check_ranges(cfg, ranges)
    k, in_fov, dist, own = _beam_lookup(cfg, grid)
    free_len = jnp.where((ranges >= cfg.range_min) & (ranges <= cfg.range_max), ranges,
                         jnp.where(ranges == jnp.inf, np.float32(cfg.range_max), 0.0))
    free = in_fov & (dist < free_len[k])
    idx, _ = _end_cells(cfg, grid, ranges)
    n_cells = grid.height * grid.width
    occ = jnp.zeros((n_cells,), bool).at[idx].set(True, mode="drop").reshape(grid.shape)
    visible = occ | free | own
    return visible.astype(jnp.float32), occ.astype(jnp.float32)


def rasterise_labels(cfg: ScanConfig, grid: GridConfig, ranges, labels) -> jax.Array:
    """Per-cell class `(H, W)` int32 from per-beam labels `(n_beams,)` int (>= 0, -1 = none):
    the largest label among the returns whose end point the cell holds, -1 where none."""
    ranges = _check_ranges(cfg, ranges)
    idx, inside = _end_cells(cfg, grid, ranges)
    lab = jnp.where(inside, jnp.asarray(labels, jnp.int32), -1)
    n_cells = grid.height * grid.width
    out = jnp.full((n_cells,), -1, jnp.int32).at[idx].max(lab, mode="drop")
    return out.reshape(grid.shape)


def grids(cfg: ScanConfig, grid: GridConfig, ranges) -> jax.Array:
    """`rasterise` stacked as the filter's input `(..., H, W, 2)` (visibility, occupancy), for
    ranges `(..., n_beams)` with any leading shape."""
    ranges = jnp.asarray(ranges)
    if ranges.shape[-1:] != (cfg.n_beams,):
        raise ValueError(f"ranges must have shape (..., {cfg.n_beams}), got {ranges.shape}")
    flat = ranges.reshape(-1, cfg.n_beams)
    vis, occ = _grids_jit(cfg, grid, flat)
    return jnp.stack([vis, occ], -1).reshape(ranges.shape[:-1] + (*grid.shape, 2))


def _grids_batch(cfg, grid, flat):
    return jax.vmap(lambda r: rasterise(cfg, grid, r))(flat)


_grids_jit = jax.jit(_grids_batch, static_argnums=(0, 1))


def scan_from_points(cfg: ScanConfig, points, valid=None, z_min: float = 0.6,
                     z_max: float = 1.5) -> jax.Array:
    """A planar scan `(n_beams,)` from a 3-D point cloud: the nearest point between two heights
    in each beam's bearing bin (the thesis: 0.6-1.5 m), `+inf` where a bin holds none.

    Args:
      points: `(N, 3)` in the laser frame of `cfg`, project axes (X forward, Y right, Z up);
        convert a `sensor_msgs/PointCloud2` (Y left) with `se2.from_ros` on `(x, y)` first.
      valid: optional `(N,)` bool mask (fixed-size clouds); NaN points are ignored.
      z_min, z_max: height band [m] in the laser frame.
    Points nearer than `range_min` or beyond `range_max` are dropped. Jittable, vmappable.
    """
    points = jnp.asarray(points, jnp.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3) = (x, y, z), got {points.shape}")
    if not z_min < z_max:
        raise ValueError(f"scan_from_points needs z_min < z_max, got [{z_min}, {z_max}]")
    ok = jnp.all(jnp.isfinite(points), -1)
    if valid is not None:
        ok = ok & jnp.asarray(valid, bool)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = jnp.hypot(x, y)
    ok = ok & (z >= z_min) & (z <= z_max) & (r >= cfg.range_min) & (r <= cfg.range_max)
    step = abs(cfg.angle_increment) or 1.0
    sign = 1.0 if cfg.angle_increment >= 0 else -1.0
    turn = jnp.mod(sign * (jnp.arctan2(y, x) - cfg.angle_min), 2 * np.pi) / step
    k = jnp.round(turn)
    k = jnp.where(k <= cfg.n_beams - 1, k, jnp.where(turn - 2 * np.pi / step >= -0.5, 0, -1))
    ok = ok & (k >= 0)
    idx = jnp.where(ok, k, cfg.n_beams).astype(jnp.int32)
    return jnp.full((cfg.n_beams,), jnp.inf, jnp.float32).at[idx].min(
        jnp.where(ok, r, jnp.inf), mode="drop")
