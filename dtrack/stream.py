"""A stateful tracker for a robot loop: feed odometry and laser scans as they come, read the
occupancy now and predictions ahead.

    tracker = StreamingTracker(bundle.load("runs/gru3_vo"), scan=ScanConfig.uniform(1081, 270.0))
    tracker.add_odometry_ros(t, x, y, yaw)      # every odometry message (REP-103 world pose)
    tracker.add_scan(t, ranges)                 # every LaserScan; steps the filter on its clock
    grid = tracker.occupancy()                  # (H, W) probabilities, current sensor frame
    future = tracker.predict(seconds=2.0)       # (k, H, W)

The filter was trained at one step period; the clock (see `StreamingTracker.add_scan` and
docs/bundles.md) maps scans at any rate onto steps of that period. The state update is exactly
`dtrack.filter.step` (jitted, compiled once per config) on `dtrack.scan.grids` of the scan.
"""
from __future__ import annotations

import math

import numpy as np

from dtrack import filter as dt
from dtrack import se2
from dtrack import scan as _scan
from dtrack.bundle import Bundle
from dtrack.configs import TrackerConfig
from dtrack.scan import ScanConfig

__all__ = ["StreamingTracker"]


def _ego(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """`se2.relative(prev, cur)` as float32, after moving both poses by `-prev`'s position in
    float64: world coordinates of a large map (UTM, 1e5 m) would lose centimetres in float32."""
    shift = np.array([prev[0], prev[1], 0.0])
    return np.asarray(se2.relative(np.float32(prev - shift), np.float32(cur - shift)), np.float32)


def _time(t, what: str) -> float:
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise ValueError(f"{what} time must be a number of seconds, got {t!r}") from None
    if not math.isfinite(t):
        raise ValueError(f"{what} time must be finite, got {t}")
    return t


class StreamingTracker:
    """Deep tracking on a live stream of odometry and laser scans.

    Frames: poses are world poses `(x, y, yaw)` of the robot's base frame in the project's
    convention (X forward, Y right, yaw clockwise; `add_odometry_ros` converts REP-103). The
    tracker's grid is `cfg.grid` centred on the base frame (its sensor cell); `scan.mount` places
    the laser in it. Answers are in the base frame at `pose` (the pose of the latest step).
    """

    def __init__(self, bundle: Bundle | None = None, *, cfg: TrackerConfig | None = None,
                 params=None, step_period: float | None = None, scan: ScanConfig,
                 layout=None, max_blank_steps: int = 1000):
        """Args:
          bundle: a loaded `dtrack.bundle.Bundle`; or else `cfg`, `params` and `step_period`.
          scan: the geometry of the robot's laser (rasterised onto `cfg.grid`).
          layout: `(H, W, C_layout)` road layout for the layout-conditioned models, else None.
          max_blank_steps: a scan that comes more than this many steps after the previous one
            raises (a clock jump, a replayed bag) instead of blanking for minutes; `reset()`.
        """
        if bundle is not None:
            if cfg is not None or params is not None or step_period is not None:
                raise ValueError("pass either a bundle or cfg, params and step_period, not both")
            cfg, params, step_period = bundle.cfg, bundle.params, bundle.step_period
        if cfg is None or params is None or step_period is None:
            raise ValueError("StreamingTracker needs a bundle, or cfg, params and step_period")
        if not isinstance(scan, ScanConfig):
            raise ValueError(f"scan must be a dtrack.scan.ScanConfig, got {type(scan).__name__}")
        if cfg.input_channels != 2:
            raise ValueError(f"model {cfg.name!r} reads {cfg.input_channels} input channels; "
                             f"laser scans give 2 (visibility, occupancy)")
        step_period = float(step_period)
        if not (math.isfinite(step_period) and step_period > 0):
            raise ValueError(f"step_period must be a positive finite number of seconds, got "
                             f"{step_period}")
        self.cfg, self.params, self.step_period, self.scan = cfg, params, step_period, scan
        self.layout, self.max_blank_steps = layout, int(max_blank_steps)
        self._blank = np.zeros((*cfg.grid_shape, cfg.input_channels), np.float32)
        self.reset()

    def reset(self) -> None:
        """Forgets everything: belief, clock, odometry and scans (e.g. after a clock jump)."""
        self._odom_t: list[float] = []
        self._odom_pose: list[np.ndarray] = []
        self._last_scan_t: float | None = None
        self._t0: float | None = None  # time of tick 0 (the first scan)
        self._tick = -1  # index of the latest tick stepped
        self._state = dt.init_state(self.cfg)
        self._probs = None
        self._pose: np.ndarray | None = None
        self._time: float | None = None
        self._before: tuple | None = None  # (state, pose) before the latest tick, to redo it

    # ------------------------------------------------------------------------- odometry
    def add_odometry(self, t: float, pose) -> None:
        """A world pose `(3,)` = (x [m], y [m], yaw [rad]) of the base frame at time `t` [s], in
        the project's frame. Times must be strictly increasing."""
        t = _time(t, "odometry")
        pose = np.asarray(pose, np.float64)
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise ValueError(f"odometry pose must be a finite (x, y, yaw), got {pose}")
        if self._odom_t and t <= self._odom_t[-1]:
            raise ValueError(f"odometry times must be strictly increasing: got {t} after "
                             f"{self._odom_t[-1]}")
        self._odom_t.append(t)
        self._odom_pose.append(pose)

    def add_odometry_ros(self, t: float, x: float, y: float, yaw: float) -> None:
        """`add_odometry` from a REP-103 world pose (Y left, yaw counter-clockwise)."""
        self.add_odometry(t, np.asarray(se2.from_ros(np.array([x, y, yaw], np.float64))))

    def _check_odometry(self, t: float) -> None:
        if not self._odom_t or t < self._odom_t[0]:
            first = f"the first odometry is at {self._odom_t[0]}" if self._odom_t else \
                "none has come yet"
            raise ValueError(f"scan at t={t} comes before any odometry ({first}); the ego-motion "
                             f"needs odometry up to the scan's time: add_odometry first")

    def _pose_at(self, t: float) -> np.ndarray:
        """Base pose at `t` interpolated from odometry (held at the last sample after it).
        Queries come at non-decreasing times, so older samples are dropped as they pass."""
        self._check_odometry(t)
        k = max(0, int(np.searchsorted(self._odom_t, t, side="right")) - 1)
        if k > 0:
            del self._odom_t[:k], self._odom_pose[:k]
        return se2.interpolate(self._odom_t, np.stack(self._odom_pose), t)

    # ------------------------------------------------------------------------- scans
    def add_scan(self, t: float, ranges) -> int:
        """Adds a laser scan taken at time `t` [s]; returns the number of new filter steps.

        The clock: tick k is at `t0 + k * step_period`, t0 being the first scan's time, and
        collects the scans in `[t_k - P/2, t_k + P/2)` (P = step_period; centred, so a laser at
        the filter's rate with jitter under P/2 gives one scan per tick). A tick's step is taken
        as soon as its first scan comes, with that scan; every later scan of the same tick
        replaces it (the step is redone from the state before the tick), so the tick ends up
        using its latest scan. A scan in a later tick first steps every tick in between with a
        blanked (all-zero) input at the tick's time. Each step uses the base pose interpolated
        from odometry at the scan's time (the tick's time when blanked) and the ego-motion from
        the previous step's pose. Returns 0 when the scan replaced the current tick's input, 1
        for the next tick, 1 + n after n blanked ticks. (Every scan costs one `dt.step`, so a
        laser much faster than the filter is best thinned before it comes here.)

        ranges: `(n_beams,)` metres, REP-117 (+inf free to range_max, -inf/NaN no reading).
        """
        t = _time(t, "scan")
        if self._last_scan_t is not None and t <= self._last_scan_t:
            raise ValueError(f"scan times must be strictly increasing: got {t} after "
                             f"{self._last_scan_t}")
        ranges = np.asarray(ranges, np.float32)
        if ranges.shape != (self.scan.n_beams,):
            raise ValueError(f"ranges must have shape ({self.scan.n_beams},) = the ScanConfig's "
                             f"n_beams, got {ranges.shape}")
        tick = 0 if self._t0 is None else math.floor((t - self._t0) / self.step_period + 0.5)
        if tick - self._tick - 1 > self.max_blank_steps:
            raise ValueError(f"scan at t={t} is {tick - self._tick - 1} steps after the previous "
                             f"one (more than max_blank_steps={self.max_blank_steps}); reset() "
                             f"after a clock jump")
        self._check_odometry(t)
        obs = _scan.grids(self.scan, self.cfg.grid, ranges)
        self._last_scan_t = t
        if self._t0 is None:
            self._t0 = t
        if tick == self._tick:  # a newer scan of the same tick: redo its step
            self._state, self._pose = self._before
            self._update(obs, self._pose_at(t), t)
            return 0
        taken = tick - self._tick
        for k in range(self._tick + 1, tick):
            t_k = self._t0 + k * self.step_period
            self._advance(self._blank, self._pose_at(t_k), t_k)
        self._advance(obs, self._pose_at(t), t)
        return taken

    def _advance(self, obs, pose: np.ndarray, t: float) -> None:
        """Steps the next tick."""
        self._before = (self._state, self._pose)
        self._tick += 1
        self._update(obs, pose, t)

    def _update(self, obs, pose: np.ndarray, t: float) -> None:
        ego = np.zeros(3, np.float32) if self._pose is None else _ego(self._pose, pose)
        self._state, self._probs = dt.step(self.cfg, self.params, self._state, obs, ego,
                                           self.layout)
        self._pose, self._time = pose, t

    # ------------------------------------------------------------------------- answers
    def _require_step(self, what: str) -> None:
        if self._probs is None:
            raise ValueError(f"{what}: no filter step yet; add odometry and a scan first")

    def occupancy(self) -> np.ndarray:
        """Occupancy probabilities `(H, W)` after the latest step, in the base frame at `pose`."""
        self._require_step("occupancy")
        return np.asarray(self._probs)

    def predict(self, n_steps: int | None = None, seconds: float | None = None,
                ego=None) -> np.ndarray:
        """Occupancy `(k, H, W)` for the next k steps with blanked inputs (`dt.predict`).

        Args:
          n_steps: k; or `seconds`, k = round(seconds / step_period) (>= 1).
          ego: `(k, 3)` planned motion of the base frame per step (`T_{t-1,t}`, like odometry
            egos); None = standing still, so every prediction is in the frame at `pose`.
        """
        self._require_step("predict")
        if (n_steps is None) == (seconds is None):
            raise ValueError("predict needs exactly one of n_steps or seconds")
        k = int(n_steps) if seconds is None else round(float(seconds) / self.step_period)
        if k < 1:
            raise ValueError(f"predict: horizon must be at least one step of {self.step_period} "
                             f"s, got n_steps={n_steps}, seconds={seconds}")
        ego = np.zeros((k, 3), np.float32) if ego is None else np.asarray(ego, np.float32)
        if ego.shape != (k, 3):
            raise ValueError(f"predict: ego must have shape ({k}, 3) for {k} steps, got "
                             f"{ego.shape}")
        return np.asarray(dt.predict(self.cfg, self.params, self._state, k, ego, self.layout))

    @property
    def state(self) -> tuple:
        """The filter's hidden state after the latest step (per layer `(H, W, C_l)`)."""
        return self._state

    @property
    def time(self) -> float | None:
        """Time of the latest step: its scan's time, or its tick's time when blanked."""
        return self._time

    @property
    def pose(self) -> np.ndarray | None:
        """World pose `(3,)` of the frame the answers are in (base pose at `time`)."""
        return None if self._pose is None else self._pose.copy()

    @property
    def steps(self) -> int:
        """Filter steps (ticks) taken since the start or `reset()`; a redone tick counts once."""
        return self._tick + 1
