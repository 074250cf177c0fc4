"""The crossing world: a variant of the moving-sensor world (`sims.moving_sensor`) in which a robot
must reach a goal across a region that moving objects cross, so that what it predicts decides
whether it collides. In Dataset 2 the objects never enter the motion grid; here they aim at it.

- The robot is a disc of `robot_radius` that starts at `(start_x, y0)` and must reach
  `(goal_x, y1)` (y0, y1 uniform in +-`lateral_jitter`), heading fixed along +X (it translates,
  it never turns: the lattice planner moves it by at most `robot_speed` per axis per step).
- The robot's region is the box `start_x <= x <= goal_x`, `|y| <= region_half_width`. Every dynamic
  object passes a point drawn uniformly in it at a step drawn uniformly in `[1, cross_time_max]`,
  heading across the route (within `cross_angle` of +-Y) at a constant speed; it is placed so that
  it cannot hit the robot before the robot can move. Static objects lie near the route, clear of
  the start and the goal.
- The robot scans like the moving sensor (`sims.lidar`); a collision is any moment of a step at
  which the robot's and an object's discs overlap (swept, both moving linearly), checked exactly.
- `rollout` drives a scripted robot (a random lattice walk towards the goal) for tracker training;
  `Episode` is the closed-loop interface a planner drives step by step.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims import geometry
from sims.geometry import GridConfig
from sims.keys import split_keys
from sims.lidar import LidarConfig, Scene, rasterise, scan, unoccluded
from sims.moving_sensor import DYNAMIC, STATIC, Sequence

__all__ = ["CrossingConfig", "CrossingParams", "State", "Frame", "EpisodeStep", "init", "observe",
           "step", "future_occupancy", "swept_collision", "rollout", "sample_batch",
           "dataset_keys", "Episode"]

_SPLITS = {"train": 0, "test": 1, "episodes": 2}


@dataclasses.dataclass(frozen=True)
class CrossingConfig:
    """Everything that decides array shapes (hashable, static under jit)."""

    grid_size: int = 45
    """Observation grid height = width, cells (robot-centred)."""
    cell_size: float = 1.0
    """World units per cell."""
    seq_len: int = 20
    """Frames per scripted training sequence, T."""
    max_static: int = 4
    """Static object slots."""
    max_dynamic: int = 6
    """Dynamic object slots."""
    n_beams: int = 720
    """Laser beams over 360 deg."""
    n_candidates: int = 16
    """Rejection-sampling draws per object."""

    def __post_init__(self):
        for name in ("grid_size", "seq_len", "max_dynamic", "n_beams", "n_candidates"):
            if getattr(self, name) < 1:
                raise ValueError(f"CrossingConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_static < 0:
            raise ValueError(f"CrossingConfig.max_static must be >= 0, got {self.max_static}")

    @property
    def n_objects(self) -> int:
        return self.max_dynamic + self.max_static

    @property
    def grid(self) -> GridConfig:
        return GridConfig(self.grid_size, self.grid_size, self.cell_size)

    @property
    def lidar(self) -> LidarConfig:
        return LidarConfig(n_beams=self.n_beams, fov_deg=360.0)


@struct.dataclass
class CrossingParams:
    """Physical parameters; lengths in world units, times in steps, angles in radians."""

    start_x: float = -8.0
    goal_x: float = 8.0
    lateral_jitter: float = 2.0  # start and goal y uniform in +-lateral_jitter
    region_half_width: float = 3.0  # the robot's region: |y| <= this between start and goal
    object_radius: float = 1.5
    robot_radius: float = 0.5
    n_static_min: int = 1
    n_static_max: int = 3
    n_dynamic_min: int = 4
    n_dynamic_max: int = 6
    # As fast as the robot (1 per axis per step): slower objects a reactive planner simply dodges.
    dyn_speed_min: float = 0.6  # units / step
    dyn_speed_max: float = 1.2
    cross_time_max: float = 25.0  # steps: latest time an object passes its crossing point
    cross_angle: float = 0.6  # rad, largest deviation of a heading from +-Y
    start_clearance: float = 2.0  # gap kept between objects and the robot at the start
    static_half_width: float = 6.0  # static objects within |y| <= this
    robot_speed: float = 1.0  # largest move per axis per step
    goal_tolerance: float = 1.0
    max_range: float = 40.0
    walk_p_forward: float = 0.7  # scripted walk: P(step forward), then P(side step) below
    walk_p_side: float = 0.2


@struct.dataclass
class State:
    pose: jax.Array  # (3,) float32 world robot pose (x, y, theta), theta stays 0
    goal: jax.Array  # (2,) float32 world goal
    obj_pos: jax.Array  # (N, 2) float32 world centres, dynamic slots first
    obj_vel: jax.Array  # (N, 2) float32 world velocity, units / step
    obj_valid: jax.Array  # (N,) bool
    obj_dynamic: jax.Array  # (N,) bool
    t: jax.Array  # () int32 steps since the start


@struct.dataclass
class Frame:
    """What one step records, in the robot frame; `moving_sensor.Sequence` stacks these."""

    visibility: jax.Array  # (H, W) float32 in {0, 1}
    occupancy: jax.Array  # (H, W) float32 in {0, 1}, observed returns
    unoccluded: jax.Array  # (H, W) float32 in {0, 1}, every cell covered by an object
    dynamic: jax.Array  # (H, W) float32 in {0, 1}, cells covered by a dynamic object
    ego: jax.Array  # (3,) float32, this pose in the robot frame of the previous step
    poses: jax.Array  # (3,) float32 world robot pose
    waypoints: jax.Array  # (2,) float32 world goal
    objects: jax.Array  # (N, 2) float32 world object centres


class EpisodeStep(NamedTuple):
    """What `Episode` reports after a reset or a move (the fields of `planner.closedloop.Step`)."""

    obs: np.ndarray  # (H, W, 2) float32 visibility, occupancy
    ego: np.ndarray  # (3,) float32 this pose in the previous robot frame
    goal: np.ndarray  # (2,) float metric goal in the robot frame
    future: np.ndarray  # (k, H, W) float32 true occupancy of the next k steps, robot held still
    collided: bool
    reached: bool


def _first(candidates, ok, fallback):
    idx = jnp.argmax(ok)
    return jnp.where(ok[idx], candidates[idx], fallback), ok[idx]


def _closest_approach(dp, dv, t0, t1):
    """Min over t in [t0, t1] of |dp + dv t|, for `(..., 2)` relative positions/velocities."""
    vv = jnp.sum(dv ** 2, -1)
    t = jnp.clip(-jnp.sum(dp * dv, -1) / jnp.maximum(vv, 1e-12), t0, t1)
    return jnp.linalg.norm(dp + dv * t[..., None], axis=-1)


def _dynamic_objects(u, params: CrossingParams, start):
    """Positions, velocities `(max_dynamic, 2)` and success flags of objects aimed across the
    robot's region, from uniform numbers `u (max_dynamic, n_candidates, 6)`."""
    def one(u):
        lo = jnp.array([params.start_x + 2.0, -params.region_half_width])
        hi = jnp.array([params.goal_x - 2.0, params.region_half_width])
        cross = lo[None] + u[:, :2] * (hi - lo)[None]
        t_cross = 1.0 + u[:, 2] * (params.cross_time_max - 1.0)
        side = jnp.where(u[:, 3] < 0.5, 1.0, -1.0)
        heading = side * jnp.pi / 2 + (2.0 * u[:, 4] - 1.0) * params.cross_angle
        speed = params.dyn_speed_min + u[:, 5] * (params.dyn_speed_max - params.dyn_speed_min)
        vel = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1) * speed[:, None]
        pos = cross - vel * t_cross[:, None]
        # clear of the robot for the first 3 steps, whatever it does (it moves <= 1.5 per step)
        gap = _closest_approach(pos - start[None], vel, 0.0, 3.0)
        ok = gap > params.object_radius + params.robot_radius + params.start_clearance
        both, _ = _first(jnp.concatenate([pos, vel], -1), ok, jnp.concatenate([pos[0], vel[0]]))
        return both, jnp.any(ok)

    both, ok = jax.vmap(one)(u)
    return both[:, :2], both[:, 2:], ok


