"""Invariants of the thesis 5.3.1 moving-sensor simulator (sims.moving_sensor)."""

import jax
import numpy as np
import pytest

from sims import moving_sensor as ms

PARAMS = ms.MovingSensorParams()
CFG1 = ms.MovingSensorConfig(dataset=1)
CFG2 = ms.MovingSensorConfig(dataset=2)
N_STATS = 400


@pytest.fixture(scope="module")
def keys1():
    return ms.dataset_keys(0, "train", N_STATS)


@pytest.fixture(scope="module")
def batch1(keys1):
    """400 Dataset-1 sequences (one compile), as NumPy."""
    return jax.tree.map(np.asarray, ms.sample_batch(keys1, CFG1, PARAMS))


@pytest.fixture(scope="module")
def batch2():
    return jax.tree.map(np.asarray, ms.sample_batch(ms.dataset_keys(0, "train", 32), CFG2, PARAMS))


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _to_local(pose, pts):
    """World points (..., N, 2) into the frame of pose (..., 3)."""
    return np.einsum("...ni,...ij->...nj", pts - pose[..., None, :2], _rot(pose[..., 2]))


def _dilate(masks, outside=False):
    """3x3 binary dilation of boolean grids (..., 45, 45)."""
    pad = [(0, 0)] * (masks.ndim - 2) + [(1, 1), (1, 1)]
    padded = np.pad(masks, pad, constant_values=outside)
    h, w = masks.shape[-2:]
    out = np.zeros_like(masks)
    for di in range(3):
        for dj in range(3):
            out |= padded[..., di:di + h, dj:dj + w]
    return out


def test_shapes_and_dtypes(batch1):
    b, t, n = N_STATS, CFG1.seq_len, CFG1.max_objects
    for name in ("visibility", "occupancy", "unoccluded", "dynamic"):
        assert getattr(batch1, name).shape == (b, t, 45, 45), name
        assert getattr(batch1, name).dtype == np.float32, name
        assert set(np.unique(getattr(batch1, name))) <= {0.0, 1.0}, name
    assert batch1.ego.shape == batch1.poses.shape == (b, t, 3)
    assert batch1.ego.dtype == batch1.poses.dtype == np.float32
    assert batch1.waypoints.shape == (b, t, 2) and batch1.objects.shape == (b, t, n, 2)
    assert batch1.object_valid.shape == batch1.object_dynamic.shape == (b, n)
    assert batch1.pure_rotation.shape == (b,)


