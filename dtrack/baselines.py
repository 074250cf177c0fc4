"""Classical baselines for the tracking F1 of chapter 4: last observed value and a model-free tracker.

Both take what the learned filter takes, one sequence `obs (T, H, W, 2)` (channel 0 visibility,
channel 1 occupancy, a blanked step all zeros; see `dtrack.filter`), and return occupancy
probabilities `(T, H, W)` in [0, 1] that drop into `dtrack.metrics.frame_scores`.

`last_observed` keeps, per cell, the value it had when last seen (a prior where never seen).
`last_observed_warped` is the same memory for a moving sensor, kept in the current frame by the
odometry: what a learned tracker must beat to show it does more than integrate the ego-motion.

`track` is a multi-stage pipeline in the spirit of the model-free baseline of thesis 4.2.3
(Wang, Posner and Newman 2015, "Model-free detection and tracking of dynamic objects with 2D
lidar", IJRR), which the thesis describes as clustering, data association, velocity estimation and
prediction of the objects' points, tuned on the training set and converted to occupancy grids.
Per observed frame:

1. Static background: per-cell counts of "seen" and "seen occupied" since the sequence began;
   a cell seen at least `background_min_seen` times and occupied in at least
   `background_fraction` of them is background, rendered occupied in every prediction.
2. Clustering: the remaining (foreground) occupied cells are dilated by `cluster_radius` and
   labelled into 8-connected components (`scipy.ndimage.label`), so returns up to
   `2 * cluster_radius` empty cells apart join; each component gives a centroid measurement and a
   shape (its cells' offsets from the centroid).
3. Association: clusters that overlap the predicted footprints of two or more confirmed tracks are
   merges (objects passing close); those tracks coast on their prediction. The rest are matched to
   tracks by the Hungarian algorithm (`scipy.optimize.linear_sum_assignment`) on centroid distance
   with a gate. Unmatched clusters start tentative tracks, confirmed after `confirm_hits` hits.
4. Track management by negative evidence: an unmatched track counts a miss only where most of its
   predicted footprint was seen and free, background, or covered by a cluster matched to another
   track (which also removes duplicate tracks). Occluded, blanked or merged tracks
   gather no miss and keep predicting; a tentative track dies at its first miss, a confirmed one
   after `delete_misses` consecutive misses, any track once its footprint has left the grid.
5. State: a constant-velocity Kalman filter per track, (row, col, v_row, v_col) in cells and
   cells/s, white-acceleration process noise. A matched cluster much smaller than the track's
   shape while the footprint is partly hidden is a partial view: the track coasts and keeps its
   shape (up to `max_partial` frames in a row, then the new view is accepted).
6. Rendering: the background, plus every confirmed (or currently observed) track: its cluster's
   cells where it was fully seen at this frame, else its last full shape stamped at the Kalman
   estimate (joined with what was seen of it, for partial or merged views). Values are 0 or 1.

Where it departs from Wang, Posner and Newman. The paper itself was not available offline; what
follows rests on the thesis' summary above and on our recollection of the paper, so it is not a
faithful reimplementation. As we understand it, their objects are sets of points rigidly attached
along the object boundary, initialised and updated from the raw laser returns, and the
static/dynamic segmentation and the objects' motion are estimated jointly in a principled Bayes
filter. Here instead: shapes are sets of grid cells taken from the last full view; the motion is a
per-track linear Kalman filter on the cluster centroid (no alignment of the shape to the returns);
association is single-hypothesis Hungarian on centroids; the static background is a count
threshold over this sequence's frames, so an object that stands still long enough is absorbed into
it; and the input is the occupancy grid, not the raw scan. Units are grid cells (0.2 m on the
intersection grid) along the grid's (row, col) axes, not the sensor's (X, Y).

The per-frame loop is plain Python/NumPy, not `lax.scan`: the number of tracks changes every frame
and association is combinatorial. Its cost grows with the number of live tracks; timings are in
`track`'s docstring.

Tuning (`tune`) picks the candidate parameters with the best mean F1. Pass training sequences
only; choosing parameters on test sequences would leak the test set into the baseline.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple, Sequence

import functools

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage, optimize

from dtrack import se2
from dtrack.warp import sample_coords

__all__ = ["TrackerParams", "TrackEstimate", "last_observed", "last_observed_warped", "track",
           "param_grid", "tuning_grid", "tune"]

_EIGHT = np.ones((3, 3), bool)  # 8-connectivity, also the dilation element


@dataclasses.dataclass(frozen=True)
class TrackerParams:
    """Parameters of the model-free tracker; lengths in grid cells, times in seconds."""

    dt: float = 0.125
    """Time between frames [s] (8 Hz laser)."""
    background_min_seen: int = 6
    """A cell must have been seen at least this many times [frames] to count as background."""
    background_fraction: float = 0.8
    """...and seen occupied in at least this fraction of those observations [0-1]."""
    cluster_radius: int = 1
    """Dilation radius [cells] before labelling: returns up to 2 * radius empty cells apart join."""
    min_cluster_cells: int = 1
    """Smaller clusters [cells] are dropped as noise."""
    gate: float = 4.0
    """Largest distance [cells] between a track's predicted and a cluster's measured centroid."""
    confirm_hits: int = 2
    """Hits [frames] after which a tentative track is confirmed and rendered while unobserved."""
    delete_misses: int = 3
    """Consecutive misses [frames] (with negative evidence) after which a confirmed track dies."""
    min_free_fraction: float = 0.5
    """A miss needs at least this fraction of the predicted footprint seen as evidence of absence
    [0-1]: free, background, or part of a cluster matched to another track."""
    min_shape_ratio: float = 0.9
    """A matched cluster smaller than this fraction of the track's shape, while the footprint is
    partly unseen, is a partial view [0-1]: the track coasts instead of updating."""
    max_partial: int = 4
    """Consecutive partial views [frames] after which the view is accepted as the new shape."""
    process_noise: float = 5.0
    """Standard deviation of the white acceleration [cells/s^2] (1 m/s^2 on a 0.2 m grid)."""
    measurement_noise: float = 0.5
    """Standard deviation of a centroid measurement [cells]."""
    init_velocity_std: float = 10.0
    """Prior standard deviation of a new track's velocity [cells/s] (its mean is 0)."""

    def __post_init__(self):
        positive = ("dt", "gate", "process_noise", "measurement_noise", "init_velocity_std")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"TrackerParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("background_fraction", "min_free_fraction", "min_shape_ratio"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"TrackerParams.{name} must be in [0, 1], got "
                                 f"{getattr(self, name)}")
        counts = {"background_min_seen": 1, "cluster_radius": 0, "min_cluster_cells": 1,
                  "confirm_hits": 1, "delete_misses": 1, "max_partial": 0}
        for name, low in counts.items():
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"TrackerParams.{name} must be an int >= {low}, got {value!r}")


