"""Recorded laser logs: one in-memory type (`Recording`), one on-disk format (a single `.npz`) and
one entry point (`read`) for every supported log (docs/recording_format.md).

A recording is a sequence of planar laser scans with the world pose of the robot's base frame at
each scan's time, everything in the project's frames (docs/conventions.md: X forward, Y right,
yaw clockwise): the readers convert from ROS REP-103 / CARMEN once, on the way in, and the
writers (dtrack.rosbag) convert back on the way out. Ranges keep ROS REP-117 semantics (`+inf`
nothing within range, `-inf` too close, NaN invalid), so no reader has to invent a "max range"
value.

    rec = read("data/carmen/intel-corrected.log.gz")     # CARMEN, ROS 1/2 bag or .npz
    x = rec.grids(GridConfig(45, 45, 0.5))               # (N, 45, 45, 2) filter input
    ego = rec.ego()                                      # (N, 3) ego-motion, ego[0] = 0
    rec.save("intel.npz"); Recording.load("intel.npz") == rec

The CARMEN and ROS readers live in dtrack.carmen and dtrack.rosbag; this module imports them only
when `read` needs them (rosbags itself is an optional extra: pip install 'predictive-sensing[ros]').
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import shutil
import tempfile
import zipfile
import zlib
from typing import Any

import jax
import numpy as np

from dtrack import scan as scan_lib
from dtrack.grid import GridConfig
from dtrack.scan import ScanConfig

__all__ = ["FORMAT", "VERSION", "RecordingError", "Recording", "read", "default_name"]

FORMAT = "dtrack.recording"
"""Value of the `format` entry of every recording file."""
VERSION = 1
"""The on-disk version this module writes and reads."""

_SCAN_KEYS = ("scan_n_beams", "scan_angle_min", "scan_angle_increment", "scan_range_min",
              "scan_range_max", "scan_mount")
_REQUIRED = ("format", "version", "name", "times", "ranges", "poses", "class_names", "meta",
             *_SCAN_KEYS)


class RecordingError(ValueError):
    """A recording or log that cannot be read or is not valid (a ValueError)."""


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True)
class Recording:
    """A planar laser log in the project's frames (docs/recording_format.md).

    Arrays are copied, cast to the dtypes below and made read-only on construction; invalid
    contents raise `RecordingError` (a ValueError) naming the field.
    """

    name: str
    """Short identifier, e.g. 'intel' (file stems by `read`)."""
    times: np.ndarray  # (N,) float64 s, strictly increasing
    """Scan time stamps, seconds, strictly increasing (see meta['timestamps'])."""
    ranges: np.ndarray  # (N, B) float32 m, REP-117 values
    """Ranges in metres; +inf = no return within range_max, -inf = too close, NaN = invalid."""
    scan: ScanConfig
    """Beam geometry, range limits and the laser's mount in the base frame (project frame)."""
    poses: np.ndarray  # (N, 3) float64, world pose of the base frame at each scan's time
    """World (odometry / map frame) pose `(x, y, yaw)` of the base frame, project convention."""
    labels: np.ndarray | None = None  # (N, B) int16 per-beam class, -1 none
    """Optional per-beam class index into `class_names`, -1 where a beam has none."""
    class_names: tuple[str, ...] = ()
    """Names of the label classes (may be empty)."""
    meta: dict = dataclasses.field(default_factory=dict)
    """JSON-able provenance: source, file, attribution, `timestamps` ('recorded' or
    'scan_order'), frames, notes of the reader."""

    def __post_init__(self):
        def fail(field, msg):
            raise RecordingError(f"Recording.{field}: {msg}")

        if not isinstance(self.name, str) or not self.name:
            fail("name", f"must be a non-empty str, got {self.name!r}")
        if not isinstance(self.scan, ScanConfig):
            fail("scan", f"must be a dtrack.scan.ScanConfig, got {type(self.scan).__name__}")
        times = np.asarray(self.times)
        if times.ndim != 1 or len(times) < 1:
            fail("times", f"must have shape (N,) with N >= 1, got shape {times.shape}")
        if not np.issubdtype(times.dtype, np.number):
            fail("times", f"must be numeric seconds, got dtype {times.dtype}")
        times = times.astype(np.float64)
        n = len(times)
        if not np.all(np.isfinite(times)):
            k = int(np.argmax(~np.isfinite(times)))
            fail("times", f"must be finite, times[{k}] = {times[k]}")
        if n > 1 and np.any(np.diff(times) <= 0):
            k = int(np.argmax(np.diff(times) <= 0)) + 1
            fail("times", f"must be strictly increasing; times[{k}] = {times[k]!r} does not "
                          f"follow times[{k - 1}] = {times[k - 1]!r}")
        ranges = np.asarray(self.ranges)
        b = self.scan.n_beams
        if ranges.shape != (n, b):
            fail("ranges", f"must have shape (N, B) = ({n}, {b}) (N from times, B = "
                           f"scan.n_beams), got {ranges.shape}")
        if not np.issubdtype(ranges.dtype, np.floating):
            fail("ranges", f"must be floating point metres (REP-117: +inf, -inf, NaN allowed), "
                           f"got dtype {ranges.dtype}")
        poses = np.asarray(self.poses)
        if poses.shape != (n, 3):
            fail("poses", f"must have shape (N, 3) = ({n}, 3), got {poses.shape}")
        if not np.issubdtype(poses.dtype, np.number) or not np.all(np.isfinite(poses)):
            bad = np.argwhere(~np.isfinite(poses.astype(np.float64)))[0] if np.issubdtype(
                poses.dtype, np.number) else None
            fail("poses", f"must be finite numbers, got dtype {poses.dtype}"
                          + (f", poses[{bad[0]}, {bad[1]}] = {poses[tuple(bad)]}"
                             if bad is not None else ""))
        labels = self.labels
        if labels is not None:
            labels = np.asarray(labels)
            if labels.shape != (n, b):
                fail("labels", f"must be None or have shape (N, B) = ({n}, {b}), got "
                               f"{labels.shape}")
            if not np.issubdtype(labels.dtype, np.integer):
                fail("labels", f"must be integers (class index, -1 none), got dtype "
                               f"{labels.dtype}")
            if labels.size and (labels.min() < -1 or labels.max() > np.iinfo(np.int16).max):
                fail("labels", f"must lie in [-1, 32767], got [{labels.min()}, {labels.max()}]")
        names = tuple(self.class_names)
        if not all(isinstance(c, str) for c in names):
            fail("class_names", f"must be a tuple of str, got {self.class_names!r}")
        if labels is not None and names and labels.size and labels.max() >= len(names):
            fail("labels", f"label {labels.max()} has no entry in class_names ({len(names)} "
                           f"names)")
        if not isinstance(self.meta, dict):
            fail("meta", f"must be a dict, got {type(self.meta).__name__}")
        try:
            json.dumps(self.meta)
        except (TypeError, ValueError) as e:
            fail("meta", f"must be JSON-able (str keys; str, number, bool, None, list, dict "
                         f"values): {e}")
        object.__setattr__(self, "times", _frozen(times))
        object.__setattr__(self, "ranges", _frozen(ranges.astype(np.float32)))
        object.__setattr__(self, "poses", _frozen(poses.astype(np.float64)))
        object.__setattr__(self, "labels", None if labels is None else
                           _frozen(labels.astype(np.int16)))
        object.__setattr__(self, "class_names", names)
        object.__setattr__(self, "meta", json.loads(json.dumps(self.meta)))

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return len(self.times)

    def __eq__(self, other) -> bool:
        if not isinstance(other, Recording):
            return NotImplemented
        if (self.name, self.scan, self.class_names, self.meta) != (
                other.name, other.scan, other.class_names, other.meta):
            return False
        if (self.labels is None) != (other.labels is None):
            return False
        same = (np.array_equal(self.times, other.times)
                and np.array_equal(self.ranges, other.ranges, equal_nan=True)
                and np.array_equal(self.poses, other.poses))
        return bool(same and (self.labels is None or np.array_equal(self.labels, other.labels)))

    __hash__ = None  # holds arrays

    @property
    def duration(self) -> float:
        """Seconds from the first to the last scan."""
        return float(self.times[-1] - self.times[0])

    @property
    def distance(self) -> float:
        """Path length of the base frame, metres (sum of the steps between scans)."""
        return float(np.sum(np.hypot(*np.diff(self.poses[:, :2], axis=0).T)))

    def __repr__(self) -> str:
        return (f"Recording({self.name!r}: {len(self)} scans x {self.scan.n_beams} beams, "
                f"{self.duration:.1f} s ({self.meta.get('timestamps', '?')}), "
                f"{self.distance:.1f} m, labels={'yes' if self.labels is not None else 'no'})")

    def slice(self, start: int | None = None, stop: int | None = None) -> "Recording":
        """Scans `start:stop` (Python slice rules) as a new Recording; `meta['first_scan']` keeps
        the index of its first scan in the original log."""
        idx = range(len(self))[slice(start, stop)]
        if len(idx) == 0:
            raise RecordingError(f"Recording.slice({start}, {stop}) of a {len(self)}-scan "
                                 f"recording is empty")
        s = slice(idx.start, idx.stop)
        meta = dict(self.meta, first_scan=int(self.meta.get("first_scan", 0)) + idx.start)
        return dataclasses.replace(
            self, times=self.times[s], ranges=self.ranges[s], poses=self.poses[s],
            labels=None if self.labels is None else self.labels[s], meta=meta)

    # ------------------------------------------------------------- derived data
    def ego(self) -> np.ndarray:
        """Ego-motion `(N, 3)` float32: `ego[0] = 0`, `ego[t] = se2.relative(poses[t-1],
        poses[t])`, the base pose at t in the base frame at t-1 (docs/conventions.md). Computed
        in float64 (world coordinates can be large) and cast at the end."""
        prev, cur = self.poses[:-1], self.poses[1:]
        d = cur[:, :2] - prev[:, :2]
        c, s = np.cos(prev[:, 2]), np.sin(prev[:, 2])
        rel = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                        _wrap(cur[:, 2] - prev[:, 2])], -1)
        return np.concatenate([np.zeros((1, 3)), rel]).astype(np.float32)

    def grids(self, grid: GridConfig) -> np.ndarray:
        """Filter input `(N, H, W, 2)` float32 (visibility, occupancy) of every scan, on a grid
        centred on the base frame (dtrack.scan.grids with `self.scan`, which holds the mount)."""
        return np.asarray(scan_lib.grids(self.scan, grid, self.ranges))

    def label_grids(self, grid: GridConfig) -> np.ndarray:
        """Per-cell class `(N, H, W)` int32 from the per-beam labels (dtrack.scan.rasterise_labels:
        the largest label among the returns a cell holds, -1 where none)."""
        if self.labels is None:
            raise RecordingError(f"Recording {self.name!r} has no labels")
        return np.asarray(_label_grids(self.scan, grid, self.ranges, self.labels))

    # ---------------------------------------------------------------- file I/O
    def save(self, path) -> pathlib.Path:
        """Writes the recording to one `.npz` file (docs/recording_format.md), atomically: a
        temporary file in the same folder is written, synced and `os.replace`d into place, so a
        failure leaves neither a partial file nor a damaged old one. Returns the path."""
        path = pathlib.Path(path)
        if path.suffix != ".npz":
            raise RecordingError(f"Recording.save: path must end in .npz, got {str(path)!r}")
        s = self.scan
        arrays = {
            "format": np.array(FORMAT), "version": np.array(VERSION, np.int64),
            "name": np.array(self.name), "times": self.times, "ranges": self.ranges,
            "poses": self.poses, "class_names": np.array(self.class_names, dtype=np.str_),
            "meta": np.array(json.dumps(self.meta, sort_keys=True)),
            "scan_n_beams": np.array(s.n_beams, np.int64),
            "scan_angle_min": np.array(s.angle_min, np.float64),
            "scan_angle_increment": np.array(s.angle_increment, np.float64),
            "scan_range_min": np.array(s.range_min, np.float64),
            "scan_range_max": np.array(s.range_max, np.float64),
            "scan_mount": np.array(s.mount, np.float64),
        }
        if self.labels is not None:
            arrays["labels"] = self.labels
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                _write_npz(f, arrays)
                f.flush()
                os.fsync(f.fileno())
        return path

    @classmethod
    def load(cls, path) -> "Recording":
        """Reads a file written by `save`. Raises RecordingError (a ValueError) naming the file
        for anything that is not a complete recording of a known version."""
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no such recording file: {str(path)!r}")
        try:
            obj = np.load(path, allow_pickle=False)
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError) as e:
            # NotImplementedError: zipfile's answer to a damaged version or flags field
            raise RecordingError(f"{path}: not a dtrack recording (.npz) file, or truncated or "
                                 f"corrupt: {e}") from e
        if not isinstance(obj, np.lib.npyio.NpzFile):
            raise RecordingError(f"{path}: not a dtrack recording: a .npy array, not an .npz "
                                 f"archive")
        try:
            with obj:
                keys = set(obj.files)
                if "format" not in keys or str(obj["format"][()]) != FORMAT:
                    got = str(obj["format"][()]) if "format" in keys else "no 'format' entry"
                    raise RecordingError(f"{path}: not a dtrack recording (format must be "
                                         f"{FORMAT!r}, got {got})")
                if "version" not in keys:
                    raise RecordingError(f"{path}: recording has no 'version' entry")
                version = int(obj["version"][()])
                if version != VERSION:
                    raise RecordingError(f"{path}: unknown recording format version {version}; "
                                         f"this dtrack reads version {VERSION}")
                missing = [k for k in _REQUIRED if k not in keys]
                if missing:
                    raise RecordingError(f"{path}: recording (version {version}) lacks the "
                                         f"entries {missing}")
                a = {k: obj[k] for k in keys}  # reads (and CRC-checks) every member
        except RecordingError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError, zlib.error,
                NotImplementedError) as e:
            raise RecordingError(f"{path}: truncated or corrupt recording file: "
                                 f"{type(e).__name__}: {e}") from e
        try:
            meta = json.loads(str(a["meta"][()]))
            scan = ScanConfig(int(a["scan_n_beams"]), float(a["scan_angle_min"]),
                              float(a["scan_angle_increment"]), float(a["scan_range_min"]),
                              float(a["scan_range_max"]),
                              tuple(float(v) for v in np.asarray(a["scan_mount"]).reshape(-1)))
            return cls(name=str(a["name"][()]), times=a["times"], ranges=a["ranges"], scan=scan,
                       poses=a["poses"], labels=a.get("labels"),
                       class_names=tuple(str(c) for c in a["class_names"].reshape(-1)),
                       meta=meta)
        except (ValueError, TypeError) as e:
            raise RecordingError(f"{path}: invalid recording: {e}") from e


