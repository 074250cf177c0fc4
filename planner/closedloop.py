"""Closed-loop planning: every step the robot observes, asks its predictor for the next k steps,
builds the cost volume, plans with space-time A* and executes the plan's first move, until it
reaches the goal, collides, or runs out of time. Scored over seeded episodes with 95% intervals.

The world is any object with `reset() -> Step` and `step(move) -> Step` (see `Step`); the
simulators provide one (`sims.crossing.Episode`), so the planner never imports a simulator. When no
path exists the robot waits, which the time limit turns into a failure: a planner that waits
forever does not look safe.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Protocol

import numpy as np

from planner import astar, costvolume

__all__ = ["Step", "World", "LoopConfig", "Episode", "run_episode", "wilson_interval",
           "summarise"]


class Step(NamedTuple):
    """What the world reports after a reset or a move; grids in the robot's current frame."""

    obs: np.ndarray  # (H, W, 2) float32 visibility, occupancy of the new scan
    ego: np.ndarray  # (3,) float32 this pose in the previous robot frame
    goal: np.ndarray  # (2,) float metric (x, y) of the goal in the robot frame
    future: np.ndarray | None  # (k, H, W) true occupancy of the next k steps (oracle), or None
    collided: bool  # the last move touched an object
    reached: bool  # the robot is within the goal tolerance


class World(Protocol):
    def reset(self) -> Step: ...
    def step(self, move: np.ndarray) -> Step: ...


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """The closed loop; lengths in cells, times in steps."""

    horizon: int = 8
    """Predicted steps k in the cost volume."""
    max_steps: int = 60
    """Time limit of an episode: not at the goal by then is a failure."""
    robot_radius: int = 1
    """Inflation of the predicted occupancy, cells (robot radius plus a margin)."""
    beta: float = 0.0
    """Weight of the ensemble spread in the risk (0: mean only; > 0: risk-averse)."""
    cell_size: float = 1.0
    """Metres per cell."""
    sensor_cell: tuple[int, int] = (22, 22)
    """(row, col) of the robot on the grid."""
    planner: astar.PlannerConfig = astar.PlannerConfig()

    def __post_init__(self):
        for name in ("horizon", "max_steps"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")


class Episode(NamedTuple):
    """Outcome of one episode."""

    collided: bool
    reached: bool  # reached the goal within the time limit without a collision
    steps: int  # steps taken
    path_length: float  # metres travelled
    failed_plans: int  # steps where no path existed (the robot waited)
    snapshot: tuple | None  # (collision volume (k, H, W), planned cells (n, 2)) at the record step


def goal_cell(goal_xy, cfg: LoopConfig) -> np.ndarray:
    """Fractional (row, col) of a metric goal `(x, y)` in the robot frame."""
    c_i, c_j = cfg.sensor_cell
    return np.array([c_i - goal_xy[0] / cfg.cell_size, c_j + goal_xy[1] / cfg.cell_size])


def run_episode(world: World, predictor, cfg: LoopConfig, record_step: int | None = None
                ) -> Episode:
    """One closed-loop episode of `predictor` (see `planner.predictors`) in `world`."""
    step = world.reset()
    predictor.reset()
    length, failed, snapshot = 0.0, 0, None
    for t in range(cfg.max_steps):
        predictor.observe(step.obs, step.ego, step.future)
        if step.reached:
            return Episode(False, True, t, length, failed, snapshot)
        mean, spread = predictor.predict(cfg.horizon)
        volume = costvolume.build(mean, spread, beta=cfg.beta, robot_radius=cfg.robot_radius)
        path = astar.plan(volume, cfg.sensor_cell, goal_cell(step.goal, cfg), cfg.planner)
        if path is None:
            failed += 1
        if t == record_step:
            snapshot = (volume.collision, None if path is None else path.cells)
        move = np.zeros(2) if path is None else path.first_move
        metric = np.array([-move[0], move[1]], np.float64) * cfg.cell_size
        length += float(np.hypot(*metric))
        step = world.step(metric)
        if step.collided:
            return Episode(True, False, t + 1, length, failed, snapshot)
    return Episode(False, bool(step.reached), cfg.max_steps, length, failed, snapshot)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial rate (well behaved at 0 and n, unlike Wald)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(episodes: list[Episode], cell_size: float = 1.0) -> dict:
    """The crossing table's row: collision rate and its 95% interval, success rate, and mean time
    to goal and path length over the successful episodes (NaN without one)."""
    n = len(episodes)
    collisions = sum(e.collided for e in episodes)
    done = [e for e in episodes if e.reached]
    return {"collision_rate": collisions / n if n else math.nan,
            "collision_ci95": list(wilson_interval(collisions, n)),
            "success_rate": len(done) / n if n else math.nan,
            "time_to_goal": float(np.mean([e.steps for e in done])) if done else math.nan,
            "path_length": float(np.mean([e.path_length for e in done])) if done else math.nan,
            "episodes": n}
