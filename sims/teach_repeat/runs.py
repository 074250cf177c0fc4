"""Teach and repeat runs along a route: keyframes of the teach pass, localisation scores of repeats.

A teach run renders the route every `spacing` metres and keeps each view as a keyframe. A repeat
run drives parallel to the taught path at a fixed lateral offset (with the controller's small
errors), localises every frame against the keyframe nearest along the path, and logs the number of
inliers y with the pose. Both return plain arrays that `save`/`load` keep in one `.npz`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sims.teach_repeat.appearance import Scene
from sims.teach_repeat.localiser import Keyframe, LocaliserConfig, localise, make_keyframe
from sims.teach_repeat.renderer import Camera, render
from sims.teach_repeat.routes import Controller, RoutePath, keyframe_arclengths, repeat_poses


@dataclasses.dataclass(frozen=True)
class TeachMap:
    """Keyframes of one teach run, stored flat: keyframe k owns features `start[k]:start[k+1]`."""

    s: np.ndarray  # (N,) arc length of each keyframe, metres
    poses: np.ndarray  # (N, 3) world (x, y, yaw)
    start: np.ndarray  # (N + 1,) int feature offsets
    keypoints: np.ndarray  # (F, 2) float32 pixels
    descriptors: np.ndarray  # (F, 32) uint8 ORB
    points: np.ndarray  # (F, 3) float64 keyframe-frame landmarks, NaN without depth

    def __len__(self) -> int:
        return len(self.s)

    def keyframe(self, k: int) -> Keyframe:
        a, b = self.start[k], self.start[k + 1]
        return Keyframe(self.poses[k], float(self.s[k]), self.keypoints[a:b], self.descriptors[a:b],
                        self.points[a:b])

    def descriptors_of(self, k: int) -> np.ndarray:
        return self.descriptors[self.start[k]:self.start[k + 1]]

    @property
    def n_landmarks(self) -> np.ndarray:
        """(N,) landmarks (features with depth) per keyframe."""
        ok = np.isfinite(self.points[:, 2]).astype(np.int64)
        return np.add.reduceat(ok, self.start[:-1]) * (np.diff(self.start) > 0)


def teach(scene: Scene, camera: Camera, path: RoutePath, spacing: float, cfg: LocaliserConfig,
          seed: int = 0) -> TeachMap:
    """Renders the taught path and stores a keyframe every `spacing` metres."""
    rng = np.random.default_rng(seed)
    s = keyframe_arclengths(path.s[-1], spacing)
    poses = path.pose(s)
    kfs = [make_keyframe(render(scene, camera, p, seed=seed * 100003 + k), camera, p, sk, cfg, rng)
           for k, (p, sk) in enumerate(zip(poses, s))]
    start = np.concatenate([[0], np.cumsum([len(k.keypoints) for k in kfs])]).astype(np.int64)
    return TeachMap(s, poses, start, np.concatenate([k.keypoints for k in kfs]),
                    np.concatenate([k.descriptors for k in kfs]), np.concatenate([k.points for k in kfs]))


@dataclasses.dataclass(frozen=True)
class RepeatRun:
    """Log of one repeat run (m frames)."""

    offset: float  # commanded lateral offset, metres right of the taught path
    poses: np.ndarray  # (m, 3) true world poses
    s: np.ndarray  # (m,) arc length of the pose projected on the taught path, metres
    lateral: np.ndarray  # (m,) true signed cross-track error, metres right +
    keyframe: np.ndarray  # (m,) int index of the nearest keyframe along the path
    n_matches: np.ndarray  # (m,) int descriptor matches
    n_inliers: np.ndarray  # (m,) int RANSAC PnP inliers: the score y
    est_lateral: np.ndarray  # (m,) lateral offset from the PnP pose (NaN when not localised)


def project(path: RoutePath, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length `(m,)` and signed cross-track (right +) `(m,)` of points `(m, 2)` on a dense path."""
    a, b = path.xy[:-1], path.xy[1:]
    seg = b - a
    t = np.clip(np.einsum("mnk,nk->mn", xy[:, None] - a[None], seg) / np.sum(seg**2, 1), 0, 1)
    foot = a[None] + t[..., None] * seg[None]
    k = np.argmin(np.sum((xy[:, None] - foot) ** 2, -1), 1)
    rows = np.arange(len(xy))
    w = xy - foot[rows, k]
    lateral = w[:, 0] * seg[k, 1] - w[:, 1] * seg[k, 0]
    lateral /= np.linalg.norm(seg[k], axis=1)
    return path.s[k] + t[rows, k] * (path.s[k + 1] - path.s[k]), lateral


def repeat(scene: Scene, camera: Camera, path: RoutePath, taught: TeachMap, offset: float,
           spacing: float, cfg: LocaliserConfig, controller: Controller = Controller(),
           seed: int = 0) -> RepeatRun:
    """Drives a repeat at `offset` metres and localises each frame against the nearest keyframe."""
    rng = np.random.default_rng(seed)
    poses = repeat_poses(path, offset, spacing, controller, rng)
    s, lateral = project(_coarse(path), poses[:, :2])
    nearest = np.argmin(np.abs(s[:, None] - taught.s[None]), 1)
    n_match, n_in, est = [], [], []
    for k, (pose, kf) in enumerate(zip(poses, nearest)):
        frame = render(scene, camera, pose, seed=seed * 100003 + k)
        loc = localise(taught.keyframe(kf), frame.gray, camera, cfg, seed=seed + k)
        n_match.append(loc.n_matches)
        n_in.append(loc.n_inliers)
        est.append(loc.position[0] if loc.n_inliers > 0 else np.nan)
    return RepeatRun(float(offset), poses, s, lateral, nearest, np.array(n_match), np.array(n_in),
                     np.array(est))


def _coarse(path: RoutePath, step: int = 5) -> RoutePath:
    """Every `step`-th sample of a dense path (enough for projection, 5x less work)."""
    keep = np.r_[np.arange(0, len(path.s) - 1, step), len(path.s) - 1]
    return RoutePath(path.s[keep], path.xy[keep], path.yaw[keep], path.curvature[keep])


def save(file, taught: TeachMap, runs: list[RepeatRun]) -> None:
    """Writes a teach map and its repeat runs to one `.npz`."""
    arrays = {f"teach_{f.name}": getattr(taught, f.name) for f in dataclasses.fields(TeachMap)}
    for i, run in enumerate(runs):
        arrays.update({f"run{i}_{f.name}": np.asarray(getattr(run, f.name)) for f in dataclasses.fields(RepeatRun)})
    np.savez_compressed(file, n_runs=len(runs), **arrays)


def load(file) -> tuple[TeachMap, list[RepeatRun]]:
    """Reads what `save` wrote."""
    with np.load(file) as z:
        taught = TeachMap(**{f.name: z[f"teach_{f.name}"] for f in dataclasses.fields(TeachMap)})
        runs = [RepeatRun(**{f.name: z[f"run{i}_{f.name}"] for f in dataclasses.fields(RepeatRun)})
                for i in range(int(z["n_runs"]))]
    return taught, [dataclasses.replace(r, offset=float(r.offset)) for r in runs]
