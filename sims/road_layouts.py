"""The RoadLayouts simulator of thesis 6.3.1: circles driving along 25 procedural two-way road
layouts (17 train, 8 test), seen by a laser at the bottom edge of a 63 x 63 grid.

Choices the thesis leaves open:
- Units are cells (1 unit = 1 cell). The sensor sits at the centre of the bottom edge, one cell
  below the centre of the bottom row (grid origin cell (63, 31), X up, Y right), so every cell is
  ahead of it. It is the thesis's 360 deg, 1441-beam (0.25 deg) scanner; only its forward half
  (bearings within +-89.1 deg of X) covers the grid. Range 80 (the far corners are at 70.4).
- A layout is 1-2 roads, each a centreline polyline whose corners are rounded by circular arcs,
  entering and leaving the grid (no intersections, no dead ends). A road has two lanes, one per
  direction, centred `lane_width / 2` either side of the centreline; traffic keeps to the
  `traffic_side` ('left' = UK, the thesis) of the road. Train layouts: lane width 5, turn radius
  10, 90 deg turns. Test layouts are other shapes (diagonals, 45/60/135 deg turns, hairpins,
  staircases) at 0.75 scale (lane width 3.75, turn radius 6), so they are never seen in training.
- The layout image `(63, 63, 2)`: channel 0 road surface, channel 1 markings (solid road edges and
  the dashed lane separator, dashes 3 x scale long every 6 x scale).
- Objects: circles of radius 1.5, 2 to 5 per sequence, all at 1 cell / step ("deterministic
  ... constant velocity"; `speed_min/max` draw one speed per sequence, so nobody overtakes). An object starts anywhere on its lane between
  the point where the lane enters the grid and where it leaves, or up to 2 steps before the
  entry: new objects appear only in the first 3 frames (thesis 6.4.1). Objects at least 4 cells
  apart along a lane where a draw allows. An object leaves when its lane ends (outside the grid).
- The sensor is static: `ego` is zero.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims import lane_graph
from sims.geometry import GridConfig, cell_centres
from sims.keys import split_keys
from sims.lidar import LidarConfig, Scene, rasterise, scan, unoccluded

_SPLITS = {"train": 0, "test": 1}
# Roads as centreline control points (u, v) in grid fractions: u left -> right, v bottom -> top.
_TRAIN_ROADS = [
    [[(0.5, -0.2), (0.5, 1.2)]],
    [[(-0.2, 0.6), (1.2, 0.6)]],
    [[(0.35, -0.2), (0.35, 0.6), (1.2, 0.6)]],
    [[(0.65, -0.2), (0.65, 0.55), (-0.2, 0.55)]],
    [[(-0.2, 0.4), (0.6, 0.4), (0.6, 1.2)]],
    [[(1.2, 0.35), (0.4, 0.35), (0.4, 1.2)]],
    [[(0.25, -0.2), (0.25, 0.35), (0.7, 0.35), (0.7, 1.2)]],
    [[(-0.2, 0.3), (0.4, 0.3), (0.4, 0.75), (1.2, 0.75)]],
    [[(0.2, -0.2), (0.2, 0.7), (0.8, 0.7), (0.8, -0.2)]],
    [[(0.2, 1.2), (0.2, 0.35), (0.8, 0.35), (0.8, 1.2)]],
    [[(0.25, -0.2), (0.25, 1.2)], [(0.75, -0.2), (0.75, 1.2)]],
    [[(-0.2, 0.82), (1.2, 0.82)], [(0.4, -0.2), (0.4, 0.45), (1.2, 0.45)]],
    [[(0.2, -0.2), (0.2, 0.3), (0.5, 0.3), (0.5, 0.7), (0.8, 0.7), (0.8, 1.2)]],
    [[(0.3, 1.2), (0.3, 0.5), (1.2, 0.5)]],
    [[(-0.2, 0.25), (1.2, 0.25)], [(-0.2, 0.72), (0.5, 0.72), (0.5, 1.2)]],
    [[(-0.2, 0.25), (0.75, 0.25), (0.75, 0.75), (0.25, 0.75), (0.25, 1.2)]],
    [[(0.82, -0.2), (0.82, 1.2)], [(-0.2, 0.5), (0.45, 0.5), (0.45, 1.2)]],
]
_TEST_ROADS = [
    [[(-0.1, -0.1), (1.1, 1.1)]],
    [[(0.4, -0.2), (0.4, 0.4), (1.2, 1.2)]],
    [[(0.3, -0.2), (0.3, 0.8), (0.75, 0.35), (1.2, 0.35)]],
    [[(0.1, -0.2), (0.3, 0.3), (0.7, 0.4), (0.6, 0.8), (0.9, 1.2)]],
    [[(0.35, -0.2), (0.35, 0.5), (0.65, 0.5), (0.65, -0.2)]],
    [[(-0.2, 0.2), (0.6, 1.2)], [(0.4, -0.2), (1.2, 0.8)]],
    [[(0.15, -0.2), (0.15, 0.25), (0.45, 0.25), (0.45, 0.55), (0.75, 0.55), (0.75, 0.85),
      (1.2, 0.85)]],
    [[(0.5, -0.2), (0.5, 0.2), (0.75, 0.5), (0.75, 0.75), (0.45, 1.2)]],
]
LAYOUT_NAMES = ([f"train_{i:02d}" for i in range(len(_TRAIN_ROADS))]
                + [f"test_{i}" for i in range(len(_TEST_ROADS))])


@dataclasses.dataclass(frozen=True)
class RoadLayoutsConfig:
    """Everything that decides array shapes or the precomputed layouts (hashable)."""

    grid_size: int = 63
    """Grid height = width, cells (thesis: 63)."""
    seq_len: int = 40
    """Frames per sequence (thesis: 40)."""
    max_objects: int = 6
    """Object slots; >= RoadLayoutsParams.n_objects_max."""
    n_beams: int = 1441
    """Beams over 360 deg (0.25 deg steps)."""
    lane_points: int = 512
    """Samples per lane polyline (every 0.5 cells)."""
    traffic_side: str = "left"
    """'left' (UK, the thesis) or 'right'."""

    def __post_init__(self):
        if self.traffic_side not in ("left", "right"):
            raise ValueError(f"traffic_side must be 'left' or 'right', got {self.traffic_side!r}")

    @property
    def grid(self) -> GridConfig:
        return GridConfig(self.grid_size, self.grid_size, 1.0,
                          origin=(float(self.grid_size), (self.grid_size - 1) / 2.0))

    @property
    def lidar(self) -> LidarConfig:
        return LidarConfig(n_beams=self.n_beams, fov_deg=360.0)


@struct.dataclass
class RoadLayoutsParams:
    """Physical parameters, cells and steps."""

    object_radius: float = 1.5
    n_objects_min: int = 2
    n_objects_max: int = 5
    speed_min: float = 1.0  # thesis: "deterministic ... constant velocity"; widen for variety
    speed_max: float = 1.0
    entry_steps: float = 2.0  # objects may enter the grid up to this many steps after frame 0
    min_gap: float = 4.0
    max_range: float = 80.0


class Layouts(NamedTuple):
    """All 25 layouts stacked; index with a layout id (train ids first)."""

    image: np.ndarray  # (L, H, W, 2) float32: road surface, markings
    graph: lane_graph.LaneGraph  # lanes of every layout, (L, E, ...)
    n_train: int


def _fillet(points: np.ndarray, radius: float, step: float = 0.25) -> np.ndarray:
    """Round every interior corner of a polyline with a tangent circular arc."""
    out = [points[0]]
    for a, b, c in zip(points[:-2], points[1:-1], points[2:]):
        d1, d2 = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
        turn = np.arccos(np.clip(d1 @ d2, -1.0, 1.0))
        if turn < 1e-3:
            out.append(b)
            continue
        t = min(radius * np.tan(turn / 2), 0.45 * np.linalg.norm(b - a),
                0.45 * np.linalg.norm(c - b))
        r = t / np.tan(turn / 2)
        side = np.sign(d1[0] * d2[1] - d1[1] * d2[0])  # + : turning towards +Y (right)
        normal = side * np.array([-d1[1], d1[0]])
        centre = b - d1 * t + normal * r
        start = np.arctan2(*(b - d1 * t - centre)[::-1])
        angles = start + side * np.linspace(0.0, turn, max(2, int(r * turn / step)))
        out.extend(centre + r * np.stack([np.cos(angles), np.sin(angles)], -1))
    out.append(points[-1])
    return np.asarray(out)


def _densify(poly: np.ndarray, step: float = 0.25) -> np.ndarray:
    """Samples every `step` along the polyline (the dash pattern reads arc length from them)."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    s = np.arange(0.0, cum[-1], step)
    return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], -1)


