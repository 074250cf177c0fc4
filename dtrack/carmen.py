"""CARMEN robot logs (`.log`, `.clf`, optionally gzipped) -> `dtrack.recording.Recording`.

Two laser messages are understood (the first one met decides; lines of the other are counted in
`meta['skipped']`), every other line (ODOM, PARAM, NEFF, SYNC, RAWLASER*, comments `#`) is skipped:

    FLASER n r_0 .. r_(n-1) x y theta odom_x odom_y odom_theta ipc_timestamp hostname
        logger_timestamp
    ROBOTLASER1 laser_type start_angle field_of_view angular_resolution maximum_range accuracy
        remission_mode n r_0 .. r_(n-1) m rem_0 .. rem_(m-1) laser_x laser_y laser_theta
        robot_x robot_y robot_theta laser_tv laser_rv forward_safety_dist side_safety_dist
        turn_axis timestamp hostname logger_timestamp

CARMEN is REP-103 (X forward, Y left, angles counter-clockwise, radians, metres). FLASER: beam k
is at -90 deg + k * 180 / (n - 1) deg; `x y theta` is the (scan-matched, in the "corrected" logs)
pose of the laser, so the base frame is the laser and the mount is the identity. ROBOTLASER1: beam k
is at `start_angle + k * angular_resolution`; the base frame is the robot and the mount is the
laser pose in the robot frame, when that offset is the same on every line (else the base is the
laser, as for FLASER, and `meta['base_frame']` says so). Everything is converted to the project
frame (Y right, yaw clockwise).

Ranges: a reading at or above `no_return_at` (FLASER default 81.0 m, just under the SICK's
81.83-81.91 m "no return" values; ROBOTLASER1 default its `maximum_range`) becomes `+inf`
(REP-117: nothing within range), a reading <= 0 becomes NaN (invalid); `ScanConfig.range_max` is
`no_return_at`.

Time stamps: `ipc_timestamp` (FLASER) / `timestamp` (ROBOTLASER1). When they are all equal (the
Freiburg campus log has only zeros), not finite, or go backwards at more than 5% of the steps,
the scans are sequenced by scan order with a nominal period (`nominal_period`, 1.0 s) and
`meta['timestamps'] = 'scan_order'`. Otherwise they are 'recorded'; the few stamps that do not
increase (the Intel log has 4, each < 1 s back) are moved to 1 ms after their predecessor, the
scans keep their file order, and `meta['timestamps_repaired']` lists their indices.
"""
from __future__ import annotations

import dataclasses
import gzip
import math
import pathlib
import zlib
from collections import Counter

import numpy as np

from dtrack.recording import Recording, RecordingError, default_name
from dtrack.scan import ScanConfig

__all__ = ["read_carmen", "KNOWN_LOGS"]

FLASER_NO_RETURN_AT = 81.0
"""FLASER readings at or above this many metres are "no return" (SICK LMS: ~81.83-81.91 m)."""

KNOWN_LOGS = {
    "intel": {
        "place": "Intel Research Lab, Seattle (indoor office)",
        "attribution": "Recorded by Dirk Haehnel; from the Radish robotics data set repository "
                       "(A. Howard and N. Roy, 2003, radish.sourceforge.net), scan-matched "
                       "('corrected') poses as redistributed in acschaefer/ple (data/carmen).",
    },
    "freiburg_campus": {
        "place": "University of Freiburg campus (outdoor)",
        "attribution": "Recorded by the University of Freiburg's Autonomous Intelligent Systems "
                       "lab; from the Radish robotics data set repository (A. Howard and N. Roy, "
                       "2003, radish.sourceforge.net), scan-matched ('corrected') poses as "
                       "redistributed in acschaefer/ple (data/carmen).",
    },
}
"""Provenance the reader adds to `meta` for the two logs shipped in data/carmen/."""

_MAX_BACKWARD_FRACTION = 0.05
_REPAIR_GAP = 1e-3


def _text(path: pathlib.Path) -> str:
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    try:
        if gz:
            with gzip.open(path, "rb") as f:
                data = f.read()
        else:
            data = path.read_bytes()
    except FileNotFoundError:
        raise
    except (EOFError, OSError, zlib.error) as e:
        raise RecordingError(f"{path}: cannot read the CARMEN log: the "
                             f"{'gzip ' if gz else ''}file is truncated or corrupt "
                             f"({type(e).__name__}: {e})") from e
    return data.decode("latin-1")


def _floats(tokens, what, lineno, path):
    try:
        return np.array([float(t) for t in tokens], np.float64)
    except ValueError as e:
        raise RecordingError(f"{path}: line {lineno}: garbled {what}: {e}") from None


