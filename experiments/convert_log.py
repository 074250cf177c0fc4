"""Convert a recorded laser log between the supported formats (docs/recording_format.md).

    python -m experiments.convert_log data/carmen/intel-corrected.log.gz intel.npz
    python -m experiments.convert_log data/carmen/intel-corrected.log.gz data/bags/intel_120.bag --first 120
    python -m experiments.convert_log my_robot.bag my_robot.npz --scan-topic /front/scan --use-tf

INPUT is anything `dtrack.recording.read` understands: a CARMEN `.log`/`.clf` (optionally `.gz`),
a ROS 1 `.bag`, a ROS 2 bag (folder, `.db3` or `.mcap`) or a recording `.npz`. OUTPUT says what
is written: `*.npz` a recording; `*.bag` a ROS 1 bag; a name without a suffix a ROS 2 bag folder
(`--storage sqlite3` or `mcap`). ROS output needs the 'ros' extra (pip install
'predictive-sensing[ros]'). Prints one summary line.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Annotated, Literal

import tyro

from dtrack import recording


@dataclasses.dataclass(frozen=True)
class Config:
    input: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="INPUT")]
    """The log to read (CARMEN, ROS 1/2 bag or .npz)."""
    output: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="OUTPUT")]
    """Where to write: *.npz (recording), *.bag (ROS 1) or a folder name (ROS 2)."""
    scan_topic: str | None = None
    """ROS input: LaserScan or PointCloud2 topic (default: the only one)."""
    odom_topic: str | None = None
    """ROS input: nav_msgs/Odometry topic (default: the only one)."""
    use_tf: bool = False
    """ROS input: poses from the /tf chain odom frame -> base frame instead of Odometry."""
    base_frame: str | None = None
    """ROS input: the robot's base frame (default: Odometry child frame, or base_link)."""
    odom_frame: str | None = None
    """ROS input: the world frame of the poses (default: Odometry frame, or odom)."""
    first: int | None = None
    """Keep only the first N scans."""
    name: str | None = None
    """Recording name (default: from the input file name)."""
    storage: Literal["sqlite3", "mcap"] = "sqlite3"
    """ROS 2 output storage."""

    def __post_init__(self):
        if self.first is not None and self.first < 1:
            raise ValueError(f"--first must be >= 1, got {self.first}")


def output_kind(path: pathlib.Path) -> str:
    """'npz', 'ros1' or 'ros2' from the output path's suffix."""
    if path.suffix == ".npz":
        return "npz"
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix == "":
        return "ros2"
    raise ValueError(f"OUTPUT {str(path)!r}: end it in .npz (recording) or .bag (ROS 1), or give "
                     f"a folder name without a suffix (ROS 2)")


def summary(rec: recording.Recording) -> str:
    return (f"{rec.name}: {len(rec)} scans x {rec.scan.n_beams} beams, {rec.duration:.1f} s "
            f"({rec.meta.get('timestamps', 'recorded')} time stamps), "
            f"{rec.distance:.1f} m travelled")


def main(cfg: Config) -> recording.Recording:
    out = pathlib.Path(cfg.output)
    kind = output_kind(out)  # before reading: a wrong suffix fails at once
    options = {k: v for k, v in (("scan_topic", cfg.scan_topic), ("odom_topic", cfg.odom_topic),
                                 ("base_frame", cfg.base_frame), ("odom_frame", cfg.odom_frame),
                                 ("name", cfg.name)) if v is not None}
    if cfg.use_tf:
        options["use_tf"] = True
    rec = recording.read(cfg.input, **options)
    if cfg.first is not None:
        rec = rec.slice(0, cfg.first)
    out.parent.mkdir(parents=True, exist_ok=True)
    if kind == "npz":
        rec.save(out)
    else:
        from dtrack import rosbag
        rosbag.write_bag(rec, out, version=1 if kind == "ros1" else 2, storage=cfg.storage)
    print(f"{summary(rec)} -> {out}")
    return rec


if __name__ == "__main__":
    main(tyro.cli(Config, prog="python -m experiments.convert_log", description=__doc__))