def _offset(centre: np.ndarray, dist: float) -> np.ndarray:
    """The polyline shifted `dist` to the right of its direction of travel (NASA frame)."""
    d = np.gradient(centre, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return centre + dist * np.stack([-d[:, 1], d[:, 0]], -1)


def _to_metric(uv, size: int) -> np.ndarray:
    uv = np.asarray(uv, np.float64)
    return np.stack([uv[:, 1] * size + 0.5, (uv[:, 0] - 0.5) * size], -1)


def _in_grid(points: np.ndarray, size: int) -> np.ndarray:
    half = size / 2.0
    return (points[:, 0] >= 0.5) & (points[:, 0] <= size + 0.5) & (np.abs(points[:, 1]) <= half)


def _draw(image: np.ndarray, xy: np.ndarray, centre: np.ndarray, lane_width: float,
          scale: float) -> None:
    d = np.linalg.norm(xy[:, :, None] - centre[None, None], axis=-1)  # (H, W, K)
    nearest = np.argmin(d, -1)
    dist = np.take_along_axis(d, nearest[..., None], -1)[..., 0]
    s = nearest * 0.25
    image[..., 0] = np.maximum(image[..., 0], dist <= lane_width)
    edge = np.abs(dist - lane_width) <= 0.5
    dash = (dist <= 0.5) & (np.mod(s, 6.0 * scale) < 3.0 * scale)
    image[..., 1] = np.maximum(image[..., 1], edge | dash)


def _layout(roads, cfg: RoadLayoutsConfig, scale: float, max_lanes: int):
    size = cfg.grid_size
    lane_width, radius = 5.0 * scale, 10.0 * scale
    xy = cell_centres(cfg.grid)
    image = np.zeros((size, size, 2), np.float32)
    pts, lengths, spawn = [], [], []
    side = -1.0 if cfg.traffic_side == "left" else 1.0
    for road in roads:
        centre = _densify(_fillet(_to_metric(road, size), radius))
        _draw(image, xy, centre, lane_width, scale)
        for direction in (centre, centre[::-1]):
            lane = _offset(direction, side * lane_width / 2)
            p, length = lane_graph.resample(lane, 0.5, cfg.lane_points)
            inside = np.nonzero(_in_grid(lane, size))[0]
            seg = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))])
            pts.append(p), lengths.append(length), spawn.append((seg[inside[0]], seg[inside[-1]]))
    n = len(pts)
    pad = max_lanes - n
    return image, lane_graph.LaneGraph(
        points=np.concatenate([np.stack(pts), np.zeros((pad, cfg.lane_points, 2), np.float32)]),
        length=np.asarray(lengths + [1.0] * pad, np.float32),
        succ=np.full((max_lanes, 1), -1, np.int32), n_succ=np.zeros(max_lanes, np.int32),
        spawn=np.asarray(spawn + [(0.0, 0.0)] * pad, np.float32),
        weight=np.asarray([1.0] * n + [0.0] * pad, np.float32), spacing=0.5)


