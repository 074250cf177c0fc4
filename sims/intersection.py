"""A busy urban junction seen by a static 2D laser (thesis 4.2.3): the stand-in for the Oxford
intersection data of chapter 4, generated on the fly in pure JAX and vmapped over PRNG keys.

Pedestrians, cyclists, cars and buses drive and walk through a four-arm junction with zebra
crossings and buildings; a 270 deg laser on a pavement corner ray-traces them every 1/8 s and the
scan is rasterised into the thesis grid (100 x 100 cells of 0.2 m, sensor-centred). Each frame
also carries the unoccluded occupancy, a per-cell class label and a moving-object mask.

The real data are not available offline, so this procedural junction replaces them (rather than SUMO,
which the drive uses: a pure-JAX engine keeps sampling jit-compiled and batched on the accelerator). Choices the
thesis leaves open, with reasons (lengths in metres, times in seconds, junction frame `J`: origin
at the junction centre, X north, Y east, heading clockwise from north, docs/conventions.md):
- Layout: two crossing roads of one lane per direction (`road_half` 3.75 m each side of the
  centreline), UK left-hand traffic (Oxford), pavements `pavement` 3.75 m wide, four building
  blocks filling the quadrants behind the pavements (walls as laser segments, solid footprints in
  the ground truth) and twelve street poles near the kerbs (circles of 0.15 m). A zebra crossing
  spans each arm in line with the pavements (the band `road_half < |x| < road_half + pavement`
  of the N/S arms, likewise for E/W); the laser sees no paint, so a zebra only shapes behaviour.
- Sensor: on the south-west pavement corner, `sensor_kerb` 0.75 m from both kerbs, facing the
  junction centre (yaw 45 deg), so the 90 deg blind wedge of the 270 deg scanner points into the
  building corner behind it, as a scanner mounted there would. The grid therefore lies at 45 deg
  to the roads and holds both near arms with their zebras, most of the junction box, the corner
  block behind the sensor, and the mouths of the far arms.
- Paths: every agent follows one route, an approach leg, a quarter-circle turn (left, right) or
  none (straight), and an exit leg; it enters and leaves at `reach + entry_margin` from the centre,
  `reach` being the radius of the circle around the junction centre that holds the whole grid, so
  agents always appear and vanish outside the grid. Vehicles and cyclists keep left (cars and buses
  1.75 m, cyclists 3.1 m from the centreline), go straight with p 0.6 and turn left / right with
  p 0.2 each; left turns start 2 m before the junction box, right turns at its edge. Pedestrians
  walk in on one of the eight pavement strips at a random lateral offset, then go straight
  (crossing the road ahead on its zebra), round the corner, or cross the road beside them on its
  zebra (p 0.4, 0.3, 0.3), and walk out.
- Sizes and speeds, drawn per agent (uniform): pedestrian a circle of diameter 0.45-0.75 m (the
  torso, arms and bags a laser at waist height cuts), walking 1.1-1.7 m/s, and one in ten
  (`ped_p_run`) running or hurrying across at 2.5-3.5 m/s; cyclist 1.65-1.95 x 0.5-0.7 m (a bicycle
  is 1.7-1.8 m long), 2.5-6.5 m/s; car 3.6-5.2 x 1.65-1.95 m (small hatchback to estate), 6-10 m/s;
  bus 10-12 x 2.45-2.55 m, 5-8 m/s. Vehicles slow for turns (lateral acceleration <= 2 m/s^2).
  The overlaps are the thesis's own observations (4.3.5): cyclists "cycle more slowly, thus
  exhibiting the behaviour of a pedestrian" and "some pedestrians were observed to run across
  the scene"; with one size per class (`IntersectionParams.ideal()`) a class could be read off a single
  scan's footprint.
- Stopping and starting: a fixed-time signal gives the N/S arms `green` 18 s, then `intergreen`
  4 s of all-red, then the E/W arms 18 s and 4 s all-red (random cycle offset per sequence).
  Vehicles and cyclists stop at a line 1 m before the zebra while their arm has red or while the
  junction holds a vehicle of the crossing axis (or a stopped one) between its line and the box
  exit, so that the box is kept clear; an agent already past its line, or too close to stop even
  at `max_decel`, goes on (the amber dilemma). Pedestrians have priority on zebras (no signal) and
  pause at random on pavements (rate 0.03 /s, for 2-12 s), the thesis's "temporarily static"
  objects. Longitudinal control is a Gipps-like safe speed: the largest speed from which the agent
  can still stop `standstill` short of its obstacle (leader, stop line) at its comfortable
  deceleration, capped by the desired speed; speed changes are limited to the acceleration and to
  `max_decel` braking, hence smooth stops and starts.
- Interaction: an agent treats as an obstacle every other agent whose body lies ahead of it inside
  a box of the two bodies' combined half widths (pedestrians ignore pedestrians, everybody sees
  vehicles, vehicles see pedestrians). When two agents see each other the one of higher priority
  (pedestrian > straight > left > right, then the lower slot) ignores the other. As a last resort
  against gridlock, an agent held by others for `patience` 10 s ignores them for `ghost_s` 3 s.
  This is car following, not full conflict resolution: vehicles in the junction box (typically
  two opposing right-turners) overlap for a few frames in about 2-4% of the time steps.
- Spawning: a free slot waits an exponential delay (per-class mean `spawn_s`) and then enters on
  a fresh random route as soon as its entry is clear (no body within its standstill gap plus
  braking distance, one entrant per entry at a time). Pedestrians start spread along their routes
  and vehicles outside, then the traffic runs `burn_in_steps` (30 s) before the first recorded
  frame, so frame 0 is busy. With the defaults about 29 pedestrians, 5 cyclists, 8 cars and one
  bus are on the map at any time, a few of each in the grid.
- Ground truth: a cell of `unoccluded` is occupied when its centre lies within `truth_margin` cells of
  an object's footprint (circle or rectangle, building blocks included). Like lidar.py's rule this
  is cell-centric, so it can differ from the scan by one boundary cell: a return lies on the
  footprint's boundary and, with pure centre inclusion (margin 0), only ~47% of the cells holding
  a return have their centre inside; a margin of half a cell diagonal (0.707) puts all of them in
  `unoccluded` but adds a one-cell rim the laser never marks (1.6% of visible free cells are then
  `unoccluded`). The default 0.5 sits between: with an ideal laser ~96-98% of observed occupied
  cells are `unoccluded`, 0.7% of visible free cells are, and objects grow by at most one cell.
  Labels come from the same covers (the highest class wins where shapes overlap), so
  `classes > 0` exactly where `unoccluded`.
- `dynamic` marks the cells of agents faster than `moving_speed` (0.25 m/s); stopped cars and
  standing pedestrians are static, as in the thesis.
- Laser: a real single-echo scanner, not an ideal ray caster (`sims.lidar.imperfect`, drawn per
  frame from the step's key). Range noise of std 3 cm (UTM-30LX: +-30 mm up to 10 m); dropouts,
  a beam that returns nothing and so reads as free space up to 30 m, with probability 0.1 on cars
  and buses (dark or glossy paint and glass scatter the beam away) and 0.01 elsewhere; and mixed
  pixels: a beam on the silhouette edge of an object, whose neighbour reads more than 0.5 m
  further, returns with probability 0.3 a range uniformly between the two surfaces, a point in
  the air behind the edge (the veiling effect of single-echo scanners). These rates are typical
  orders of magnitude, not a calibration of the thesis's sensor. They change what a frame shows,
  not the labels: on the 6 sequences of tests/test_intersection.py, 94% of returns lie on an
  object instead of 97%, and 4.8% of visible free cells inside one instead of 2.2%. They matter
  for the comparison of chapter 4: a pipeline that copies or clusters the last scan carries each
  spurious or missing return forward, while a learned filter predicts the expected observation.
  `IntersectionParams.ideal()` switches them off, with the one-size agents: an idealised
  junction with perfect sensing and one size per class.

Speed (jax 0.10.2, the 2 CPU cores otherwise idle): `sample_batch` of 8 sequences x 40 frames at
100 x 100 (240 burn-in steps each), laser artefacts included, takes 1.96-2.33 s after a compile
of about 10 s; with `IntersectionParams.ideal()` (the same compiled code, the artefact draws
still made) 1.86-2.14 s (two runs of three batches each).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims import geometry
from sims.geometry import GridConfig
from sims.keys import split_keys
from sims.lidar import LidarConfig, Scene, imperfect, rasterise, scan_with_hits

# Class labels of `classes` (per cell) and of agent kinds.
BACKGROUND, STATIC, PEDESTRIAN, CYCLIST, VEHICLE = 0, 1, 2, 3, 4
CLASS_NAMES = ("background", "static", "pedestrian", "cyclist", "vehicle")
# Agent kinds (slot order); cars and buses share the class VEHICLE.
PED, CYC, CAR, BUS = 0, 1, 2, 3
KIND_CLASS = np.array([PEDESTRIAN, CYCLIST, VEHICLE, VEHICLE], np.int32)
_SPLITS = {"train": 0, "val": 1, "test": 2}
_HALF_PI = float(np.pi / 2)


@dataclasses.dataclass(frozen=True)
class IntersectionConfig:
    """Everything that decides array shapes (hashable, static under jit)."""

    grid_size: int = 100
    """Observation grid height = width, cells (thesis: 100)."""
    cell_size: float = 0.2
    """Metres per cell (thesis: 0.2)."""
    n_beams: int = 1081
    """Laser beams over `fov_deg` (1081 = 0.25 deg steps over 270 deg, Hokuyo UTM-30LX)."""
    fov_deg: float = 270.0
    seq_len: int = 40
    """Recorded frames per sequence, T (thesis: 40 at 8 Hz)."""
    burn_in_steps: int = 240
    """Traffic steps simulated before the first frame (240 = 30 s at 8 Hz)."""
    max_pedestrians: int = 30
    max_cyclists: int = 6
    max_cars: int = 12
    max_buses: int = 2

    @property
    def grid(self) -> GridConfig:
        return GridConfig(self.grid_size, self.grid_size, self.cell_size)

    @property
    def lidar(self) -> LidarConfig:
        return LidarConfig(n_beams=self.n_beams, fov_deg=self.fov_deg)

    @property
    def kinds(self) -> np.ndarray:
        """Kind of every agent slot `(N,)` int32: pedestrians, cyclists, cars, then buses."""
        counts = (self.max_pedestrians, self.max_cyclists, self.max_cars, self.max_buses)
        return np.repeat(np.arange(4, dtype=np.int32), counts)

    @property
    def n_agents(self) -> int:
        return len(self.kinds)


@struct.dataclass
class IntersectionParams:
    """Physical parameters: metres, seconds, m/s, m/s^2; per-class values in PED, CYC, CAR, BUS
    order."""

    dt: float = 0.125  # 8 Hz
    max_range: float = 30.0
    road_half: float = 3.75  # kerb to centreline; one lane per direction
    pavement: float = 3.75
    sensor_kerb: float = 0.75  # sensor distance from both kerbs of the south-west corner
    sensor_yaw: float = float(np.pi / 4)  # facing the junction centre
    entry_margin: float = 1.0  # agents enter/leave this far outside the grid's circumcircle
    left_setback: float = 2.0  # left turns start this far before the junction box
    stop_gap: float = 1.0  # stop line to zebra
    vehicle_offset: float = 1.75  # lane centre to road centreline, cars and buses
    cyclist_offset: float = 3.1
    length: tuple = (0.6, 1.8, 4.4, 11.0)  # a pedestrian is a circle of diameter length = width
    width: tuple = (0.6, 0.6, 1.8, 2.5)
    length_spread: tuple = (0.15, 0.15, 0.8, 1.0)  # per agent, uniform in length +- spread
    width_spread: tuple = (0.15, 0.1, 0.15, 0.05)  # (pedestrians: the length draw, a circle)
    speed_min: tuple = (1.1, 2.5, 6.0, 5.0)
    speed_max: tuple = (1.7, 6.5, 10.0, 8.0)
    ped_p_run: float = 0.1  # pedestrians who run (or hurry across) instead of walking
    run_min: float = 2.5
    run_max: float = 3.5
    accel: tuple = (1.0, 1.0, 2.0, 1.2)
    decel: tuple = (1.5, 2.0, 3.0, 2.0)  # comfortable braking
    max_decel: float = 6.0
    standstill: tuple = (0.4, 1.0, 1.5, 1.5)  # gap kept to an obstacle when stopped
    lookahead: tuple = (3.0, 25.0, 30.0, 30.0)
    spawn_s: tuple = (1.0, 5.0, 1.0, 12.0)  # mean delay before a free slot enters again
    lateral_margin: float = 0.15
    lateral_accel: float = 2.0
    p_straight: float = 0.6  # vehicles and cyclists; the rest turns left / right equally
    ped_p_straight: float = 0.4
    ped_p_corner: float = 0.3  # the rest crosses the road beside it
    green: float = 18.0
    intergreen: float = 4.0
    ped_stop_rate: float = 0.03  # per second, on pavements only
    ped_stop_min: float = 2.0
    ped_stop_max: float = 12.0
    patience: float = 10.0  # seconds held by other agents before ignoring them
    ghost_s: float = 3.0
    moving_speed: float = 0.25  # slower agents are labelled static
    truth_margin: float = 0.5  # cells; see the module note on ground truth
    # The laser's imperfections (module note "Laser"; all zero: an ideal scanner).
    range_noise: float = 0.03  # m, std of the range error (UTM-30LX: +-30 mm up to 10 m)
    drop_vehicle: float = 0.1  # probability that a beam on a car or bus returns nothing
    drop_other: float = 0.01  # the same on anything else
    p_mixed: float = 0.3  # probability of a mixed return on a beam at a depth edge
    edge_gap: float = 0.5  # m; a beam is at an edge when its neighbour reads this much further

    @classmethod
    def ideal(cls) -> "IntersectionParams":
        """The junction before per-agent sizes, runners, slow cyclists and laser artefacts:
        one size and speed range per class, an ideal scanner (what `static_intersection
        long` was trained on; same random streams, so the same traffic otherwise)."""
        return cls(length=(0.6, 1.8, 4.5, 11.0), length_spread=(0.0,) * 4,
                   width_spread=(0.0,) * 4, speed_min=(1.1, 4.0, 6.0, 5.0),
                   speed_max=(1.7, 5.5, 10.0, 8.0), ped_p_run=0.0, range_noise=0.0,
                   drop_vehicle=0.0, drop_other=0.0, p_mixed=0.0)


@struct.dataclass
class Route:
    """One path per agent slot: approach on arm `q`, turn `sigma`, exit (canonical arm 0 comes
    from the south heading north; `mirror` flips it about its axis, for pedestrians)."""

    q: jax.Array  # (N,) int32 arm, the canonical path rotated by q * 90 deg
    sigma: jax.Array  # (N,) float32 turn: -1 left, 0 straight, +1 right
    mirror: jax.Array  # (N,) float32 +1 or -1
    offset: jax.Array  # (N,) float32 lateral offset of the approach leg
    turn_at: jax.Array  # (N,) float32 distance from the centre where the turn starts
    radius: jax.Array  # (N,) float32 turn radius (0: a sharp corner)
    entry: jax.Array  # (N,) float32 distance from the centre of the first point
    v_des: jax.Array  # (N,) float32 desired speed
    length: jax.Array  # (N,) float32 body length (pedestrians: diameter)
    width: jax.Array  # (N,) float32 body width (pedestrians: = length)


@struct.dataclass
class State:
    route: Route  # every field (N,)
    s: jax.Array  # (N,) float32 distance travelled along the route
    v: jax.Array  # (N,) float32 speed
    active: jax.Array  # (N,) bool
    spawn_wait: jax.Array  # (N,) float32 seconds before a free slot may enter
    stop_left: jax.Array  # (N,) float32 seconds of a voluntary stop left (pedestrians)
    stuck: jax.Array  # (N,) float32 seconds held by other agents (see `patience`)
    time: jax.Array  # () float32 signal clock, seconds


@struct.dataclass
class Frame:
    """What one step records; `Sequence` stacks these over time."""

    visibility: jax.Array  # (H, W) float32 in {0, 1}
    occupancy: jax.Array  # (H, W) float32 in {0, 1}, observed returns
    unoccluded: jax.Array  # (H, W) float32 in {0, 1}, unoccluded occupancy
    classes: jax.Array  # (H, W) int32 in BACKGROUND..VEHICLE, > 0 exactly where unoccluded
    dynamic: jax.Array  # (H, W) float32 in {0, 1}, cells of moving agents
    agent_xy: jax.Array  # (N, 2) float32 agent centres, sensor frame
    agent_heading: jax.Array  # (N,) float32 agent headings, sensor frame
    agent_speed: jax.Array  # (N,) float32 m/s
    agent_valid: jax.Array  # (N,) bool, slot in use
    ns_green: jax.Array  # () bool, the N/S arms have green


@struct.dataclass
class Sequence:
    """One rollout; a batch adds a leading B axis to every field."""

    visibility: jax.Array  # (T, H, W) float32
    occupancy: jax.Array  # (T, H, W) float32
    unoccluded: jax.Array  # (T, H, W) float32
    classes: jax.Array  # (T, H, W) int32
    dynamic: jax.Array  # (T, H, W) float32
    agent_xy: jax.Array  # (T, N, 2) float32
    agent_heading: jax.Array  # (T, N) float32
    agent_speed: jax.Array  # (T, N) float32
    agent_valid: jax.Array  # (T, N) bool
    ns_green: jax.Array  # (T,) bool
    agent_kind: jax.Array  # (N,) int32 in PED..BUS
    ego: jax.Array  # (T, 3) float32, zeros (static sensor)


def _table(cfg: IntersectionConfig, values):
    """A per-kind tuple of `IntersectionParams` -> one value per slot `(N,)`."""
    return jnp.asarray(values, jnp.float32)[cfg.kinds]


def sensor_pose(params: IntersectionParams):
    """The sensor pose `(3,)` in the junction frame."""
    c = -(params.road_half + params.sensor_kerb)
    return jnp.stack([c, c, params.sensor_yaw]).astype(jnp.float32)


def _entry(cfg, params):
    """Distance from the centre at which each slot's agent enters and leaves, `(N,)`."""
    reach = jnp.linalg.norm(sensor_pose(params)[:2]) + cfg.grid_size * cfg.cell_size / np.sqrt(2)
    longest = _table(cfg, params.length) + _table(cfg, params.length_spread)
    return reach + longest / 2 + params.entry_margin


