"""Space-time A* over a cost volume: a holonomic robot on the grid moves up to `max_speed` cells
per step (Chebyshev) or waits, and pays per step for time, distance, collision risk and
localisation failure at the cell it arrives in.

States are (time, row, col) with time capped at the volume's horizon: past the last predicted step
the world is taken as frozen at that prediction, so the search space is finite and a path may end
beyond the horizon. Cells whose risk reaches `block` are forbidden (a hard constraint the soft cost
alone cannot give: a weighted cost can always be outbid by a long enough detour). The heuristic is
the exact cost-to-go on a static map holding each cell's cheapest cost over time, which never
overestimates and steers the search around static obstacles.
"""
from __future__ import annotations

import dataclasses
import heapq
import math
from typing import NamedTuple

import numpy as np

from planner.costvolume import CostVolume

__all__ = ["PlannerConfig", "Plan", "plan", "static_cost_to_go", "moves"]


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Weights and limits of the planner; lengths in cells, times in steps."""

    max_speed: int = 1
    """Largest move per step, cells along each axis (1: the 8 neighbours)."""
    time_cost: float = 1.0
    """Cost of one step, moving or waiting (what makes waiting forever expensive)."""
    distance_cost: float = 0.1
    """Cost per cell travelled."""
    collision_weight: float = 20.0
    """Cost per unit of collision risk at the arrival cell."""
    envelope_weight: float = 0.0
    """Cost per unit of localisation-failure probability at the arrival cell."""
    block: float = 0.5
    """Risk at or above which a cell is forbidden at that step (> 1 disables)."""
    goal_radius: float = 1.0
    """A cell within this distance [cells] of the goal ends the search."""
    max_expansions: int = 200_000
    """Search budget; the plan fails past it."""

    def __post_init__(self):
        if not isinstance(self.max_speed, int) or self.max_speed < 1:
            raise ValueError(f"max_speed must be an integer >= 1 cell, got {self.max_speed!r}")
        for name in ("time_cost", "distance_cost", "collision_weight", "envelope_weight",
                     "goal_radius"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)}")
        if self.time_cost + self.distance_cost <= 0:
            raise ValueError("time_cost + distance_cost must be > 0, or A* has no reason to stop")


class Plan(NamedTuple):
    """A planned path; `cells[0]` is the start."""

    cells: np.ndarray  # (n + 1, 2) int64 (row, col) after each step
    cost: float  # total cost of the path
    expansions: int  # states popped from the open list

    @property
    def length(self) -> float:
        """Cells travelled (diagonal steps count sqrt 2)."""
        return float(np.sum(np.linalg.norm(np.diff(self.cells, axis=0), axis=1)))

    @property
    def first_move(self) -> np.ndarray:
        """(d row, d col) of the first step, zero for a path of no step."""
        if len(self.cells) < 2:
            return np.zeros(2, np.int64)
        return self.cells[1] - self.cells[0]


def moves(max_speed: int) -> np.ndarray:
    """Every (d row, d col) with Chebyshev norm <= max_speed, the wait (0, 0) first: `(M, 2)`."""
    r = np.arange(-max_speed, max_speed + 1)
    grid = np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)
    order = np.argsort(np.abs(grid).sum(1), kind="stable")
    return grid[order]


def _shift(a: np.ndarray, di: int, dj: int, fill: float) -> np.ndarray:
    """`out[i, j] = a[i + di, j + dj]`, `fill` outside."""
    out = np.full_like(a, fill)
    h, w = a.shape
    out[max(0, -di):h - max(0, di), max(0, -dj):w - max(0, dj)] = \
        a[max(0, di):h - max(0, -di), max(0, dj):w - max(0, -dj)]
    return out


def static_cost_to_go(step_cost: np.ndarray, goal_mask: np.ndarray, cfg: PlannerConfig
                      ) -> np.ndarray:
    """Exact cost-to-go `(H, W)` to `goal_mask` on a static map whose arrival cost is `step_cost`
    (inf where forbidden), by Bellman-Ford relaxation over whole grids (vectorised)."""
    value = np.where(goal_mask, 0.0, np.inf)
    ms = [m for m in moves(cfg.max_speed) if m.any()]
    for _ in range(step_cost.size):
        best = value.copy()
        for di, dj in ms:
            # value of moving from (i, j) to (i + di, j + dj) and arriving there
            arrive = _shift(value + step_cost, di, dj, np.inf)
            best = np.minimum(best, arrive + cfg.distance_cost * math.hypot(di, dj))
        best = np.where(goal_mask, 0.0, best)
        if np.array_equal(best, value):
            break
        value = best
    return value


def _check(volume: CostVolume, start, goal) -> tuple[tuple[int, int], np.ndarray]:
    if not isinstance(volume, CostVolume):
        raise TypeError(f"volume must be a planner.CostVolume, got {type(volume).__name__}")
    h, w = volume.shape
    start = tuple(int(v) for v in np.asarray(start).reshape(-1))
    if len(start) != 2 or not (0 <= start[0] < h and 0 <= start[1] < w):
        raise ValueError(f"start must be a (row, col) cell inside the {h} x {w} grid, got {start}")
    goal = np.asarray(goal, np.float64).reshape(-1)
    if goal.shape != (2,) or not np.isfinite(goal).all():
        raise ValueError(f"goal must be a finite (row, col), got {goal}")
    return start, goal


def plan(volume: CostVolume, start, goal, cfg: PlannerConfig = PlannerConfig()) -> Plan | None:
    """The cheapest path from the cell `start` at step 0 to within `cfg.goal_radius` of `goal`.

    Args:
      volume: collision risk `(T, H, W)` (slice t = arrival at step t + 1) and envelope `(H, W)`.
      start: `(row, col)` int cell of the robot now.
      goal: `(row, col)`, fractional allowed; may lie outside the grid (then the goal cells are
        the in-grid cells within `goal_radius`, and none may exist).

    Returns:
      The `Plan`, or None when no path exists within the budget (every route blocked).
    """
    start, goal = _check(volume, start, goal)
    horizon, (h, w) = volume.horizon, volume.shape
    risk = volume.collision
    arrival = (cfg.time_cost + cfg.collision_weight * risk
               + cfg.envelope_weight * volume.envelope[None])
    arrival = np.where(risk >= cfg.block, np.inf, arrival)  # (T, H, W)
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    goal_mask = np.hypot(ii - goal[0], jj - goal[1]) <= cfg.goal_radius + 1e-9
    if not goal_mask.any():
        return None
    heuristic = static_cost_to_go(arrival.min(0), goal_mask, cfg)
    ms = moves(cfg.max_speed)
    step_len = np.hypot(ms[:, 0], ms[:, 1])
    best = {(0, *start): 0.0}
    parent = {}
    open_list = [(heuristic[start], 0.0, 0, *start)]
    expansions = 0
    while open_list and expansions < cfg.max_expansions:
        _, g, t, i, j = heapq.heappop(open_list)
        if g > best.get((t, i, j), np.inf):
            continue
        expansions += 1
        if goal_mask[i, j]:
            return _trace(parent, (t, i, j), g, expansions)
        nt = min(t + 1, horizon)
        cost = arrival[nt - 1]
        for (di, dj), length in zip(ms, step_len):
            ni, nj = i + di, j + dj
            if not (0 <= ni < h and 0 <= nj < w) or not np.isfinite(cost[ni, nj]):
                continue
            ng = g + cost[ni, nj] + cfg.distance_cost * length
            key = (nt, ni, nj)
            if ng < best.get(key, np.inf) and np.isfinite(heuristic[ni, nj]):
                best[key] = ng
                parent[key] = (t, i, j)
                heapq.heappush(open_list, (ng + heuristic[ni, nj], ng, nt, ni, nj))
    return None


def _trace(parent: dict, node: tuple, cost: float, expansions: int) -> Plan:
    cells = [node[1:]]
    while node in parent:
        node = parent[node]
        cells.append(node[1:])
    return Plan(np.asarray(cells[::-1], np.int64), float(cost), expansions)