def test_same_key_same_sequence_and_keys_differ(batch1, batch2):
    again = jax.tree.map(np.asarray, ms.sample_batch(ms.dataset_keys(0, "train", 32), CFG2, PARAMS))
    for a, b in zip(jax.tree.leaves(batch2), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    for b in (batch1, batch2):
        assert not np.array_equal(b.occupancy[0], b.occupancy[1])
        assert not np.array_equal(b.poses[0], b.poses[1])


def test_dataset_keys_splits_never_share():
    train, test = ms.dataset_keys(3, "train", 800), ms.dataset_keys(3, "test", 200)
    both = np.concatenate([np.asarray(train), np.asarray(test)])
    assert len({tuple(k) for k in both}) == 1000
    np.testing.assert_array_equal(ms.dataset_keys(3, "test", 5), np.asarray(test)[:5])
    assert not np.array_equal(ms.dataset_keys(4, "train", 5), np.asarray(train)[:5])
    with pytest.raises(ValueError):
        ms.dataset_keys(3, "val", 5)


def test_occupancy_is_visible_and_on_objects(batch1, batch2):
    for b in (batch1, batch2):
        assert np.all(b.occupancy <= b.visibility)
        occ, truth = b.occupancy.astype(bool), b.unoccluded.astype(bool)
        # Every return is on an object or a neighbouring cell; beyond the grid edge an object
        # whose centre cells are out of view may still show its rim, hence the padding with 1.
        near = _dilate(truth, outside=True)
        assert np.all(near[occ])
        # A return sits on the circle's rim, so its cell centre falls inside about half the time.
        assert np.mean(truth[occ]) > 0.4
        assert occ.sum(axis=(2, 3)).mean() > 10  # objects are seen at every frame
        assert np.all(b.visibility[:, :, 22, 22] == 1) and np.all(b.occupancy[:, :, 22, 22] == 0)


def test_objects_never_touch_the_motion_grid(batch1, batch2):
    for b in (batch1, batch2):
        outside = np.maximum(np.abs(b.objects) - PARAMS.motion_half, 0.0)
        clearance = np.linalg.norm(outside, axis=-1) - PARAMS.object_radius  # (B, T, N)
        valid = np.broadcast_to(b.object_valid[:, None], clearance.shape)
        assert clearance[valid].min() >= PARAMS.object_margin - 1e-4
        assert np.all(np.abs(b.objects[valid]) <= PARAMS.world_half - PARAMS.object_radius + 1e-4)
        assert np.all(b.object_valid.sum(1) >= PARAMS.n_objects_min)
        assert np.all(b.object_valid.sum(1) <= PARAMS.n_objects_max)


def test_objects_do_not_overlap_each_other(batch1, batch2):
    for b in (batch1, batch2):
        d = np.linalg.norm(b.objects[:, :, :, None] - b.objects[:, :, None], axis=-1)
        pair = b.object_valid[:, None, :, None] & b.object_valid[:, None, None, :]
        pair &= ~np.eye(b.objects.shape[2], dtype=bool)
        overlapping = ((d < 2 * PARAMS.object_radius) & pair).any(axis=(1, 2, 3))
        assert overlapping.mean() < 0.01  # a soft constraint, met in practice


def test_sensor_stays_in_motion_grid_and_waypoints_outside(batch1):
    assert np.abs(batch1.poses[..., :2]).max() <= PARAMS.motion_half + 1e-4
    assert np.all(np.abs(batch1.waypoints).max(-1) > PARAMS.motion_half)
    # The edge turn-back keeps the safety clamp almost idle.
    assert np.mean(np.abs(batch1.poses[..., :2]) >= PARAMS.motion_half - 1e-4) < 0.01


def test_dynamic_labels(batch1, batch2):
    assert not batch1.object_dynamic.any() and batch1.dynamic.sum() == 0
    assert batch2.dynamic.sum() > 0 and np.all(batch2.dynamic <= batch2.unoccluded)
    dyn = batch2.object_dynamic.sum()
    static = (batch2.object_valid & ~batch2.object_dynamic).sum()
    assert 1.3 < dyn / static < 1.7
    moved = np.linalg.norm(batch2.objects[:, -1] - batch2.objects[:, 0], axis=-1)  # (B, N)
    assert np.all(moved[batch2.object_dynamic] > 0.3 * (CFG2.seq_len - 1) - 1e-3)
    assert np.all(moved[batch2.object_valid & ~batch2.object_dynamic] == 0)
    np.testing.assert_array_equal(batch1.objects, batch1.objects[:, :1].repeat(20, 1))


def test_ego_composes_to_world_poses(batch1):
    assert np.all(batch1.ego[:, 0] == 0)
    pose = batch1.poses[:, 0].astype(np.float64)
    for t in range(1, CFG1.seq_len):
        step = batch1.ego[:, t].astype(np.float64)
        xy = pose[:, :2] + np.einsum("bij,bj->bi", _rot(pose[:, 2]), step[:, :2])
        pose = np.concatenate([xy, pose[:, 2:] + step[:, 2:]], -1)
        np.testing.assert_allclose(pose[:, :2], batch1.poses[:, t, :2], atol=1e-3)
        dyaw = np.angle(np.exp(1j * (pose[:, 2] - batch1.poses[:, t, 2])))
        np.testing.assert_allclose(dyaw, 0.0, atol=1e-4)


def test_static_objects_follow_the_inverse_ego(batch1):
    """p_t = R(dtheta)^T (p_{t-1} - (dx, dy)) for a static object seen in sensor frames."""
    local = _to_local(batch1.poses, batch1.objects)  # (B, T, N, 2)
    ego = batch1.ego[:, 1:]
    predicted = np.einsum("btni,btij->btnj", local[:, :-1] - ego[:, :, None, :2], _rot(ego[..., 2]))
    valid = np.broadcast_to(batch1.object_valid[:, None], predicted.shape[:3])
    np.testing.assert_allclose(predicted[valid], local[:, 1:][valid], atol=1e-3)


def _ego_agreement(batch, warp, n_seq=16):
    """Fraction of static ground-truth cells at t that land, moved into frame t-1 by
    `warp(cell_centres, ego_t)` (nearest cell), on ground truth at t-1: exactly, and within 1."""
    i, j = np.meshgrid(np.arange(45), np.arange(45), indexing="ij")
    p = np.stack([22.0 - i, j - 22.0], -1).reshape(-1, 2)  # cell centres, conventions.md
    truth = batch.unoccluded[:n_seq].astype(bool)
    near = _dilate(truth)
    exact = close = total = 0
    for b in range(n_seq):
        for t in range(1, truth.shape[1]):
            q = warp(p, batch.ego[b, t].astype(np.float64))
            qi, qj = np.round(22.0 - q[:, 0]).astype(int), np.round(q[:, 1] + 22.0).astype(int)
            now = truth[b, t].reshape(-1) & (qi >= 0) & (qi < 45) & (qj >= 0) & (qj < 45)
            exact += truth[b, t - 1][qi[now], qj[now]].sum()
            close += near[b, t - 1][qi[now], qj[now]].sum()
            total += now.sum()
    return exact / total, close / total


def test_grids_agree_with_ego(batch1):
    """The docs/conventions.md warp q = R(dtheta) p + (dx, dy) maps frame t onto frame t-1."""
    exact, close = _ego_agreement(batch1, lambda p, e: p @ _rot(e[2]).T + e[:2])
    assert exact > 0.8 and close > 0.99  # discs of ~10 cells resampled to the nearest cell
    _, wrong = _ego_agreement(batch1, lambda p, e: p @ _rot(-e[2]).T + e[:2])
    assert wrong < 0.6  # the test can tell a flipped yaw


def test_motion_statistics(batch1):
    moving = ~batch1.pure_rotation
    disp = np.linalg.norm(batch1.poses[:, -1, :2] - batch1.poses[:, 0, :2], axis=-1)
    path_yaw = np.rad2deg(np.abs(batch1.ego[:, :, 2]).sum(1))
    assert disp[moving].mean() > 2.0  # several cells
    assert path_yaw.mean() > 30.0  # tens of degrees
    backwards = batch1.ego[moving, 1:, 0] < -1e-3
    assert 0.05 < backwards.mean() < 0.5  # the sensor sometimes reverses
    # About 5% pure-rotation sequences: a 3-sigma binomial band around 20 of 400.
    n_rot = batch1.pure_rotation.sum()
    sigma = np.sqrt(N_STATS * 0.05 * 0.95)
    assert abs(n_rot - 0.05 * N_STATS) < 3 * sigma
    still = np.abs(batch1.poses[batch1.pure_rotation, :, :2] - batch1.poses[batch1.pure_rotation, :1, :2])
    assert n_rot > 0 and still.max() == 0
    assert np.all(disp[moving] > 0)