def _sample_routes(key, cfg: IntersectionConfig, params: IntersectionParams) -> Route:
    """A fresh random route for every slot."""
    k_q, k_turn, k_mirror, k_off, k_speed = jax.random.split(key, 5)
    n, ped = cfg.n_agents, jnp.asarray(cfg.kinds == PED)
    u = jax.random.uniform(k_turn, (n,))
    p0 = jnp.where(ped, params.ped_p_straight, params.p_straight)
    p1 = jnp.where(ped, params.ped_p_corner, (1.0 - params.p_straight) / 2)
    sigma = jnp.where(u < p0, 0.0, jnp.where(u < p0 + p1, -1.0, 1.0))
    h = params.road_half
    lateral = jax.random.uniform(k_off, (n,), minval=h + 0.8, maxval=h + params.pavement - 0.5)
    lane = jnp.where(jnp.asarray(cfg.kinds == CYC), params.cyclist_offset, params.vehicle_offset)
    offset = jnp.where(ped, lateral, lane)
    turn_at = jnp.where(ped, offset, jnp.where(sigma < 0, h + params.left_setback, h))
    speed = jax.random.uniform(k_speed, (n,))
    lo, hi = _table(cfg, params.speed_min), _table(cfg, params.speed_max)
    # Draws added after the first five use their own keys, so those five streams are unchanged.
    k_len, k_wid, k_run = jax.random.split(jax.random.fold_in(key, 5), 3)
    length = _table(cfg, params.length) + _table(cfg, params.length_spread) * jax.random.uniform(
        k_len, (n,), minval=-1.0, maxval=1.0)
    width = _table(cfg, params.width) + _table(cfg, params.width_spread) * jax.random.uniform(
        k_wid, (n,), minval=-1.0, maxval=1.0)
    run = ped & jax.random.bernoulli(k_run, params.ped_p_run, (n,))
    v_des = jnp.where(run, params.run_min + (params.run_max - params.run_min) * speed,
                      lo + (hi - lo) * speed)
    return Route(
        q=jax.random.randint(k_q, (n,), 0, 4),
        sigma=sigma,
        mirror=jnp.where(ped & jax.random.bernoulli(k_mirror, 0.5, (n,)), -1.0, 1.0),
        offset=offset,
        turn_at=turn_at,
        radius=jnp.where(ped, 0.0, turn_at + sigma * offset),
        entry=_entry(cfg, params),
        v_des=v_des,
        length=length,
        width=jnp.where(ped, length, width),
    )