def _write_npz(f, arrays: dict) -> None:
    np.savez_compressed(f, **arrays)


@contextlib.contextmanager
def atomic_path(path: pathlib.Path):
    """Yields a temporary path in a private folder beside `path`; on success it is moved onto
    `path` (a file or a folder, replacing an old one), on any failure everything is removed.
    Shared by Recording.save and the bag writers."""
    path = pathlib.Path(path)
    parent = path.parent if str(path.parent) else pathlib.Path(".")
    work = pathlib.Path(tempfile.mkdtemp(dir=parent, prefix=f".{path.name}.", suffix=".tmp"))
    try:
        tmp = work / path.name
        yield tmp
        if not tmp.exists():
            raise RecordingError(f"nothing was written for {path}")
        if tmp.is_file():
            os.chmod(tmp, 0o644)
        old = None
        if path.is_dir() and not path.is_symlink():
            old = work / ".old"
            os.replace(path, old)  # a folder cannot be replaced while it holds files
        try:
            os.replace(tmp, path)
        except BaseException:
            if old is not None:
                os.replace(old, path)
            raise
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _label_grids(cfg: ScanConfig, grid: GridConfig, ranges, labels):
    return _label_grids_jit(cfg, grid, ranges, labels)


_label_grids_jit = jax.jit(
    lambda cfg, grid, r, lab: jax.vmap(lambda a, b: scan_lib.rasterise_labels(cfg, grid, a, b))(
        r, lab), static_argnums=(0, 1))


