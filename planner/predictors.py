"""What the planner can be told about the next k steps, behind one interface: `reset()`, then per
step `observe(obs, ego, future)` and `predict(k) -> (mean (k, H, W), spread (k, H, W) or None)`,
every grid in the robot's current frame with zero future ego-motion.

- `CurrentScan`: the occupied cells of the latest scan, frozen (what a reactive planner sees).
- `LastObservedWarped`: `dtrack.baselines.last_observed_warped` over a window of recent scans,
  frozen: memory of occluded static structure, no motion.
- `ModelFree`: `dtrack.baselines.track` made ego-compensated: scans are resampled into a frame fixed
  in the world (`anchor`, placed by the odometry), tracked there, extrapolated k blanked steps by
  the tracks' constant velocities, and resampled back into the current frame; what it renders
  now stays in every future step.
- `DeepEnsemble`: K deep trackers (`dtrack.ensemble`) filtering every scan; the prediction is the
  members' mean and spread (K = 1 is one tracker).
- `Oracle`: the true future occupancy, handed in by the simulator through `observe(future=...)`.
"""
from __future__ import annotations

import numpy as np

from dtrack import baselines, ensemble, se2
from dtrack.configs import TrackerConfig
from dtrack.warp import sample_coords

__all__ = ["resample_nearest", "CurrentScan", "LastObservedWarped", "ModelFree", "DeepEnsemble",
           "Oracle"]


def resample_nearest(grid, pose, *, cell_size: float = 1.0, origin=None) -> np.ndarray:
    """Grids `(..., H, W)` of an old frame seen from a new frame whose pose in the old frame is
    `pose (3,)`: nearest-neighbour sampling (exact for whole-cell shifts), 0 off the old grid."""
    grid = np.asarray(grid)
    if grid.ndim < 2:
        raise ValueError(f"grid must be (..., H, W), got shape {grid.shape}")
    pose = np.asarray(pose, np.float32)
    if pose.shape != (3,):
        raise ValueError(f"pose must be (3,) = (x, y, theta), got shape {pose.shape}")
    h, w = grid.shape[-2:]
    ij = np.rint(np.asarray(sample_coords((h, w), pose, cell_size, origin))).astype(np.int64)
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < h) & (ij[..., 1] >= 0) & (ij[..., 1] < w)
    i, j = np.clip(ij[..., 0], 0, h - 1), np.clip(ij[..., 1], 0, w - 1)
    return np.where(inside, grid[..., i, j], 0).astype(grid.dtype)


def _occupied(obs) -> np.ndarray:
    obs = np.asarray(obs, np.float32)
    return ((obs[..., 0] > 0.5) & (obs[..., 1] > 0.5)).astype(np.float32)