def route_lengths(r: Route):
    """Lengths of the approach leg, the turn and the whole route, each `(N,)`."""
    approach = jnp.where(r.sigma == 0, 2 * r.entry, r.entry - r.turn_at)
    arc = jnp.where(r.sigma == 0, 0.0, r.radius * _HALF_PI)
    exit_leg = jnp.where(r.sigma == 0, 0.0, r.entry + r.sigma * r.offset - r.radius)
    return approach, arc, approach + arc + exit_leg


def route_pose(r: Route, s):
    """Junction-frame centres `(N, 2)` and headings `(N,)` after travelling `s (N,)`."""
    approach, arc, _ = route_lengths(r)
    straight = jnp.stack([s - r.entry, -r.offset], -1)
    phi = jnp.clip((s - approach) / jnp.maximum(r.radius, 1e-6), 0.0, _HALF_PI)
    phi = jnp.where(s > approach + arc, _HALF_PI, phi)  # sharp corners jump at once
    turning = jnp.stack([-r.turn_at + r.radius * jnp.sin(phi),
                         -r.offset + r.sigma * r.radius * (1 - jnp.cos(phi))], -1)
    u = jnp.maximum(s - approach - arc, 0.0)
    turning = turning + jnp.stack([jnp.zeros_like(u), r.sigma * u], -1)
    on_approach = (r.sigma == 0) | (s <= approach)
    xy = jnp.where(on_approach[:, None], straight, turning)
    heading = jnp.where(on_approach, 0.0, r.sigma * phi)
    xy = xy * jnp.stack([jnp.ones_like(r.mirror), r.mirror], -1)
    angle = r.q.astype(jnp.float32) * _HALF_PI
    xy = jnp.einsum("nij,nj->ni", geometry.rotation(angle), xy)
    return xy, geometry.wrap_angle(r.mirror * heading + angle)


