"""Objects that drive along a lane graph at constant speed: the motion shared by the chapter 6
simulators (synthetic RoadLayouts and OpenStreetMap layouts).

A lane is a directed polyline sampled every `spacing` units; at its end an object takes one of
the lane's successors uniformly at random (a junction), or leaves the map if it has none (a dead
end is given its own reverse lane as successor by the map builder, i.e. a U-turn). Objects "cut
corners": over the last `c` units of a lane and the first `c` of the next (c = min(cut, half of
either lane)) the position follows the quadratic Bezier curve from the point `c` before the end,
via the junction, to the point `c` into the next lane, so turns are smooth and continuous.

Pure JAX on one unbatched world: a fixed number of object slots with an `alive` mask.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class LaneGraph:
    points: jax.Array  # (E, P, 2) float32 polyline samples every `spacing`, padded with the end
    length: jax.Array  # (E,) float32 lane length
    succ: jax.Array  # (E, S) int32 successor lanes, -1 padded
    n_succ: jax.Array  # (E,) int32, 0 = the lane leaves the map
    spawn: jax.Array  # (E, 2) float32 arc-length interval where objects may start
    weight: jax.Array  # (E,) float32 relative probability of starting on a lane (0 = never)
    spacing: float = struct.field(pytree_node=False, default=0.5)


@struct.dataclass
class Objects:
    prev: jax.Array  # (N,) int32 lane before the current one (-1 none)
    lane: jax.Array  # (N,) int32 current lane
    next: jax.Array  # (N,) int32 lane after the current one (-1: leaves the map)
    s: jax.Array  # (N,) float32 arc length along `lane`
    speed: jax.Array  # (N,) float32 units / step
    alive: jax.Array  # (N,) bool


def resample(polyline: np.ndarray, spacing: float, n_points: int) -> tuple[np.ndarray, float]:
    """A NumPy polyline `(K, 2)` -> `(n_points, 2)` samples every `spacing` (padded) and length."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(cum[-1])
    if length > spacing * (n_points - 1):
        raise ValueError(f"lane of length {length:.1f} needs more than {n_points} points")
    s = np.minimum(np.arange(n_points) * spacing, length)
    pts = np.stack([np.interp(s, cum, polyline[:, 0]), np.interp(s, cum, polyline[:, 1])], -1)
    return pts.astype(np.float32), length


def point_at(graph: LaneGraph, lane, s):
    """Position `(..., 2)` at arc length `s` (clipped to the lane) of `lane` (int arrays)."""
    n = graph.points.shape[1]
    u = jnp.clip(s / graph.spacing, 0.0, n - 1.0)
    i0 = jnp.minimum(jnp.floor(u).astype(jnp.int32), n - 2)
    p0, p1 = graph.points[lane, i0], graph.points[lane, i0 + 1]
    frac = jnp.broadcast_to((u - i0.astype(u.dtype))[..., None], p0.shape)
    return p0 * (1.0 - frac) + p1 * frac


def _cut(graph: LaneGraph, a, b, cut):
    return jnp.minimum(cut, 0.5 * jnp.minimum(graph.length[a], graph.length[b]))


def _corner(graph: LaneGraph, a, b, u, cut):
    """Point at parameter `u` in [0, 1] of the corner from lane `a` into lane `b`."""
    c = _cut(graph, a, b, cut)
    p0, p2 = point_at(graph, a, graph.length[a] - c), point_at(graph, b, c)
    p1 = 0.5 * (point_at(graph, a, graph.length[a]) + point_at(graph, b, 0.0))
    u = u[..., None]
    return (1 - u) ** 2 * p0 + 2 * (1 - u) * u * p1 + u ** 2 * p2


