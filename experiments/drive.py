"""The thesis's real-world drive (5.3.2, Fig 5.17-5.19) on a simulated drive through a real map:
SUMO traffic on the Helsinki OpenStreetMap network (sims.sumo_drive), an ego car with a 360 deg
lidar, GRU3DilConv_48 with the ego-motion warp (VO) against the same tracker without it (no_VO)
and the `last_observed_warped` baseline, overall and by the ego's speed and yaw rate.

    python -m experiments.drive           # 'quick': ~30 min on 2 CPU cores, generation included
    python -m experiments.drive smoke     # a minute; used by the tests
    python -m experiments.drive paper     # the thesis's 28 x 18 m grid at 0.2 m (GPU)

The drive is generated once (cached under ~/.cache/predictive-sensing/) and read back through
`dtrack.recording.read`, as a recorded log would be. Train, validation and test sequences come
from different map tiles, over `buffer` metres apart. Writes results/drive/<preset>/metrics.json
(curves drive/VO, drive/no_VO, drive/last_observed_warped; tables blanked_mean_f1, f1_by_speed,
f1_by_yaw_rate), fig5_17_f1.png, fig5_18_speed.png, fig5_19_yaw_rate.png, sequence_fast.png.
"""
from __future__ import annotations

import json
import pathlib
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from dtrack import baselines, metrics, recording
from dtrack import filter as dt
from dtrack.configs import with_features
from experiments import figures, results, tracking
from sims import sumo_drive

EXPERIMENT = "drive"
MODELS = {"VO": "GRU3DilConv_48_VO", "no_VO": "GRU3DilConv_48_no_VO"}
BASELINE = "last_observed_warped"


@dataclass(frozen=True)
class Config(tracking.TrainingFields):
    preset: str = "quick"
    """Name of the preset; results go to <out>/drive/<preset>/."""
    duration: float = 450.0
    """Seconds of drive recorded per ego car (10 Hz)."""
    warmup: float = 150.0
    """Seconds of traffic before the egos start, so the streets are full."""
    n_egos: int = 6
    """Ego cars driving through the same traffic at once."""
    drive_dir: str | None = None
    """Folder of the generated drive (None: the cache, keyed by the drive's parameters)."""
    height: int = 35
    """Grid rows (X forward): 35 x 0.8 m = 28 m, the thesis's length."""
    width: int = 23
    """Grid columns (Y right): 23 x 0.8 m = 18.4 m (thesis: 18 m)."""
    cell_size: float = 0.8
    """Metres per cell (thesis: 0.2)."""
    seq_len: int = 10
    """Frames per sequence (thesis: 40, with 5 shown / 5 blanked repeating)."""
    shown: int = 5
    """Frames shown, then as many blanked, repeating."""
    train_stride: int = 5
    """Frames between starts of training sequences."""
    test_stride: int = 10
    """Frames between starts of test and validation sequences (= seq_len: disjoint)."""
    features: int = 8
    """Feature maps per GRU layer (thesis: 16)."""
    kernel: int = 3
    """Kernel of the dilated GRU convolutions (thesis: 3, dilations 1, 2, 4)."""
    max_val: int = 200
    """At most this many validation sequences (evenly spaced), to bound validation time."""
    speed_bin: float = 2.0
    """Width of the speed bins, m/s (Fig 5.18)."""
    yaw_bin: float = 10.0
    """Width of the yaw-rate bins, deg/s (Fig 5.19)."""

    experiment: ClassVar[str] = EXPERIMENT

    @property
    def shown_mask(self) -> np.ndarray:
        return tracking.schedule(self.seq_len, self.shown, self.shown)

    @property
    def drive(self) -> sumo_drive.DriveConfig:
        return sumo_drive.DriveConfig(duration=self.duration, warmup=self.warmup,
                                      n_egos=self.n_egos,
                                      seed=self.data_seed, min_frames=self.seq_len)


PRESETS = {
    "smoke": ("About a minute: 60 s of drive by 4 egos, a tiny model, a few steps.",
              Config(preset="smoke", duration=60.0, warmup=30.0, n_egos=4, height=18, width=12,
                     cell_size=1.6, features=4, steps=4, batch_size=2, eval_every=2,
                     ckpt_every=2, optimizer="adam", learning_rate=3e-3, progress=False)),
    "quick": ("Default, ~30 min on 2 CPU cores: 0.8 m cells, 10-frame sequences, 8 maps.",
              Config(preset="quick", steps=600, batch_size=8, optimizer="adam",
                     learning_rate=3e-3, grad_clip=1.0, eval_every=100, patience=3,
                     ckpt_every=100)),
    "paper": ("Thesis: 140 x 90 cells of 0.2 m, 40-frame sequences, 16 maps, five runs (GPU).",
              Config(preset="paper", duration=3600.0, n_egos=6, height=140, width=90,
                     cell_size=0.2, seq_len=40, features=16, train_stride=10, test_stride=40,
                     steps=40000, batch_size=1, runs=5, max_val=400)),
}