def _green(q, time, params):
    """Whether arm `q (N,)` has green at `time`: N/S arms (q even) first, then E/W."""
    cycle = 2 * (params.green + params.intergreen)
    t = jnp.mod(time, cycle)
    ns = t < params.green
    ew = (t >= params.green + params.intergreen) & (t < 2 * params.green + params.intergreen)
    return jnp.where(q % 2 == 0, ns, ew)


def _obstacle_speeds(cfg, params, xy, heading, v, active, route, ghost):
    """Per slot `(N,)`: the safe speed behind the agents it must respect, and the clear gap to the
    nearest body that is ahead of it or overlaps it (for entering).

    Slot `i` respects `j` when `j`'s body lies ahead of `i` within their combined half widths
    (plus `lateral_margin`) and `lookahead`; mutual pairs are resolved by priority; a `ghost (N,)`
    respects nobody.
    """
    kinds = cfg.kinds
    n = len(kinds)
    ped = kinds == PED
    length, width = route.length, route.width
    d = xy[None, :, :] - xy[:, None, :]  # (N, N, 2), j relative to i
    c, s = jnp.cos(heading)[:, None], jnp.sin(heading)[:, None]
    dx, dy = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    rel = heading[None, :] - heading[:, None]
    ca, sa = jnp.abs(jnp.cos(rel)), jnp.abs(jnp.sin(rel))
    along = length[None] / 2 * ca + width[None] / 2 * sa  # j's half extent along i's heading
    across = length[None] / 2 * sa + width[None] / 2 * ca
    gap = dx - length[:, None] / 2 - along
    interacts = jnp.asarray(~(ped[:, None] & ped[None, :]) & ~np.eye(n, dtype=bool))
    beside = jnp.abs(dy) < width[:, None] / 2 + across + params.lateral_margin
    beside &= interacts & active[None, :]
    ahead = beside & (dx > 0) & (gap < _table(cfg, params.lookahead)[:, None])
    prio = jnp.where(jnp.asarray(ped), 3.0, jnp.where(route.sigma == 0, 2.0, 1.5 - route.sigma / 2))
    index = jnp.arange(n)
    wins = (prio[:, None] > prio[None]) | ((prio[:, None] == prio[None]) & (index[:, None] < index[None]))
    respects = ahead & ~(ahead.T & wins) & ~ghost[:, None]
    lead_v = jnp.maximum(v[None, :] * jnp.cos(rel), 0.0)
    b = _table(cfg, params.decel)[:, None]
    room = jnp.maximum(gap - _table(cfg, params.standstill)[:, None], 0.0)
    safe = jnp.where(respects, jnp.sqrt(lead_v**2 + 2 * b * room), jnp.inf)
    not_behind = beside & (dx + length[:, None] / 2 + along > 0)
    return jnp.min(safe, -1), jnp.min(jnp.where(not_behind, gap, jnp.inf), -1)


