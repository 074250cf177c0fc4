"""Planner: hand-checked A* paths (around a wall, waiting for a cell that will be occupied), the
heuristic against the search it guides, risk aversion, the envelope probability in the GP's
target space, the predictors' frames, and a closed loop on a toy world."""
import math

import numpy as np
import pytest

from planner import astar, closedloop, costvolume, predictors
from planner.astar import PlannerConfig
from planner.costvolume import CostVolume

def _volume(risk):
    risk = np.asarray(risk, float)
    return CostVolume(risk, np.zeros(risk.shape[1:]))


def test_astar_golden_path_around_a_wall():
    risk = np.zeros((1, 5, 5))
    risk[0, 0:4, 2] = 1.0  # wall in column 2, open at row 4
    p = astar.plan(_volume(risk), (2, 0), (2, 4),
                   PlannerConfig(time_cost=1.0, distance_cost=0.1, goal_radius=0.0))
    np.testing.assert_array_equal(p.cells, [[2, 0], [3, 1], [4, 2], [3, 3], [2, 4]])
    assert p.cost == pytest.approx(4 + 0.4 * math.sqrt(2))
    assert p.length == pytest.approx(4 * math.sqrt(2))


def test_astar_straight_line_on_empty_grid():
    p = astar.plan(_volume(np.zeros((3, 5, 5))), (2, 0), (2, 4),
                   PlannerConfig(goal_radius=0.0))
    np.testing.assert_array_equal(p.cells[:, 0], 2)
    assert p.cost == pytest.approx(4 + 0.4)


def test_astar_waits_for_a_cell_occupied_at_step_two():
    risk = np.zeros((4, 3, 5))
    risk[:, [0, 2], :] = 1.0  # a one-row corridor
    risk[1, 1, 2] = 1.0  # its middle cell is occupied at step 2 (slice 1) only
    cfg = PlannerConfig(goal_radius=0.0)
    p = astar.plan(_volume(risk), (1, 0), (1, 4), cfg)
    for t, (i, j) in enumerate(p.cells[1:]):
        assert risk[min(t, 3), i, j] < cfg.block, f"step {t + 1} enters a blocked cell"
    assert len(p.cells) == 6  # four moves and one wait
    assert tuple(p.cells[2]) != (1, 2)
    # without the obstacle it would pass at step 2
    free = np.zeros((4, 3, 5))
    free[:, [0, 2], :] = 1.0
    assert tuple(astar.plan(_volume(free), (1, 0), (1, 4), cfg).cells[2]) == (1, 2)


def test_astar_returns_none_when_goal_is_walled_off():
    risk = np.zeros((2, 5, 5))
    risk[:, :, 2] = 1.0
    assert astar.plan(_volume(risk), (2, 0), (2, 4), PlannerConfig(goal_radius=0.0)) is None


def test_static_heuristic_equals_search_cost_on_a_static_map():
    rng = np.random.default_rng(0)
    risk = rng.uniform(0, 0.6, size=(1, 9, 9))
    cfg = PlannerConfig(collision_weight=3.0, goal_radius=0.0)
    vol = _volume(risk)
    p = astar.plan(vol, (0, 0), (8, 8), cfg)
    arrival = np.where(risk[0] >= cfg.block, np.inf, cfg.time_cost + cfg.collision_weight * risk[0])
    goal = np.zeros((9, 9), bool)
    goal[8, 8] = True
    h = astar.static_cost_to_go(arrival, goal, cfg)
    assert p.cost == pytest.approx(h[0, 0])


def test_risk_averse_planner_avoids_ensemble_disagreement():
    mean = np.zeros((2, 5, 7))
    spread = np.zeros_like(mean)
    mean[:, 2, 2:5] = 0.01  # cheaper than the 0.08 of a detour
    spread[:, 2, 2:5] = 0.3  # members disagree on the straight route
    cfg = PlannerConfig(collision_weight=1.0, goal_radius=0.0)
    straight = astar.plan(costvolume.build(mean, spread, beta=0.0, robot_radius=0),
                          (2, 0), (2, 6), cfg)
    averse = astar.plan(costvolume.build(mean, spread, beta=2.0, robot_radius=0),
                        (2, 0), (2, 6), cfg)
    assert (straight.cells[:, 0] == 2).all()
    assert not any(tuple(c) in {(2, 2), (2, 3), (2, 4)} for c in averse.cells)