@functools.lru_cache(maxsize=4)
def build_layouts(cfg: RoadLayoutsConfig) -> Layouts:
    """The 25 layouts (17 train, then 8 test); milliseconds, cached in memory per config."""
    max_lanes = 2 * max(len(r) for r in _TRAIN_ROADS + _TEST_ROADS)
    made = ([_layout(r, cfg, 1.0, max_lanes) for r in _TRAIN_ROADS]
            + [_layout(r, cfg, 0.75, max_lanes) for r in _TEST_ROADS])
    graphs = [g for _, g in made]
    stacked = jax.tree.map(lambda *a: np.stack(a), *graphs)
    return Layouts(image=np.stack([im for im, _ in made]), graph=stacked,
                   n_train=len(_TRAIN_ROADS))


@struct.dataclass
class Sequence:
    """One rollout; a batch adds a leading B axis to every field."""

    visibility: jax.Array  # (T, H, W) float32 in {0, 1}
    occupancy: jax.Array  # (T, H, W) float32 in {0, 1}, observed returns
    unoccluded: jax.Array  # (T, H, W) float32 in {0, 1}, every cell covered by an object
    ego: jax.Array  # (T, 3) float32, zeros (static sensor)
    layout: jax.Array  # (H, W, 2) float32: road surface, markings
    layout_id: jax.Array  # () int32
    objects: jax.Array  # (T, N, 2) float32 centres, sensor frame
    object_valid: jax.Array  # (T, N) bool, in the world at t


