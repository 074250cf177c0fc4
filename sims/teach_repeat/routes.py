"""Taught routes of the park (lines and circular arcs) and the poses of teach and repeat runs.

World frame: x east, y north, z up, metres; a planar pose is `(x, y, yaw)` with yaw counter-clockwise
from +x. Lateral offsets and cross-track errors are positive to the RIGHT of the direction of
travel (the sensor-frame Y of docs/conventions.md). Curvature is positive for left turns.

Route A (~100 m) runs along a row of buildings and benches, crosses an open lawn and returns to a
building block; Route B (~70 m) winds through open park with sparse trees; Route C (~80 m), in a
third area, is driven once only to build the bag-of-words vocabulary.
"""

from __future__ import annotations

import dataclasses

import numpy as np

OFFSETS = (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)  # thesis repeat offsets, metres (right +)


@dataclasses.dataclass(frozen=True)
class Route:
    """A route as a start pose and segments `(length_m, curvature_1_per_m)`."""

    name: str
    start: tuple[float, float, float]  # (x, y, yaw) metres, radians
    segments: tuple[tuple[float, float], ...]

    @property
    def length(self) -> float:
        return float(sum(length for length, _ in self.segments))


ROUTE_A = Route("A", (10.0, 120.0, 0.0),
                ((30.0, 0.0), (14.0, -1 / 13.0), (20.0, 0.0), (14.0, 1 / 12.0), (22.0, 0.0)))
ROUTE_B = Route("B", (150.0, 10.0, np.pi / 2),
                ((14.0, 0.0), (20.0, -1 / 14.0), (12.0, 0.0), (16.0, 1 / 11.0), (8.0, 0.0)))
ROUTE_C = Route("C", (20.0, -80.0, 0.3),
                ((20.0, 0.0), (18.0, 1 / 15.0), (16.0, 0.0), (14.0, -1 / 10.0), (12.0, 0.0)))
ROUTES = {"A": ROUTE_A, "B": ROUTE_B, "C": ROUTE_C}


@dataclasses.dataclass(frozen=True)
class RoutePath:
    """Densely sampled route: every field has leading shape (n,)."""

    s: np.ndarray  # (n,) arc length, metres
    xy: np.ndarray  # (n, 2) positions, metres
    yaw: np.ndarray  # (n,) heading, radians
    curvature: np.ndarray  # (n,) 1/m, left positive

    def pose(self, s: np.ndarray) -> np.ndarray:
        """Poses `(m, 3)` = (x, y, yaw) at arc lengths `s` (m,), clipped to the route."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        return np.stack([x, y, np.interp(s, self.s, self.yaw)], -1)

    def offset_pose(self, s: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """Poses parallel to the route at `lateral` metres to the right (m,) of arc lengths `s`."""
        pose = self.pose(s)
        lateral = np.broadcast_to(np.asarray(lateral, np.float64), pose[:, 0].shape)
        right = np.stack([np.sin(pose[:, 2]), -np.cos(pose[:, 2])], -1)
        return np.concatenate([pose[:, :2] + lateral[:, None] * right, pose[:, 2:]], -1)


def sample_route(route: Route, step: float = 0.02) -> RoutePath:
    """Integrates the segments exactly (lines and arcs) at spacing `step` metres."""
    if not step > 0:
        raise ValueError(f"step must be > 0 metres, got {step}")
    x, y, yaw = route.start
    xs, ys, yaws, ks, ss = [x], [y], [yaw], [route.segments[0][1]], [0.0]
    s0 = 0.0
    for length, k in route.segments:
        if not length > 0:
            raise ValueError(f"segment lengths must be > 0, got {length} in route {route.name}")
        n = max(1, int(np.ceil(length / step)))
        t = np.linspace(0, length, n + 1)[1:]
        th = yaw + k * t
        if abs(k) < 1e-12:
            px, py = x + t * np.cos(yaw), y + t * np.sin(yaw)
        else:
            px = x + (np.sin(th) - np.sin(yaw)) / k
            py = y - (np.cos(th) - np.cos(yaw)) / k
        xs += list(px)
        ys += list(py)
        yaws += list(th)
        ks += [k] * n
        ss += list(s0 + t)
        x, y, yaw, s0 = px[-1], py[-1], th[-1], s0 + length
    return RoutePath(np.array(ss), np.stack([xs, ys], -1), np.array(yaws), np.array(ks))


def keyframe_arclengths(length: float, spacing: float) -> np.ndarray:
    """Arc lengths of teach keyframes every `spacing` metres, `(n,)`."""
    if not 0 < spacing < length:
        raise ValueError(f"keyframe spacing must lie in (0, route length={length}) m, got {spacing}")
    return np.arange(0.0, length + 1e-9, spacing)


@dataclasses.dataclass(frozen=True)
class Controller:
    """Path-tracking imperfections of a repeat run (a real controller never holds the line exactly).

    Heading lags the path in turns by `lag_m * curvature` radians, and both heading and lateral
    position wander smoothly with standard deviations `yaw_jitter` (rad) and `lateral_jitter` (m).
    """

    lag_m: float = 0.8
    yaw_jitter: float = 0.02
    lateral_jitter: float = 0.04
    along_jitter: float = 0.05


def repeat_poses(path: RoutePath, offset: float, spacing: float, controller: Controller,
                 rng: np.random.Generator) -> np.ndarray:
    """Camera poses `(m, 3)` of a repeat run at `offset` metres right of the taught path.

    Frames are taken every `spacing` metres of taught arc length from a random phase, so repeat
    frames do not sit exactly beside the keyframes.
    """
    if not spacing > 0:
        raise ValueError(f"repeat spacing must be > 0 metres, got {spacing}")
    s = np.arange(rng.uniform(0, spacing), path.s[-1], spacing)
    s = np.clip(s + controller.along_jitter * rng.standard_normal(s.shape), 0, path.s[-1])
    lateral = offset + controller.lateral_jitter * _smooth_noise(rng, s.size)
    pose = path.offset_pose(s, lateral)
    k = np.interp(s, path.s, path.curvature)
    pose[:, 2] += -controller.lag_m * k + controller.yaw_jitter * _smooth_noise(rng, s.size)
    return pose


def _smooth_noise(rng: np.random.Generator, n: int, width: int = 5) -> np.ndarray:
    """Unit-variance noise correlated over about `width` samples."""
    white = rng.standard_normal(n + 2 * width)
    kernel = np.hanning(2 * width + 1)
    smooth = np.convolve(white, kernel / np.sqrt(np.sum(kernel**2)), mode="same")
    return smooth[width:width + n]