def test_inflate_disc_and_collision_risk():
    g = np.zeros((1, 5, 5))
    g[0, 2, 2] = 1.0
    want = np.zeros((5, 5))
    want[2, 1:4] = want[1:4, 2] = 1.0
    np.testing.assert_array_equal(costvolume.inflate(g, 1)[0], want)
    np.testing.assert_allclose(costvolume.collision_risk(np.full((1, 1, 1), 0.3),
                                                         np.full((1, 1, 1), 0.5), beta=2.0), 1.0)


def test_localisation_failure_in_target_space():
    f = costvolume.localisation_failure
    assert f(np.array(5.0), np.array(1.0)) == pytest.approx(0.5)  # sqrt(25) = 5
    assert f(np.array(6.0), np.array(1.0)) == pytest.approx(0.158655, rel=1e-5)
    assert f(np.array(25.0), np.array(3.0), target="count") == pytest.approx(0.5)
    assert f(np.array(np.nan), np.array(1.0), off_route=0.7) == pytest.approx(0.7)
    with pytest.raises(ValueError, match="target must be"):
        f(np.array(1.0), np.array(1.0), target="log")


def test_resample_nearest_integer_shift():
    rng = np.random.default_rng(1)
    g = rng.uniform(size=(7, 7)).astype(np.float32)
    # the new frame is one cell ahead (x forward = up): new row i shows old row i - 1
    out = predictors.resample_nearest(g, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(out[1:], g[:-1])
    np.testing.assert_array_equal(out[0], 0)


def test_model_free_predicts_constant_velocity_motion():
    pred = predictors.ModelFree((15, 15))
    pred.reset()
    for t in range(6):
        obs = np.zeros((15, 15, 2), np.float32)
        obs[..., 0] = 1.0
        obs[7, 2 + t, 1] = 1.0  # an object moving one column per step
        pred.observe(obs, np.zeros(3))
    future, spread = pred.predict(2)
    assert spread is None
    assert future[0, 7, 8] == 1.0 and future[1, 7, 9] == 1.0  # extrapolated
    assert (future[:, 7, 7] == 1.0).all()  # what it sees now stays
    assert (future[:, 7, 6] == 0.0).all() and future.sum() == 4  # nothing else


class _Crossing:
    """A toy world on a 5 x 13 robot-centred grid: the robot starts at world cell (2, 0) with the
    goal at (2, 6); an object walks down world column 3, at row t - 1 at step t (1 <= t <= 5), so
    a robot driving straight at one cell per step meets it at step 3."""

    h, w, centre = 5, 13, (2, 6)

    def _object(self, t):
        return (t - 1, 3) if 1 <= t <= 5 else None

    def _grid(self, t):
        occ = np.zeros((self.h, self.w), np.float32)
        obj = self._object(t)
        if obj is not None:
            i, j = obj[0] - self.row + self.centre[0], obj[1] - self.col + self.centre[1]
            if 0 <= i < self.h and 0 <= j < self.w:
                occ[i, j] = 1.0
        return occ

    def _step(self, collided=False):
        obs = np.stack([np.ones((self.h, self.w), np.float32), self._grid(self.t)], -1)
        future = np.stack([self._grid(self.t + n) for n in range(1, 5)])
        goal = np.array([float(self.row - 2), float(6 - self.col)])
        return closedloop.Step(obs, self.ego, goal, future, collided,
                               (self.row, self.col) == (2, 6))

    def reset(self):
        self.t, self.row, self.col, self.ego = 0, 2, 0, np.zeros(3, np.float32)
        return self._step()

    def step(self, move):
        self.t += 1
        self.row -= int(round(move[0]))
        self.col += int(round(move[1]))
        self.ego = np.array([move[0], move[1], 0.0], np.float32)
        return self._step(collided=self._object(self.t) == (self.row, self.col))


def test_closed_loop_oracle_avoids_and_current_scan_collides():
    cfg = closedloop.LoopConfig(horizon=4, max_steps=15, robot_radius=0, sensor_cell=(2, 6),
                                planner=PlannerConfig(goal_radius=0.0))
    oracle = closedloop.run_episode(_Crossing(), predictors.Oracle(), cfg)
    assert oracle.reached and not oracle.collided and oracle.path_length >= 6
    blind = closedloop.run_episode(_Crossing(), predictors.CurrentScan(), cfg)
    assert blind.collided and not blind.reached and blind.steps == 3


def test_wilson_interval_and_summary():
    lo, hi = closedloop.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    eps = [closedloop.Episode(False, True, 10, 8.0, 0, None),
           closedloop.Episode(True, False, 3, 2.0, 0, None)]
    row = closedloop.summarise(eps)
    assert row["collision_rate"] == 0.5 and row["success_rate"] == 0.5
    assert row["time_to_goal"] == 10 and row["path_length"] == 8.0 and row["episodes"] == 2


def _corridor_map():
    """A 5 x 9 envelope map (1 m cells): row 2 is off the corridor (NaN) between columns 2 and 6,
    rows 0-1 and 3-4 hold sqrt(matches) ~ N(8, 1), far above the threshold 5."""
    from gpenv.costmap import CostMap
    mean = np.full((5, 9), 8.0)
    mean[2, 2:7] = np.nan
    return CostMap(mean, np.ones((5, 9)), origin=(0.0, 4.0), cell_size=1.0)


def test_envelope_aware_path_stays_where_it_localises():
    from planner import envelope
    cmap = _corridor_map()
    p_fail = envelope.failure_map(cmap)
    assert p_fail[2, 4] == 1.0 and p_fail[0, 0] == pytest.approx(1.35e-3, rel=0.05)
    a, b = np.array([0.0, 2.0]), np.array([8.0, 2.0])  # cells (2, 0) and (2, 8)
    short_xy, short = envelope.plan_between(p_fail, cmap, a, b, 0.0)
    aware_xy, aware = envelope.plan_between(p_fail, cmap, a, b, 4.0)
    assert short.length == pytest.approx(8.0)  # straight through the gap
    assert aware.length > short.length
    frac = lambda xy: np.mean(envelope.failure_at(p_fail, cmap, xy) > 0.5)
    assert frac(aware_xy) == 0.0 and frac(short_xy) == pytest.approx(5 / 9)
    np.testing.assert_allclose(short_xy[[0, -1]], [a, b])


def test_along_and_shortcut_golden():
    from planner import envelope
    # at a vertex the heading is the segment ahead's
    poses = envelope.along(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]]), 1.0)
    np.testing.assert_allclose(poses, [[0, 0, 0], [1, 0, 0], [2, 0, np.pi / 2], [2, 1, np.pi / 2]],
                               atol=1e-12)
    # a U: up 10, across 2, down 10; the best cut within 14 m joins the two arms' ends
    xy = np.concatenate([np.stack([np.zeros(11), np.arange(11.0)], 1),
                         np.stack([[1.0, 2.0], [10.0, 10.0]], 1),
                         np.stack([np.full(10, 2.0), np.arange(9.0, -1.0, -1.0)], 1)])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    sa, sb = envelope.shortcut(xy, s, 14.0)
    assert sb - sa == pytest.approx(14.0) and 3.0 <= sa <= 5.0
    # where the route below y = 6 is predicted not to localise, A and B must sit higher
    sa, sb = envelope.shortcut(xy, s, 14.0, localised=xy[:, 1] >= 6.0)
    assert sa == pytest.approx(6.0) and sb == pytest.approx(16.0)
    with pytest.raises(ValueError, match="spacing"):
        envelope.along(xy, 0.0)