class TrackEstimate(NamedTuple):
    """One track at one frame (returned by `track(..., return_tracks=True)`)."""

    id: int  # unique within the sequence
    position: np.ndarray  # (2,) float, (row, col) centroid [cells]
    velocity: np.ndarray  # (2,) float, (d row/dt, d col/dt) [cells/s]
    confirmed: bool
    observed: bool  # matched to a cluster (fully or partially seen) at this frame
    cells: np.ndarray  # (K, 2) int, cells drawn for it (rendered only if confirmed or observed)


# ----------------------------------------------------------------------------- validation
def _check_obs(obs, name: str = "obs") -> np.ndarray:
    shape = tuple(np.shape(obs))
    if len(shape) != 4 or shape[-1] != 2 or min(shape[:3], default=0) < 1:
        raise ValueError(f"{name} must have shape (T, H, W, 2) with channels (visibility, "
                         f"occupancy) last, as in dtrack.filter, got {shape}")
    obs = np.asarray(obs, np.float32)
    if not np.isfinite(obs).all():
        raise ValueError(f"{name} contains NaN or infinite values; observations must be finite "
                         f"grids in [0, 1]")
    return obs


def _split(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boolean visibility and occupancy (T, H, W); occupancy only counts on visible cells."""
    vis = obs[..., 0] > 0.5
    return vis, vis & (obs[..., 1] > 0.5)


# ----------------------------------------------------------------------------- last observed
def last_observed(obs, prior: float = 0.0) -> np.ndarray:
    """Each cell keeps its last visible value (occupied 1, free 0); never-seen cells get `prior`.

    Args:
      obs: `(T, H, W, 2)` visibility and occupancy; blanked steps (all zeros) change nothing.
      prior: value of a cell not yet seen, in [0, 1].

    Returns:
      `(T, H, W)` float32 in [0, 1].
    """
    obs = _check_obs(obs)
    if not 0.0 <= prior <= 1.0:
        raise ValueError(f"prior must be in [0, 1], got {prior}")
    vis, occ = _split(obs)
    steps = np.arange(vis.shape[0])[:, None, None]
    last = np.maximum.accumulate(np.where(vis, steps, -1), axis=0)  # last frame seen, -1 never
    value = np.take_along_axis(occ, np.maximum(last, 0), axis=0).astype(np.float32)
    return np.where(last >= 0, value, np.float32(prior)).astype(np.float32)


def last_observed_warped(obs, ego, *, cell_size: float = 1.0,
                         sensor_cell: tuple[float, float] | None = None,
                         prior: float = 0.0) -> np.ndarray:
    """`last_observed` for a moving sensor: every cell of frame t shows the value of the same
    world point in the latest frame s <= t that saw it, found by warping frame s once by the
    motion composed from s to t (nearest neighbour, so one-cell walls stay whole; warping the
    remembered grid again at every step would blur them below the 0.5 threshold).

    Args:
      obs: `(T, H, W, 2)` visibility and occupancy; blanked steps (all zeros) change nothing.
      ego: `(T, 3)` motion of each step in the previous frame (`dtrack.filter` convention).
      cell_size: metres per cell; sensor_cell: `(c_i, c_j)` of the sensor (None = centre).
      prior: value of a cell not yet seen, in [0, 1].

    Returns:
      `(T, H, W)` float32 in {0, 1, prior}.
    """
    obs = _check_obs(obs)
    ego = np.asarray(ego, np.float32)
    if ego.shape != (obs.shape[0], 3) or not np.isfinite(ego).all():
        raise ValueError(f"ego must be finite with shape ({obs.shape[0]}, 3) = (dx, dy, dtheta) "
                         f"per step, got shape {ego.shape}")
    if not 0.0 <= prior <= 1.0:
        raise ValueError(f"prior must be in [0, 1], got {prior}")
    vis, occ = _split(obs)
    origin = None if sensor_cell is None else (float(sensor_cell[0]), float(sensor_cell[1]))
    out = _warped_memory(jnp.asarray(vis), jnp.asarray(occ), jnp.asarray(ego),
                         float(cell_size), origin, np.float32(prior))
    return np.asarray(out)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _warped_memory(vis, occ, ego, cell_size, origin, prior):
    T, H, W = vis.shape
    _, poses = jax.lax.scan(lambda p, e: (se2.compose(p, e),) * 2, jnp.zeros(3), ego)
    frames = jnp.arange(T)

    def at(t):  # frame t's view of every earlier frame s, nearest neighbour
        rel = jax.vmap(lambda p: se2.relative(p, poses[t]))(poses)  # pose of t in each s
        ij = jnp.round(jax.vmap(lambda e: sample_coords((H, W), e, cell_size, origin))(rel))
        i, j = ij[..., 0].astype(jnp.int32), ij[..., 1].astype(jnp.int32)
        inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        i, j = jnp.clip(i, 0, H - 1), jnp.clip(j, 0, W - 1)
        seen = inside & vis[frames[:, None, None], i, j] & (frames <= t)[:, None, None]
        last = jnp.max(jnp.where(seen, frames[:, None, None], -1), axis=0)  # (H, W)
        s = jnp.maximum(last, 0)[None]
        value = occ[s[0], jnp.take_along_axis(i, s, 0)[0], jnp.take_along_axis(j, s, 0)[0]]
        return jnp.where(last >= 0, value.astype(jnp.float32), prior)

    return jax.lax.map(at, frames)


# ----------------------------------------------------------------------------- Kalman filter
class _Kalman(NamedTuple):
    F: np.ndarray  # (4, 4) transition
    Q: np.ndarray  # (4, 4) process noise
    R: np.ndarray  # (2, 2) measurement noise
    P0: np.ndarray  # (4, 4) prior covariance of a new track


def _kalman(p: TrackerParams) -> _Kalman:
    dt, q = p.dt, p.process_noise ** 2
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    axis = q * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
    Q = np.zeros((4, 4))
    Q[np.ix_([0, 2], [0, 2])] = axis
    Q[np.ix_([1, 3], [1, 3])] = axis
    r = p.measurement_noise ** 2
    P0 = np.diag([r, r, p.init_velocity_std ** 2, p.init_velocity_std ** 2])
    return _Kalman(F, Q, r * np.eye(2), P0)


@dataclasses.dataclass
class _Track:
    id: int
    x: np.ndarray  # (4,) row, col [cells], v_row, v_col [cells/s]
    P: np.ndarray  # (4, 4)
    shape: np.ndarray  # (K, 2) float, offsets of the last full view from its centroid
    hits: int = 1
    misses: int = 0
    partial: int = 0
    observed: bool = True
    view: np.ndarray | None = None  # (K, 2) int cells of the cluster matched at this frame
    full_view: bool = True  # the view updated the track (not a partial or merged one)

    def predict(self, kf: _Kalman) -> None:
        self.x = kf.F @ self.x
        self.P = kf.F @ self.P @ kf.F.T + kf.Q

    def update(self, kf: _Kalman, z: np.ndarray) -> None:
        S = self.P[:2, :2] + kf.R
        K = self.P[:, :2] @ np.linalg.inv(S)
        self.x = self.x + K @ (z - self.x[:2])
        self.P = self.P - K @ self.P[:2, :]

    def footprint(self, grid: tuple[int, int]) -> np.ndarray:
        """(K', 2) int cells of the shape stamped at the estimate, clipped to the grid."""
        cells = np.rint(self.x[:2] + self.shape).astype(np.int64)
        inside = (cells >= 0).all(1) & (cells[:, 0] < grid[0]) & (cells[:, 1] < grid[1])
        return cells[inside]


# ----------------------------------------------------------------------------- one frame
class _Cluster(NamedTuple):
    centroid: np.ndarray  # (2,) float [cells]
    offsets: np.ndarray  # (K, 2) float, cells minus centroid


def _clusters(fg: np.ndarray, p: TrackerParams) -> tuple[np.ndarray, list[_Cluster]]:
    """Label image (H, W) int (0 = none) and the clusters; label k is `clusters[k - 1]`."""
    grown = ndimage.binary_dilation(fg, _EIGHT, iterations=p.cluster_radius) \
        if p.cluster_radius else fg
    labels = ndimage.label(grown, _EIGHT)[0] * fg
    flat = np.flatnonzero(labels)
    order = np.argsort(labels.flat[flat], kind="stable")
    flat, ids = flat[order], labels.flat[flat[order]]
    clusters, out = [], np.zeros_like(labels)
    for group in np.split(flat, np.flatnonzero(np.diff(ids)) + 1) if flat.size else []:
        if group.size < p.min_cluster_cells:
            continue
        cells = np.stack(np.unravel_index(group, fg.shape), 1).astype(np.float64)
        centroid = cells.mean(0)
        clusters.append(_Cluster(centroid, cells - centroid))
        out.flat[group] = len(clusters)
    return out, clusters


def _cells(clusters) -> np.ndarray:
    """(K, 2) int grid cells of the given clusters."""
    return np.concatenate([np.rint(c.centroid + c.offsets) for c in clusters]).astype(np.int64)


def _hungarian(tracks: list[_Track], clusters: list[_Cluster], gate: float):
    """Pairs (track index, cluster index) of a minimum-distance assignment within the gate."""
    if not tracks or not clusters:
        return []
    pred = np.stack([t.x[:2] for t in tracks])
    meas = np.stack([c.centroid for c in clusters])
    dist = np.linalg.norm(pred[:, None] - meas[None], axis=-1)
    rows, cols = optimize.linear_sum_assignment(np.where(dist <= gate, dist, 1e9))
    return [(r, c) for r, c in zip(rows, cols) if dist[r, c] <= gate]


class _Tracker:
    """Mutable state of one sequence: background counts, live tracks, id counter."""

    def __init__(self, grid: tuple[int, int], p: TrackerParams):
        self.grid, self.p, self.kf = grid, p, _kalman(p)
        self.seen = np.zeros(grid, np.int32)
        self.hit = np.zeros(grid, np.int32)
        self.tracks: list[_Track] = []
        self.next_id = 0

    @property
    def background(self) -> np.ndarray:
        p = self.p
        return (self.seen >= p.background_min_seen) & (
            self.hit >= p.background_fraction * self.seen)

    def step(self, vis: np.ndarray, occ: np.ndarray) -> np.ndarray:
        for t in self.tracks:
            t.predict(self.kf)
            t.observed, t.view = False, None
        if vis.any():  # a blanked frame gives no evidence at all: tracks only predict
            self.seen += vis
            self.hit += occ
            self._observe(vis, occ & ~self.background)
        self.tracks = [t for t in self.tracks if len(t.footprint(self.grid))]
        return self.render()

    def _merges(self, labels: np.ndarray, n_clusters: int, prints: list[np.ndarray]):
        """Labels of clusters under the footprints of two or more confirmed tracks, the labels
        under each track's footprint, and the indices of the tracks that coast on a merge."""
        over = [set(labels[c[:, 0], c[:, 1]].tolist()) - {0} for c in prints]
        confirmed = [i for i, t in enumerate(self.tracks) if t.hits >= self.p.confirm_hits]
        merged = {k for k in range(1, n_clusters + 1) if sum(k in over[i] for i in confirmed) >= 2}
        return merged, over, {i for i in confirmed if over[i] & merged}

    def _observe(self, vis: np.ndarray, fg: np.ndarray) -> None:
        p = self.p
        labels, clusters = _clusters(fg, p)
        prints = [t.footprint(self.grid) for t in self.tracks]
        merged, over, coasting = self._merges(labels, len(clusters), prints)
        free_tracks = [i for i in range(len(self.tracks)) if i not in coasting]
        free_clusters = [k for k in range(len(clusters)) if k + 1 not in merged]
        pairs = _hungarian([self.tracks[i] for i in free_tracks],
                           [clusters[k] for k in free_clusters], p.gate)
        matched = {free_tracks[r]: free_clusters[c] for r, c in pairs}
        # Cells of clusters that other tracks explain are no sign of this one: evidence of absence.
        absent = vis & (~fg | np.isin(labels, [k + 1 for k in matched.values()]))
        dead = set()
        for i, t in enumerate(self.tracks):
            cells = prints[i]
            if i in coasting:
                t.observed, t.misses, t.full_view = True, 0, False
                t.view = _cells(clusters[k - 1] for k in over[i] & merged)
            elif i in matched:
                self._hit(t, clusters[matched[i]], vis[cells[:, 0], cells[:, 1]].sum())
            else:
                if absent[cells[:, 0], cells[:, 1]].sum() >= p.min_free_fraction * len(t.shape):
                    t.misses += 1
                    if t.hits < p.confirm_hits or t.misses >= p.delete_misses:
                        dead.add(i)
        self.tracks = [t for i, t in enumerate(self.tracks) if i not in dead]
        used = set(matched.values())
        for k in free_clusters:
            if k not in used:
                c = clusters[k]
                x = np.concatenate([c.centroid, np.zeros(2)])
                self.tracks.append(_Track(self.next_id, x, self.kf.P0.copy(), c.offsets,
                                          view=_cells([c])))
                self.next_id += 1

    def _hit(self, t: _Track, c: _Cluster, n_visible: int) -> None:
        p = self.p
        t.observed, t.misses, t.hits, t.view = True, 0, t.hits + 1, _cells([c])
        partial = n_visible < len(t.shape) and len(c.offsets) < p.min_shape_ratio * len(t.shape)
        t.full_view = not (partial and t.partial < p.max_partial)
        if not t.full_view:
            t.partial += 1
            return
        t.partial = 0
        t.update(self.kf, c.centroid)
        t.shape = c.offsets

    def drawn(self, t: _Track) -> np.ndarray:
        """(K, 2) int cells drawn for a track: what was seen of it, plus the predicted footprint
        where that view was partial or merged (or absent)."""
        if t.view is not None and t.full_view:
            return t.view
        cells = t.footprint(self.grid)
        return cells if t.view is None else np.concatenate([t.view, cells])

    def render(self) -> np.ndarray:
        out = self.background.astype(np.float32)
        for t in self.tracks:
            if t.hits >= self.p.confirm_hits or t.observed:
                cells = self.drawn(t)
                out[cells[:, 0], cells[:, 1]] = 1.0
        return out

    def estimates(self) -> list[TrackEstimate]:
        return [TrackEstimate(t.id, t.x[:2].copy(), t.x[2:].copy(), t.hits >= self.p.confirm_hits,
                              t.observed, self.drawn(t)) for t in self.tracks]


# ----------------------------------------------------------------------------- public API
def track(obs, params: TrackerParams = TrackerParams(), *, return_tracks: bool = False):
    """Run the model-free tracker over one sequence (see the module docstring).

    Speed (NumPy/SciPy, measured on a shared 2-core CPU): a 40-frame 100 x 100 sequence with 8
    moving blocks, two walls and 20 blanked frames takes 20-35 ms; with 10% of the cells randomly
    unseen plus clutter returns (about 70 live tracks) 120-140 ms; with 30% unseen (160 tracks)
    about 300 ms. `last_observed` takes about 10 ms on the same sequence.

    Args:
      obs: `(T, H, W, 2)` visibility and occupancy per frame (channels last as in
        `dtrack.filter`); a blanked step is all zeros.
      params: `TrackerParams`.
      return_tracks: also return the tracks alive after every frame.

    Returns:
      `probs (T, H, W)` float32 in {0, 1}, or `(probs, tracks)` where `tracks[t]` is the list of
      `TrackEstimate`s after frame `t`.
    """
    obs = _check_obs(obs)
    if not isinstance(params, TrackerParams):
        raise ValueError(f"params must be a TrackerParams, got {type(params).__name__}")
    vis, occ = _split(obs)
    tracker = _Tracker(obs.shape[1:3], params)
    probs, history = np.zeros(obs.shape[:3], np.float32), []
    for t in range(obs.shape[0]):
        probs[t] = tracker.step(vis[t], occ[t])
        if return_tracks:
            history.append(tracker.estimates())
    return (probs, history) if return_tracks else probs


def param_grid(base: TrackerParams = TrackerParams(), **values: Sequence) -> list[TrackerParams]:
    """Every combination of the given field values over `base`, e.g.
    `param_grid(gate=[2, 4, 8], process_noise=[1, 5])` gives 6 candidates."""
    names = list(values)
    return [dataclasses.replace(base, **dict(zip(names, combo)))
            for combo in itertools.product(*(values[n] for n in names))]


def tuning_grid(cell_size: float) -> list[TrackerParams]:
    """The 8 candidates the experiments tune the tracker over on a grid of `cell_size` metres:
    gate 4 or 8 cells, cluster radius 0 or 1, deletion after 3 or 6 misses. Lengths (gate,
    process noise) are set for 0.2 m cells and scale with 0.2 / cell_size, so that they stay the
    same in metres."""
    if not cell_size > 0:
        raise ValueError(f"cell_size must be > 0 metres, got {cell_size}")
    scale = 0.2 / cell_size
    return param_grid(TrackerParams(process_noise=5.0 * scale), gate=[4.0 * scale, 8.0 * scale],
                      cluster_radius=[0, 1], delete_misses=[3, 6])


def tune(obs, targets, masks, candidates: Sequence[TrackerParams], *, frames=None,
         empty_f1: float = 0.0, return_scores: bool = False):
    """The candidate with the best mean F1 (`dtrack.metrics.frame_scores`) over the sequences.

    Pass TRAINING sequences only (the thesis tunes this baseline on the training set); tuning on
    the test split would make the baseline's test scores optimistic. Ties go to the first
    candidate.

    Args:
      obs: `(N, T, H, W, 2)` inputs as given to the tracker (blanked where it gets no input).
      targets: `(N, T, H, W)` occupancy to score against (e.g. the un-blanked observation).
      masks: `(N, T, H, W)` cells that count (e.g. the un-blanked visibility).
      candidates: `TrackerParams` to compare, e.g. from `param_grid`.
      frames: optional `(T,)` bool, the frames that count (e.g. only blanked ones); all by default.
      empty_f1: F1 of a frame with no true and no predicted occupied cell (0 as in the thesis).
      return_scores: also return the `(len(candidates),)` mean F1 of every candidate.

    Returns:
      The best `TrackerParams`, or `(best, scores)`.
    """
    from dtrack.metrics import frame_scores

    shape = tuple(np.shape(obs))
    if len(shape) != 5 or shape[-1] != 2:
        raise ValueError(f"obs must have shape (N, T, H, W, 2), got {shape}")
    for name, arr in (("targets", targets), ("masks", masks)):
        if tuple(np.shape(arr)) != shape[:4]:
            raise ValueError(f"{name} must have shape (N, T, H, W) = {shape[:4]} matching obs, "
                             f"got {tuple(np.shape(arr))}")
    candidates = list(candidates)
    if not candidates:
        raise ValueError("candidates must hold at least one TrackerParams, got none")
    keep = np.ones(shape[1], bool) if frames is None else np.asarray(frames, bool)
    if keep.shape != (shape[1],) or not keep.any():
        raise ValueError(f"frames must be a (T,) = ({shape[1]},) bool array with at least one "
                         f"True, got shape {keep.shape}")
    scores = []
    for cand in candidates:
        probs = np.stack([track(o, cand) for o in obs])
        f1 = np.asarray(frame_scores(probs, np.asarray(targets, np.float32),
                                     np.asarray(masks, np.float32), empty_f1=empty_f1).f1)
        scores.append(float(f1[:, keep].mean()))
    best = candidates[int(np.argmax(scores))]
    return (best, np.asarray(scores)) if return_scores else best