def observe(params, grid: GridConfig, lidar: LidarConfig, centres, valid):
    """`(visibility, occupancy, unoccluded)` `(H, W)` of circles `centres (N, 2)` (sensor frame)."""
    radii = jnp.full(centres.shape[:1], params.object_radius)
    ranges = scan(lidar, Scene.from_circles(centres, radii, valid), params.max_range)
    vis, occ = rasterise(lidar, grid, ranges, params.max_range)
    return vis, occ, unoccluded(grid, centres, radii, valid).occupancy


def rollout_on(key, graph: lane_graph.LaneGraph, cfg, params, grid: GridConfig,
               lidar: LidarConfig, cut: float = 0.0):
    """Frames of objects spawned and driven on `graph` (one layout); shared with sims.osm."""
    k_n, k_v, k_spawn, k_steps = jax.random.split(key, 4)
    n = jax.random.randint(k_n, (), params.n_objects_min, params.n_objects_max + 1)
    speed = jax.random.uniform(k_v, (), minval=params.speed_min, maxval=params.speed_max)
    obj = lane_graph.spawn(k_spawn, graph, cfg.max_objects, n, speed, params.entry_steps,
                           params.min_gap)

    def body(o, t):
        centres, valid = lane_graph.positions(graph, o, cut), lane_graph.visible_now(graph, o)
        frame = observe(params, grid, lidar, centres, valid) + (centres, valid)
        return lane_graph.advance(jax.random.fold_in(k_steps, t), graph, o), frame

    _, frames = jax.lax.scan(body, obj, jnp.arange(cfg.seq_len))
    return frames


def rollout(key, layout_id, layouts: Layouts, cfg: RoadLayoutsConfig,
            params: RoadLayoutsParams) -> Sequence:
    """One sequence on layout `layout_id`; the same key and layout give the same sequence."""
    graph = jax.tree.map(lambda a: jnp.asarray(a)[layout_id], layouts.graph)
    vis, occ, unocc, centres, valid = rollout_on(key, graph, cfg, params, cfg.grid, cfg.lidar)
    return Sequence(visibility=vis, occupancy=occ, unoccluded=unocc,
                    ego=jnp.zeros((cfg.seq_len, 3), jnp.float32),
                    layout=jnp.asarray(layouts.image)[layout_id],
                    layout_id=jnp.asarray(layout_id, jnp.int32), objects=centres,
                    object_valid=valid)


@functools.partial(jax.jit, static_argnums=2)
def _sample(keys, layout_ids, cfg, params, image, graph):
    layouts = Layouts(image=image, graph=graph, n_train=0)
    return jax.vmap(lambda k, l: rollout(k, l, layouts, cfg, params))(keys, layout_ids)


def sample_batch(keys, layout_ids, cfg: RoadLayoutsConfig, params: RoadLayoutsParams) -> Sequence:
    """`rollout` vmapped over `keys (B,)` and `layout_ids (B,)`."""
    layouts = build_layouts(cfg)
    return _sample(keys, jnp.asarray(layout_ids, jnp.int32), cfg, params, layouts.image,
                   layouts.graph)


def split_layouts(split: str, cfg: RoadLayoutsConfig = RoadLayoutsConfig()) -> np.ndarray:
    """Layout ids of 'train' (17) or 'test' (8)."""
    n_train = build_layouts(cfg).n_train
    return np.arange(n_train) if split == "train" else np.arange(n_train, len(LAYOUT_NAMES))


def dataset(seed: int, split: str, n: int, cfg: RoadLayoutsConfig = RoadLayoutsConfig()):
    """Keys `(n, 2)` and layout ids `(n,)` of sequences 0..n-1 of `split`, spread equally over
    the split's layouts (thesis: 2040 train / 400 test)."""
    keys = split_keys(seed, split, n, _SPLITS)
    ids = split_layouts(split, cfg)
    return keys, ids[np.arange(n) % len(ids)]