def tracker_config(cfg: Config, name: str) -> dt.TrackerConfig:
    base = dt.build(name, grid_shape=(cfg.height, cfg.width), cell_size=cfg.cell_size)
    return with_features(base, cfg.features, cfg.kernel)


def motion(rec: recording.Recording) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and absolute yaw rate (deg/s) `(N,)` of the odometry at every frame (the
    motion since the previous frame; frame 0 takes frame 1's)."""
    ego = rec.ego().astype(np.float64)
    dt_ = np.diff(rec.times, prepend=rec.times[0] - np.median(np.diff(rec.times)))
    speed, yaw = np.hypot(ego[:, 0], ego[:, 1]) / dt_, np.degrees(np.abs(ego[:, 2])) / dt_
    speed[0], yaw[0] = speed[min(1, len(speed) - 1)], yaw[min(1, len(yaw) - 1)]
    return speed, yaw


def windows(cfg: Config, rec: recording.Recording, stride: int) -> dict[str, np.ndarray]:
    """Sequences of `seq_len` frames every `stride` frames of one recording (uint8 grids, ego
    with the identity first, and the speed and yaw rate of every frame)."""
    grids = np.asarray(rec.grids(tracker_config(cfg, MODELS["VO"]).grid))
    ego = np.asarray(rec.ego())
    speed, yaw = motion(rec)
    starts = np.arange(0, len(rec) - cfg.seq_len + 1, stride)
    idx = starts[:, None] + np.arange(cfg.seq_len)
    seq_ego = ego[idx].astype(np.float32)
    seq_ego[:, 0] = 0.0
    return {"visibility": grids[idx, ..., 0].astype(np.uint8),
            "occupancy": grids[idx, ..., 1].astype(np.uint8), "ego": seq_ego,
            "speed": speed[idx].astype(np.float32), "yaw_rate": yaw[idx].astype(np.float32)}


def load_splits(cfg: Config, paths: list[pathlib.Path]) -> dict[str, dict]:
    """Train / val / test sequences from the drive's recordings, by each one's `meta['split']`."""
    parts: dict[str, list] = {s: [] for s in sumo_drive.SPLITS}
    for path in paths:
        rec = recording.read(path)
        split = rec.meta["split"]
        stride = cfg.train_stride if split == "train" else cfg.test_stride
        if len(rec) >= cfg.seq_len:
            parts[split].append(windows(cfg, rec, stride))
    data = {"val": {}}  # no validation tiles driven: train without early stopping
    for split, ws in parts.items():
        if not ws and split == "val":
            continue
        if not ws:
            raise ValueError(f"the drive has no {split} sequence of {cfg.seq_len} frames; "
                             f"drive longer (--duration) or with more egos (--n-egos)")
        data[split] = {k: np.concatenate([w[k] for w in ws]) for k in ws[0]}
    n_val = len(data["val"].get("ego", ()))
    if n_val > cfg.max_val:
        keep = np.linspace(0, n_val - 1, cfg.max_val).astype(int)
        data["val"] = {k: v[keep] for k, v in data["val"].items()}
    return data


def binned(f1: dict[str, np.ndarray], values: np.ndarray, blanked: np.ndarray,
           width: float) -> dict[str, dict]:
    """Mean F1 of every model over the blanked frames in each bin of `values` (lower edge as
    the row key), with the number of frames of the bin."""
    v = values[:, blanked].ravel()
    bins = np.floor(v / width).astype(int)
    table = {}
    for b in np.unique(bins):
        sel = bins == b
        row = {name: float(f[:, blanked].ravel()[sel].mean()) for name, f in f1.items()}
        row["frames"] = int(sel.sum())
        table[f"{b * width:g}"] = row
    return table


def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    folder = pathlib.Path(cfg.drive_dir) if cfg.drive_dir else None
    paths, drive_record = sumo_drive.generate(cfg.drive, folder)
    t_gen = time.perf_counter() - t0
    data = load_splits(cfg, paths)
    blanked = ~cfg.shown_mask
    obs = tracking.observations(data["test"], cfg.shown_mask)
    grid = tracker_config(cfg, MODELS["VO"]).grid
    probs = {BASELINE: np.stack([baselines.last_observed_warped(o, e, cell_size=cfg.cell_size,
                                                                sensor_cell=grid.centre)
                                 for o, e in zip(obs, data["test"]["ego"])])}
    info = {"sequences": {k: len(v.get("ego", ())) for k, v in data.items()}, "models": {},
            "generation_s": t_gen}
    for short, name in MODELS.items():
        tcfg = tracker_config(cfg, name)
        t = time.perf_counter()
        params, runs = tracking.train_and_select(
            cfg, tcfg, data, cfg.shown_mask,
            pathlib.Path(cfg.ckpt_root) / EXPERIMENT / cfg.preset / short)
        probs[short] = tracking.predict_probs(tcfg, params, data["test"], cfg.shown_mask)
        info["models"][short] = {"architecture": name, "params": dt.count_params(params),
                                 "runs": runs, "train_s": time.perf_counter() - t}
    f1 = {name: tracking.f1_per_frame(p, data["test"]) for name, p in probs.items()}
    curves = {f"drive/{name}": results.curve(*metrics.f1_curve(f), blanked)
              for name, f in f1.items()}
    keys = {"VO": "vo", "no_VO": "no_vo", BASELINE: BASELINE}
    short_f1 = {keys[k]: v for k, v in f1.items()}
    tables = {
        "blanked_mean_f1": {"drive": {k: float(v[:, blanked].mean()) for k, v in short_f1.items()}},
        "blanked_f1_std": {"drive": {k: float(v[:, blanked].std()) for k, v in short_f1.items()}},
        "f1_by_speed": binned(short_f1, data["test"]["speed"], blanked, cfg.speed_bin),
        "f1_by_yaw_rate": binned(short_f1, data["test"]["yaw_rate"], blanked, cfg.yaw_bin)}
    _figures(cfg, out, curves, tables, data["test"], probs)
    seeds = [cfg.data_seed, *range(cfg.init_seed, cfg.init_seed + cfg.runs)]
    path = results.write_metrics(
        out, experiment=EXPERIMENT, preset=cfg.preset, seeds=seeds,
        runtime_s=time.perf_counter() - t0, curves=curves, tables=tables, config=cfg,
        extra={"drive": {k: v for k, v in drive_record.items() if k != "recordings"},
               "info": info, "f1_convention": "per frame, visible cells, vs observed occupancy;"
               " speed and yaw rate of the odometry at the scored frame"})
    print(json.dumps({k: tables[k] for k in ("blanked_mean_f1", "blanked_f1_std")}, indent=1))
    print(f"metrics: {path}")
    return json.loads(path.read_text())


def _figures(cfg: Config, out: pathlib.Path, curves: dict, tables: dict, test: dict,
             probs: dict) -> None:
    figures.plot_f1_curves(out / "fig5_17_f1.png", curves,
                           f"Drive: F1 on {len(test['ego'])} test sequences (mean \u00b11 std)")
    for table, unit, name, width in (
            ("f1_by_speed", "speed [m/s]", "fig5_18_speed.png", cfg.speed_bin),
            ("f1_by_yaw_rate", "|yaw rate| [deg/s]", "fig5_19_yaw_rate.png", cfg.yaw_bin)):
        _plot_bins(out / name, tables[table], unit, width)
    k = int(np.argmax(test["speed"].mean(1)))  # the fastest test sequence
    vis, occ = test["visibility"][k].astype(np.float32), test["occupancy"][k].astype(np.float32)
    outcomes = {m: np.asarray(metrics.tp_fp_fn_image(p[k], occ, vis)) for m, p in probs.items()}
    figures.plot_sequence(out / "sequence_fast.png", visibility=vis, occupancy=occ,
                          shown=cfg.shown_mask, outcomes=outcomes, ego=test["ego"][k],
                          title=f"test sequence {k} at {test['speed'][k].mean():.1f} m/s: input, "
                                f"then TP/FP/FN per model", every=1)


def _plot_bins(path: pathlib.Path, table: dict, unit: str, width: float) -> None:
    """Fig 5.18 / 5.19: blanked-step F1 of each model per bin (at the bin's centre), and the
    number of blanked test frames in each bin below."""
    import matplotlib.pyplot as plt

    edges = [float(e) for e in table]
    centres = [e + width / 2 for e in edges]
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(6, 5), sharex=True,
                                 gridspec_kw={"height_ratios": [3, 1]})
    for col in ("vo", "no_vo", BASELINE):
        ax.plot(centres, [table[e][col] for e in table], marker="o", label=col)
    ax.set_ylabel("blanked-step F1")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    bx.bar(centres, [table[e]["frames"] for e in table], width=0.8 * width, color="0.6")
    bx.set_ylabel("frames")
    bx.set_xlabel(unit)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
