"""ROS 1 and ROS 2 bags <-> `dtrack.recording.Recording`, with the pure-Python `rosbags` package
(no ROS installation): `read_bag`, `write_bag` and `write_occupancy_bag` (the filter's output as
`nav_msgs/OccupancyGrid`). rosbags is an optional extra, imported only when these functions run:
pip install 'predictive-sensing[ros]'.

Frames (docs/recording_format.md): everything on disk is ROS REP-103 (X forward, Y left, yaw
counter-clockwise, quaternions), everything in a Recording is the project's (X forward, Y right,
yaw clockwise); the conversion negates Y and yaw (dtrack.se2.from_ros / to_ros), and a LaserScan's
`angle_min` / `angle_increment` are negated (dtrack.scan.ScanConfig.from_ros), so the beams keep
their order. Ranges are REP-117 both sides. Only the yaw of 3-D poses is used (planar robot).

Reading (`read_bag`):
- scans: `sensor_msgs/msg/LaserScan`, or `sensor_msgs/msg/PointCloud2` binned into a planar
  360 deg scan of `n_beams` by bearing, points with `z_min <= z <= z_max` in the cloud's frame
  (dtrack.scan.scan_from_points); time = each message's `header.stamp`;
- poses of the base frame in the odometry frame at each scan's stamp: `nav_msgs/msg/Odometry`
  (`header.frame_id` -> `child_frame_id`) interpolated linearly (yaw along the shorter arc), or
  with `use_tf` the `/tf` + `/tf_static` chain `odom_frame -> base_frame`; a scan outside the
  time span of the poses is an error, never an extrapolation;
- the laser's mount: the `/tf_static` chain `base_frame -> header.frame_id` of the scans
  (identity, with a note in `meta['mount']`, when the bag has none).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import pathlib
import types
from collections import deque

import jax
import numpy as np

from dtrack import se2
from dtrack.grid import GridConfig
from dtrack.recording import Recording, RecordingError, atomic_path, default_name
from dtrack.scan import ScanConfig, scan_from_points

__all__ = ["read_bag", "write_bag", "write_occupancy_bag", "occupancy_layout", "LASER_SCAN",
           "POINT_CLOUD2", "ODOMETRY", "TF_MESSAGE", "OCCUPANCY_GRID", "META_TOPIC"]

LASER_SCAN = "sensor_msgs/msg/LaserScan"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
STRING = "std_msgs/msg/String"
META_TOPIC = "/dtrack/meta"
"""A latched std_msgs/String that `write_bag` adds: JSON of the recording's name and meta
(provenance, attribution), merged back by `read_bag`; ignored by everything else."""

_SCAN_TYPES = (LASER_SCAN, POINT_CLOUD2)
_SPAN_TOL_NS = 1000  # 1 us: a scan this close to the end of the pose span is inside it


def _rosbags():
    """The rosbags modules, imported on first use with a clear message when absent."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as Reader1Error, Writer as Writer1
        from rosbags.rosbag2 import ReaderError as Reader2Error, StoragePlugin, Writer as Writer2
        from rosbags.typesys import Stores, get_typestore, get_types_from_msg
    except ImportError as e:
        raise ImportError("reading or writing ROS bags needs the rosbags package: "
                          "pip install 'predictive-sensing[ros]' (or pip install rosbags)") from e
    return types.SimpleNamespace(**locals())


def _ros1_typestore(rb):
    store = rb.get_typestore(rb.Stores.ROS1_NOETIC)
    if TF_MESSAGE not in store.types:  # noetic's store lacks tf2_msgs
        store.register(rb.get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                             TF_MESSAGE))
    return store


def _ros2_typestore(rb):
    return rb.get_typestore(rb.Stores.ROS2_HUMBLE)