def _times(stamps: np.ndarray, period: float):
    """(times, mode, repaired indices) for the scan stamps (module docstring)."""
    n = len(stamps)
    steps = np.diff(stamps)
    if n > 1 and np.all(np.isfinite(stamps)) and not np.all(stamps == stamps[0]) and \
            np.mean(steps <= 0) <= _MAX_BACKWARD_FRACTION:
        times = stamps.copy()
        repaired = []
        for k in range(1, n):
            if times[k] <= times[k - 1]:
                times[k] = times[k - 1] + _REPAIR_GAP
                repaired.append(k)
        return times, "recorded", repaired
    if n == 1 and np.isfinite(stamps[0]) and stamps[0] != 0:
        return stamps.copy(), "recorded", []
    return np.arange(n, dtype=np.float64) * period, "scan_order", []


def read_carmen(path, name: str | None = None, no_return_at: float | None = None, *,
                nominal_period: float = 1.0) -> Recording:
    """Reads the FLASER or ROBOTLASER1 scans of a CARMEN log (plain or gzip) into a Recording.

    Args:
      path: the log (`.log`, `.clf`, gzip detected from the content).
      name: recording name; default from the file name (`intel-corrected.log.gz` -> 'intel').
      no_return_at: readings >= this [m] are no return (+inf); default 81.0 m for FLASER, the
        line's `maximum_range` for ROBOTLASER1. Also the ScanConfig's `range_max`.
      nominal_period: seconds between scans when the log has no usable time stamps.
    Raises RecordingError (a ValueError) naming the file and line for a log without laser lines,
    a truncated or garbled line, a beam count or geometry that changes, or a truncated gzip.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such CARMEN log: {str(path)!r}")
    if not (nominal_period > 0 and math.isfinite(nominal_period)):
        raise ValueError(f"read_carmen: nominal_period must be > 0 s, got {nominal_period}")
    name = name or default_name(path)
    kind = None
    first_line = 0
    ranges, poses, stamps, geometry, mounts = [], [], [], None, []
    skipped = Counter()
    for lineno, line in enumerate(_text(path).splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        head = tok[0]
        if head not in ("FLASER", "ROBOTLASER1"):
            skipped[head] += 1
            continue
        if kind is None:
            kind, first_line = head, lineno
        elif head != kind:
            skipped[head] += 1
            continue
        if head == "FLASER":
            r, pose, stamp, geo, mount = _flaser(tok, lineno, path)
        else:
            r, pose, stamp, geo, mount = _robotlaser1(tok, lineno, path)
        if geometry is None:
            geometry = geo
        elif len(r) != geometry[0]:
            raise RecordingError(f"{path}: line {lineno}: {head} has {len(r)} beams, the first "
                                 f"laser line (line {first_line}) has {geometry[0]}")
        elif not np.allclose(geo, geometry, rtol=0, atol=1e-6):
            raise RecordingError(f"{path}: line {lineno}: {head} beam geometry (start angle, "
                                 f"resolution, maximum range) {geo[1:]} differs from the first "
                                 f"laser line's (line {first_line}) {geometry[1:]}")
        ranges.append(r)
        poses.append(pose)
        stamps.append(stamp)
        mounts.append(mount)
    if kind is None:
        raise RecordingError(f"{path}: no FLASER or ROBOTLASER1 lines: not a CARMEN laser log "
                             f"(message types seen: {dict(skipped) or 'none'})")
    n, angle_min, increment, max_range = geometry
    limit = float(no_return_at) if no_return_at is not None else (
        FLASER_NO_RETURN_AT if kind == "FLASER" else max_range)
    if not limit > 0:
        raise ValueError(f"read_carmen: no_return_at must be > 0 m, got {no_return_at}")
    r = np.stack(ranges).astype(np.float32)
    r = np.where(r >= np.float32(limit), np.float32(np.inf), r)
    r = np.where(r <= 0, np.float32(np.nan), r)

    poses = np.stack(poses)  # REP-103 world poses (robot for ROBOTLASER1, laser for FLASER)
    mounts = np.stack(mounts)
    base = "laser"
    mount_ros = (0.0, 0.0, 0.0)
    meta_notes = {}
    if kind == "ROBOTLASER1":
        spread = np.max(np.abs(mounts - mounts[0]), axis=0)
        if spread[0] <= 1e-3 and spread[1] <= 1e-3 and spread[2] <= 1e-3:
            base, mount_ros = "robot", tuple(float(v) for v in mounts[0])
        else:
            poses = np.stack([_compose(p, m) for p, m in zip(poses, mounts)])
            meta_notes["base_frame_note"] = (
                f"the laser offset in the robot frame varies by up to {spread.tolist()} "
                f"(m, m, rad) between lines, so the base frame is the laser")
    scan = ScanConfig.from_ros(int(n), angle_min, increment, 0.0, limit, mount_ros)
    scan = dataclasses.replace(scan, mount=tuple(v + 0.0 for v in scan.mount))  # no -0.0
    poses_proj = poses * np.array([1.0, -1.0, -1.0])
    poses_proj[:, 2] = (poses_proj[:, 2] + np.pi) % (2 * np.pi) - np.pi
    poses_proj += 0.0

    times, mode, repaired = _times(np.asarray(stamps, np.float64), nominal_period)
    meta = {"source": "CARMEN log", "file": path.name, "message": kind,
            "timestamps": mode, "base_frame": base, "no_return_at_m": limit,
            "skipped": dict(sorted(skipped.items()))}
    if mode == "scan_order":
        meta["nominal_period_s"] = float(nominal_period)
        meta["timestamps_note"] = ("the log's time stamps are unusable (all equal, not finite or "
                                   "not increasing); scans are sequenced by scan order with the "
                                   "nominal period")
    if repaired:
        meta["timestamps_repaired"] = repaired
        meta["timestamps_note"] = (f"{len(repaired)} stamps did not increase and were set to "
                                   f"{_REPAIR_GAP} s after their predecessor (file order kept)")
    if kind == "FLASER":
        meta["pose_note"] = "x y theta of each FLASER line: the laser's (scan-matched) pose"
    meta.update(meta_notes)
    meta.update(KNOWN_LOGS.get(name, {}))
    return Recording(name=name, times=times, ranges=r, scan=scan, poses=poses_proj, meta=meta)


def _compose(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def _flaser(tok, lineno, path):
    try:
        n = int(tok[1])
    except (IndexError, ValueError):
        raise RecordingError(f"{path}: line {lineno}: garbled FLASER line: the beam count "
                             f"{tok[1] if len(tok) > 1 else '(missing)'!r} is not an integer") \
            from None
    if n < 2:
        raise RecordingError(f"{path}: line {lineno}: FLASER with {n} beams (needs >= 2)")
    if not n + 9 <= len(tok) <= n + 11:
        raise RecordingError(f"{path}: line {lineno}: truncated or garbled FLASER line: {n} "
                             f"beams need {n + 11} fields (n, ranges, x y theta, odom x y theta, "
                             f"ipc_timestamp, hostname, logger_timestamp), got {len(tok)}")
    r = _floats(tok[2:2 + n], "FLASER ranges", lineno, path)
    rest = _floats(tok[2 + n:2 + n + 7], "FLASER pose or time stamp", lineno, path)
    if not np.all(np.isfinite(rest[:3])):
        raise RecordingError(f"{path}: line {lineno}: FLASER pose {rest[:3]} is not finite")
    geo = np.array([n, -math.pi / 2, math.pi / (n - 1), 0.0])  # no maximum range in FLASER
    return r, rest[:3], rest[6], geo, np.zeros(3)


def _robotlaser1(tok, lineno, path):
    def bad(msg):
        return RecordingError(f"{path}: line {lineno}: truncated or garbled ROBOTLASER1 line: "
                              f"{msg}")
    try:
        n = int(tok[8])
    except (IndexError, ValueError):
        raise bad("no integer num_readings in field 9") from None
    try:
        m = int(tok[9 + n])
    except (IndexError, ValueError):
        raise bad(f"no integer num_remissions after the {n} ranges") from None
    j = 10 + n + m
    if not j + 12 <= len(tok) <= j + 14:
        raise bad(f"{n} ranges and {m} remissions need {j + 14} fields, got {len(tok)}")
    head = _floats(tok[1:8], "ROBOTLASER1 laser configuration", lineno, path)
    r = _floats(tok[9:9 + n], "ROBOTLASER1 ranges", lineno, path)
    tail = _floats(tok[j:j + 12], "ROBOTLASER1 poses or time stamp", lineno, path)
    laser, robot = tail[0:3], tail[3:6]
    if not (np.all(np.isfinite(tail[:6])) and np.all(np.isfinite(head[1:5]))):
        raise RecordingError(f"{path}: line {lineno}: ROBOTLASER1 geometry or poses not finite")
    if n < 1:
        raise RecordingError(f"{path}: line {lineno}: ROBOTLASER1 with {n} readings")
    # the laser's pose in the robot frame (REP-103)
    c, s = math.cos(robot[2]), math.sin(robot[2])
    d = laser[:2] - robot[:2]
    dth = (laser[2] - robot[2] + math.pi) % (2 * math.pi) - math.pi
    mount = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], dth])
    geo = np.array([n, head[1], head[3], head[4]])  # beams, start angle, resolution, max range
    return r, robot, tail[11], geo, mount
