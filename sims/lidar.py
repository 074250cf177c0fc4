"""A 2D laser range finder: analytic ray tracing of circles and segments, a real scanner's
artefacts, and the unoccluded ground truth (the network input of docs/conventions.md).

Everything here works in the sensor frame (origin at the sensor, X forward, Y right). A scene is a
fixed-size set of circles plus a fixed-size set of line segments (polygon edges, e.g. buildings),
each with a valid mask, so the same compiled code serves any number of objects up to the maximum.

Scans become grids through `dtrack.scan.rasterise`, the rule a robot's own scans go through
(every return occupies the cell that holds its end point; cells in front of it on its beam are
free; cells behind it unobserved). The simulators read a miss as `max_range`; `rasterise` here
turns it into REP-117's `+inf` and keeps cells at or beyond `max_range` unobserved.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dtrack import scan as dscan
from sims.geometry import GridConfig, cell_centres

_EPS = 1e-9
_RANGE_BOUND = 1e4  # metres, above every simulated max_range


@dataclasses.dataclass(frozen=True)
class LidarConfig:
    """Beam layout: `n_beams` evenly spaced over `fov_deg`, both ends included, centred ahead.

    The default (1441 beams over 360 deg) is the thesis sensor: 0.25 deg steps, the first beam at
    -180 deg and the last at +180 deg (the same direction, traced twice). A 270 deg sensor with
    0.25 deg steps is `LidarConfig(n_beams=1081, fov_deg=270.0)`.
    """

    n_beams: int = 1441
    fov_deg: float = 360.0

    @property
    def step_rad(self) -> float:
        return float(np.deg2rad(self.fov_deg) / (self.n_beams - 1))

    @property
    def first_rad(self) -> float:
        return float(-np.deg2rad(self.fov_deg) / 2.0)

    @property
    def angles(self) -> np.ndarray:
        """Beam bearings `(n_beams,)` in radians (0 ahead, positive to the right)."""
        return (self.first_rad + self.step_rad * np.arange(self.n_beams)).astype(np.float32)

    @property
    def scan_config(self) -> dscan.ScanConfig:
        """The same beams as a `dtrack.scan.ScanConfig`. Its `range_max` is a bound above any
        simulated return; a simulator's own (traced) `max_range` is applied by `rasterise`."""
        return dscan.ScanConfig(self.n_beams, self.first_rad, self.step_rad, 0.0, _RANGE_BOUND)


@struct.dataclass
class Scene:
    """Objects in the sensor frame; invalid entries are ignored."""

    centres: jax.Array  # (N, 2) float32, circle centres (x, y)
    radii: jax.Array  # (N,) float32
    circle_valid: jax.Array  # (N,) bool
    segments: jax.Array  # (M, 2, 2) float32, end points (x, y) of each segment
    segment_valid: jax.Array  # (M,) bool

    @classmethod
    def from_circles(cls, centres, radii, valid=None) -> "Scene":
        centres = jnp.asarray(centres, jnp.float32)
        n = centres.shape[0]
        valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
        return cls(centres, jnp.broadcast_to(jnp.asarray(radii, jnp.float32), (n,)), valid,
                   jnp.zeros((0, 2, 2), jnp.float32), jnp.zeros((0,), bool))

    @classmethod
    def from_segments(cls, segments, valid=None) -> "Scene":
        segments = jnp.asarray(segments, jnp.float32)
        m = segments.shape[0]
        valid = jnp.ones((m,), bool) if valid is None else jnp.asarray(valid, bool)
        return cls(jnp.zeros((0, 2), jnp.float32), jnp.zeros((0,), jnp.float32),
                   jnp.zeros((0,), bool), segments, valid)


def ray_circle_distances(directions, centres, radii, valid):
    """Distance along each unit ray from the origin to the first circle boundary.

    Args:
      directions: (B, 2) unit vectors.
      centres: (N, 2); radii: (N,); valid: (N,) bool.
    Returns:
      (B, N) distances, `inf` for a miss; 0 where the origin lies inside the circle.
    """
    t_closest = directions @ centres.T  # (B, N) projection of each centre on each ray
    r2 = (radii**2)[None]
    miss2 = jnp.sum(centres**2, -1)[None] - t_closest**2  # squared distance from centre to the line
    half_chord = jnp.sqrt(jnp.maximum(r2 - miss2, 0.0))
    t_near = t_closest - half_chord
    hit = (miss2 <= r2) & (t_near >= 0.0)
    inside = jnp.sum(centres**2, -1)[None] < r2
    dist = jnp.where(hit, t_near, jnp.inf)
    dist = jnp.where(inside, 0.0, dist)
    return jnp.where(valid[None], dist, jnp.inf)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ray_segment_distances(directions, segments, valid):
    """Distance along each unit ray from the origin to each segment.

    Solves `t u = p + s (q - p)` with `t >= 0`, `0 <= s <= 1`; parallel rays miss.

    Args:
      directions: (B, 2) unit vectors.
      segments: (M, 2, 2) end points `p = segments[:, 0]`, `q = segments[:, 1]`.
      valid: (M,) bool.
    Returns:
      (B, M) distances, `inf` for a miss.
    """
    p, edge = segments[None, :, 0], segments[None, :, 1] - segments[None, :, 0]  # (1, M, 2)
    u = directions[:, None, :]  # (B, 1, 2)
    denom = _cross(u, edge)  # (B, M)
    ok = jnp.abs(denom) > _EPS
    safe = jnp.where(ok, denom, 1.0)
    t = _cross(p, edge) / safe
    s = _cross(p, u) / safe
    hit = ok & (t >= 0.0) & (s >= 0.0) & (s <= 1.0) & valid[None]
    return jnp.where(hit, t, jnp.inf)