def _static_objects(u, params: CrossingParams, start, goal):
    """Centres `(max_static, 2)` and success flags of static objects near the route, clear of the
    start and the goal, from uniform numbers `u (max_static, n_candidates, 2)`."""
    def one(u):
        lo = jnp.array([params.start_x - 2.0, -params.static_half_width])
        hi = jnp.array([params.goal_x + 2.0, params.static_half_width])
        pos = lo[None] + u * (hi - lo)[None]
        clear = params.object_radius + params.robot_radius + params.start_clearance
        ok = (jnp.linalg.norm(pos - start[None], axis=-1) > clear) & (
            jnp.linalg.norm(pos - goal[None], axis=-1) > clear)
        return _first(pos, ok, pos[0])

    return jax.vmap(one)(u)


def _count(u, low, high):
    """A uniform integer in [low, high] from a uniform number u in [0, 1)."""
    return jnp.minimum(low + jnp.floor(u * (high - low + 1)), high).astype(jnp.int32)


def init(key, cfg: CrossingConfig, params: CrossingParams) -> State:
    """A fresh episode: start, goal and objects (dynamic slots first)."""
    # One draw of every uniform number the episode needs: each random call is a threefry kernel,
    # which XLA:CPU takes most of a second to compile.
    n, d, s = cfg.n_candidates, cfg.max_dynamic, cfg.max_static
    u = jax.random.uniform(key, (4 + d * n * 6 + s * n * 2,))
    y0, y1 = (2.0 * u[:2] - 1.0) * params.lateral_jitter
    start = jnp.stack([jnp.float32(params.start_x), y0])
    goal = jnp.stack([jnp.float32(params.goal_x), y1])
    d_pos, d_vel, d_ok = _dynamic_objects(u[4:4 + d * n * 6].reshape(d, n, 6), params, start)
    s_pos, s_ok = _static_objects(u[4 + d * n * 6:].reshape(s, n, 2), params, start, goal)
    n_dyn = _count(u[2], params.n_dynamic_min, params.n_dynamic_max)
    n_sta = _count(u[3], params.n_static_min, params.n_static_max)
    d_valid = d_ok & (jnp.arange(d) < n_dyn)
    s_valid = s_ok & (jnp.arange(s) < n_sta)
    return State(pose=jnp.concatenate([start, jnp.zeros(1)]).astype(jnp.float32),
                 goal=goal.astype(jnp.float32),
                 obj_pos=jnp.concatenate([d_pos, s_pos]).astype(jnp.float32),
                 obj_vel=jnp.concatenate([d_vel, jnp.zeros_like(s_pos)]).astype(jnp.float32),
                 obj_valid=jnp.concatenate([d_valid, s_valid]),
                 obj_dynamic=jnp.concatenate([d_valid, jnp.zeros_like(s_valid)]),
                 t=jnp.int32(0))