def _target_speed(cfg, params, state, route, xy, heading, v, ghost):
    """The speed each agent aims for this step `(N,)`, and whether a signal, a blocked junction
    box or a voluntary stop (rather than another agent) holds it, `(N,)` bool."""
    ped = jnp.asarray(cfg.kinds == PED)
    b = _table(cfg, params.decel)
    agents, _ = _obstacle_speeds(cfg, params, xy, heading, v, state.active, route, ghost)
    line = route.entry - (params.road_half + params.pavement + params.stop_gap)
    to_line = line - state.s - route.length / 2
    # Committed once past the line or too close to stop even at `max_decel` (the amber dilemma);
    # the 0.5 m slack keeps an agent braking for the line from committing in the last step.
    can_stop = (to_line > -0.01) & (v**2 / (2 * params.max_decel) < to_line + 0.5)
    # Keep the junction clear: wait at the line while a vehicle of the crossing axis, or a stopped
    # one, is between its own line and the point where its rear leaves the box.
    approach, arc, _ = route_lengths(route)
    half = route.length / 2
    cleared = jnp.where(route.sigma == 0, route.entry + params.road_half, approach + arc) + half
    inside = state.active & ~ped & (to_line <= -0.01) & (state.s < cleared)
    axis = route.q % 2
    stopped = v < params.moving_speed
    blocking = inside[None, :] & ((axis[None, :] != axis[:, None]) | stopped[None, :])
    busy = jnp.any(blocking & ~np.eye(cfg.n_agents, dtype=bool), -1)
    held = (~_green(route.q, state.time, params) | busy) & ~ped & can_stop
    to_line = jnp.maximum(to_line, 0.0)
    signal = jnp.where(held, jnp.minimum(jnp.sqrt(2 * b * to_line), to_line / params.dt), jnp.inf)
    v_arc = jnp.sqrt(params.lateral_accel * route.radius)
    before_exit = (route.sigma != 0) & ~ped & (state.s < approach + arc)
    curve = jnp.sqrt(v_arc**2 + 2 * b * jnp.maximum(approach - state.s, 0.0))
    curve = jnp.where(before_exit, curve, jnp.inf)
    target = jnp.minimum(jnp.minimum(route.v_des, agents), jnp.minimum(signal, curve))
    pausing = state.stop_left > 0
    return jnp.where(pausing, 0.0, target), held | pausing


