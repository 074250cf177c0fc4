"""The SUMO drive (sims.sumo_drive, experiments.drive): SUMO's angle and front-bumper convention,
the lidar seeing an agent where it is (ahead on the grid, labelled by class), the geographic split
keeping train and test frames apart, odometry noise, and one real SUMO run on the Helsinki map."""
import json
import pathlib

import numpy as np
import pytest

from dtrack.grid import GridConfig
from dtrack.recording import Recording
from sims import sumo_drive as sd

CFG = sd.DriveConfig()
EMPTY = {"segments": np.zeros((0, 2, 2)), "furniture": np.zeros((0, 2)),
         "furniture_radius": np.zeros(0)}


def test_sumo_angle_and_front_bumper():
    # Heading east (SUMO 90 deg) at the front bumper (x=10 east, y=0): centre 2 m west of it.
    pose = sd.sumo_to_pose(10.0, 0.0, 90.0, 4.0)
    np.testing.assert_allclose(pose, [0.0, 8.0, np.pi / 2], atol=1e-12)
    # Heading north (0 deg): X is north, so the centre is 2 m south of the bumper.
    np.testing.assert_allclose(sd.sumo_to_pose(3.0, 5.0, 0.0, 4.0), [3.0, 3.0, 0.0], atol=1e-12)
    # 270 deg (west) is yaw -90 deg: clockwise from north, wrapped to (-pi, pi].
    assert sd.sumo_to_pose(0.0, 0.0, 270.0, 0.0)[2] == pytest.approx(-np.pi / 2)


def test_vehicle_classes():
    assert sd.CLASS_NAMES[sd.agent_class("bus")] == "vehicle"
    assert sd.CLASS_NAMES[sd.agent_class("passenger")] == "vehicle"
    assert sd.CLASS_NAMES[sd.agent_class("bicycle")] == "cyclist"


def _frame(ego_pose, agents):
    ranges, labels = sd.cast(CFG, EMPTY, np.asarray([ego_pose]), [np.asarray(agents, np.float32)],
                             chunk=1)
    return Recording("t", [0.0], ranges, CFG.scan, [ego_pose], labels, sd.CLASS_NAMES)


def test_bus_ahead_is_ahead_on_the_grid_and_labelled_vehicle():
    yaw = 0.7  # the ego heads 40 deg east of north; a bus 8 m ahead of it, turned across
    ego = np.array([100.0, -50.0, yaw])
    bus = [100 + 8 * np.cos(yaw), -50 + 8 * np.sin(yaw), yaw + 1.2, 12.0, 2.5,
           sd.agent_class("bus")]
    rec = _frame(ego, [bus])
    hit = np.isfinite(rec.ranges[0])
    bearings = rec.scan.angles[hit]
    assert hit.any() and np.all(np.abs(bearings) < np.radians(60))  # all returns ahead
    assert {sd.CLASS_NAMES[c] for c in rec.labels[0][hit]} == {"vehicle"}
    assert np.all(rec.labels[0][~hit] == -1)
    grid = GridConfig(35, 23, 0.8)
    occ = rec.grids(grid)[0, ..., 1]
    rows, cols = np.nonzero(occ)
    assert len(rows) and np.all(rows < 17)  # X forward is up the grid: above the sensor row
    assert abs(np.mean(cols) - 11) < 3
    # The box's near face is at 8 m minus its half-width (the bus is nearly side-on).
    assert np.nanmin(rec.ranges[0]) == pytest.approx(8 - 1.25, abs=0.6)


def test_pedestrian_is_a_circle_and_right_is_right():
    ego = np.array([0.0, 0.0, 0.0])
    ped = [0.0, 5.0, 0.0, 0.5, 0.5, 3]  # 5 m east = 5 m to the right of a north-facing ego
    rec = _frame(ego, [ped])
    k = int(np.nanargmin(rec.ranges[0]))
    assert rec.scan.angles[k] == pytest.approx(np.pi / 2, abs=0.01)
    assert rec.ranges[0, k] == pytest.approx(4.75, abs=0.01)
    assert sd.CLASS_NAMES[rec.labels[0, k]] == "pedestrian"


def test_building_edge_is_a_segment():
    world = dict(EMPTY, segments=np.array([[[10.0, -20.0], [10.0, 20.0]]]))  # a wall 10 m north
    ranges, labels = sd.cast(CFG, world, np.zeros((1, 3)), [np.zeros((0, 6), np.float32)],
                             chunk=1)
    ahead = int(np.argmin(np.abs(CFG.scan.angles)))
    assert ranges[0, ahead] == pytest.approx(10.0, abs=1e-3)
    assert sd.CLASS_NAMES[labels[0, ahead]] == "building"