def _truth(state: State, positions, cfg: CrossingConfig, params: CrossingParams):
    centres = geometry.to_local(state.pose, positions)
    radii = jnp.full(centres.shape[:1], params.object_radius)
    classes = jnp.where(state.obj_dynamic, DYNAMIC, STATIC)
    return unoccluded(cfg.grid, centres, radii, state.obj_valid, classes)


def observe(state: State, cfg: CrossingConfig, params: CrossingParams):
    """`(visibility, occupancy, unoccluded, dynamic)`, each `(H, W)` float32, at `state`."""
    centres = geometry.to_local(state.pose, state.obj_pos)
    radii = jnp.full(centres.shape[:1], params.object_radius)
    ranges = scan(cfg.lidar, Scene.from_circles(centres, radii, state.obj_valid), params.max_range)
    visibility, occupancy = rasterise(cfg.lidar, cfg.grid, ranges, params.max_range)
    truth = _truth(state, state.obj_pos, cfg, params)
    return visibility, occupancy, truth.occupancy, (truth.label == DYNAMIC).astype(jnp.float32)


def _frame(state: State, ego, cfg, params) -> Frame:
    vis, occ, unocc, dyn = observe(state, cfg, params)
    return Frame(visibility=vis, occupancy=occ, unoccluded=unocc, dynamic=dyn,
                 ego=ego.astype(jnp.float32), poses=state.pose, waypoints=state.goal,
                 objects=state.obj_pos)


def swept_collision(p0, p1, c0, c1, valid, radius):
    """Whether a disc moving linearly from `p0` to `p1 (2,)` overlaps, at any moment of the step,
    any valid disc moving from `c0` to `c1 (N, 2)`; `radius` is the sum of the two radii."""
    gap = _closest_approach(c0 - p0[None], (c1 - c0) - (p1 - p0)[None], 0.0, 1.0)
    return jnp.any(valid & (gap < radius))


def step(state: State, move, cfg: CrossingConfig, params: CrossingParams):
    """Moves the robot by `move (2,)` (world units in its frame, clipped to `robot_speed` per
    axis) while the objects move on; returns `(state, frame, collided, reached)`."""
    move = jnp.clip(jnp.asarray(move, jnp.float32), -params.robot_speed, params.robot_speed)
    xy = geometry.to_parent(state.pose, move)
    pose = jnp.concatenate([xy, state.pose[2:]])
    obj = state.obj_pos + state.obj_vel
    collided = swept_collision(state.pose[:2], xy, state.obj_pos, obj, state.obj_valid,
                               params.object_radius + params.robot_radius)
    new = state.replace(pose=pose, obj_pos=obj, t=state.t + 1)
    reached = jnp.linalg.norm(state.goal - xy) <= params.goal_tolerance
    return new, _frame(new, geometry.relative(state.pose, pose), cfg, params), collided, reached