_SUFFIXES = (".log.gz", ".clf.gz", ".log", ".clf", ".npz", ".bag", ".db3", ".mcap")


def default_name(path) -> str:
    """Recording name from a file name: known suffixes and '-corrected' stripped, '-' -> '_'
    (`intel-corrected.log.gz` -> 'intel', `freiburg-campus-corrected.log.gz` ->
    'freiburg_campus'); a ROS 2 folder gives its own name."""
    base = pathlib.Path(path).name
    for suffix in _SUFFIXES:
        if base.lower().endswith(suffix):
            base = base[: -len(suffix)]
            break
    for tag in ("-corrected", "_corrected"):
        if base.endswith(tag):
            base = base[: -len(tag)]
    return base.replace("-", "_") or "recording"


def _kind(path: pathlib.Path) -> str:
    low = path.name.lower()
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "ros2"
        raise RecordingError(f"{path}: a folder, but not a ROS 2 bag (no metadata.yaml in it)")
    if low.endswith(".npz"):
        return "npz"
    if low.endswith((".log", ".log.gz", ".clf", ".clf.gz")):
        return "carmen"
    if low.endswith(".bag"):
        return "ros1"
    if low.endswith((".db3", ".mcap")):
        return "ros2"
    raise RecordingError(f"{path}: unknown log type; read understands .npz recordings, CARMEN "
                         f".log/.clf (optionally .gz), ROS 1 .bag and ROS 2 bags (a folder with "
                         f"metadata.yaml, or a .db3 / .mcap file)")


def read(path, **options: Any) -> Recording:
    """Any supported log -> Recording, dispatching on the file:

    - `.npz`: `Recording.load` (option `name` renames it);
    - `.log`, `.log.gz`, `.clf`, `.clf.gz`: `dtrack.carmen.read_carmen(path, **options)`;
    - `.bag` (ROS 1), `.db3`, `.mcap` or a folder with `metadata.yaml` (ROS 2):
      `dtrack.rosbag.read_bag(path, **options)` (needs the `ros` extra).
    `name` defaults to `default_name(path)`.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such log: {str(path)!r}")
    kind = _kind(path)
    if kind == "npz":
        unknown = set(options) - {"name"}
        if unknown:
            raise TypeError(f"read: options {sorted(unknown)} do not apply to a .npz recording")
        rec = Recording.load(path)
        return dataclasses.replace(rec, name=options["name"]) if options.get("name") else rec
    if kind == "carmen":
        from dtrack.carmen import read_carmen
        return read_carmen(path, **options)
    from dtrack.rosbag import read_bag
    return read_bag(path, **options)