def _advance(key, state: State, cfg: IntersectionConfig, params: IntersectionParams) -> State:
    """One traffic step of `params.dt` (no sensing)."""
    k_route, k_spawn, k_stop, k_len = jax.random.split(key, 4)
    n, ped = cfg.n_agents, jnp.asarray(cfg.kinds == PED)
    fresh = _sample_routes(k_route, cfg, params)
    route = jax.tree.map(lambda a, b: jnp.where(state.active, a, b), state.route, fresh)
    s = jnp.where(state.active, state.s, 0.0)
    v = jnp.where(state.active, state.v, 0.0)
    xy, heading = route_pose(route, s)
    ghost = state.stuck >= params.patience
    target, excused = _target_speed(cfg, params, state.replace(s=s), route, xy, heading, v, ghost)
    rise = jnp.minimum(v + _table(cfg, params.accel) * params.dt, target)
    v_new = jnp.where(target > v, rise, jnp.maximum(v - params.max_decel * params.dt, target))
    v_new = jnp.where(state.active, jnp.maximum(v_new, 0.0), 0.0)
    s_new = s + v_new * params.dt
    # An agent held by others (not by a signal or a pause) for `patience` seconds ignores them
    # for `ghost_s` seconds: the safety net against gridlock.
    waiting = state.active & (v_new < params.moving_speed) & ~excused
    stuck = jnp.where(ghost | waiting, state.stuck + params.dt, 0.0)
    stuck = jnp.where(stuck >= params.patience + params.ghost_s, 0.0, stuck)
    # Free slots enter once their wait is over and their entry is clear, one per entry at a time.
    _, clear = _obstacle_speeds(cfg, params, xy, heading, v, state.active, route, ghost)
    room = _table(cfg, params.standstill) + route.v_des**2 / (2 * _table(cfg, params.decel))
    ready = ~state.active & (state.spawn_wait <= 0) & (clear > room)
    length = route.length
    near = (jnp.linalg.norm(xy[:, None] - xy[None], axis=-1)
            < (length[:, None] + length[None]) / 2 + room[None])
    earlier = jnp.asarray(np.tril(np.ones((n, n), bool), -1))  # j < i
    enter = ready & ~jnp.any(near & ready[None, :] & earlier, -1)
    done = state.active & (s_new >= route_lengths(route)[2])
    active = (state.active | enter) & ~done
    wait = jax.random.exponential(k_spawn, (n,)) * _table(cfg, params.spawn_s)
    spawn_wait = jnp.where(done, wait, state.spawn_wait - params.dt)
    # Pedestrians pause at random on pavements (never on the road).
    on_road = jnp.any(jnp.abs(xy) < params.road_half, -1)
    begin = ped & active & ~on_road & (state.stop_left <= 0)
    begin &= jax.random.bernoulli(k_stop, params.ped_stop_rate * params.dt, (n,))
    pause = jax.random.uniform(k_len, (n,), minval=params.ped_stop_min, maxval=params.ped_stop_max)
    stop_left = jnp.where(begin, pause, jnp.maximum(state.stop_left - params.dt, 0.0))
    return State(route=route, s=jnp.where(enter | done, 0.0, s_new),
                 v=jnp.where(enter, route.v_des, jnp.where(done, 0.0, v_new)), active=active,
                 spawn_wait=spawn_wait, stop_left=jnp.where(active, stop_left, 0.0),
                 stuck=jnp.where(active, stuck, 0.0), time=state.time + params.dt)


