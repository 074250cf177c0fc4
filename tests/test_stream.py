"""The streaming tracker equals a hand loop of `scan.rasterise` + `dt.step` with egos from
`se2.relative`, on its clock: one step per tick, the latest scan of a tick, blanked ticks in gaps,
odometry interpolated at the scan's time."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import filter as dt
from dtrack import scan as sc
from dtrack import se2
from dtrack.bundle import Bundle
from dtrack.configs import with_features
from dtrack.stream import StreamingTracker

P = 0.1  # step period [s]
LASER = sc.ScanConfig.uniform(48, 270.0, range_max=9.0, mount=(0.5, 0.0, 0.0))
ATOL = 1e-5  # egos are computed in float64 then rounded, se2.relative in float32


@pytest.fixture(scope="module")
def model():
    cfg = with_features(dt.build("GRU3_VO", grid_shape=(16, 16), cell_size=1.0), 4, 3)
    return cfg, dt.init_params(jax.random.key(0), cfg)


def _tracker(model, **kw):
    cfg, params = model
    return StreamingTracker(cfg=cfg, params=params, step_period=P, scan=LASER, **kw)


def _ranges(i):
    r = np.random.default_rng(i).uniform(1.0, 11.0, LASER.n_beams).astype(np.float32)
    r[i % 7] = np.inf  # REP-117: free to range_max
    r[(i + 3) % 11] = np.nan  # no reading
    return r


def _pose(t):
    return np.array([2.0 * t + 0.3, -0.5 * t * t, 0.4 * t - 0.2])


def _hand(model, scans, poses):
    """The reference: one dt.step per (ranges or None = blanked, pose)."""
    cfg, params = model
    state, prev, probs = dt.init_state(cfg), None, None
    for r, pose in zip(scans, poses):
        if r is None:
            obs = jnp.zeros((*cfg.grid_shape, 2))
        else:
            obs = jnp.stack(sc.rasterise(LASER, cfg.grid, r), -1)
        ego = jnp.zeros(3) if prev is None else se2.relative(jnp.float32(prev), jnp.float32(pose))
        state, probs = dt.step(cfg, params, state, obs, ego)
        prev = pose
    return state, probs


def _assert_state(tracker, state, probs, atol=ATOL):
    for a, b in zip(tracker.state, state):
        np.testing.assert_allclose(a, b, atol=atol)
    np.testing.assert_allclose(tracker.occupancy(), probs, atol=atol)


def test_one_scan_per_tick_equals_a_hand_loop(model):
    tracker = _tracker(model)
    times = [1.0 + P * k for k in range(5)]
    for k, t in enumerate(times):
        tracker.add_odometry(t, _pose(t))
        assert tracker.add_scan(t, _ranges(k)) == 1
        assert tracker.steps == k + 1 and tracker.time == t
        np.testing.assert_array_equal(tracker.pose, _pose(t))
        state, probs = _hand(model, [_ranges(i) for i in range(k + 1)],
                             [_pose(s) for s in times[: k + 1]])
        _assert_state(tracker, state, probs, atol=0.0 if k == 0 else ATOL)
    assert tracker.occupancy().shape == (16, 16) and tracker.occupancy().dtype == np.float32


def test_the_step_compiles_once(model):
    tracker = _tracker(model)
    for k in range(2):
        tracker.add_odometry(P * k, _pose(P * k))
        tracker.add_scan(P * k, _ranges(k))
    size = dt.trace_counts()["step"]
    for k in range(2, 5):
        tracker.add_odometry(P * k, _pose(P * k))
        tracker.add_scan(P * k, _ranges(k))
    assert dt.trace_counts()["step"] == size


def test_scans_at_three_times_the_rate_use_the_latest_of_each_tick(model):
    tracker = _tracker(model)
    times = [j * P / 3 for j in range(9)]
    taken = []
    for j, t in enumerate(times):
        tracker.add_odometry(t, _pose(t))
        taken.append(tracker.add_scan(t, _ranges(j)))
    # tick k collects [k P - P/2, k P + P/2): scans 0-1 -> tick 0, 2-4 -> 1, 5-7 -> 2, 8 -> 3
    assert taken == [1, 0, 1, 0, 0, 1, 0, 0, 1] and tracker.steps == 4
    latest = [1, 4, 7, 8]
    state, probs = _hand(model, [_ranges(j) for j in latest], [_pose(times[j]) for j in latest])
    _assert_state(tracker, state, probs)
    assert tracker.time == times[8]


def test_a_gap_of_two_periods_steps_twice_blanked(model):
    tracker = _tracker(model)
    for k in range(5):
        tracker.add_odometry(P * k, _pose(P * k))
    assert [tracker.add_scan(t, _ranges(i)) for i, t in enumerate([0.0, P, 4 * P])] == [1, 1, 3]
    assert tracker.steps == 5 and tracker.time == 4 * P
    state, probs = _hand(model, [_ranges(0), _ranges(1), None, None, _ranges(2)],
                         [_pose(P * k) for k in range(5)])
    _assert_state(tracker, state, probs)


def test_odometry_is_interpolated_at_the_scan_time(model):
    tracker = _tracker(model)
    tracker.add_odometry(0.0, [0.0, 0.0, 0.0])
    tracker.add_odometry(1.0, [2.0, 4.0, 0.4])
    tracker.add_scan(0.5, _ranges(0))
    np.testing.assert_allclose(tracker.pose, [1.0, 2.0, 0.2], atol=1e-12)
    tracker.add_scan(0.6, _ranges(1))  # the next tick: ego from the pose at 0.5 to that at 0.6
    np.testing.assert_allclose(tracker.pose, [1.2, 2.4, 0.24], atol=1e-12)
    state, probs = _hand(model, [_ranges(0), _ranges(1)], [[1.0, 2.0, 0.2], [1.2, 2.4, 0.24]])
    _assert_state(tracker, state, probs)
    tracker.add_scan(1.3, _ranges(2))  # after the last odometry the pose is held
    np.testing.assert_allclose(tracker.pose, [2.0, 4.0, 0.4])


def test_yaw_interpolates_along_the_short_arc_and_ros_poses_flip(model):
    tracker = _tracker(model)
    tracker.add_odometry(0.0, [0.0, 0.0, 3.0])
    tracker.add_odometry(1.0, [0.0, 0.0, -3.0])
    tracker.add_scan(0.25, _ranges(0))
    assert math.isclose(tracker.pose[2], 3.0 + 0.25 * (2 * math.pi - 6.0))
    ros = _tracker(model)
    ros.add_odometry_ros(0.0, 1.0, 2.0, 0.3)  # REP-103: Y left, yaw counter-clockwise
    ros.add_scan(0.0, _ranges(0))
    np.testing.assert_allclose(ros.pose, [1.0, -2.0, -0.3])


def test_predict_equals_dt_predict(model):
    cfg, params = model
    tracker = _tracker(model)
    for k in range(3):
        tracker.add_odometry(P * k, _pose(P * k))
        tracker.add_scan(P * k, _ranges(k))
    want = dt.predict(cfg, params, tracker.state, 3, jnp.zeros((3, 3)))
    for got in (tracker.predict(seconds=0.3), tracker.predict(seconds=0.26),
                tracker.predict(n_steps=3)):
        assert got.shape == (3, 16, 16)
        np.testing.assert_array_equal(got, want)
    plan = np.tile(np.float32([1.0, 0.2, 0.1]), (2, 1))
    np.testing.assert_array_equal(tracker.predict(n_steps=2, ego=plan),
                                  dt.predict(cfg, params, tracker.state, 2, plan))
    assert not np.allclose(tracker.predict(n_steps=2, ego=plan), want[:2], atol=1e-3)
    for kw in (dict(seconds=0.01), dict(n_steps=2, seconds=0.2), dict(),
               dict(n_steps=2, ego=np.zeros((3, 3)))):
        with pytest.raises(ValueError, match="predict"):
            tracker.predict(**kw)


def test_reset_starts_a_new_clock(model):
    tracker = _tracker(model)
    tracker.add_odometry(5.0, _pose(0.0))
    tracker.add_scan(5.0, _ranges(0))
    tracker.reset()
    assert tracker.steps == 0 and tracker.time is None and tracker.pose is None
    tracker.add_odometry(0.0, _pose(0.0))
    assert tracker.add_scan(0.0, _ranges(0)) == 1  # earlier than before the reset: allowed
    state, probs = _hand(model, [_ranges(0)], [_pose(0.0)])
    _assert_state(tracker, state, probs, atol=0.0)


def test_bundle_or_cfg_params_and_period(model):
    cfg, params = model
    b = Bundle(cfg=cfg, params=params, step_period=0.25, scan=None, provenance={}, path=None)
    assert StreamingTracker(b, scan=LASER).step_period == 0.25
    with pytest.raises(ValueError, match="either a bundle"):
        StreamingTracker(b, cfg=cfg, scan=LASER)
    with pytest.raises(ValueError, match="needs a bundle"):
        StreamingTracker(cfg=cfg, params=params, scan=LASER)
    with pytest.raises(ValueError, match="step_period"):
        StreamingTracker(cfg=cfg, params=params, step_period=0.0, scan=LASER)


def test_bad_inputs_raise_and_change_nothing(model):
    tracker = _tracker(model)
    with pytest.raises(ValueError, match="before any odometry .none has come yet"):
        tracker.add_scan(0.0, _ranges(0))
    tracker.add_odometry(1.0, _pose(1.0))
    with pytest.raises(ValueError, match="before any odometry .the first odometry is at 1.0"):
        tracker.add_scan(0.5, _ranges(0))
    with pytest.raises(ValueError, match="odometry times must be strictly increasing"):
        tracker.add_odometry(1.0, _pose(1.0))
    with pytest.raises(ValueError, match="finite"):
        tracker.add_odometry(float("nan"), _pose(1.0))
    with pytest.raises(ValueError, match="finite"):
        tracker.add_odometry(2.0, [0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="occupancy: no filter step yet"):
        tracker.occupancy()
    tracker.add_scan(1.0, _ranges(0))
    for t, r, match in [(1.0, _ranges(1), "scan times must be strictly increasing"),
                        (0.9, _ranges(1), "scan times must be strictly increasing"),
                        (float("nan"), _ranges(1), "scan time must be finite"),
                        (1.1, _ranges(1)[:-1], r"ranges must have shape \(48,\)"),
                        (1.1 + 2000 * P, _ranges(1), "max_blank_steps")]:
        with pytest.raises(ValueError, match=match):
            tracker.add_scan(t, r)
    assert tracker.steps == 1 and tracker.time == 1.0
    state, probs = _hand(model, [_ranges(0)], [_pose(1.0)])
    _assert_state(tracker, state, probs, atol=0.0)