def positions(graph: LaneGraph, obj: Objects, cut: float):
    """Centres `(N, 2)` of the objects, with corners cut (module docstring)."""
    on_lane = point_at(graph, obj.lane, obj.s)
    prev, nxt = jnp.maximum(obj.prev, 0), jnp.maximum(obj.next, 0)
    c_in, c_out = _cut(graph, prev, obj.lane, cut), _cut(graph, obj.lane, nxt, cut)
    entering = (obj.prev >= 0) & (obj.s < c_in)
    leaving = (obj.next >= 0) & (obj.s > graph.length[obj.lane] - c_out)
    u_in = 0.5 + 0.5 * obj.s / jnp.maximum(c_in, 1e-6)
    u_out = 0.5 * (obj.s - graph.length[obj.lane] + c_out) / jnp.maximum(c_out, 1e-6)
    pos = jnp.where(entering[:, None], _corner(graph, prev, obj.lane, u_in, cut), on_lane)
    return jnp.where(leaving[:, None], _corner(graph, obj.lane, nxt, u_out, cut), pos)


def choose_next(key, graph: LaneGraph, lane):
    """A uniformly random successor of each `lane` `(N,)`, -1 where there is none."""
    pick = jax.random.randint(key, lane.shape, 0, jnp.maximum(graph.n_succ[lane], 1))
    return jnp.where(graph.n_succ[lane] > 0, graph.succ[lane, pick], -1)


def advance(key, graph: LaneGraph, obj: Objects) -> Objects:
    """One step: move by `speed`; at a lane end switch to `next` (or leave the map). Up to two
    switches per step, so lanes may be shorter than one step (not shorter than half)."""
    s = obj.s + obj.speed
    for i in range(2):
        over = obj.alive & (s >= graph.length[obj.lane])
        leaves = over & (obj.next < 0)
        new_lane = jnp.where(over & ~leaves, obj.next, obj.lane)
        s = jnp.where(over & ~leaves, s - graph.length[obj.lane], s)
        new_next = choose_next(jax.random.fold_in(key, i), graph, jnp.maximum(new_lane, 0))
        obj = obj.replace(prev=jnp.where(over, obj.lane, obj.prev), lane=new_lane,
                          next=jnp.where(over & ~leaves, new_next, obj.next),
                          alive=obj.alive & ~leaves)
    return obj.replace(s=s)


def spawn(key, graph: LaneGraph, n_slots: int, n_objects, speed, lead_steps: float,
          min_gap: float, n_candidates: int = 16) -> Objects:
    """`n_objects` (traced int) objects at `speed` on lanes drawn by `graph.weight`, starting
    uniformly in `[spawn_lo - lead_steps * speed, spawn_hi]` (so an object may enter the spawn
    interval during the first `lead_steps` steps), kept `min_gap` apart along a shared lane where
    a draw allows."""
    k_lane, k_s, k_next = jax.random.split(key, 3)
    logits = jnp.log(jnp.maximum(graph.weight, 1e-30))

    def place(carry, slot):
        lanes, ss, placed = carry
        kl, ks = jax.random.fold_in(k_lane, slot), jax.random.fold_in(k_s, slot)
        cand_lane = jax.random.categorical(kl, logits, shape=(n_candidates,))
        lo = graph.spawn[cand_lane, 0] - lead_steps * speed
        cand_s = jax.random.uniform(ks, (n_candidates,), minval=lo, maxval=graph.spawn[cand_lane, 1])
        clash = ((cand_lane[:, None] == lanes[None]) & (jnp.abs(cand_s[:, None] - ss[None]) < min_gap)
                 & placed[None])
        ok = ~jnp.any(clash, -1)
        idx = jnp.argmax(ok)
        return (lanes.at[slot].set(cand_lane[idx]), ss.at[slot].set(cand_s[idx]),
                placed.at[slot].set(slot < n_objects)), None

    init = (jnp.zeros(n_slots, jnp.int32), jnp.zeros(n_slots), jnp.zeros(n_slots, bool))
    (lanes, ss, alive), _ = jax.lax.scan(place, init, jnp.arange(n_slots))
    return Objects(prev=jnp.full(n_slots, -1, jnp.int32), lane=lanes,
                   next=choose_next(k_next, graph, lanes), s=ss,
                   speed=jnp.full(n_slots, speed, jnp.float32), alive=alive)


def visible_now(graph: LaneGraph, obj: Objects):
    """Alive objects that have reached their lane (a negative `s` is still waiting to enter)."""
    return obj.alive & (obj.s >= 0.0)