def init(key, cfg: IntersectionConfig, params: IntersectionParams) -> State:
    """Pedestrians spread along their routes, vehicles waiting outside, a random signal phase."""
    k_route, k_s, k_wait, k_time = jax.random.split(key, 4)
    route = _sample_routes(k_route, cfg, params)
    ped = jnp.asarray(cfg.kinds == PED)
    s = jax.random.uniform(k_s, (cfg.n_agents,)) * route_lengths(route)[2]
    wait = jax.random.uniform(k_wait, (cfg.n_agents,)) * 2 * _table(cfg, params.spawn_s)
    cycle = 2 * (params.green + params.intergreen)
    return State(route=route, s=jnp.where(ped, s, 0.0), v=jnp.where(ped, route.v_des, 0.0),
                 active=ped, spawn_wait=jnp.where(ped, 0.0, wait),
                 stop_left=jnp.zeros((cfg.n_agents,)), stuck=jnp.zeros((cfg.n_agents,)),
                 time=jax.random.uniform(k_time, (), maxval=cycle))


def _rectangles(centres, heading, length, width):
    """Corners `(R, 4, 2)` of rectangles `(R,)`, in the frame of `centres (R, 2)`."""
    hl, hw = length[:, None] / 2, width[:, None] / 2
    local = jnp.stack([jnp.concatenate([hl, hl, -hl, -hl], -1),
                       jnp.concatenate([hw, -hw, -hw, hw], -1)], -1)
    return jnp.einsum("rij,rkj->rki", geometry.rotation(heading), local) + centres[:, None]


def _static_layout(params: IntersectionParams):
    """Building blocks `(4, 5)` rows (x, y, heading, length, width) and poles `(12, 3)` rows
    (x, y, radius), junction frame."""
    h, p, big = params.road_half, params.pavement, 40.0
    signs = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    blocks = jnp.concatenate([signs * (h + p + big / 2), jnp.zeros((4, 1)),
                              jnp.full((4, 2), big)], -1)
    kerb = h + 0.3  # bollards and lamp posts by the kerb, clear of walking pedestrians
    corner = jnp.array([[kerb, h + 5.0], [h + 5.0, kerb], [kerb, h + 11.0]])
    poles = (signs[:, None] * corner[None]).reshape(-1, 2)
    return blocks, jnp.concatenate([poles, jnp.full((12, 1), 0.15)], -1)


def _rect_cover(points, centres, heading, length, width, margin):
    """Whether each point `(H, W, 2)` lies within `margin` of each rectangle `(R,)`:
    `(H, W, R)` bool."""
    d = points[..., None, :] - centres[None, None]  # (H, W, R, 2)
    c, s = jnp.cos(heading)[None, None], jnp.sin(heading)[None, None]
    lx, ly = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    ex = jnp.maximum(jnp.abs(lx) - (length / 2)[None, None], 0.0)
    ey = jnp.maximum(jnp.abs(ly) - (width / 2)[None, None], 0.0)
    return ex**2 + ey**2 <= margin**2


def _circle_cover(points, centres, radii, margin):
    d2 = jnp.sum((points[..., None, :] - centres[None, None]) ** 2, -1)  # (H, W, K)
    return d2 <= ((radii + margin) ** 2)[None, None]


def _labels(cover, shape_class, shape_moving):
    """Covers `(H, W, S)` -> (target, classes, dynamic), `(H, W)` each."""
    classes = jnp.max(jnp.where(cover, shape_class[None, None], BACKGROUND), -1,
                      initial=BACKGROUND)
    dynamic = jnp.any(cover & shape_moving[None, None], -1)
    return (classes > 0).astype(jnp.float32), classes.astype(jnp.int32), dynamic