# ---------------------------------------------------------------- SE(2) in float64, REP-103
def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _wrap(a):
    return (np.asarray(a, np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def _compose(a, b):
    """Batched `a (..., 3) o b (..., 3)` (same maths as dtrack.se2.compose), float64."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1],
                     a[..., 1] + s * b[..., 0] + c * b[..., 1],
                     _wrap(a[..., 2] + b[..., 2])], -1)


def _inverse(a):
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([-c * a[..., 0] - s * a[..., 1], s * a[..., 0] - c * a[..., 1],
                     -a[..., 2]], -1)


def _frame(f: str) -> str:
    return f.lstrip("/")


def _describe(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({ty})" for t, ty in sorted(topics.items())) or "none"


def _pick(path, topics: dict[str, str], given, kinds, what: str, hint: str = "",
          used: dict[str, str] | None = None) -> str:
    if given is not None:
        if given not in topics:
            raise RecordingError(f"{path}: unknown {what} topic {given!r}; the bag has the "
                                 f"topics {_describe(topics)}")
        if topics[given] not in kinds:
            raise RecordingError(f"{path}: {what} topic {given!r} has type {topics[given]}, "
                                 f"expected one of {list(kinds)}")
        return given
    found = [t for t, ty in (topics if used is None else used).items() if ty in kinds]
    if len(found) == 1:
        return found[0]
    why = "no topic" if not found else f"{len(found)} topics"
    raise RecordingError(f"{path}: {why} of type {' or '.join(kinds)} for the {what}; name one "
                         f"(the bag has the topics {_describe(topics)}){hint}")


def _source(path: pathlib.Path):
    """(what AnyReader opens, is ROS 2, storage) for a bag path."""
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise RecordingError(f"{path}: a folder without metadata.yaml is not a ROS 2 bag")
        return path, True, "mcap" if any(path.glob("*.mcap")) else "sqlite3"
    low = path.name.lower()
    if low.endswith(".bag"):
        return path, False, "ros1"
    if low.endswith((".db3", ".mcap")):
        if (path.parent / "metadata.yaml").is_file():
            return path.parent, True, "mcap" if low.endswith(".mcap") else "sqlite3"
        return path, True, "mcap" if low.endswith(".mcap") else "sqlite3"
    raise RecordingError(f"{path}: not a ROS bag (.bag, a ROS 2 folder, .db3 or .mcap)")


def _cloud_xyz(msg) -> np.ndarray:
    """`(N, 3)` float32 x, y, z (the message's own axes) of a PointCloud2."""
    fields = {f.name: f for f in msg.fields}
    missing = [k for k in "xyz" if k not in fields]
    if missing:
        raise RecordingError(f"PointCloud2 without the fields {missing} (has {list(fields)})")
    fmt = {7: "f4", 8: "f8"}
    bad = {k: fields[k].datatype for k in "xyz" if fields[k].datatype not in fmt}
    if bad:
        raise RecordingError(f"PointCloud2 fields {bad} are not FLOAT32 (7) or FLOAT64 (8)")
    end = ">" if msg.is_bigendian else "<"
    dt = np.dtype({"names": list("xyz"), "formats": [end + fmt[fields[k].datatype] for k in "xyz"],
                   "offsets": [fields[k].offset for k in "xyz"], "itemsize": msg.point_step})
    data = np.asarray(msg.data, np.uint8)
    rows = data[: msg.height * msg.row_step].reshape(msg.height, msg.row_step)
    pts = np.frombuffer(np.ascontiguousarray(rows[:, : msg.width * msg.point_step]).tobytes(), dt)
    return np.stack([pts["x"], pts["y"], pts["z"]], -1).astype(np.float32)


@dataclasses.dataclass
class _Collected:
    scan_ns: list = dataclasses.field(default_factory=list)
    scan_frames: list = dataclasses.field(default_factory=list)
    scan_geo: list = dataclasses.field(default_factory=list)
    scan_data: list = dataclasses.field(default_factory=list)
    odom: list = dataclasses.field(default_factory=list)  # (ns, parent, child, x, y, yaw)
    tf: list = dataclasses.field(default_factory=list)  # (ns, parent, child, x, y, yaw)
    tf_static: list = dataclasses.field(default_factory=list)
    stored_meta: dict | None = None


def _collect(rb, path, src, is2, scan_topic, odom_topic, use_tf):
    data = _Collected()
    store = _ros2_typestore(rb) if is2 else _ros1_typestore(rb)
    with rb.AnyReader([src], default_typestore=store) as reader:
        topics, counts = {}, {}
        for c in reader.connections:
            topics.setdefault(c.topic, c.msgtype)
            counts[c.topic] = counts.get(c.topic, 0) + int(getattr(c, "msgcount", 1) or 0)
        # topics without messages are listed but never picked by default
        scan_topics = {t: ty for t, ty in topics.items() if counts[t] > 0 or t == scan_topic}
        scan_topic = _pick(path, topics, scan_topic, _SCAN_TYPES, "scan", used=scan_topics)
        if not use_tf:
            hint = ("; or pass use_tf=True to take the poses from /tf"
                    if topics.get("/tf") == TF_MESSAGE else "")
            odom_topics = {t: ty for t, ty in topics.items() if counts[t] > 0 or t == odom_topic}
            odom_topic = _pick(path, topics, odom_topic, (ODOMETRY,), "odometry", hint,
                               used=odom_topics)
        elif topics.get("/tf") != TF_MESSAGE:
            raise RecordingError(f"{path}: use_tf needs a /tf topic of type {TF_MESSAGE}; the "
                                 f"bag has the topics {_describe(topics)}")
        wanted = {scan_topic, "/tf_static"} | ({"/tf"} if use_tf else {odom_topic}) | {META_TOPIC}
        expected = {"/tf_static": TF_MESSAGE, "/tf": TF_MESSAGE, META_TOPIC: STRING}
        conns = [c for c in reader.connections if c.topic in wanted
                 and c.msgtype == expected.get(c.topic, c.msgtype)]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == scan_topic:
                h = msg.header
                data.scan_ns.append(int(h.stamp.sec) * 10**9 + int(h.stamp.nanosec))
                data.scan_frames.append(_frame(h.frame_id))
                if conn.msgtype == LASER_SCAN:
                    r = np.array(msg.ranges, np.float32)
                    data.scan_geo.append((len(r), float(msg.angle_min),
                                          float(msg.angle_increment), float(msg.range_min),
                                          float(msg.range_max)))
                    data.scan_data.append(r)
                else:
                    data.scan_data.append(_cloud_xyz(msg))
            elif conn.topic in ("/tf", "/tf_static"):
                out = data.tf if conn.topic == "/tf" else data.tf_static
                for tr in msg.transforms:
                    v = tr.transform.translation
                    out.append((int(tr.header.stamp.sec) * 10**9 + int(tr.header.stamp.nanosec),
                                _frame(tr.header.frame_id), _frame(tr.child_frame_id),
                                float(v.x), float(v.y), _yaw(tr.transform.rotation)))
            elif conn.topic == META_TOPIC:
                with contextlib.suppress(ValueError, TypeError):
                    stored = json.loads(msg.data)
                    if isinstance(stored, dict):
                        data.stored_meta = stored
            else:
                h, p = msg.header, msg.pose.pose
                data.odom.append((int(h.stamp.sec) * 10**9 + int(h.stamp.nanosec),
                                  _frame(h.frame_id), _frame(msg.child_frame_id),
                                  float(p.position.x), float(p.position.y), _yaw(p.orientation)))
    return data, scan_topic, topics[scan_topic], odom_topic


class _Edges:
    """Transforms between frames: static ones (constant) and timed ones (interpolated)."""

    def __init__(self, path, dynamic, static):
        self.path = path
        self.samples: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self.static: dict[tuple[str, str], np.ndarray] = {}
        for ns, parent, child, x, y, yaw in static:
            self.static[(parent, child)] = np.array([x, y, yaw])
        grouped: dict[tuple[str, str], list] = {}
        for ns, parent, child, x, y, yaw in dynamic:
            grouped.setdefault((parent, child), []).append((ns, x, y, yaw))
        for key, rows in grouped.items():
            self.samples[key] = _series(rows)

    @property
    def frames(self) -> list[str]:
        return sorted({f for k in (*self.samples, *self.static) for f in k})

    def chain(self, source: str, target: str, static_only: bool = False):
        """[(parent, child, forward)] from `source` to `target`, or None."""
        keys = list(self.static) + ([] if static_only else list(self.samples))
        nbrs: dict[str, list] = {}
        for p, c in keys:
            nbrs.setdefault(p, []).append((c, (p, c, True)))
            nbrs.setdefault(c, []).append((p, (p, c, False)))
        prev = {source: None}
        todo = deque([source])
        while todo:
            f = todo.popleft()
            if f == target:
                steps = []
                while prev[f] is not None:
                    f, step = prev[f]
                    steps.append(step)
                return steps[::-1]
            for g, step in nbrs.get(f, []):
                if g not in prev:
                    prev[g] = (f, step)
                    todo.append(g)
        return None

    def at(self, chain, t_ns: np.ndarray, what: str) -> np.ndarray:
        """Pose `(N, 3)` of the chain's last frame in its first at the times `t_ns (N,)`."""
        out = np.zeros((len(t_ns), 3))
        for parent, child, forward in chain:
            if (parent, child) in self.static and (parent, child) not in self.samples:
                step = np.broadcast_to(self.static[(parent, child)], out.shape)
            else:
                times, poses = self.samples[(parent, child)]
                step = _interpolate(self.path, times, poses, t_ns,
                                    f"{what} (/tf {parent} -> {child})")
            out = _compose(out, step if forward else _inverse(step))
        return out


def _series(rows):
    """Sorted (ns (M,), poses (M, 3)) with repeated stamps dropped (the first kept)."""
    rows = sorted(rows, key=lambda r: r[0])
    ns = np.array([r[0] for r in rows], np.int64)
    keep = np.concatenate([[True], np.diff(ns) > 0])
    return ns[keep], np.array([r[1:] for r in rows], np.float64)[keep]


def _interpolate(path, times_ns, poses, t_ns, what):
    lo, hi = times_ns[0] - _SPAN_TOL_NS, times_ns[-1] + _SPAN_TOL_NS
    out = (t_ns < lo) | (t_ns > hi)
    if np.any(out):
        raise RecordingError(
            f"{path}: {int(out.sum())} of {len(t_ns)} scans lie outside the time span of the "
            f"{what}, [{times_ns[0] / 1e9:.6f}, {times_ns[-1] / 1e9:.6f}] s (scans span "
            f"[{t_ns[0] / 1e9:.6f}, {t_ns[-1] / 1e9:.6f}] s); poses are not extrapolated: trim "
            f"the scans (Recording.slice) or record the poses over the whole scan")
    if len(times_ns) == 1:
        return np.broadcast_to(poses[0], (len(t_ns), 3)).copy()
    t0 = times_ns[0]
    out = np.asarray(se2.interpolate((times_ns - t0) / 1e9, poses, (t_ns - t0) / 1e9), np.float64)
    # se2.interpolate wraps yaw in float32 (JAX); where a scan's stamp is a pose's stamp, the
    # pose is taken as it is, bit for bit
    k = np.clip(np.searchsorted(times_ns, t_ns), 0, len(times_ns) - 1)
    hit = times_ns[k] == t_ns
    out[hit] = poses[k[hit]]
    return out


def _scan_config(path, topic, data: _Collected, n_beams, cloud_range, mount_ros, is_cloud):
    if is_cloud:
        return ScanConfig.uniform(int(n_beams), 360.0, range_min=float(cloud_range[0]),
                                  range_max=float(cloud_range[1]))
    first = data.scan_geo[0]
    names = ("beam count", "angle_min", "angle_increment", "range_min", "range_max")
    for k, geo in enumerate(data.scan_geo):
        if geo[0] != first[0]:
            raise RecordingError(f"{path}: scan {k} on {topic} has {geo[0]} beams, scan 0 has "
                                 f"{first[0]}; a recording needs one beam geometry")
        diff = [n for n, a, b in zip(names[1:], geo[1:], first[1:]) if abs(a - b) > 1e-6]
        if diff:
            raise RecordingError(f"{path}: scan {k} on {topic} changes the beam geometry "
                                 f"({', '.join(diff)}: {geo[1:]} vs scan 0's {first[1:]})")
    try:
        return ScanConfig.from_ros(first[0], first[1], first[2], first[3], first[4], mount_ros)
    except ValueError as e:
        raise RecordingError(f"{path}: the LaserScans on {topic} have an invalid geometry: "
                             f"{e}") from e


def read_bag(path, *, scan_topic: str | None = None, odom_topic: str | None = None,
             use_tf: bool = False, base_frame: str | None = None, odom_frame: str | None = None,
             z_min: float = 0.6, z_max: float = 1.5, n_beams: int = 1441,
             name: str | None = None, cloud_range: tuple[float, float] = (0.0, 100.0)
             ) -> Recording:
    """A ROS 1 `.bag` or ROS 2 bag (folder, `.db3` or `.mcap`) -> Recording (module docstring).

    Args:
      path: the bag.
      scan_topic: LaserScan or PointCloud2 topic; default the only topic of those types.
      odom_topic: Odometry topic (without `use_tf`); default the only Odometry topic.
      use_tf: take the base poses from the /tf chain `odom_frame -> base_frame` instead.
      base_frame: robot base frame; default the Odometry's child_frame_id, with `use_tf`
        'base_link' (or 'base_footprint' when there is no base_link).
      odom_frame: the world frame of the poses; default the Odometry's frame_id, with `use_tf`
        'odom'.
      z_min, z_max: height band [m] of PointCloud2 points (cloud frame) that make the scan.
      n_beams: beams of the 360 deg scan made from a PointCloud2.
      name: recording name; default from the file name.
      cloud_range: (range_min, range_max) [m] of the scan made from a PointCloud2.
    Raises RecordingError (a ValueError) naming the file and the problem: an unknown topic (with
    the list of topics), scan stamps that do not increase, a beam count or geometry that changes,
    scans outside the time span of the poses, a truncated or corrupt bag.
    """
    rb = _rosbags()
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such bag: {str(path)!r}")
    src, is2, storage = _source(path)
    try:
        data, scan_topic, scan_type, odom_topic = _collect(rb, path, src, is2, scan_topic,
                                                           odom_topic, use_tf)
    except RecordingError:
        raise
    except Exception as e:  # rosbags raises many kinds on damaged files (its own, struct, sqlite)
        raise RecordingError(f"{path}: cannot read the bag, truncated or corrupt? "
                             f"({type(e).__name__}: {e})") from e

    if not data.scan_ns:
        raise RecordingError(f"{path}: no messages on the scan topic {scan_topic}")
    t_ns = np.array(data.scan_ns, np.int64)
    if len(t_ns) > 1 and np.any(np.diff(t_ns) <= 0):
        k = int(np.argmax(np.diff(t_ns) <= 0)) + 1
        raise RecordingError(f"{path}: the scan time stamps (header.stamp) on {scan_topic} are "
                             f"not strictly increasing: scan {k} at {t_ns[k] / 1e9:.9f} s follows "
                             f"scan {k - 1} at {t_ns[k - 1] / 1e9:.9f} s")
    laser_frame = data.scan_frames[0]
    if any(f != laser_frame for f in data.scan_frames):
        k = next(i for i, f in enumerate(data.scan_frames) if f != laser_frame)
        raise RecordingError(f"{path}: scan {k} on {scan_topic} is in frame "
                             f"{data.scan_frames[k]!r}, scan 0 in {laser_frame!r}")
    edges = _Edges(path, data.tf, data.tf_static)
    meta = {}

    # poses of the base frame in the odometry frame (REP-103) at the scan stamps
    if use_tf:
        odom_frame = odom_frame or "odom"
        if base_frame is None:
            base_frame = next((f for f in ("base_link", "base_footprint") if f in edges.frames),
                              "base_link")
        chain = edges.chain(odom_frame, base_frame)
        if chain is None:
            raise RecordingError(f"{path}: no /tf chain from {odom_frame!r} to {base_frame!r}; "
                                 f"the frames in /tf and /tf_static are {edges.frames}")
        poses_ros = edges.at(chain, t_ns, f"poses {odom_frame} -> {base_frame}")
        meta["pose_source"] = f"/tf chain {odom_frame} -> {base_frame} at each scan's stamp"
    else:
        if not data.odom:
            raise RecordingError(f"{path}: no messages on the odometry topic {odom_topic}")
        parent, child = data.odom[0][1], data.odom[0][2]
        if base_frame is not None and _frame(base_frame) != child:
            raise RecordingError(f"{path}: the odometry on {odom_topic} is of {child!r}, not of "
                                 f"base_frame {base_frame!r}; leave base_frame unset or use "
                                 f"use_tf=True")
        if odom_frame is not None and _frame(odom_frame) != parent:
            raise RecordingError(f"{path}: the odometry on {odom_topic} is in {parent!r}, not "
                                 f"in odom_frame {odom_frame!r}")
        base_frame, odom_frame = child, parent
        times, poses = _series([(r[0], *r[3:]) for r in data.odom])
        poses_ros = _interpolate(path, times, poses, t_ns, f"odometry on {odom_topic}")
        meta["pose_source"] = (f"{ODOMETRY} on {odom_topic}, interpolated at each scan's stamp")

    # the laser's mount in the base frame
    mount_ros = (0.0, 0.0, 0.0)
    if laser_frame == base_frame:
        meta["mount"] = f"identity: the scans are in the base frame {base_frame!r}"
    else:
        chain = edges.chain(base_frame, laser_frame, static_only=True)
        if chain is None:
            meta["mount"] = (f"identity: the bag has no /tf_static transform {base_frame} -> "
                             f"{laser_frame}")
        else:
            mount_ros = tuple(float(v) for v in edges.at(chain, t_ns[:1], "mount")[0])
            meta["mount"] = f"/tf_static {base_frame} -> {laser_frame}"

    is_cloud = scan_type == POINT_CLOUD2
    cfg = _scan_config(path, scan_topic, data, n_beams, cloud_range, mount_ros, is_cloud)
    if is_cloud:
        if not z_min < z_max:
            raise ValueError(f"read_bag: z_min must be < z_max, got [{z_min}, {z_max}]")
        ranges = np.stack([_bin_cloud(cfg, xyz, z_min, z_max) for xyz in data.scan_data])
        mount = tuple(float(v) + 0.0 for v in np.asarray(mount_ros) * np.array([1, -1, -1]))
        cfg = dataclasses.replace(cfg, mount=mount)
        meta["cloud"] = {"z_min": z_min, "z_max": z_max, "n_beams": int(n_beams),
                         "range": list(cloud_range)}
    else:
        ranges = np.stack(data.scan_data)
        cfg = dataclasses.replace(cfg, mount=tuple(v + 0.0 for v in cfg.mount))

    stored = data.stored_meta or {}
    stored_meta = stored.get("meta", {}) if isinstance(stored.get("meta"), dict) else {}
    out = dict(stored_meta)
    if "source" in stored_meta:
        out["converted_from"] = {k: stored_meta[k] for k in ("source", "file")
                                 if k in stored_meta}
    out.update({"source": "ROS 2 bag" if is2 else "ROS 1 bag", "file": path.name,
                "storage": storage, "scan_topic": scan_topic, "scan_type": scan_type,
                "laser_frame": laser_frame, "base_frame": base_frame, "odom_frame": odom_frame,
                "timestamps": stored_meta.get("timestamps", "recorded"), **meta})
    if not use_tf:
        out["odom_topic"] = odom_topic
    poses = poses_ros * np.array([1.0, -1.0, -1.0]) + 0.0  # se2.from_ros, in float64
    poses[:, 2] = _wrap(poses[:, 2]) + 0.0
    return Recording(name=name or default_name(path), times=t_ns / 1e9, ranges=ranges, scan=cfg,
                     poses=poses, meta=out)


def _bin_cloud(cfg: ScanConfig, xyz_ros: np.ndarray, z_min, z_max) -> np.ndarray:
    """One PointCloud2 (REP-103 axes) -> `(n_beams,)` ranges; clouds are padded to a power of
    two so that a bag of varying cloud sizes compiles only a few shapes."""
    pts = xyz_ros * np.array([1.0, -1.0, 1.0], np.float32)  # Y left -> Y right
    n = len(pts)
    size = max(1024, 1 << max(n - 1, 0).bit_length())
    padded = np.zeros((size, 3), np.float32)
    padded[:n] = pts
    valid = np.arange(size) < n
    return np.asarray(_scan_from_points_jit(cfg, padded, valid, float(z_min), float(z_max)))


_scan_from_points_jit = jax.jit(scan_from_points, static_argnums=(0, 3, 4))


# ------------------------------------------------------------------------------ writing
class _Out:
    """A bag being written: typestore, connections and serialisation for ROS 1 or 2."""

    def __init__(self, writer, store, version):
        self.writer, self.store, self.version = writer, store, version
        self.seq: dict[str, int] = {}

    def connection(self, topic, msgtype, latched=False):
        if self.version == 1:
            return self.writer.add_connection(topic, msgtype, typestore=self.store,
                                              latching=1 if latched else None)
        return self.writer.add_connection(topic, msgtype, typestore=self.store)

    def write(self, conn, ns: int, msg):
        raw = (self.store.serialize_ros1(msg, conn.msgtype) if self.version == 1 else
               self.store.serialize_cdr(msg, conn.msgtype))
        self.writer.write(conn, int(ns), raw)

    def T(self, name):
        return self.store.types[name]

    def time(self, ns: int):
        return self.T("builtin_interfaces/msg/Time")(sec=int(ns // 10**9),
                                                      nanosec=int(ns % 10**9))

    def header(self, ns: int, frame_id: str, topic: str):
        kw = {"stamp": self.time(ns), "frame_id": frame_id}
        if self.version == 1:
            kw["seq"] = self.seq.get(topic, 0)
            self.seq[topic] = kw["seq"] + 1
        return self.T("std_msgs/msg/Header")(**kw)

    def pose(self, x, y, yaw):
        return self.T("geometry_msgs/msg/Pose")(
            position=self.T("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0),
            orientation=self.quaternion(yaw))

    def quaternion(self, yaw):
        return self.T("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                      w=math.cos(yaw / 2))

    def transform(self, ns, parent, child, x, y, yaw, topic):
        T = self.T
        return T("geometry_msgs/msg/TransformStamped")(
            header=self.header(ns, parent, topic), child_frame_id=child,
            transform=T("geometry_msgs/msg/Transform")(
                translation=T("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=0.0),
                rotation=self.quaternion(yaw)))


def _check_target(path: pathlib.Path, version: int, storage: str):
    if version not in (1, 2):
        raise ValueError(f"bag version must be 1 (ROS 1 .bag) or 2 (ROS 2 folder), got "
                         f"{version!r}")
    if version == 1 and path.suffix != ".bag":
        raise ValueError(f"a ROS 1 bag's path must end in .bag, got {str(path)!r}")
    if version == 2 and path.suffix in (".bag", ".npz", ".db3", ".mcap"):
        raise ValueError(f"a ROS 2 bag is a folder; give a folder name without the "
                         f"{path.suffix} suffix, got {str(path)!r}")
    if storage not in ("sqlite3", "mcap"):
        raise ValueError(f"storage must be 'sqlite3' or 'mcap', got {storage!r}")


@contextlib.contextmanager
def _bag_writer(path: pathlib.Path, version: int, storage: str):
    """An `_Out` writing to a temporary path that is moved onto `path` only when complete."""
    rb = _rosbags()
    with atomic_path(path) as tmp:
        if version == 1:
            writer, store = rb.Writer1(tmp), _ros1_typestore(rb)
        else:
            plugin = rb.StoragePlugin.MCAP if storage == "mcap" else rb.StoragePlugin.SQLITE3
            import inspect
            accepts = inspect.signature(rb.Writer2).parameters  # keywords differ across rosbags
            kw = {k: v for k, v in (("version", 8), ("storage_plugin", plugin)) if k in accepts}
            if storage == "mcap" and "storage_plugin" not in kw:
                raise ImportError("writing MCAP needs a newer rosbags: pip install -U rosbags")
            writer, store = rb.Writer2(tmp, **kw), _ros2_typestore(rb)
        writer.open()
        try:
            yield _Out(writer, store, version)
        except BaseException:
            with contextlib.suppress(Exception):
                writer.close()
            raise
        writer.close()


def _stamps(times) -> np.ndarray:
    times = np.asarray(times, np.float64)
    if np.any(times < 0) or not np.all(np.isfinite(times)):
        raise ValueError("ROS time stamps must be finite and >= 0 s; shift the recording's "
                         f"times (they span [{times.min()}, {times.max()}])")
    return np.round(times * 1e9).astype(np.int64)


def write_bag(recording: Recording, path, *, version: int = 1, storage: str = "sqlite3",
              scan_topic: str = "/scan", odom_topic: str = "/odom", base_frame: str = "base_link",
              laser_frame: str = "laser", odom_frame: str = "odom", tf: bool = False,
              meta_topic: str | None = META_TOPIC) -> pathlib.Path:
    """Writes a Recording as a ROS bag in REP-103: one `sensor_msgs/LaserScan` (frame
    `laser_frame`) and one `nav_msgs/Odometry` (`odom_frame` -> `base_frame`, zero twist) per
    scan at the scan's stamp, a latched `/tf_static` `base_frame -> laser_frame` (the mount),
    optionally (`tf`) the same poses on `/tf`, and the recording's name and meta as JSON on
    `meta_topic` (None: not written). Labels are not written (ROS has no message for them).

    Args:
      version: 1 -> a ROS 1 `.bag` file; 2 -> a ROS 2 bag folder (metadata.yaml, version 8).
      storage: ROS 2 storage, 'sqlite3' or 'mcap'.
    The bag is written to a temporary path beside `path` and moved into place when complete
    (replacing an old one); on failure nothing is left. Times must be >= 0 s. LaserScan angles
    are float32 on the wire, so a read back ScanConfig differs from the original by < 1e-7 rad.
    Returns the path.
    """
    path = pathlib.Path(path)
    _check_target(path, version, storage)
    ns = _stamps(recording.times)
    cfg = recording.scan
    poses = recording.poses * np.array([1.0, -1.0, -1.0])  # -> REP-103
    mount = np.asarray(cfg.mount, np.float64) * np.array([1.0, -1.0, -1.0])
    a_min, a_inc = -cfg.angle_min, -cfg.angle_increment
    zeros36 = np.zeros(36, np.float64)
    with _bag_writer(path, version, storage) as out:
        T = out.T
        c_static = out.connection("/tf_static", TF_MESSAGE, latched=True)
        c_meta = out.connection(meta_topic, STRING, latched=True) if meta_topic else None
        c_odom = out.connection(odom_topic, ODOMETRY)
        c_tf = out.connection("/tf", TF_MESSAGE) if tf else None
        c_scan = out.connection(scan_topic, LASER_SCAN)
        out.write(c_static, ns[0], T(TF_MESSAGE)(transforms=[out.transform(
            ns[0], base_frame, laser_frame, *mount, "/tf_static")]))
        if c_meta is not None:
            blob = json.dumps({"format": "dtrack.recording.meta", "name": recording.name,
                               "meta": recording.meta, "class_names": list(recording.class_names)})
            out.write(c_meta, ns[0], T(STRING)(data=blob))
        vec0 = T("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0)
        period = float(np.median(np.diff(recording.times))) if len(ns) > 1 else 0.0
        for k in range(len(ns)):
            x, y, yaw = poses[k]
            odom = _odometry_msg(out, ns[k], odom_frame, base_frame, x, y, yaw, zeros36, vec0,
                                 odom_topic)
            out.write(c_odom, ns[k], odom)
            if c_tf is not None:
                out.write(c_tf, ns[k], T(TF_MESSAGE)(transforms=[out.transform(
                    ns[k], odom_frame, base_frame, x, y, yaw, "/tf")]))
            out.write(c_scan, ns[k], T(LASER_SCAN)(
                header=out.header(ns[k], laser_frame, scan_topic), angle_min=a_min,
                angle_max=a_min + (cfg.n_beams - 1) * a_inc, angle_increment=a_inc,
                time_increment=0.0, scan_time=period, range_min=cfg.range_min,
                range_max=cfg.range_max, ranges=np.asarray(recording.ranges[k], np.float32),
                intensities=np.zeros(0, np.float32)))
    return path


def _odometry_msg(out: _Out, ns, parent, child, x, y, yaw, cov, vec0, topic):
    T = out.T
    return T(ODOMETRY)(
        header=out.header(ns, parent, topic), child_frame_id=child,
        pose=T("geometry_msgs/msg/PoseWithCovariance")(pose=out.pose(x, y, yaw),
                                                        covariance=cov),
        twist=T("geometry_msgs/msg/TwistWithCovariance")(
            twist=T("geometry_msgs/msg/Twist")(linear=vec0, angular=vec0), covariance=cov))


def occupancy_layout(grid: GridConfig, pose) -> tuple[np.ndarray, float]:
    """Origin `(x, y)` (REP-103, in the odometry frame) and yaw of the OccupancyGrid of a grid
    whose base frame is at the project-convention `pose (3,)`; see `write_occupancy_bag`."""
    s = grid.cell_size
    c_i, c_j = grid.centre
    # our cell (H-1, W-1) is map cell (0, 0): its corner in the base frame, REP-103 axes
    corner = np.array([(c_i - (grid.height - 1)) * s - s / 2,
                       -((grid.width - 1) - c_j) * s - s / 2])
    x, y, yaw = float(pose[0]), -float(pose[1]), -float(pose[2])
    c, sn = math.cos(yaw), math.sin(yaw)
    origin = np.array([x + c * corner[0] - sn * corner[1], y + sn * corner[0] + c * corner[1]])
    return origin, yaw


def write_occupancy_bag(path, times, probs, grid: GridConfig, poses, *, version: int = 1,
                        storage: str = "sqlite3", topic: str = "/dtrack/occupancy",
                        frame_id: str = "odom", unknown=None) -> pathlib.Path:
    """The filter's occupancy `probs (N, H, W)` in [0, 1] as one `nav_msgs/OccupancyGrid` per
    step, in the odometry frame `frame_id`, at `times (N,)` [s].

    Values: `round(100 p)` in 0..100, -1 where the optional `unknown (N, H, W)` bool mask is set
    (nowhere without it). Orientation: the map's x axis is the grid's X (forward, up the image)
    and its y axis the robot's left (-Y, leftwards on the image), so a RViz display shows the grid
    as the robot sees it. OccupancyGrid data is row-major with x along the width, hence
    `data2d = ours[::-1, ::-1].T` (map width = H, map height = W: map cell `(r, c)` is our cell
    `(H-1-c, W-1-r)`); `info.origin` is the outer corner of our cell `(H-1, W-1)` (its centre
    minus half a cell on both map axes), expressed in the odometry frame through the base pose
    `poses[t]` (project convention, converted to REP-103), with the base yaw as orientation.
    Written like `write_bag` (temporary path, moved into place when complete). Returns the path.
    """
    path = pathlib.Path(path)
    _check_target(path, version, storage)
    probs = np.asarray(probs, np.float64)
    poses = np.asarray(poses, np.float64)
    n = len(probs)
    if probs.shape != (n, *grid.shape):
        raise ValueError(f"probs must have shape (N, H, W) = (N, {grid.height}, {grid.width}), "
                         f"got {probs.shape}")
    if poses.shape != (n, 3) or not np.all(np.isfinite(poses)):
        raise ValueError(f"poses must be finite with shape (N, 3) = ({n}, 3), got {poses.shape}")
    if not np.all((probs >= 0) & (probs <= 1)):
        raise ValueError("probs must lie in [0, 1] (no NaN)")
    values = np.rint(100.0 * probs).astype(np.int8)
    if unknown is not None:
        unknown = np.asarray(unknown, bool)
        if unknown.shape != probs.shape:
            raise ValueError(f"unknown must have the shape of probs {probs.shape}, got "
                             f"{unknown.shape}")
        values = np.where(unknown, np.int8(-1), values)
    ns = _stamps(times)
    if ns.shape != (n,):
        raise ValueError(f"times must have shape (N,) = ({n},), got {ns.shape}")
    with _bag_writer(path, version, storage) as out:
        T = out.T
        conn = out.connection(topic, OCCUPANCY_GRID)
        for k in range(n):
            origin, yaw = occupancy_layout(grid, poses[k])
            data2d = values[k][::-1, ::-1].T  # (W, H): rows = map y, columns = map x
            info = T("nav_msgs/msg/MapMetaData")(
                map_load_time=out.time(ns[k]), resolution=float(grid.cell_size),
                width=grid.height, height=grid.width, origin=out.pose(*origin, yaw))
            out.write(conn, ns[k], T(OCCUPANCY_GRID)(
                header=out.header(ns[k], frame_id, topic), info=info,
                data=np.ascontiguousarray(data2d).reshape(-1)))
    return path