def _check_k(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k (prediction steps) must be an integer >= 1, got {k!r}")
    return int(k)


class CurrentScan:
    """The latest scan's occupied cells, repeated for every future step."""

    name = "current_scan"

    def reset(self) -> None:
        self._occ = None

    def observe(self, obs, ego, future=None) -> None:
        self._occ = _occupied(obs)

    def predict(self, k: int):
        return np.repeat(self._occ[None], _check_k(k), 0), None


class LastObservedWarped:
    """`baselines.last_observed_warped` over the last `window` scans (older ones fall out; a fixed
    window keeps one compiled shape), its latest frame repeated for every future step."""

    name = "last_observed_warped"

    def __init__(self, grid_shape: tuple[int, int], cell_size: float = 1.0, window: int = 16,
                 sensor_cell=None):
        self.grid_shape, self.cell_size, self.window = tuple(grid_shape), cell_size, window
        self.sensor_cell = sensor_cell

    def reset(self) -> None:
        self._obs = np.zeros((self.window, *self.grid_shape, 2), np.float32)
        self._ego = np.zeros((self.window, 3), np.float32)

    def observe(self, obs, ego, future=None) -> None:
        self._obs = np.concatenate([self._obs[1:], np.asarray(obs, np.float32)[None]])
        self._ego = np.concatenate([self._ego[1:], np.asarray(ego, np.float32)[None]])
        self._ego[0] = 0.0  # the window's first frame is its own reference

    def predict(self, k: int):
        memory = baselines.last_observed_warped(self._obs, self._ego, cell_size=self.cell_size,
                                                sensor_cell=self.sensor_cell)[-1]
        return np.repeat(memory[None], _check_k(k), 0), None


class ModelFree:
    """The model-free tracker in a world-fixed frame: `anchor (3,)` is that frame's pose in the
    odometry frame (the first pose is the identity)."""

    name = "model_free"

    def __init__(self, grid_shape, cell_size: float = 1.0, anchor=(0.0, 0.0, 0.0),
                 params: baselines.TrackerParams | None = None, window: int = 24):
        self.grid_shape, self.cell_size = tuple(grid_shape), cell_size
        self.anchor = np.asarray(anchor, np.float32)
        self.params = params or baselines.TrackerParams(dt=1.0, process_noise=0.3,
                                                        init_velocity_std=1.0, gate=3.0,
                                                        background_min_seen=4)
        self.window = window

    def reset(self) -> None:
        self._pose = np.zeros(3, np.float32)
        self._world = []

    def observe(self, obs, ego, future=None) -> None:
        self._pose = np.asarray(se2.compose(self._pose, np.asarray(ego, np.float32)))
        to_anchor = np.asarray(se2.relative(self._pose, self.anchor))
        self._world.append(np.moveaxis(resample_nearest(
            np.moveaxis(np.asarray(obs, np.float32), -1, 0), to_anchor,
            cell_size=self.cell_size), 0, -1))
        self._world = self._world[-self.window:]

    def predict(self, k: int):
        k = _check_k(k)
        seq = np.concatenate([np.stack(self._world),
                              np.zeros((k, *self.grid_shape, 2), np.float32)])
        rendered = baselines.track(seq, self.params)
        # A tentative track has no velocity yet and is rendered only while observed: keep what
        # the tracker renders now in every future step, so that it never forgets what it sees.
        future = np.maximum(rendered[-k:], rendered[-k - 1])
        back = np.asarray(se2.relative(self.anchor, self._pose))
        return resample_nearest(future, back, cell_size=self.cell_size), None


class DeepEnsemble:
    """K deep trackers filtering the scans with the ego-motion; mean and spread of their
    predictions (spread None for K = 1)."""

    def __init__(self, cfg: TrackerConfig, params: dict, name: str = "deep_tracker"):
        self.cfg, self.params, self.name = cfg, params, name
        self.k = ensemble.size(params)

    def reset(self) -> None:
        self._state = ensemble.init_state(self.cfg, self.k)

    def observe(self, obs, ego, future=None) -> None:
        self._state, _ = ensemble.step(self.cfg, self.params, self._state,
                                       np.asarray(obs, np.float32), np.asarray(ego, np.float32))

    def predict(self, k: int):
        probs = np.asarray(ensemble.predict(self.cfg, self.params, self._state, _check_k(k)))
        mean, spread = probs.mean(0), probs.std(0)
        return mean, (spread if self.k > 1 else None)


class Oracle:
    """The true future occupancy `(k', H, W)` the simulator passes to `observe`."""

    name = "oracle"

    def reset(self) -> None:
        self._future = None

    def observe(self, obs, ego, future=None) -> None:
        if future is None:
            raise ValueError("Oracle.observe needs future=(k, H, W), the true occupancy ahead")
        self._future = np.asarray(future, np.float32)

    def predict(self, k: int):
        k = _check_k(k)
        if k > len(self._future):
            raise ValueError(f"k must be <= the {len(self._future)} true future steps given, "
                             f"got {k}")
        return self._future[:k], None