def observe(state: State, cfg: IntersectionConfig, params: IntersectionParams,
            key: jax.Array | None = None) -> Frame:
    """Ray-traces and labels the junction at `state`; `key` draws the laser's artefacts
    (`params.range_noise`, `drop_*`, `p_mixed`), None gives the ideal scan."""
    kinds = cfg.kinds
    ped, rect = kinds == PED, kinds != PED
    pose = sensor_pose(params)
    xy, heading = route_pose(state.route, state.s)
    length, width = state.route.length, state.route.width
    blocks, poles = _static_layout(params)
    # Rectangles: the vehicle-like agents, then the building blocks.
    r_xy = jnp.concatenate([xy[rect], blocks[:, :2]])
    r_head = jnp.concatenate([heading[rect], blocks[:, 2]])
    r_len = jnp.concatenate([length[rect], blocks[:, 3]])
    r_wid = jnp.concatenate([width[rect], blocks[:, 4]])
    r_valid = jnp.concatenate([state.active[rect], jnp.ones((4,), bool)])
    corners = _rectangles(r_xy, r_head, r_len, r_wid)
    segments = jnp.stack([corners, jnp.roll(corners, -1, axis=1)], 2).reshape(-1, 2, 2)
    c_xy = jnp.concatenate([xy[ped], poles[:, :2]])
    c_rad = jnp.concatenate([length[ped] / 2, poles[:, 2]])
    c_valid = jnp.concatenate([state.active[ped], jnp.ones((len(poles),), bool)])
    scene = Scene(geometry.to_local(pose, c_xy), c_rad, c_valid,
                  geometry.to_local(pose, segments), jnp.repeat(r_valid, 4))
    ranges, hit = scan_with_hits(cfg.lidar, scene, params.max_range)
    if key is not None:
        # Circles (pedestrians, poles) come first in the scene, then 4 segments per rectangle.
        vehicle = np.isin(kinds[rect], (CAR, BUS))
        buildings = np.zeros(len(blocks), bool)
        on_vehicle = np.concatenate([np.zeros(len(c_rad), bool),
                                     np.repeat(np.concatenate([vehicle, buildings]), 4)])
        drop = jnp.where(jnp.asarray(on_vehicle)[hit], params.drop_vehicle, params.drop_other)
        ranges = imperfect(key, ranges, drop, params.max_range, params.range_noise,
                           params.p_mixed, params.edge_gap)
    visible, occupied = rasterise(cfg.lidar, cfg.grid, ranges, params.max_range)
    # Ground truth in the junction frame, one cover per shape.
    cells = geometry.to_parent(pose, jnp.asarray(geometry.cell_centres(cfg.grid)))
    margin = params.truth_margin * cfg.cell_size
    cover = jnp.concatenate([
        _rect_cover(cells, r_xy, r_head, r_len, r_wid, margin) & r_valid[None, None],
        _circle_cover(cells, c_xy, c_rad, margin) & c_valid[None, None]], -1)
    moving = state.active & (state.v > params.moving_speed)
    shape_class = np.concatenate([KIND_CLASS[kinds[rect]], np.full(len(blocks), STATIC),
                                  KIND_CLASS[kinds[ped]], np.full(len(poles), STATIC)])
    shape_moving = jnp.concatenate([moving[rect], jnp.zeros(len(blocks), bool), moving[ped],
                                    jnp.zeros(len(poles), bool)])
    target, classes, dynamic = _labels(cover, jnp.asarray(shape_class), shape_moving)
    return Frame(visibility=visible, occupancy=occupied, unoccluded=target, classes=classes,
                 dynamic=dynamic.astype(jnp.float32), agent_xy=geometry.to_local(pose, xy),
                 agent_heading=geometry.wrap_angle(heading - pose[2]),
                 agent_speed=jnp.where(state.active, state.v, 0.0), agent_valid=state.active,
                 ns_green=_green(jnp.zeros((), jnp.int32), state.time, params))


def step(key, state: State, cfg: IntersectionConfig,
         params: IntersectionParams) -> tuple[State, Frame]:
    """Advances the traffic by `params.dt`; returns the new state and its `Frame`."""
    new = _advance(key, state, cfg, params)
    return new, observe(new, cfg, params, jax.random.fold_in(key, 1))


def rollout(key, cfg: IntersectionConfig, params: IntersectionParams) -> Sequence:
    """One sequence of `cfg.seq_len` frames after `cfg.burn_in_steps` unrecorded steps."""
    k_init, k_burn, k_steps = jax.random.split(key, 3)

    def burn(s, t):
        return _advance(jax.random.fold_in(k_burn, t), s, cfg, params), None

    state, _ = jax.lax.scan(burn, init(k_init, cfg, params), jnp.arange(cfg.burn_in_steps))

    def body(s, t):
        return step(jax.random.fold_in(k_steps, t), s, cfg, params)

    _, frames = jax.lax.scan(body, state, jnp.arange(cfg.seq_len))
    return Sequence(**vars(frames), agent_kind=jnp.asarray(cfg.kinds),
                    ego=jnp.zeros((cfg.seq_len, 3), jnp.float32))


@functools.partial(jax.jit, static_argnums=1)
def sample_batch(keys, cfg: IntersectionConfig, params: IntersectionParams) -> Sequence:
    """`rollout` vmapped over `keys (B, 2)`; every field gains a leading B axis."""
    return jax.vmap(lambda k: rollout(k, cfg, params))(keys)


def dataset_keys(seed: int, split: str, n: int):
    """Keys `(n, 2)` of sequences 0..n-1 of `split` ('train', 'val' or 'test') of dataset `seed`;
    the splits never share a key."""
    return split_keys(seed, split, n, _SPLITS)
