"""Golden values and scenario checks of the classical baselines (last observed, model-free tracker)."""

import dataclasses

import numpy as np
import pytest

from dtrack import baselines as bl
from dtrack.metrics import frame_scores

H = W = 30


def blocks(T, starts, velocities, size=3, grid=(H, W)):
    """Truth (n_objects, T, H, W) of square blocks; start (row, col) of the top-left corner,
    velocity in cells per frame (row, col)."""
    out = np.zeros((len(starts), T, *grid), np.float32)
    for k, (start, vel) in enumerate(zip(starts, velocities)):
        for t in range(T):
            r, c = (np.asarray(start) + t * np.asarray(vel)).round().astype(int)
            out[k, t, max(r, 0):max(r + size, 0), max(c, 0):max(c + size, 0)] = 1.0
    return out


def observe(truth, visible):
    """obs (T, H, W, 2) = (visibility, occupancy seen on visible cells)."""
    return np.stack([visible, truth * visible], -1).astype(np.float32)


def centroid(grid):
    return np.argwhere(grid > 0.5).mean(0)


def f1(prob, target):
    return float(frame_scores(prob, target, np.ones_like(target)).f1)


# ---------------------------------------------------------------- last observed


def test_last_observed_golden_values():
    # One row of 3 cells over 4 frames. Cell 0: seen occupied, then unseen -> stays 1.
    # Cell 1: never seen -> prior. Cell 2: free, occupied, blanked frame, free.
    vis = np.array([[1, 0, 1], [0, 0, 1], [0, 0, 0], [0, 0, 1]], np.float32)[:, None]
    occ = np.array([[1, 0, 0], [0, 0, 1], [0, 0, 0], [0, 0, 0]], np.float32)[:, None]
    obs = np.stack([vis, occ], -1)  # (4, 1, 3, 2)
    want = np.array([[1, .3, 0], [1, .3, 1], [1, .3, 1], [1, .3, 0]], np.float32)[:, None]
    got = bl.last_observed(obs, prior=0.3)
    assert got.shape == (4, 1, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, want)
    np.testing.assert_allclose(bl.last_observed(obs)[:, 0, 1], 0.0)  # default prior


def test_last_observed_ignores_occupancy_on_invisible_cells():
    obs = np.zeros((2, 1, 1, 2), np.float32)
    obs[0] = (1, 0)  # seen free
    obs[1] = (0, 1)  # "occupied" but not visible: not an observation
    np.testing.assert_allclose(bl.last_observed(obs)[:, 0, 0], [0.0, 0.0])


# ---------------------------------------------------------------- tracking through occlusion


@pytest.mark.parametrize("occlusion", ["blanked", "hidden"])
def test_block_tracked_through_occlusion(occlusion):
    T, shown = 16, 6
    truth = blocks(T, [(10, 2)], [(0, 1)])[0]
    visible = np.ones((T, H, W), np.float32)
    if occlusion == "blanked":
        visible[shown:] = 0.0  # no input at all
    else:
        visible[:, :, 8 + 3:] = 0.0  # cols >= 11 hidden: the block enters it at frame 7
    probs, tracks = bl.track(observe(truth, visible), return_tracks=True)
    assert probs.shape == (T, H, W) and probs.dtype == np.float32
    assert probs.min() >= 0.0 and probs.max() <= 1.0
    hidden_frames = range(shown, T) if occlusion == "blanked" else range(9, T)
    for t in hidden_frames:
        if occlusion == "hidden":
            assert truth[t][visible[t] > 0].sum() == 0  # the object is entirely unseen
        assert np.linalg.norm(centroid(probs[t]) - centroid(truth[t])) <= 1.0, t
        assert f1(probs[t], truth[t]) >= 0.8, t
        assert len(tracks[t]) == 1 and tracks[t][0].confirmed
    np.testing.assert_allclose(tracks[-1][0].velocity, [0.0, 8.0], atol=0.5)  # 1 cell/frame at 8 Hz


def test_last_observed_loses_the_occluded_block():
    # The contrast the tracker must beat: last_observed leaves the block where it was last seen.
    T, shown = 16, 6
    truth = blocks(T, [(10, 2)], [(0, 1)])[0]
    visible = np.ones((T, H, W), np.float32)
    visible[shown:] = 0.0
    probs = bl.last_observed(observe(truth, visible))
    assert f1(probs[-1], truth[-1]) == 0.0
    assert f1(bl.track(observe(truth, visible))[-1], truth[-1]) == 1.0


# ---------------------------------------------------------------- identities through a crossing


def nearest_track(tracks, truth_t):
    c = centroid(truth_t)
    confirmed = [tr for tr in tracks if tr.confirmed]
    return min(confirmed, key=lambda tr: np.linalg.norm(tr.position - c))


