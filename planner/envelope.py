"""Localisation-aware paths: plan from A to B on a taught route's envelope cost map, where a path
may leave the route but pays for the probability of losing localisation on the way.

The map is `gpenv.costmap.CostMap` holding the GP's predictive mean and standard deviation in its
fitted target space (sqrt of the match count by default); a cell off the taught corridor has no
prediction and counts as a failure (no keyframe sees it from there). The shortest path is the same
search with the envelope weight at zero, so the two differ only in what they pay for.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from gpenv.costmap import CostMap
from planner import astar
from planner.costvolume import CostVolume, localisation_failure

__all__ = ["failure_map", "plan_between", "along", "failure_at", "shortcut"]


def failure_map(cmap: CostMap, threshold: float = 25.0, target: str = "sqrt") -> np.ndarray:
    """P(matches < threshold) per cell `(H, W)` of a target-space envelope map, 1 off the route."""
    if not isinstance(cmap, CostMap):
        raise TypeError(f"cmap must be a gpenv.costmap.CostMap, got {type(cmap).__name__}")
    return localisation_failure(cmap.mean, cmap.std, threshold, target, off_route=1.0)


def plan_between(p_fail: np.ndarray, cmap: CostMap, a, b, envelope_weight: float,
                 cfg: astar.PlannerConfig = astar.PlannerConfig(distance_cost=1.0)
                 ) -> tuple[np.ndarray, astar.Plan]:
    """The cheapest path between world points `a` and `b (2,)` on the map's grid: returns its
    cell centres `(n, 2)` in world metres and the `Plan`. Raises ValueError when A or B is off
    the map or no path exists."""
    p_fail = np.asarray(p_fail, np.float64)
    if p_fail.shape != cmap.shape:
        raise ValueError(f"p_fail must have the map's shape {cmap.shape}, got {p_fail.shape}")
    ends = cmap.to_cell(np.stack([np.asarray(a, float), np.asarray(b, float)]))
    h, w = cmap.shape
    if not ((ends >= 0) & (ends < [h, w])).all():
        raise ValueError(f"a and b must lie on the map ({h} x {w} cells), got cells "
                         f"{ends.tolist()}")
    volume = CostVolume(np.zeros((1, h, w)), p_fail)
    search = dataclasses.replace(cfg, envelope_weight=float(envelope_weight), goal_radius=0.0)
    plan = astar.plan(volume, ends[0], ends[1], search)
    if plan is None:
        raise ValueError(f"no path between cells {ends[0].tolist()} and {ends[1].tolist()}")
    centres = cmap.cell_centres()
    return centres[plan.cells[:, 0], plan.cells[:, 1]], plan


def along(xy, spacing: float) -> np.ndarray:
    """Poses `(m, 3)` = (x, y, yaw) every `spacing` metres along the polyline `xy (n, 2)`, yaw the
    direction of the segment ahead (at a vertex, the heading the robot turns to; the last pose
    keeps the last segment's)."""
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
        raise ValueError(f"xy must be a polyline (n >= 2, 2), got shape {xy.shape}")
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 metres, got {spacing}")
    seg = np.diff(xy, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    q = np.arange(0.0, s[-1] + 1e-9, spacing)
    x, y = np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])
    k = np.clip(np.searchsorted(s, q, side="right") - 1, 0, len(seg) - 1)
    return np.stack([x, y, np.arctan2(seg[k, 1], seg[k, 0])], -1)


def failure_at(p_fail: np.ndarray, cmap: CostMap, xy) -> np.ndarray:
    """The failure probability `(m,)` at world points `xy (m, 2)` (1 off the map)."""
    ij = cmap.to_cell(np.asarray(xy, np.float64))
    h, w = cmap.shape
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < h) & (ij[:, 1] >= 0) & (ij[:, 1] < w)
    out = np.ones(len(ij))
    out[inside] = np.asarray(p_fail)[ij[inside, 0], ij[inside, 1]]
    return out


def shortcut(path_xy, path_s, max_gap: float, localised=None, min_localised: float = 0.5,
             min_saving: float = 0.1) -> tuple[float, float]:
    """Arc lengths `(s_a, s_b)` of the two points at most `max_gap` metres apart along the taught
    path `path_xy (n, 2)` (arc lengths `path_s (n,)`) whose straight chord is shortest relative to
    the path between them: the A and B where cutting across the route saves the most.

    localised: optional `(n,)` bool, where the envelope predicts the robot localises on the path;
      then A and B must localise, and so must `min_localised` of the path between them (a pair
      where the route itself fails says nothing about leaving it), and the chord must save at
      least `min_saving` of the path between them (else the pair is no shortcut). Unconstrained
      if no pair qualifies.
    """
    xy, s = np.asarray(path_xy, np.float64), np.asarray(path_s, np.float64)
    if xy.shape != (len(s), 2):
        raise ValueError(f"path_xy must be (n, 2) with n = len(path_s) = {len(s)}, got {xy.shape}")
    ok = np.ones(len(s), bool) if localised is None else np.asarray(localised, bool)
    if ok.shape != s.shape:
        raise ValueError(f"localised must have shape {s.shape}, got {ok.shape}")
    frac = np.concatenate([[0.0], np.cumsum(ok)])
    idx = np.linspace(0, len(s) - 1, min(len(s), 200)).astype(int)
    best = {True: (-np.inf, None), False: (-np.inf, None)}
    for i in idx:
        for j in idx[idx > i]:
            gap = s[j] - s[i]
            if gap > max_gap:
                break
            saving = gap - np.hypot(*(xy[j] - xy[i]))
            good = bool(ok[i] and ok[j] and saving >= min_saving * gap
                        and (frac[j + 1] - frac[i]) / (j + 1 - i) >= min_localised)
            for key in {good, False}:
                if saving > best[key][0]:
                    best[key] = (saving, (float(s[i]), float(s[j])))
    pair = best[True][1] or best[False][1]
    return pair if pair is not None else (float(s[0]), float(s[-1]))