@functools.partial(jax.jit, static_argnums=(1, 3))
def future_occupancy(state: State, cfg: CrossingConfig, params: CrossingParams, k: int):
    """The true occupancy `(k, H, W)` of the next k steps in the current robot frame, the robot
    held still (the frame a planner's cost volume uses)."""
    def at(n):
        return _truth(state, state.obj_pos + state.obj_vel * n, cfg, params).occupancy

    return jax.vmap(at)(jnp.arange(1, k + 1, dtype=jnp.float32))


def _walk(key, state: State, params: CrossingParams):
    """The scripted robot: a lattice walk, forward with `walk_p_forward`, sideways towards the
    goal's side or away with `walk_p_side`."""
    u = jax.random.uniform(key, (3,))
    fwd = (u[0] < params.walk_p_forward).astype(jnp.float32)
    side = (u[1] < params.walk_p_side).astype(jnp.float32)
    sign = jnp.where(u[2] < 0.5, 1.0, -1.0)
    return jnp.stack([fwd, side * sign]) * params.robot_speed


def rollout(key, cfg: CrossingConfig, params: CrossingParams) -> Sequence:
    """One scripted sequence of `cfg.seq_len` frames (tracker training data); collisions are
    ignored. Same fields as `moving_sensor.Sequence`."""
    k_init, k_steps = jax.random.split(key)
    state = init(k_init, cfg, params)
    first = _frame(state, jnp.zeros(3), cfg, params)

    def body(s, t):
        s, frame, _, _ = step(s, _walk(jax.random.fold_in(k_steps, t), s, params), cfg, params)
        return s, frame

    _, rest = jax.lax.scan(body, state, jnp.arange(1, cfg.seq_len))
    frames = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)
    return Sequence(**vars(frames), object_valid=state.obj_valid,
                    object_dynamic=state.obj_dynamic, pure_rotation=jnp.bool_(False))


@functools.partial(jax.jit, static_argnums=1)
def sample_batch(keys, cfg: CrossingConfig, params: CrossingParams) -> Sequence:
    """`rollout` vmapped over `keys (B,)`; every field gains a leading B axis."""
    return jax.vmap(lambda k: rollout(k, cfg, params))(keys)


def dataset_keys(seed: int, split: str, n: int):
    """Keys `(n, 2)` of items 0..n-1 of `split` ('train', 'test' or 'episodes')."""
    return split_keys(seed, split, n, _SPLITS)


@functools.partial(jax.jit, static_argnums=(1, 3))
def _reset(key, cfg, params, k):
    state = init(key, cfg, params)
    return state, _frame(state, jnp.zeros(3), cfg, params), future_occupancy(state, cfg, params, k)


@functools.partial(jax.jit, static_argnums=(2, 4))
def _advance(state, move, cfg, params, k):
    state, frame, collided, reached = step(state, move, cfg, params)
    return state, frame, future_occupancy(state, cfg, params, k), collided, reached


class Episode:
    """One seeded episode driven step by step (`reset()`, then `step(move)`), reporting
    `EpisodeStep`s in the robot frame; `horizon` true future steps come with each (oracle)."""

    def __init__(self, key, cfg: CrossingConfig, params: CrossingParams, horizon: int):
        self.key, self.cfg, self.params, self.horizon = key, cfg, params, int(horizon)

    def _report(self, frame, future, collided=False, reached=False) -> EpisodeStep:
        obs = np.stack([np.asarray(frame.visibility), np.asarray(frame.occupancy)], -1)
        goal = np.asarray(geometry.to_local(self.state.pose, self.state.goal))
        reached = bool(reached) or bool(np.linalg.norm(goal) <= self.params.goal_tolerance)
        return EpisodeStep(obs, np.asarray(frame.ego), goal, np.asarray(future),
                           bool(collided), reached)

    def reset(self) -> EpisodeStep:
        self.state, frame, future = _reset(self.key, self.cfg, self.params, self.horizon)
        return self._report(frame, future)

    def step(self, move) -> EpisodeStep:
        move = np.asarray(move, np.float32)
        if move.shape != (2,) or not np.isfinite(move).all():
            raise ValueError(f"move must be a finite (dx, dy) in the robot frame, got {move!r}")
        self.state, frame, future, collided, reached = _advance(self.state, move, self.cfg,
                                                                self.params, self.horizon)
        return self._report(frame, future, collided, reached)