@pytest.mark.parametrize("vertical", [False, True])
def test_two_crossing_objects_keep_their_identities(vertical):
    # A moves right on rows 10-12, B left on rows 11-13: their blobs merge for several frames.
    # Transposed (vertical), the clusters' label order (row-major) flips at the crossing, so
    # matching tracks to clusters by their order instead of by distance would swap or lose them.
    T = 26
    truth = blocks(T, [(10, 2), (11, 25)], [(0, 1), (0, -1)])
    if vertical:
        truth = truth.transpose(0, 1, 3, 2)
    union = truth.max(0)
    probs, tracks = bl.track(observe(union, np.ones_like(union)), return_tracks=True)
    along = np.argwhere(union.transpose(0, 2, 1) if vertical else union)  # (t, across, along)
    merged = [t for t in range(T) if np.abs(np.diff(np.sort(along[along[:, 0] == t, 2]))).max() <= 3]
    assert merged and 0 < merged[0] and merged[-1] < T - 4  # the scene really has a merge
    before, after = 5, T - 1
    ids_before = [nearest_track(tracks[before], truth[k, before]).id for k in range(2)]
    ids_after = [nearest_track(tracks[after], truth[k, after]).id for k in range(2)]
    assert ids_before[0] != ids_before[1]
    assert ids_after == ids_before
    confirmed = [tr for tr in tracks[after] if tr.confirmed]
    assert sorted(tr.id for tr in confirmed) == sorted(ids_before)  # no duplicates
    assert all(tr.observed for tr in confirmed)  # matched to their clusters, not coasting
    for k in range(2):  # and the tracks sit on their objects after the crossing
        tr = nearest_track(tracks[after], truth[k, after])
        assert np.linalg.norm(tr.position - centroid(truth[k, after])) <= 1.0
    for t in merged:
        assert f1(probs[t], union[t]) >= 0.8, t


# ---------------------------------------------------------------- static background


def test_static_wall_is_background_rendered_while_blanked():
    T, shown = 20, 10
    wall = np.zeros((T, H, W), np.float32)
    wall[:, 5, 4:26] = 1.0
    visible = np.ones((T, H, W), np.float32)
    visible[shown:] = 0.0
    probs, tracks = bl.track(observe(wall, visible), return_tracks=True)
    for t in range(shown, T):
        np.testing.assert_array_equal(probs[t], wall[t])
        assert tracks[t] == []  # it is background, not a (static) track
    # with the background disabled it would be a track: the wall is not rendered by chance
    no_bg = dataclasses.replace(bl.TrackerParams(), background_min_seen=10 ** 6, confirm_hits=50)
    assert bl.track(observe(wall, visible), no_bg)[shown:].sum() == 0


@pytest.mark.parametrize("shown, is_background", [(3, False), (8, True)])
def test_background_needs_enough_observations(shown, is_background):
    # min_seen = 4: a wall seen 3 times stays a (static, confirmed) track; seen 8 times it
    # becomes background and its track dies of negative evidence before the blank.
    wall = np.zeros((12, 8, 8), np.float32)
    wall[:, 2, 1:7] = 1.0
    visible = np.ones_like(wall)
    visible[shown:] = 0.0
    probs, tracks = bl.track(observe(wall, visible), bl.TrackerParams(background_min_seen=4),
                             return_tracks=True)
    np.testing.assert_array_equal(probs[-1], wall[-1])  # rendered either way
    assert (tracks[-1] == []) == is_background


@pytest.mark.parametrize("fraction, rendered", [(0.8, False), (0.4, True)])
def test_background_fraction(fraction, rendered):
    # A cell occupied every other frame (half its observations), then blanked.
    obs = np.zeros((12, 6, 6, 2), np.float32)
    obs[:10, ..., 0] = 1.0
    obs[0:10:2, 3, 3, 1] = 1.0
    p = bl.TrackerParams(background_fraction=fraction, background_min_seen=4)
    probs = bl.track(obs, p)
    assert probs[-1, 3, 3] == float(rendered)
    assert probs[-1].sum() == float(rendered)


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize("fn", [bl.last_observed, bl.track])
def test_input_checks_name_the_argument(fn):
    with pytest.raises(ValueError, match=r"obs must have shape \(T, H, W, 2\).*got \(4, 2, 5, 5\)"):
        fn(np.zeros((4, 2, 5, 5)))
    with pytest.raises(ValueError, match="obs must have shape"):
        fn(np.zeros((5, 5, 2)))
    bad = np.zeros((3, 5, 5, 2))
    bad[1, 2, 2, 0] = np.nan
    with pytest.raises(ValueError, match="obs contains NaN"):
        fn(bad)


def test_parameter_checks():
    with pytest.raises(ValueError, match="TrackerParams.gate must be > 0"):
        bl.TrackerParams(gate=0.0)
    with pytest.raises(ValueError, match="TrackerParams.confirm_hits must be an int >= 1"):
        bl.TrackerParams(confirm_hits=0)
    with pytest.raises(ValueError, match="TrackerParams.background_fraction must be in"):
        bl.TrackerParams(background_fraction=1.5)
    with pytest.raises(ValueError, match="prior must be in"):
        bl.last_observed(np.zeros((1, 2, 2, 2)), prior=2.0)
    with pytest.raises(ValueError, match="masks must have shape"):
        bl.tune(np.zeros((1, 2, 4, 4, 2)), np.zeros((1, 2, 4, 4)), np.zeros((2, 4, 4)),
                [bl.TrackerParams()])


