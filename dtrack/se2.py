"""SE(2) poses in one place: compose, invert, relative pose, interpolation at a time stamp and the
conversion from ROS (REP-103) to this project's frames.

A pose `(x, y, theta)` maps a point `p` of its own frame to `R(theta) p + (x, y)` in the parent
frame. Project frames (docs/conventions.md): X forward, Y right, yaw positive clockwise seen from
above. ROS REP-103: X forward, Y left, yaw counter-clockwise; the two differ by the sign of Y and
of yaw, so `from_ros` and `to_ros` are the same map. Poses are `(3,)` and points `(..., 2)`;
the functions are jittable and written unbatched (`jax.vmap` them), except `interpolate` and the
ROS conversions, which take any leading shape.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["wrap_angle", "rotation", "to_parent", "to_local", "compose", "inverse", "relative",
           "interpolate", "from_ros", "to_ros"]


def wrap_angle(a):
    """Wraps angles to [-pi, pi)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def rotation(theta):
    """Rotation matrices `(..., 2, 2)` acting on `(x, y)` column vectors."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def to_parent(pose, points):
    """Points `(..., 2)` given in the frame of `pose (3,)` -> coordinates in the parent frame."""
    rotated = points @ rotation(pose[2]).T
    return rotated + jnp.broadcast_to(pose[:2], rotated.shape)


def to_local(pose, points):
    """Points `(..., 2)` in the parent frame -> coordinates in the frame of `pose (3,)`."""
    return (points - jnp.broadcast_to(pose[:2], points.shape)) @ rotation(pose[2])


def compose(a, b):
    """`T_ac = T_ab T_bc`: pose `b (3,)` given in frame `a (3,)` -> pose in the parent of `a`;
    the angle is wrapped to [-pi, pi). Unbatched: `jax.vmap` for batches of poses."""
    return jnp.concatenate([to_parent(a, b[:2]), wrap_angle(a[2:] + b[2:])])


def inverse(pose):
    """The parent frame's pose `(3,)` expressed in the frame of `pose (3,)`."""
    return jnp.concatenate([to_local(pose, jnp.zeros(2, pose.dtype)), wrap_angle(-pose[2:])])


def relative(prev, cur):
    """`T_{prev,cur}`: the pose `cur (3,)` expressed in the frame of `prev (3,)` (both given in
    one parent frame). For consecutive sensor poses this is the filter's ego-motion."""
    return compose(inverse(prev), cur)


def interpolate(times, poses, t):
    """Poses `(..., 3)` at time stamps `t (...,)` from a trajectory `poses (N, 3)` at increasing
    `times (N,)`: linear in position, along the shorter arc in yaw, clamped at both ends.

    NumPy in, NumPy out (it serves readers and the streaming loop, on host data). Raises
    ValueError when `times` is not strictly increasing or shapes disagree.
    """
    times, poses = np.asarray(times, np.float64), np.asarray(poses, np.float64)
    if times.ndim != 1 or poses.shape != (len(times), 3) or len(times) < 1:
        raise ValueError(f"interpolate: times must be (N,) and poses (N, 3) with N >= 1, got "
                         f"times {times.shape} and poses {poses.shape}")
    if np.any(np.diff(times) <= 0):
        k = int(np.argmax(np.diff(times) <= 0))
        raise ValueError(f"interpolate: times must be strictly increasing; times[{k}] = "
                         f"{times[k]} is followed by {times[k + 1]}")
    t = np.asarray(t, np.float64)
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, max(len(times) - 2, 0))
    if len(times) == 1:
        return np.broadcast_to(poses[0], t.shape + (3,)).copy()
    w = np.clip((t - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    a, b = poses[k], poses[k + 1]
    dth = np.asarray(wrap_angle(b[..., 2] - a[..., 2]))
    xy = a[..., :2] + w[..., None] * (b[..., :2] - a[..., :2])
    th = np.asarray(wrap_angle(a[..., 2] + w * dth))
    return np.concatenate([xy, th[..., None]], -1)


def from_ros(pose):
    """A REP-103 pose or point set `(..., 3)` / `(..., 2)` (X forward, Y left, yaw
    counter-clockwise) -> the project's (X forward, Y right, yaw clockwise): Y and yaw negate."""
    pose = jnp.asarray(pose)
    flip = jnp.asarray([1.0, -1.0, -1.0][: pose.shape[-1]], pose.dtype if
                       jnp.issubdtype(pose.dtype, jnp.floating) else jnp.float32)
    return pose * flip.reshape((1,) * (pose.ndim - 1) + flip.shape)


to_ros = from_ros  # the map is its own inverse
