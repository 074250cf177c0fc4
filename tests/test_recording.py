"""Recorded logs: dtrack.recording (format, Recording), dtrack.carmen and dtrack.rosbag.

Frames are checked by values computed by hand: REP-103 on disk (Y left, yaw counter-clockwise),
the project's X forward / Y right / yaw clockwise in memory, and the grid's Y-right columns.
"""
import dataclasses
import gzip
import json
import math
import pathlib
import shutil

import jax
import numpy as np
import pytest

from dtrack import se2
from dtrack import scan as scan_lib
from dtrack.grid import GridConfig
from dtrack.recording import Recording, RecordingError, default_name, read
from dtrack.scan import ScanConfig

rosbags = pytest.importorskip("rosbags")
from dtrack import rosbag  # noqa: E402
from dtrack.carmen import read_carmen  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
INTEL = DATA / "carmen" / "intel-corrected.log.gz"
CAMPUS = DATA / "carmen" / "freiburg-campus-corrected.log.gz"
GRID = GridConfig(45, 45, 0.5)  # sensor cell (22, 22)


# ----------------------------------------------------------------------------- helpers
def _ros_time(ts, t):
    ns = int(round(t * 1e9))
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _hand_bag(path, version=1, *, scans=(), odoms=(), static=(), clouds=()):
    """A bag written message by message with rosbags' own writer and typestore (REP-103).

    scans: (t, angle_min, angle_increment, ranges) LaserScans in frame 'laser' on /scan;
    odoms: (t, x, y, yaw) Odometry odom -> base_link on /odom; static: (parent, child, x, y,
    yaw) on /tf_static; clouds: (t, points (N, 3)) PointCloud2 in frame 'laser' on /points.
    Messages go in with increasing bag time, whatever their header stamps."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    if version == 1:
        from rosbags.rosbag1 import Writer
        ts = get_typestore(Stores.ROS1_NOETIC)
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                       "tf2_msgs/msg/TFMessage"))
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        ts = get_typestore(Stores.ROS2_HUMBLE)
        writer, ser = Writer(path, version=8), ts.serialize_cdr
    T = ts.types

    def header(t, frame):
        kw = {"stamp": _ros_time(ts, t), "frame_id": frame}
        return T["std_msgs/msg/Header"](**(kw | ({"seq": 0} if version == 1 else {})))

    def quat(yaw):
        return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                 w=math.cos(yaw / 2))

    vec = T["geometry_msgs/msg/Vector3"]
    with writer:
        bag_ns = 1
        c_static = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        c_odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        c_scan = writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        c_cloud = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        if static:
            tfs = [T["geometry_msgs/msg/TransformStamped"](
                header=header(0.0, p), child_frame_id=c, transform=T["geometry_msgs/msg/Transform"](
                    translation=vec(x=x, y=y, z=0.0), rotation=quat(yaw)))
                for p, c, x, y, yaw in static]
            writer.write(c_static, bag_ns, ser(T["tf2_msgs/msg/TFMessage"](transforms=tfs),
                                               "tf2_msgs/msg/TFMessage"))
        for t, x, y, yaw in odoms:
            bag_ns += 1
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=quat(yaw))
            twist = T["geometry_msgs/msg/Twist"](linear=vec(x=0.0, y=0.0, z=0.0),
                                                 angular=vec(x=0.0, y=0.0, z=0.0))
            msg = T["nav_msgs/msg/Odometry"](
                header=header(t, "odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist,
                                                                 covariance=np.zeros(36)))
            writer.write(c_odom, bag_ns, ser(msg, "nav_msgs/msg/Odometry"))
        for t, a0, da, r in scans:
            bag_ns += 1
            r = np.asarray(r, np.float32)
            msg = T["sensor_msgs/msg/LaserScan"](
                header=header(t, "laser"), angle_min=a0, angle_max=a0 + (len(r) - 1) * da,
                angle_increment=da, time_increment=0.0, scan_time=0.0, range_min=0.0,
                range_max=10.0, ranges=r, intensities=np.zeros(0, np.float32))
            writer.write(c_scan, bag_ns, ser(msg, "sensor_msgs/msg/LaserScan"))
        for t, pts in clouds:
            bag_ns += 1
            pts = np.asarray(pts, np.float32)
            field = T["sensor_msgs/msg/PointField"]
            fields = [field(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
            padded = np.zeros((len(pts), 4), np.float32)  # point_step 16: x y z + padding
            padded[:, :3] = pts
            msg = T["sensor_msgs/msg/PointCloud2"](
                header=header(t, "laser"), height=1, width=len(pts), fields=fields,
                is_bigendian=False, point_step=16, row_step=16 * len(pts),
                data=np.frombuffer(padded.tobytes(), np.uint8), is_dense=False)
            writer.write(c_cloud, bag_ns, ser(msg, "sensor_msgs/msg/PointCloud2"))
    return path


def _bag_path(tmp_path, version, stem="hand"):
    return tmp_path / (f"{stem}.bag" if version == 1 else stem)


LEFT_SCAN = (-math.pi / 2, math.pi / 2, [np.inf, np.inf, 3.0])  # beams right, ahead, left


# ------------------------------------------------------------- simulated round trip
def _simulated():
    from sims import lidar
    lcfg = lidar.LidarConfig(n_beams=361, fov_deg=360.0)
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.2, 0.1], [1.0, 0.3, 0.3], [1.4, 0.8, 0.6]])
    mount = (0.3, -0.1, 0.05)
    centres = np.array([[4.0, 1.0], [-3.0, 2.0], [1.0, -4.0]], np.float32)
    ranges = []
    for p in poses:
        laser = se2.compose(jax.numpy.asarray(p, jax.numpy.float32),
                            jax.numpy.asarray(mount, jax.numpy.float32))
        scene = lidar.Scene.from_circles(se2.to_local(laser, centres), 1.0)
        r = np.asarray(lidar.scan(lcfg, scene, 40.0))
        ranges.append(np.where(r >= 40.0, np.inf, r))
    cfg = ScanConfig.uniform(361, 360.0, range_max=40.0, mount=mount)
    np.testing.assert_allclose(cfg.angles, lcfg.angles, atol=1e-6)  # the same beams
    rec = Recording(name="sim", times=10.0 + 0.1 * np.arange(4), ranges=np.stack(ranges),
                    scan=cfg, poses=poses, meta={"source": "sims.lidar"})
    return rec


@pytest.mark.parametrize("version,storage", [(1, "sqlite3"), (2, "sqlite3"), (2, "mcap")])
def test_simulated_scans_round_trip_through_bags(tmp_path, version, storage):
    rec = _simulated()
    assert np.isinf(rec.ranges).any() and np.isfinite(rec.ranges).any()
    path = rosbag.write_bag(rec, _bag_path(tmp_path, version, "sim"), version=version,
                            storage=storage)
    back = rosbag.read_bag(path)
    assert len(back) == 4 and back.name == "sim"
    np.testing.assert_array_equal(back.ranges, rec.ranges)
    np.testing.assert_allclose(back.poses, rec.poses, atol=1e-12)
    np.testing.assert_allclose(back.times, rec.times, atol=1e-9)
    np.testing.assert_allclose(back.scan.mount, rec.scan.mount, atol=1e-12)
    np.testing.assert_allclose(back.scan.angles, rec.scan.angles, atol=1e-6)
    assert (back.scan.range_min, back.scan.range_max) == (0.0, 40.0)
    np.testing.assert_allclose(back.ego(), rec.ego(), atol=1e-6)
    assert back.meta["source"] == ("ROS 1 bag" if version == 1 else "ROS 2 bag")
    assert back.meta["converted_from"] == {"source": "sims.lidar"}
    # the grids of the bag equal those computed straight from the simulated ranges
    direct = np.asarray(scan_lib.grids(rec.scan, GRID, rec.ranges))
    np.testing.assert_array_equal(back.grids(GRID), direct)
    assert direct[..., 1].sum() > 10  # the circles are seen


def test_write_bag_with_tf_reads_back_through_the_tf_chain(tmp_path):
    rec = _simulated()
    path = rosbag.write_bag(rec, tmp_path / "tf.bag", tf=True, odom_frame="map",
                            base_frame="base_footprint")
    back = rosbag.read_bag(path, use_tf=True, odom_frame="map")
    assert back.meta["base_frame"] == "base_footprint"
    np.testing.assert_allclose(back.poses, rec.poses, atol=1e-12)
    np.testing.assert_allclose(back.scan.mount, rec.scan.mount, atol=1e-12)


# ---------------------------------------------------------------- hand-built REP-103
@pytest.mark.parametrize("version", [1, 2])
def test_hand_built_rep103_bag_lands_left_and_converts_poses(tmp_path, version):
    path = _hand_bag(_bag_path(tmp_path, version), version,
                     scans=[(1.0, *LEFT_SCAN), (1.5, *LEFT_SCAN), (2.0, *LEFT_SCAN)],
                     odoms=[(1.0, 0.0, 0.0, 0.0), (2.0, 1.0, 2.0, math.pi / 2)],
                     static=[("base_link", "laser", 0.2, 0.1, 0.0)])
    rec = read(path)
    assert rec.meta["mount"] == "/tf_static base_link -> laser"
    np.testing.assert_allclose(rec.scan.mount, (0.2, -0.1, 0.0), atol=1e-12)  # 0.1 left -> -0.1
    np.testing.assert_allclose(rec.scan.angles, [math.pi / 2, 0.0, -math.pi / 2], atol=1e-6)
    # poses: REP-103 (1, 2, +90 deg CCW) -> project (1, -2, -90 deg); 1.5 s interpolated
    np.testing.assert_allclose(rec.poses, [[0, 0, 0], [0.5, -1.0, -math.pi / 4],
                                           [1.0, -2.0, -math.pi / 2]], atol=1e-6)
    # ego-motion: forward and to the LEFT (negative project y), turning CCW (negative yaw)
    ego = rec.ego()
    np.testing.assert_allclose(ego[1], [0.5, -1.0, -math.pi / 4], atol=1e-6)
    expect = se2.relative(jax.numpy.asarray(rec.poses[1], jax.numpy.float32),
                          jax.numpy.asarray(rec.poses[2], jax.numpy.float32))
    np.testing.assert_allclose(ego[2], expect, atol=1e-6)
    # the only return, 3 m to the robot's LEFT, is in the sensor's row, left of its column
    occ = rec.grids(GRID)[0, ..., 1]
    cells = np.argwhere(occ > 0)
    assert cells.tolist() == [[22, 16]]  # base (0.2, -3.1) m: row 22, column 22 - 6.2 -> 16
    assert cells[0, 1] < 22 and cells[0, 0] == 22
    # scan 2: robot at REP-103 (1, 2) facing +Y; the laser at (0.9, 2.2); left is -X -> (-2.1,
    # 2.2) in REP-103, (-2.1, -2.2) in the project's world
    a = rec.scan.angles[2]
    p_laser = jax.numpy.asarray([3.0 * math.cos(a), 3.0 * math.sin(a)])
    p_base = se2.to_parent(jax.numpy.asarray(rec.scan.mount), p_laser)
    p_world = se2.to_parent(jax.numpy.asarray(rec.poses[2]), p_base)
    np.testing.assert_allclose(p_world, [-2.1, -2.2], atol=1e-5)


def test_hand_built_bag_without_tf_static_has_identity_mount(tmp_path):
    path = _hand_bag(tmp_path / "bare.bag", scans=[(1.0, *LEFT_SCAN)], odoms=[(1.0, 0, 0, 0)])
    rec = rosbag.read_bag(path)
    assert rec.scan.mount == (0.0, 0.0, 0.0)
    assert rec.meta["mount"].startswith("identity")
    assert np.argwhere(rec.grids(GRID)[0, ..., 1] > 0).tolist() == [[22, 16]]


def test_point_cloud_is_binned_by_bearing_in_the_height_band(tmp_path):
    pts = [[0.0, 3.0, 1.0],  # REP-103 left, in the band -> project bearing -90 deg
           [0.0, -2.0, 1.2],  # right -> +90 deg
           [3.0, 0.0, 0.2],  # ahead but below z_min
           [np.nan, 0.0, 1.0]]
    path = _hand_bag(tmp_path / "cloud.bag", clouds=[(1.0, pts)], scans=[(1.0, *LEFT_SCAN)],
                     odoms=[(1.0, 0.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match="2 topics.*/points.*/scan"):
        rosbag.read_bag(path)  # two scan topics: name one
    rec = rosbag.read_bag(path, scan_topic="/points", n_beams=9)  # 45 deg from -180 deg
    expect = np.full(9, np.inf, np.float32)
    expect[2], expect[6] = 3.0, 2.0
    np.testing.assert_allclose(rec.ranges[0], expect, atol=1e-6)
    assert rec.meta["scan_type"] == rosbag.POINT_CLOUD2


# --------------------------------------------------------------------------- CARMEN
FLASER_LINES = """# a comment
PARAM robot_frontlaser_offset 0.0 nohost 0
ODOM 0 0 0 0 0 0 9.9 host 9.9
FLASER 5 1.0 2.0 81.9 3.0 4.0 1.0 2.0 0.5 1.1 2.1 0.6 10.0 host 10.0
NEFF 15
FLASER 5 1.5 2.5 82.0 3.5 4.5 1.5 2.5 0.7 1.5 2.5 0.7 10.5 host 10.5
"""


@pytest.mark.parametrize("gz", [False, True])
def test_carmen_flaser_by_hand(tmp_path, gz):
    path = tmp_path / ("hand-corrected.log.gz" if gz else "hand.clf")
    if gz:
        with gzip.open(path, "wt") as f:
            f.write(FLASER_LINES)
    else:
        path.write_text(FLASER_LINES)
    rec = read(path)
    assert rec.name == "hand" and len(rec) == 2 and rec.scan.n_beams == 5
    # REP-103 bearings -90, -45, 0, 45, 90 deg (CCW) -> project 90, 45, 0, -45, -90 (CW)
    np.testing.assert_allclose(np.rad2deg(rec.scan.angles), [90, 45, 0, -45, -90], atol=1e-4)
    np.testing.assert_array_equal(rec.ranges[0], np.float32([1.0, 2.0, np.inf, 3.0, 4.0]))
    np.testing.assert_allclose(rec.poses, [[1.0, -2.0, -0.5], [1.5, -2.5, -0.7]])
    np.testing.assert_allclose(rec.times, [10.0, 10.5])
    assert rec.scan.mount == (0.0, 0.0, 0.0) and rec.scan.range_max == 81.0
    assert rec.meta["timestamps"] == "recorded" and rec.meta["message"] == "FLASER"
    assert rec.meta["skipped"] == {"NEFF": 1, "ODOM": 1, "PARAM": 1}
    # beam 0 (CARMEN -90 deg: the robot's right) at 1 m lands right of the sensor column
    cells = np.argwhere(rec.grids(GRID)[0, ..., 1] > 0)
    assert [22, 24] in cells.tolist()


def test_carmen_robotlaser1_by_hand(tmp_path):
    # robot at REP-103 (1, 1, +90 deg), laser 0.1 m ahead of it -> laser at (1, 1.1)
    lines = ("ROBOTLASER1 0 -1.5707963 3.1415927 1.5707963 8.0 0.01 0 3 1.0 8.0 2.0 0 "
             "1.0 1.1 1.5707963 1.0 1.0 1.5707963 0 0 0 0 0 20.0 host 20.0\n"
             "ROBOTLASER1 0 -1.5707963 3.1415927 1.5707963 8.0 0.01 0 3 1.5 9.0 2.5 2 5 5 "
             "2.0 1.1 1.5707963 2.0 1.0 1.5707963 0 0 0 0 0 21.0 host 21.0\n")
    path = tmp_path / "robot.log"
    path.write_text(lines)
    rec = read_carmen(path)
    assert rec.meta["message"] == "ROBOTLASER1" and rec.meta["base_frame"] == "robot"
    np.testing.assert_allclose(rec.scan.mount, (0.1, 0.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(rec.scan.angles, [math.pi / 2, 0.0, -math.pi / 2], atol=1e-6)
    assert rec.scan.range_max == 8.0
    np.testing.assert_array_equal(rec.ranges, np.float32([[1.0, np.inf, 2.0],
                                                          [1.5, np.inf, 2.5]]))
    np.testing.assert_allclose(rec.poses, [[1, -1, -math.pi / 2], [2, -1, -math.pi / 2]],
                               atol=1e-6)
    np.testing.assert_allclose(rec.times, [20.0, 21.0])


def test_shipped_carmen_logs():
    intel, campus = read(INTEL), read(CAMPUS)
    assert (intel.name, campus.name) == ("intel", "freiburg_campus")
    assert intel.ranges.shape == (910, 180) and campus.ranges.shape == (2008, 360)
    assert intel.meta["timestamps"] == "recorded"
    assert intel.meta["timestamps_repaired"] == [295, 601, 627, 725]
    assert campus.meta["timestamps"] == "scan_order"
    np.testing.assert_array_equal(campus.times, np.arange(2008.0))
    assert "Haehnel" in intel.meta["attribution"] and "Radish" in campus.meta["attribution"]
    for rec in (intel, campus):
        assert np.all(np.diff(rec.times) > 0)
        assert np.isinf(rec.ranges).any() and np.nanmax(rec.ranges[np.isfinite(rec.ranges)]) < 81
        steps = np.hypot(*rec.ego()[1:, :2].T)
        assert 0.3 < np.median(steps) < 1.5  # subsampled logs: about a metre between scans
    assert default_name("freiburg-campus-corrected.log.gz") == "freiburg_campus"


def test_shipped_bags_hold_the_first_120_intel_scans():
    ref = read(INTEL).slice(0, 120)
    for path in (DATA / "bags" / "intel_120.bag", DATA / "bags" / "intel_120_ros2"):
        assert sum(f.stat().st_size for f in ([path] if path.is_file() else path.iterdir())) < 1e6
        rec = read(path)
        assert len(rec) == 120 and rec.name == default_name(path)  # intel_120(_ros2)
        np.testing.assert_array_equal(rec.ranges, ref.ranges)
        np.testing.assert_allclose(rec.poses, ref.poses, atol=1e-12)
        np.testing.assert_allclose(rec.times, ref.times, atol=1e-9)
        assert "Haehnel" in rec.meta["attribution"]


# ------------------------------------------------------------------------ bad files
def test_unknown_topic_lists_the_topics():
    with pytest.raises(ValueError, match="unknown scan topic '/nope'") as e:
        rosbag.read_bag(DATA / "bags" / "intel_120.bag", scan_topic="/nope")
    for part in ("/scan (sensor_msgs/msg/LaserScan)", "/odom (nav_msgs/msg/Odometry)",
                 "intel_120.bag"):
        assert part in str(e.value)


@pytest.mark.parametrize("kwargs,match", [
    ({"scans": [(1.0, *LEFT_SCAN), (3.0, *LEFT_SCAN), (2.0, *LEFT_SCAN)]},
     r"not strictly increasing: scan 2 at 2\.0+ s follows scan 1 at 3\.0+ s"),
    ({"scans": [(1.0, *LEFT_SCAN), (2.0, -1.0, 0.5, [1.0, 1.0, 1.0, 1.0])]},
     "scan 1 on /scan has 4 beams, scan 0 has 3"),
    ({"scans": [(1.0, *LEFT_SCAN), (2.0, -math.pi / 2, math.pi / 3, [1.0, 1.0, 1.0])]},
     "changes the beam geometry .*angle_increment"),
    ({"scans": [(1.0, *LEFT_SCAN), (2.0, *LEFT_SCAN), (3.0, *LEFT_SCAN)],
      "odoms": [(1.0, 0, 0, 0), (2.0, 1, 0, 0)]},
     r"1 of 3 scans lie outside the time span of the odometry on /odom, \[1\.0+, 2\.0+\] s"),
])
def test_bad_bags_raise_naming_the_problem(tmp_path, kwargs, match):
    kwargs.setdefault("odoms", [(0.0, 0, 0, 0), (5.0, 1, 0, 0)])
    path = _hand_bag(tmp_path / "bad.bag", **kwargs)
    with pytest.raises(ValueError, match=match):
        rosbag.read_bag(path)


def test_truncated_files_raise_value_errors_naming_the_file(tmp_path):
    bag = tmp_path / "cut.bag"
    data = (DATA / "bags" / "intel_120.bag").read_bytes()
    bag.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.bag.*truncated or corrupt"):
        rosbag.read_bag(bag)
    db = tmp_path / "cut.db3"
    data = (DATA / "bags" / "intel_120_ros2" / "intel_120_ros2.db3").read_bytes()
    db.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="cut.db3"):
        read(db)
    log = tmp_path / "cut.log.gz"
    log.write_bytes(INTEL.read_bytes()[:100_000])
    with pytest.raises(ValueError, match="cut.log.gz.*gzip file is truncated or corrupt"):
        read(log)
    npz = tmp_path / "cut.npz"
    read(INTEL).slice(0, 50).save(npz)
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.npz.*(truncated|corrupt)"):
        read(npz)


def test_bad_carmen_lines_name_the_line(tmp_path):
    good = "FLASER 3 1 2 3 0 0 0 0 0 0 1.0 h 1.0\n"
    cases = {
        "beams.log": (good + "FLASER 4 1 2 3 4 0 0 0 0 0 0 2.0 h 2.0\n",
                      "line 2: FLASER has 4 beams, the first laser line \\(line 1\\) has 3"),
        "short.log": (good + "FLASER 3 1 2 3 0 0\n", "line 2: truncated or garbled FLASER"),
        "garbled.log": ("# c\n" + good + "FLASER 3 1 x 3 0 0 0 0 0 0 2.0 h 2.0\n",
                        "line 3: garbled FLASER ranges"),
        "none.log": ("ODOM 0 0 0 0 0 0 1 h 1\n", "no FLASER or ROBOTLASER1 lines.*ODOM"),
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=match):
            read_carmen(tmp_path / name)


def test_npz_that_is_not_a_recording_or_of_an_unknown_version(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz: not a dtrack recording"):
        Recording.load(tmp_path / "other.npz")
    np.savez(tmp_path / "future.npz", format=np.array("dtrack.recording"), version=np.array(99))
    with pytest.raises(ValueError, match="unknown recording format version 99"):
        Recording.load(tmp_path / "future.npz")
    np.savez(tmp_path / "partial.npz", format=np.array("dtrack.recording"), version=np.array(1),
             times=np.zeros(1))
    with pytest.raises(ValueError, match="lacks the entries .*'ranges'"):
        Recording.load(tmp_path / "partial.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ValueError, match="text.npz"):
        Recording.load(tmp_path / "text.npz")


def test_failed_writes_leave_nothing_half_written(tmp_path, monkeypatch):
    import dtrack.recording as recording_mod
    rec = read(INTEL).slice(0, 10)
    target = tmp_path / "rec.npz"
    rec.save(target)
    before = target.read_bytes()

    def broken(f, arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(recording_mod, "_write_npz", broken)
    with pytest.raises(OSError, match="disk full"):
        rec.slice(0, 5).save(target)
    with pytest.raises(OSError):
        rec.save(tmp_path / "new.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.npz"]
    assert target.read_bytes() == before  # the old file is untouched
    monkeypatch.undo()

    calls = []

    def odometry_fails_third(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("injected failure")
        return original(*args, **kw)

    original = rosbag._odometry_msg
    monkeypatch.setattr(rosbag, "_odometry_msg", odometry_fails_third)
    for version, out in ((1, tmp_path / "x.bag"), (2, tmp_path / "x_ros2")):
        calls.clear()
        with pytest.raises(RuntimeError, match="injected"):
            rosbag.write_bag(rec, out, version=version)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.npz"]


# -------------------------------------------------------------------- Recording type
def test_save_load_round_trip_and_validation(tmp_path):
    base = read(INTEL).slice(3, 13)
    ranges = np.array(base.ranges)
    ranges[0, :3] = [np.nan, -np.inf, np.inf]
    labels = np.full(ranges.shape, -1, np.int16)
    labels[:, 10:20] = 1
    rec = dataclasses.replace(base, ranges=ranges, labels=labels,
                              class_names=("static", "person"),
                              meta=dict(base.meta, nested={"a": [1, 2.5, None]}))
    path = rec.save(tmp_path / "r.npz")
    back = Recording.load(path)
    assert back == rec and back is not rec and back != base
    assert back.meta["first_scan"] == 3 and len(back) == 10
    assert (back.times.dtype, back.ranges.dtype, back.poses.dtype, back.labels.dtype) == (
        np.float64, np.float32, np.float64, np.int16)
    assert not back.ranges.flags.writeable
    with np.load(path) as z:
        assert str(z["format"]) == "dtrack.recording" and int(z["version"]) == 1
        assert json.loads(str(z["meta"]))["nested"] == {"a": [1, 2.5, None]}
    lab = rec.label_grids(GRID)
    assert lab.shape == (10, 45, 45) and set(np.unique(lab)) <= {-1, 1} and (lab == 1).any()
    assert read(path, name="renamed").name == "renamed"

    kw = {f.name: getattr(rec, f.name) for f in dataclasses.fields(rec)}
    bad_times = np.array(rec.times)
    bad_times[4] = bad_times[3]
    for change, match in [
        ({"times": bad_times}, r"times: must be strictly increasing; times\[4\]"),
        ({"ranges": ranges[:, :5]}, r"ranges: must have shape \(N, B\) = \(10, 180\)"),
        ({"ranges": np.zeros(ranges.shape, np.int32)}, "ranges: must be floating point"),
        ({"poses": np.full((10, 3), np.nan)}, "poses: must be finite"),
        ({"labels": labels[:5]}, "labels: must be None or have shape"),
        ({"meta": {"x": object()}}, "meta: must be JSON-able"),
    ]:
        with pytest.raises(ValueError, match=match):
            Recording(**(kw | change))


def test_ego_matches_se2_relative_and_slice():
    rec = read(CAMPUS).slice(100, 140)
    ego = rec.ego()
    assert ego.shape == (40, 3) and ego.dtype == np.float32
    np.testing.assert_array_equal(ego[0], 0.0)
    p = jax.numpy.asarray(rec.poses, jax.numpy.float32)
    expect = jax.vmap(se2.relative)(p[:-1], p[1:])
    np.testing.assert_allclose(ego[1:], expect, atol=2e-5)
    # composing the ego-motion from the first pose gives every pose back
    pose = np.asarray(rec.poses[0])
    for t in range(1, 40):
        pose = np.asarray(se2.compose(jax.numpy.asarray(pose), jax.numpy.asarray(ego[t])))
    np.testing.assert_allclose(pose[:2], rec.poses[-1, :2], atol=1e-3)
    with pytest.raises(ValueError, match="empty"):
        rec.slice(50, 60)


# ----------------------------------------------------------------- OccupancyGrid
def _occupancy_messages(path):
    from rosbags.highlevel import AnyReader
    with AnyReader([pathlib.Path(path)]) as reader:
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]


@pytest.mark.parametrize("version", [1, 2])
def test_occupancy_grid_orientation(tmp_path, version):
    grid = GridConfig(7, 9, 0.5)  # not square: a transposition cannot hide; sensor at (3, 4)
    pose = np.array([2.0, -1.0, -0.5])  # project; REP-103 (2, 1, +0.5 rad CCW)
    probs = np.zeros((2, 7, 9))
    probs[0, 1, 2] = 1.0  # x = (3 - 1) 0.5 = 1 m ahead, y = (2 - 4) 0.5 = -1 m: 1 m to the left
    probs[1] = np.arange(63).reshape(7, 9) / 100.0  # every cell its own value
    unknown = np.zeros(probs.shape, bool)
    unknown[0, 6, 8] = True
    path = rosbag.write_occupancy_bag(_bag_path(tmp_path, version, "occ"), [1.0, 2.0], probs,
                                      grid, np.stack([pose, pose]), version=version,
                                      unknown=unknown)
    msgs = _occupancy_messages(path)
    assert len(msgs) == 2 and msgs[0].header.frame_id == "odom"
    info = msgs[0].info
    assert (info.width, info.height) == (7, 9) and math.isclose(info.resolution, 0.5)
    q = info.origin.orientation
    yaw = math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z)
    assert math.isclose(yaw, 0.5, abs_tol=1e-9)  # the base yaw in REP-103

    def odom_xy(r, c):  # centre of map cell (row r, column c) in the odom frame
        mx, my = (c + 0.5) * info.resolution, (r + 0.5) * info.resolution
        o = info.origin.position
        return np.array([o.x + math.cos(yaw) * mx - math.sin(yaw) * my,
                         o.y + math.sin(yaw) * mx + math.cos(yaw) * my])

    data = np.asarray(msgs[0].data).reshape(info.height, info.width)
    assert (data == 100).sum() == 1 and (data == -1).sum() == 1 and (data == 0).sum() == 61
    r, c = np.argwhere(data == 100)[0]
    # 1 m ahead and 1 m to the left of the robot at REP-103 (2, 1) facing 0.5 rad CCW
    ahead, left = np.array([math.cos(0.5), math.sin(0.5)]), np.array([-math.sin(0.5),
                                                                       math.cos(0.5)])
    np.testing.assert_allclose(odom_xy(r, c), np.array([2.0, 1.0]) + ahead + left, atol=1e-9)
    # every cell: map cell -> our (i, j) from its value -> the same odom point both ways
    data = np.asarray(msgs[1].data).reshape(info.height, info.width)
    assert sorted(data.reshape(-1).tolist()) == list(range(63))
    for r in range(info.height):
        for c in range(info.width):
            i, j = divmod(int(data[r, c]), 9)
            xy = np.array([(3 - i) * 0.5, (j - 4) * 0.5])  # base frame, project axes
            world = np.asarray(se2.to_parent(jax.numpy.asarray(pose), jax.numpy.asarray(xy)))
            np.testing.assert_allclose(odom_xy(r, c), world * [1, -1], atol=1e-5)


def test_read_dispatch_and_names(tmp_path):
    assert default_name("intel-corrected.log.gz") == "intel"
    assert default_name("a-b.bag") == "a_b" and default_name("run-corrected.clf") == "run"
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="unknown log type"):
        read(tmp_path / "notes.txt")
    (tmp_path / "folder").mkdir()
    with pytest.raises(ValueError, match="metadata.yaml"):
        read(tmp_path / "folder")
    shutil.copytree(DATA / "bags" / "intel_120_ros2", tmp_path / "copy")
    assert read(tmp_path / "copy" / "intel_120_ros2.db3").meta["storage"] == "sqlite3"
    with pytest.raises(RecordingError):
        read(tmp_path / "folder")


def test_missing_rosbags_names_the_extra(monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # import fails as if absent
    with pytest.raises(ImportError, match=r"pip install 'predictive-sensing\[ros\]'"):
        rosbag.read_bag(DATA / "bags" / "intel_120.bag")