def test_no_test_frame_within_the_buffer_of_a_train_frame():
    cfg = sd.DriveConfig(tile_size=100.0, buffer=40.0)
    tiles, lo = sd.tile_classes(cfg, (0.0, 0.0, 600.0, 600.0))
    xy = np.random.default_rng(0).uniform(0, 600, (6000, 2))
    split = sd.frame_split(cfg, tiles, lo, xy)
    assert set(np.unique(split)) == {-1, 0, 1, 2}
    for a, b in ((0, 2), (0, 1), (1, 2)):
        pa, pb = xy[split == a], xy[split == b]
        d = np.hypot(*(pa[:, None] - pb[None]).transpose(2, 0, 1))
        assert d.min() > cfg.buffer
    grid_reach = np.hypot(14.0, 9.0)  # the thesis's 28 x 18 m grid around each frame
    assert cfg.buffer > 2 * grid_reach  # so no two grids of different splits overlap


def test_runs_cut_at_split_and_piece_changes():
    split = np.array([0, 0, 0, -1, 2, 2, 2, 2, 2, 0])
    piece = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 1])
    assert sd.runs(split, piece, 2) == [(0, 3, 0), (4, 6, 2), (6, 9, 2)]


def test_odometry_noise_zero_is_exact_and_small_noise_is_small():
    t = np.arange(50) * 0.1
    poses = np.stack([10 * t, np.sin(t), 0.1 * t], -1)
    assert sd.odometry(CFG, poses, np.random.default_rng(0)) is poses
    noisy = sd.odometry(sd.DriveConfig(odometry_noise=(0.01, 0.001)), poses,
                        np.random.default_rng(0))
    true_ego = Recording("a", t, np.zeros((50, 1)), sd.ScanConfig(1, 0.0, 0.0), poses).ego()
    noisy_ego = Recording("b", t, np.zeros((50, 1)), sd.ScanConfig(1, 0.0, 0.0), noisy).ego()
    err = np.abs(noisy_ego - true_ego)
    assert 0 < err[:, :2].max() < 0.05 and 0 < err[:, 2].max() < 0.005


@pytest.mark.slow
def test_smoke_drive_end_to_end(tmp_path):
    pytest.importorskip("sumo")
    pytest.importorskip("pyrosm")
    pytest.importorskip("osmium")
    from experiments import drive, reproduce
    cfg = drive.PRESETS["smoke"][1]
    import dataclasses
    cfg = dataclasses.replace(cfg, out=str(tmp_path / "results"),
                              ckpt_root=str(tmp_path / "ckpt"), drive_dir=str(tmp_path / "drive"))
    m = drive.main(cfg)
    assert set(m["curves"]) == {"drive/VO", "drive/no_VO", "drive/last_observed_warped"}
    for table in ("f1_by_speed", "f1_by_yaw_rate"):
        rows = m["tables"][table]
        assert all(set(r) >= {"vo", "no_vo", "frames"} for r in rows.values())
        n_blanked = int((~cfg.shown_mask).sum()) * m["info"]["sequences"]["test"]
        assert sum(r["frames"] for r in rows.values()) == n_blanked
    rec = m["drive"]
    assert rec["frames"]["train"] > 0 and rec["frames"]["test"] > 0
    reference = json.loads((pathlib.Path(__file__).parent / "smoke_reference"
                            / "drive.json").read_text())
    assert reproduce.compare(reference, m) == []  # every value, within reproduce's tolerances


def test_body_follows_the_front_bumper_smoothly():
    # Straight north at 1 m per step: centre half a length behind the bumper, heading north.
    front = np.stack([np.arange(20.0), np.zeros(20)], -1)
    poses = sd.body_poses(front, np.full(20, 4.0), 0.0)
    np.testing.assert_allclose(poses[:, 0], np.arange(20.0) - 2.0, atol=1e-9)
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=1e-9)
    # A sharp 90 deg corner of the path: the body turns over about a length, without jumps.
    corner = np.concatenate([front[:10], [[9.0, 1.0 + k] for k in range(10)]])
    poses = sd.body_poses(corner, np.full(20, 4.0), 0.0)
    assert np.hypot(*np.diff(poses[:, :2], axis=0).T).max() <= 1.0 + 1e-9
    assert np.abs(np.diff(poses[:, 2])).max() < np.radians(30)
    assert poses[-1, 2] == pytest.approx(np.pi / 2)  # now heading east (yaw clockwise)
