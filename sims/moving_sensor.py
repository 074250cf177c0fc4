"""The moving-sensor simulator of thesis section 5.3.1 (Datasets 1 and 2 of chapter 5).

A laser scanner drives inside a small "motion grid" at the centre of a square world of circular
objects, steering towards random waypoints; every step it ray-traces the scene and rasterises the
scan into a sensor-centred grid, and records its ego-motion (docs/conventions.md).

Choices the thesis leaves open (all in `MovingSensorParams` unless they decide shapes):
- World `[-22.5, 22.5]^2` (45 x 45 units, one unit = one cell) centred on (0, 0); motion grid
  `[-6, 6]^2`. The observation grid is sensor-centred, 45 x 45 cells of 1 unit, the sensor at cell
  (22, 22) looking up (X up, Y right), so the whole world stays in view wherever the sensor is.
  The lidar reaches 40 units, past the grid corners (31.1 units), so only occlusion hides cells.
- Objects: circles of radius 1.75, kept at least 1 unit clear of the motion grid at every step
  (hard constraint, by rejection over `n_candidates` draws; a slot with no admissible draw is left
  empty, which is practically never) and, where a draw allows, 0.5 units apart from each other
  over the whole sequence. 8 to 12 objects per sequence; in Dataset 2, 60% of them (rounded) are
  dynamic, i.e. 1.5x as many dynamic as static on average. Dynamic objects move at a constant
  velocity of 0.3 to 0.8 units/step in a uniform direction; their whole `seq_len`-step path
  stays clear of the motion grid and inside the world.
- Sensor: starts uniformly in `[-3, 3]^2` with a uniform heading. Controller (per step of 1): with
  `e` the heading error between the sensor X axis and the direction to the waypoint, the yaw rate
  is `clip(0.3 e, +-0.25 rad)` (zero once `|e| < 0.02`), and the sensor moves 0.5 units along
  `sign(cos e)` times its X axis, i.e. backwards while the waypoint is behind it, always closing
  in on the waypoint. Waypoints are uniform in the world outside the motion grid. A new one is
  drawn after 5 to 15 steps (counter), or, when the sensor comes within 1.5 units of the
  motion-grid edge with its waypoint beyond that edge, a new one in the direction of the centre
  (within 60 deg of it). Positions are finally clamped to the motion grid, a safety net that
  rarely acts. With probability 0.05 a sequence is pure rotation (no translation).
- Frame 0 is the initial state; `ego[0] = 0` and `ego[t]` is the pose at t in the frame at t-1.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from sims import geometry
from sims.geometry import GridConfig
from sims.keys import split_keys
from sims.lidar import LidarConfig, Scene, rasterise, scan, unoccluded

_SPLITS = {"train": 0, "test": 1}
STATIC, DYNAMIC = 1, 2  # object classes in the label maps


@dataclasses.dataclass(frozen=True)
class MovingSensorConfig:
    """Everything that decides array shapes (hashable, static under jit)."""

    dataset: int = 1
    """1: static objects only; 2: static and dynamic objects."""
    grid_size: int = 45
    """Observation grid height = width, cells."""
    cell_size: float = 1.0
    """World units per cell."""
    seq_len: int = 20
    """Frames per sequence, T."""
    max_objects: int = 16
    """Object slots; must be >= `MovingSensorParams.n_objects_max`."""
    n_beams: int = 1441
    """Laser beams over 360 deg (1441 = 0.25 deg steps)."""
    n_candidates: int = 32
    """Rejection-sampling draws per object / waypoint."""

    def __post_init__(self):
        if self.dataset not in (1, 2):
            raise ValueError(f"dataset must be 1 or 2, got {self.dataset}")

    @property
    def grid(self) -> GridConfig:
        return GridConfig(self.grid_size, self.grid_size, self.cell_size)

    @property
    def lidar(self) -> LidarConfig:
        return LidarConfig(n_beams=self.n_beams, fov_deg=360.0)


@struct.dataclass
class MovingSensorParams:
    """Physical parameters; lengths in world units, times in steps, angles in radians."""

    world_half: float = 22.5  # world is [-world_half, world_half]^2
    motion_half: float = 6.0  # motion grid is [-motion_half, motion_half]^2
    object_radius: float = 1.75
    object_margin: float = 1.0  # min clearance between an object and the motion grid
    object_gap: float = 0.5  # desired clearance between two objects (soft)
    n_objects_min: int = 8
    n_objects_max: int = 12
    dynamic_fraction: float = 0.6  # Dataset 2: dynamic / all = 1.5 / 2.5
    dyn_speed_min: float = 0.3  # units / step
    dyn_speed_max: float = 0.8
    speed: float = 0.5  # sensor linear speed, units / step
    yaw_gain: float = 0.3  # yaw rate per unit heading error, 1 / step
    max_yaw_rate: float = 0.25  # rad / step (about 14 deg)
    heading_tol: float = 0.02  # rad: stop rotating below this heading error
    edge_margin: float = 1.5  # distance to the motion-grid edge that triggers a turn back
    waypoint_steps_min: int = 5
    waypoint_steps_max: int = 15
    p_pure_rotation: float = 0.05
    init_half: float = 3.0  # initial position uniform in [-init_half, init_half]^2
    max_range: float = 40.0


@struct.dataclass
class State:
    pose: jax.Array  # (3,) float32 world pose (x, y, theta)
    waypoint: jax.Array  # (2,) float32 world position
    steps_left: jax.Array  # () int32 steps before a forced new waypoint
    pure_rotation: jax.Array  # () bool, no translation in this sequence
    obj_pos: jax.Array  # (N, 2) float32 world centres
    obj_vel: jax.Array  # (N, 2) float32 world velocity, units / step
    obj_valid: jax.Array  # (N,) bool
    obj_dynamic: jax.Array  # (N,) bool


@struct.dataclass
class Frame:
    """What one step records; `Sequence` stacks these over time."""

    visibility: jax.Array  # (H, W) float32 in {0, 1}
    occupancy: jax.Array  # (H, W) float32 in {0, 1}, observed returns
    unoccluded: jax.Array  # (H, W) float32 in {0, 1}, every cell covered by an object
    dynamic: jax.Array  # (H, W) float32 in {0, 1}, cells covered by a dynamic object
    ego: jax.Array  # (3,) float32, this pose in the sensor frame of the previous step
    poses: jax.Array  # (3,) float32 world sensor pose (x, y, theta)
    waypoints: jax.Array  # (2,) float32 world waypoint in use
    objects: jax.Array  # (N, 2) float32 world object centres


@struct.dataclass
class Sequence:
    """One rollout; a batch adds a leading B axis to every field."""

    visibility: jax.Array  # (T, H, W) float32 in {0, 1}
    occupancy: jax.Array  # (T, H, W) float32 in {0, 1}, observed returns
    unoccluded: jax.Array  # (T, H, W) float32 in {0, 1}, every cell covered by an object
    dynamic: jax.Array  # (T, H, W) float32 in {0, 1}, cells covered by a dynamic object
    ego: jax.Array  # (T, 3) float32, pose at t in the sensor frame at t-1; ego[0] = 0
    poses: jax.Array  # (T, 3) float32 world sensor poses (x, y, theta)
    waypoints: jax.Array  # (T, 2) float32 world waypoint in use at t
    objects: jax.Array  # (T, N, 2) float32 world object centres
    object_valid: jax.Array  # (N,) bool
    object_dynamic: jax.Array  # (N,) bool
    pure_rotation: jax.Array  # () bool


def _first(candidates, ok, fallback):
    """The first candidate `(K, ...)` with `ok (K,)`, else `fallback`; also returns any(ok)."""
    idx = jnp.argmax(ok)
    return jnp.where(ok[idx], candidates[idx], fallback), ok[idx]


def _uniform_square(key, shape, half):
    return jax.random.uniform(key, shape + (2,), minval=-half, maxval=half)


def _outside_motion_grid(key, cfg, params, pos, towards_centre: bool):
    """A uniform world point outside the motion grid; with `towards_centre`, one whose direction
    from `pos (2,)` lies within 60 deg of the direction to the centre."""
    cands = _uniform_square(key, (cfg.n_candidates,), params.world_half)
    ok = jnp.max(jnp.abs(cands), -1) > params.motion_half
    if towards_centre:
        to_wp, to_centre = cands - pos[None], -pos
        norms = jnp.linalg.norm(to_wp, axis=-1) * jnp.linalg.norm(to_centre) + 1e-6
        ok &= to_wp @ to_centre / norms > 0.5
    # Fallback for the (~1e-30) case of no admissible draw: beyond the centre, seen from pos.
    chebyshev = jnp.max(jnp.abs(pos))
    away = jnp.where(chebyshev > 1e-3, -pos / jnp.maximum(chebyshev, 1e-3), jnp.array([1.0, 0.0]))
    return _first(cands, ok, away * (params.motion_half + 2.0))[0]


def _path_clear_of_box(start, disp, half):
    """Whether the segment `start + s disp`, s in [0, 1], avoids the box `|x|, |y| <= half`.

    Slab test; `start`, `disp` are `(..., 2)`, the result `(...)` bool.
    """
    moving = jnp.abs(disp) > 1e-9
    safe = jnp.where(moving, disp, 1.0)
    t1, t2 = (-half - start) / safe, (half - start) / safe
    inside_still = jnp.abs(start) <= half
    lo = jnp.where(moving, jnp.minimum(t1, t2), jnp.where(inside_still, -jnp.inf, jnp.inf))
    hi = jnp.where(moving, jnp.maximum(t1, t2), jnp.where(inside_still, jnp.inf, -jnp.inf))
    enter = jnp.maximum(jnp.max(lo, -1), 0.0)
    leave = jnp.minimum(jnp.min(hi, -1), 1.0)
    return enter > leave


def _closest_approach(dp, dv, horizon):
    """Min over t in [0, horizon] of |dp + dv t|, for `(..., 2)` relative positions/velocities."""
    vv = jnp.sum(dv**2, -1)
    t = jnp.clip(-jnp.sum(dp * dv, -1) / jnp.maximum(vv, 1e-12), 0.0, horizon)
    return jnp.linalg.norm(dp + dv * t[..., None], axis=-1)


def _place_objects(key, cfg: MovingSensorConfig, params: MovingSensorParams):
    """Positions, velocities, valid and dynamic masks of `max_objects` slots, dynamic first."""
    k_n, k_slots = jax.random.split(key)
    n = jax.random.randint(k_n, (), params.n_objects_min, params.n_objects_max + 1)
    n_dyn = jnp.round(n.astype(jnp.float32) * params.dynamic_fraction).astype(jnp.int32) if cfg.dataset == 2 else 0
    slots = jnp.arange(cfg.max_objects)
    wanted, dynamic = slots < n, slots < n_dyn
    horizon = cfg.seq_len - 1.0
    r = params.object_radius
    forbidden = params.motion_half + params.object_margin + r

    def place(carry, slot):
        pos, vel, placed = carry
        k_pos, k_dir, k_speed = jax.random.split(jax.random.fold_in(k_slots, slot), 3)
        cands = _uniform_square(k_pos, (cfg.n_candidates,), params.world_half - r)
        heading = jax.random.uniform(k_dir, (cfg.n_candidates,), maxval=2 * jnp.pi)
        speed = jax.random.uniform(k_speed, (cfg.n_candidates,), minval=params.dyn_speed_min,
                                   maxval=params.dyn_speed_max)
        v = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1) * speed[:, None]
        v = jnp.where(dynamic[slot], v, 0.0)
        end = cands + v * horizon
        hard = _path_clear_of_box(cands, v * horizon, forbidden)
        hard &= jnp.max(jnp.abs(end), -1) <= params.world_half - r
        gaps = _closest_approach(cands[:, None] - pos[None], v[:, None] - vel[None], horizon)  # (K, N)
        soft = jnp.all((gaps >= 2 * r + params.object_gap) | ~placed[None], -1)
        both = jnp.concatenate([cands, v], -1)
        best, ok_best = _first(both, hard & soft, jnp.zeros(4))
        fallback, ok_hard = _first(both, hard, jnp.zeros(4))
        chosen = jnp.where(ok_best, best, fallback)
        valid = wanted[slot] & ok_hard
        pos, vel = pos.at[slot].set(chosen[:2]), vel.at[slot].set(chosen[2:])
        return (pos, vel, placed.at[slot].set(valid)), None

    zeros = jnp.zeros((cfg.max_objects, 2))
    init = (zeros, zeros, jnp.zeros((cfg.max_objects,), bool))
    (pos, vel, valid), _ = jax.lax.scan(place, init, slots)
    return pos, vel, valid, dynamic & valid


def init(key, cfg: MovingSensorConfig, params: MovingSensorParams) -> State:
    k_obj, k_pos, k_yaw, k_wp, k_steps, k_rot = jax.random.split(key, 6)
    obj_pos, obj_vel, obj_valid, obj_dynamic = _place_objects(k_obj, cfg, params)
    xy = _uniform_square(k_pos, (), params.init_half)
    yaw = jax.random.uniform(k_yaw, (1,), minval=-jnp.pi, maxval=jnp.pi)
    return State(
        pose=jnp.concatenate([xy, yaw]),
        waypoint=_outside_motion_grid(k_wp, cfg, params, xy, False),
        steps_left=jax.random.randint(k_steps, (), params.waypoint_steps_min,
                                      params.waypoint_steps_max + 1),
        pure_rotation=jax.random.bernoulli(k_rot, params.p_pure_rotation),
        obj_pos=obj_pos, obj_vel=obj_vel, obj_valid=obj_valid, obj_dynamic=obj_dynamic,
    )


def _next_waypoint(key, state, cfg, params):
    """The waypoint to steer to this step and the updated step counter."""
    k_rand, k_back, k_steps = jax.random.split(key, 3)
    pos = state.pose[:2]
    near = jnp.abs(pos) > params.motion_half - params.edge_margin
    normal = jnp.where(near, jnp.sign(pos), 0.0)
    turn_back = jnp.dot(state.waypoint - pos, normal) > 0.0  # near an edge, heading beyond it
    timeout = state.steps_left <= 0
    waypoint = jnp.where(
        turn_back,
        _outside_motion_grid(k_back, cfg, params, pos, True),
        jnp.where(timeout, _outside_motion_grid(k_rand, cfg, params, pos, False), state.waypoint),
    )
    fresh = jax.random.randint(k_steps, (), params.waypoint_steps_min,
                               params.waypoint_steps_max + 1)
    steps_left = jnp.where(turn_back | timeout, fresh, state.steps_left - 1)
    return waypoint, steps_left


def _control(pose, waypoint, pure_rotation, params):
    """Yaw rate and signed forward speed of the waypoint controller."""
    to_wp = waypoint - pose[:2]
    err = geometry.wrap_angle(jnp.arctan2(to_wp[1], to_wp[0]) - pose[2])
    yaw_rate = jnp.clip(params.yaw_gain * err, -params.max_yaw_rate, params.max_yaw_rate)
    yaw_rate = jnp.where(jnp.abs(err) < params.heading_tol, 0.0, yaw_rate)
    speed = jnp.where(pure_rotation, 0.0, params.speed * jnp.sign(jnp.cos(err)))
    return yaw_rate, speed


def observe(state: State, cfg: MovingSensorConfig, params: MovingSensorParams):
    """`(visibility, occupancy, unoccluded, dynamic)`, each `(H, W)` float32, at `state`."""
    centres = geometry.to_local(state.pose, state.obj_pos)
    radii = jnp.full(centres.shape[:1], params.object_radius)
    ranges = scan(cfg.lidar, Scene.from_circles(centres, radii, state.obj_valid), params.max_range)
    visibility, occupancy = rasterise(cfg.lidar, cfg.grid, ranges, params.max_range)
    classes = jnp.where(state.obj_dynamic, DYNAMIC, STATIC)
    truth = unoccluded(cfg.grid, centres, radii, state.obj_valid, classes)
    dynamic = (truth.label == DYNAMIC).astype(jnp.float32)
    return visibility, occupancy, truth.occupancy, dynamic


def _frame(state, ego, cfg, params) -> Frame:
    vis, occ, unocc, dyn = observe(state, cfg, params)
    return Frame(visibility=vis, occupancy=occ, unoccluded=unocc, dynamic=dyn,
                 ego=ego.astype(jnp.float32), poses=state.pose, waypoints=state.waypoint,
                 objects=state.obj_pos)


def step(key, state: State, cfg: MovingSensorConfig,
         params: MovingSensorParams) -> tuple[State, Frame]:
    """Advances the world by one step; returns the new state and its `Frame`."""
    waypoint, steps_left = _next_waypoint(key, state, cfg, params)
    yaw_rate, speed = _control(state.pose, waypoint, state.pure_rotation, params)
    heading = state.pose[2]
    xy = state.pose[:2] + speed * jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    xy = jnp.clip(xy, -params.motion_half, params.motion_half)
    pose = jnp.concatenate([xy, geometry.wrap_angle(heading + yaw_rate)[None]])
    new = state.replace(pose=pose, waypoint=waypoint, steps_left=steps_left,
                        obj_pos=state.obj_pos + state.obj_vel)
    return new, _frame(new, geometry.relative(state.pose, pose), cfg, params)


def rollout(key, cfg: MovingSensorConfig, params: MovingSensorParams) -> Sequence:
    """One sequence of `cfg.seq_len` frames; the same key always gives the same sequence."""
    k_init, k_steps = jax.random.split(key)
    state = init(k_init, cfg, params)
    first = _frame(state, jnp.zeros(3), cfg, params)

    def body(s, t):
        return step(jax.random.fold_in(k_steps, t), s, cfg, params)

    _, rest = jax.lax.scan(body, state, jnp.arange(1, cfg.seq_len))
    frames = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)
    return Sequence(**vars(frames), object_valid=state.obj_valid, object_dynamic=state.obj_dynamic,
                    pure_rotation=state.pure_rotation)


@functools.partial(jax.jit, static_argnums=1)
def sample_batch(keys, cfg: MovingSensorConfig, params: MovingSensorParams) -> Sequence:
    """`rollout` vmapped over `keys (B,)`; every field gains a leading B axis."""
    return jax.vmap(lambda k: rollout(k, cfg, params))(keys)


def dataset_keys(seed: int, split: str, n: int):
    """Keys `(n, 2)` of sequences 0..n-1 of `split` ('train' or 'test') of the dataset `seed`."""
    return split_keys(seed, split, n, _SPLITS)