# ---------------------------------------------------------------- tuning


def test_tune_rejects_a_gate_too_small_for_the_speed():
    T, shown = 14, 6
    truth = np.stack([blocks(T, [(r, 1)], [(0, 2)])[0] for r in (5, 15)])  # 2 cells/frame
    seen = np.ones_like(truth)
    obs = observe(truth, seen)
    obs[:, shown:] = 0.0  # blanked: only the tracks' predictions can score
    small, right = bl.param_grid(gate=[1.0, 5.0])
    best, scores = bl.tune(obs, truth, seen, [small, right], return_scores=True)
    assert best == right
    assert scores[1] > scores[0] + 0.3
    assert bl.tune(obs, truth, seen, [right, small]) == right  # not just the order
    blanked = np.arange(T) >= shown
    _, blank_scores = bl.tune(obs, truth, seen, [small, right], frames=blanked,
                              return_scores=True)
    assert blank_scores[0] == 0.0 and blank_scores[1] > 0.9


def test_param_grid_is_the_product():
    grid = bl.param_grid(gate=[2.0, 4.0], process_noise=[1.0, 2.0, 3.0])
    assert len(grid) == 6
    assert {(p.gate, p.process_noise) for p in grid} == {(g, q) for g in (2.0, 4.0)
                                                          for q in (1.0, 2.0, 3.0)}


def test_tuning_grid_keeps_lengths_in_metres():
    fine, coarse = bl.tuning_grid(0.2), bl.tuning_grid(0.4)
    assert len(fine) == len(coarse) == 8
    assert {(p.gate, p.cluster_radius, p.delete_misses) for p in fine} == {
        (g, r, m) for g in (4.0, 8.0) for r in (0, 1) for m in (3, 6)}
    for a, b in zip(fine, coarse):  # half the cells at twice the cell size: same metres
        assert b.gate == a.gate / 2 and b.process_noise == a.process_noise / 2
        assert (b.cluster_radius, b.delete_misses) == (a.cluster_radius, a.delete_misses)
    with pytest.raises(ValueError, match="cell_size"):
        bl.tuning_grid(0.0)


def _random_obs(seed, T=6, H=9, W=11):
    rng = np.random.default_rng(seed)
    vis = (rng.random((T, H, W)) < 0.6).astype(np.float32)
    occ = vis * (rng.random((T, H, W)) < 0.3)
    return np.stack([vis, occ], -1)


def test_last_observed_warped_without_motion_is_last_observed():
    obs = _random_obs(0)
    obs[4:] = 0
    np.testing.assert_array_equal(bl.last_observed_warped(obs, np.zeros((6, 3)), prior=0.3),
                                  bl.last_observed(obs, prior=0.3))


def test_last_observed_warped_follows_whole_cell_motion():
    """Moving 1 cell forward per step (dx = +1 m, 1 m cells), what was seen at row i of frame s
    sits at row i + (t - s) of frame t: the memory equals last_observed of the rolled grids."""
    obs = _random_obs(1)
    obs[3:] = 0  # blanked after 3 frames: only memory remains
    ego = np.zeros((6, 3))
    ego[1:, 0] = 1.0
    got = bl.last_observed_warped(obs, ego, prior=0.5)
    for t in range(3, 6):
        shifted = np.zeros_like(obs[:3])
        for s in range(3):
            shifted[s, t - s:] = obs[s, :obs.shape[1] - (t - s)]
        np.testing.assert_array_equal(got[t], bl.last_observed(shifted, prior=0.5)[-1])


def test_last_observed_warped_keeps_a_one_cell_wall_whole_under_sub_cell_motion():
    T, H, W = 12, 21, 21
    obs = np.zeros((T, H, W, 2), np.float32)
    obs[0, :, :, 0] = 1.0
    obs[0, :, 14, 1] = 1.0  # a wall one cell wide, 4 cells right of the sensor
    ego = np.zeros((T, 3), np.float32)
    ego[1:, 1] = 0.3  # 0.3 cells to the right per step, inputs blanked
    got = bl.last_observed_warped(obs, ego)
    assert set(np.unique(got)) <= {0.0, 1.0}
    # after 10 steps of 0.3 m the wall is 3 cells nearer: column 11, still one cell wide
    assert np.all(got[10, 2:-2, 11] == 1.0) and got[10, 2:-2].sum() == H - 4


def test_last_observed_warped_checks_ego():
    with pytest.raises(ValueError, match=r"ego must be finite with shape \(6, 3\)"):
        bl.last_observed_warped(_random_obs(2), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="ego must be finite"):
        bl.last_observed_warped(_random_obs(2), np.full((6, 3), np.nan))
