"""Run a trained tracker bundle over a recording and write what it predicts: the occupancy of
every step (npz), a GIF of the input beside the prediction with the blanked spans marked, and
optionally a ROS bag of `nav_msgs/OccupancyGrid` messages in the odometry frame.

    python -m experiments.replay --bundle results/recorded/quick/bundles/intel_GRU3_VO \\
        --log data/carmen/intel-corrected.log.gz --out results/replay/intel --frames 120

The input follows a repeating schedule (`--shown` scans seen, then `--blanked` scans predicted
with no input), so the GIF shows both filtering and prediction; `--blanked 0` only filters.
"""
from __future__ import annotations

import dataclasses
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402
from matplotlib import animation  # noqa: E402

from dtrack import bundle, metrics, recording  # noqa: E402
from dtrack import filter as dt  # noqa: E402
from experiments import tracking  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Config:
    bundle: str
    """Folder of a trained tracker bundle (dtrack.bundle.save)."""
    log: str
    """Recording to replay: CARMEN .log(.gz), ROS 1 .bag, ROS 2 folder/.db3/.mcap or .npz."""
    out: str = "results/replay"
    """Output folder: predictions.npz, replay.gif (and occupancy.bag with --bag)."""
    start: int = 0
    """First scan replayed."""
    frames: int | None = 200
    """Scans replayed (None: to the end)."""
    shown: int = 5
    """Scans shown in each period of the schedule."""
    blanked: int = 5
    """Scans predicted without input after each shown span (0: filter only)."""
    scan_topic: str | None = None
    """ROS bags: the LaserScan or PointCloud2 topic."""
    odom_topic: str | None = None
    """ROS bags: the nav_msgs/Odometry topic."""
    gif: bool = True
    """Write replay.gif."""
    fps: float = 4.0
    """Frames per second of the GIF."""
    bag: bool = False
    """Also write occupancy.bag (ROS 1; needs the 'ros' extra)."""

    def __post_init__(self):
        if self.start < 0:
            raise ValueError(f"--start must be >= 0, got {self.start}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"--frames must be >= 1 or None, got {self.frames}")
        if self.shown < 1 or self.blanked < 0:
            raise ValueError(f"--shown must be >= 1 and --blanked >= 0, got {self.shown} and "
                             f"{self.blanked}")
        if not self.fps > 0:
            raise ValueError(f"--fps must be > 0, got {self.fps}")


def replay(cfg: Config) -> dict:
    """Filter the recording with the bundle; returns the arrays written to predictions.npz."""
    trained = bundle.load(cfg.bundle)
    options = {k: v for k, v in (("scan_topic", cfg.scan_topic), ("odom_topic", cfg.odom_topic))
               if v is not None}
    rec = recording.read(cfg.log, **options)
    stop = len(rec) if cfg.frames is None else min(len(rec), cfg.start + cfg.frames)
    if cfg.start >= stop:
        raise ValueError(f"--start {cfg.start} is past the end of {cfg.log} ({len(rec)} scans)")
    rec = rec.slice(cfg.start, stop)
    grids = np.asarray(rec.grids(trained.cfg.grid), np.float32)
    ego = np.asarray(rec.ego(), np.float32)
    ego[0] = 0.0
    shown = tracking.schedule(len(rec), cfg.shown, cfg.blanked)
    probs, _ = dt.run(trained.cfg, trained.params, dt.blank_inputs(grids, shown),
                      ego if trained.cfg.ego_warp else None)
    probs = np.asarray(probs)
    f1 = np.asarray(metrics.frame_scores(probs, grids[..., 1], grids[..., 0]).f1)
    return {"probs": probs, "visibility": grids[..., 0], "occupancy": grids[..., 1],
            "shown": shown, "times": rec.times, "poses": rec.poses, "f1": f1,
            "scan_index": np.arange(cfg.start, stop)}


def write_gif(path: pathlib.Path, out: dict, fps: float, sensor_cell) -> None:
    """Input (grey unobserved, white free, black return; 'no input' when blanked) beside the
    predicted occupancy probability, one frame per scan."""
    fig, (ax_in, ax_p) = plt.subplots(1, 2, figsize=(6.4, 3.6))
    vis, occ, probs, shown = out["visibility"], out["occupancy"], out["probs"], out["shown"]
    image = np.where(occ > 0.5, 0.0, np.where(vis > 0.5, 1.0, 0.75))
    im_in = ax_in.imshow(image[0], cmap="gray", vmin=0, vmax=1)
    im_p = ax_p.imshow(probs[0], cmap="magma", vmin=0, vmax=1)
    for ax in (ax_in, ax_p):
        ax.plot([sensor_cell[1]], [sensor_cell[0]], marker="^", color="orange", ms=5)
        ax.set_xticks([])
        ax.set_yticks([])
    ax_p.set_title("predicted occupancy")
    title = fig.suptitle("")

    def draw(t):
        im_in.set_data(image[t] if shown[t] else np.full(image[t].shape, 0.5))
        im_p.set_data(probs[t])
        ax_in.set_title("input" if shown[t] else "BLANKED: no input", color="k" if shown[t]
                        else "red")
        title.set_text(f"scan {out['scan_index'][t]}  F1 {out['f1'][t]:.2f}")
        return im_in, im_p, title

    anim = animation.FuncAnimation(fig, draw, frames=len(shown), blit=False)
    anim.save(path, writer=animation.PillowWriter(fps=fps), dpi=80)
    plt.close(fig)


def main(cfg: Config) -> pathlib.Path:
    out_dir = pathlib.Path(cfg.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = replay(cfg)
    trained = bundle.load(cfg.bundle)
    np.savez_compressed(out_dir / "predictions.npz", **out)
    if cfg.gif:
        write_gif(out_dir / "replay.gif", out, cfg.fps, trained.cfg.grid.centre)
    if cfg.bag:
        from dtrack import rosbag
        rosbag.write_occupancy_bag(out_dir / "occupancy.bag", out["times"], out["probs"],
                                   trained.cfg.grid, out["poses"])
    blanked = ~out["shown"]
    summary = f"mean F1 shown {out['f1'][out['shown']].mean():.3f}"
    if blanked.any():
        summary += f", blanked {out['f1'][blanked].mean():.3f}"
    print(f"{len(out['shown'])} scans replayed, {summary}; wrote {sorted(p.name for p in out_dir.iterdir())} to {out_dir}")
    return out_dir


if __name__ == "__main__":
    main(tyro.cli(Config, prog="python -m experiments.replay", description=__doc__))