def scan(cfg: LidarConfig, scene: Scene, max_range):
    """Ranges of every beam, `(n_beams,)` float32, clipped to `max_range` (a miss reads max).
    (Under jit the unused hit indices of `scan_with_hits` are dead code and cost nothing.)"""
    return scan_with_hits(cfg, scene, max_range)[0]


def scan_with_hits(cfg: LidarConfig, scene: Scene, max_range):
    """`scan`, plus the primitive each beam hit `(n_beams,)` int32: circle `i` is `i`, segment
    `j` is `n_circles + j` (meaningless where the beam reads `max_range`)."""
    angles = cfg.angles
    directions = jnp.asarray(np.stack([np.cos(angles), np.sin(angles)], -1))
    hits = jnp.concatenate(
        [
            ray_circle_distances(directions, scene.centres, scene.radii, scene.circle_valid),
            ray_segment_distances(directions, scene.segments, scene.segment_valid),
        ],
        axis=1,
    )  # (n_beams, n_circles + n_segments)
    ranges = jnp.minimum(jnp.min(hits, axis=1, initial=jnp.inf), max_range).astype(jnp.float32)
    if hits.shape[1] == 0:
        return ranges, jnp.zeros(hits.shape[0], jnp.int32)
    return ranges, jnp.argmin(hits, axis=1).astype(jnp.int32)


def imperfect(key, ranges, drop_prob, max_range, range_noise=0.0, p_mixed=0.0, edge_gap=0.5):
    """A real scanner's artefacts applied to ideal `ranges (n_beams,)`:

    - range noise: Gaussian, std `range_noise` metres, on every return;
    - mixed pixels: a beam whose neighbour (either side) reads more than `edge_gap` further, on
      something (not max range), straddles a depth edge; with probability `p_mixed` it returns
      a range uniformly between its own and that neighbour's, a point in the air behind the
      object's silhouette (the veiling effect of single-echo scanners such as the UTM-30LX);
    - dropouts: with probability `drop_prob (n_beams,)` (the hit surface's) a beam returns
      nothing and reads `max_range`, i.e. free space through the object (dark or specular
      paint and glass).

    All probabilities zero and `range_noise` 0 return `ranges` unchanged."""
    k_noise, k_mix, k_frac, k_drop = jax.random.split(key, 4)
    n = ranges.shape[0]
    hit = ranges < max_range
    left = jnp.concatenate([ranges[:1], ranges[:-1]])
    right = jnp.concatenate([ranges[1:], ranges[-1:]])
    behind = jnp.maximum(jnp.where(left < max_range, left, 0.0),
                         jnp.where(right < max_range, right, 0.0))
    edge = hit & (behind > ranges + edge_gap)
    mixed = edge & jax.random.bernoulli(k_mix, p_mixed, (n,))
    out = jnp.where(mixed, ranges + jax.random.uniform(k_frac, (n,)) * (behind - ranges), ranges)
    out = out + range_noise * jax.random.normal(k_noise, (n,)) * hit.astype(out.dtype)
    dropped = hit & jax.random.bernoulli(k_drop, drop_prob, (n,))
    out = jnp.where(dropped | ~hit, max_range, jnp.clip(out, 0.0, max_range))
    return out.astype(jnp.float32)


def rasterise(cfg: LidarConfig, grid: GridConfig, ranges, max_range):
    """Scan -> `(visibility, occupancy)`, each `(H, W)` float32 in {0, 1}, by
    `dtrack.scan.rasterise`.

    Args:
      ranges: (n_beams,) from `scan` (a miss reads `max_range`).
      max_range: returns at or beyond it are misses: the beam is free up to `max_range`, and
        cells whose centre lies at or beyond it stay unobserved. May be traced.
    """
    ranges = jnp.asarray(ranges, jnp.float32)
    visible, occupied = dscan.rasterise(cfg.scan_config, grid,
                                        jnp.where(ranges < max_range, ranges, jnp.inf))
    xy = cell_centres(grid)
    beyond = jnp.asarray(np.hypot(xy[..., 0], xy[..., 1])) >= max_range
    return jnp.where(beyond, occupied, visible), occupied


class Unoccluded(NamedTuple):
    occupancy: jax.Array  # (H, W) float32, 1 where a cell centre lies inside a valid circle
    object_id: jax.Array  # (H, W) int32, index of the (lowest-index) covering circle, -1 if none
    label: jax.Array  # (H, W) int32, `classes[object_id]`, -1 if none


def unoccluded(grid: GridConfig, centres, radii, valid, classes=None) -> Unoccluded:
    """Ground truth: every cell whose centre lies inside a circle, seen or not.

    Args:
      centres: (N, 2) sensor frame; radii: (N,); valid: (N,) bool.
      classes: optional (N,) int32 class of each circle (defaults to 0 for all).
    """
    xy = cell_centres(grid)
    n = centres.shape[0]
    d2 = ((xy[..., :1] - centres[None, None, :, 0]) ** 2
          + (xy[..., 1:] - centres[None, None, :, 1]) ** 2)  # (H, W, N)
    inside = (d2 <= (radii**2)[None, None]) & valid[None, None]
    # A min-reduction over indices (not argmax + gather) is several times faster on CPU.
    first = jnp.min(jnp.where(inside, jnp.arange(n, dtype=jnp.int32), n), -1, initial=n)
    covered = first < n
    object_id = jnp.where(covered, first, -1)
    classes = jnp.zeros((n,), jnp.int32) if classes is None else jnp.asarray(classes, jnp.int32)
    label = jnp.where(covered, jnp.append(classes, -1)[first], -1)
    return Unoccluded(covered.astype(jnp.float32), object_id, label)
