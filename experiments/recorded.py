"""Deep tracking on recorded laser logs: GRU3_VO against GRU3_no_VO and the two memory baselines
(`last_observed`, `last_observed_warped`) on real robot data, through the same recorded-log path a
user's own ROS bag or CARMEN log takes (`dtrack.recording.read`).

    python -m experiments.recorded                 # 'quick': both shipped CARMEN logs
    python -m experiments.recorded smoke           # seconds; used by the tests
    python -m experiments.recorded quick --log my_run.bag --scan-topic /scan --odom-topic /odom

Each log is rasterised onto the tracker's grid, cut into sequences and split in time (train, then
validation, then test, no overlap); the models train self-supervised with the input blanked after
`shown` frames and are scored by blanked-step F1 on the test sequences. Writes
results/recorded/<preset>/metrics.json (curves `<log>/<model>`), the F1-versus-horizon figures,
TP/FP/FN sequences and one trained bundle per log and model under `bundles/` (load with
`dtrack.bundle.load`; replay with `python -m experiments.replay`).
"""
from __future__ import annotations

import json
import pathlib
import time
from dataclasses import dataclass
from typing import ClassVar

import jax
import numpy as np

from dtrack import bundle, metrics, recording
from dtrack import filter as dt
from dtrack.configs import with_features
from experiments import figures, results, tracking

EXPERIMENT = "recorded"
SHIPPED_LOGS = ("data/carmen/intel-corrected.log.gz", "data/carmen/freiburg-campus-corrected.log.gz")
MODELS = ("GRU3_VO", "GRU3_no_VO")
BASELINES = ("last_observed", "last_observed_warped")


@dataclass(frozen=True)
class Config(tracking.TrainingFields):
    preset: str = "quick"
    """Name of the preset; results go to <out>/recorded/<preset>/."""
    log: tuple[str, ...] = SHIPPED_LOGS
    """Recordings to use (repeatable): CARMEN .log(.gz), ROS 1 .bag, ROS 2 folder/.db3/.mcap or
    a dtrack recording .npz. Each is named by its file (`dtrack.recording.default_name`:
    intel-corrected.log.gz -> intel, my_run.bag -> my_run)."""
    scan_topic: str | None = None
    """ROS bags: the LaserScan or PointCloud2 topic (None: the only one there is)."""
    odom_topic: str | None = None
    """ROS bags: the nav_msgs/Odometry topic (None: the only one there is)."""
    height: int = 48
    """Grid rows (X forward, up the grid)."""
    width: int = 48
    """Grid columns (Y to the right)."""
    cell_size: float = 0.4
    """Metres per cell."""
    sensor_row: float = 35.5
    """Row of the sensor cell: the lasers of the shipped logs see the half-plane ahead, so the
    grid reaches further ahead (14.2 m) than behind (4.8 m)."""
    seq_len: int = 10
    """Frames per sequence (thesis drive: 5 shown, 5 blanked)."""
    shown: int = 5
    """Frames shown before the input is blanked."""
    train_stride: int = 1
    """Scans between the starts of consecutive training sequences (they may overlap)."""
    test_stride: int = 10
    """Scans between the starts of test sequences (= seq_len: no test frame is scored twice,
    so the 95% intervals are over independent windows)."""
    val_fraction: float = 0.1
    """Fraction of each log, after the training part, used for early stopping."""
    test_fraction: float = 0.25
    """Final fraction of each log used for testing."""
    first: int | None = None
    """Use only the first N scans of each log (None: all)."""
    features: int = 8
    """Feature maps per GRU layer (thesis: 16)."""
    kernel: int = 5
    """Kernel size of the GRU convolutions (thesis GRU3: 7)."""
    n_examples: int = 1
    """Qualitative test sequences drawn per log."""

    def __post_init__(self):
        super().__post_init__()
        tracking.require_counts(self, ("height", "width", "seq_len", "train_stride", "test_stride",
                                       "features"))
        tracking.require_shown(self)
        if not (0 < self.val_fraction < 1 and 0 < self.test_fraction < 1
                and self.val_fraction + self.test_fraction < 0.9):
            raise ValueError(f"--val-fraction and --test-fraction must be in (0, 1) and leave at "
                             f"least 10% for training, got {self.val_fraction} and "
                             f"{self.test_fraction}")
        if not (self.cell_size > 0 and np.isfinite(self.cell_size)):
            raise ValueError(f"--cell-size must be a positive number of metres, got "
                             f"{self.cell_size}")
        if not 0 <= self.sensor_row <= self.height - 1:
            raise ValueError(f"--sensor-row must be in [0, height - 1] = [0, {self.height - 1}], "
                             f"got {self.sensor_row}")
        if self.kernel % 2 == 0:
            raise ValueError(f"--kernel must be odd, got {self.kernel}")
        if not self.log:
            raise ValueError("--log needs at least one recording")
        if self.first is not None and self.first < 3 * self.seq_len:
            raise ValueError(f"--first must be >= 3 * seq_len = {3 * self.seq_len}, got "
                             f"{self.first}")

    experiment: ClassVar[str] = EXPERIMENT

    @property
    def shown_mask(self) -> np.ndarray:
        return tracking.schedule(self.seq_len, self.shown, self.seq_len - self.shown)

    @property
    def sensor_cell(self) -> tuple[float, float]:
        return (float(self.sensor_row), (self.width - 1) / 2.0)


PRESETS = {
    "smoke": ("Seconds: 120 scans of each log, a tiny model, a few steps.",
              Config(preset="smoke", first=120, height=24, width=24, cell_size=0.8,
                     sensor_row=17.5, features=4, kernel=3, steps=4, batch_size=2,
                     eval_every=2, ckpt_every=2, optimizer="adam", learning_rate=3e-3,
                     progress=False)),
    "quick": ("Default, minutes on 2 CPU cores: GRU3 with 8 maps and 5x5 kernels, Adam.",
              Config(preset="quick", steps=800, batch_size=4, optimizer="adam",
                     learning_rate=3e-3, grad_clip=1.0, eval_every=100, patience=4,
                     ckpt_every=100)),
    "paper": ("Thesis-like: GRU3 16 maps 7x7, 0.2 m cells over the same area, five runs.",
              Config(preset="paper", height=96, width=96, cell_size=0.2, sensor_row=71.5,
                     features=16, kernel=7, steps=20000, batch_size=1, runs=5)),
}


def tracker_config(cfg: Config, name: str) -> dt.TrackerConfig:
    base = dt.build(name, grid_shape=(cfg.height, cfg.width), cell_size=cfg.cell_size,
                    sensor_cell=cfg.sensor_cell)
    return with_features(base, cfg.features, cfg.kernel)


def load_log(cfg: Config, path: str) -> recording.Recording:
    options = {k: v for k, v in (("scan_topic", cfg.scan_topic), ("odom_topic", cfg.odom_topic))
               if v is not None}
    rec = recording.read(path, name=recording.default_name(path), **options)
    return rec if cfg.first is None else rec.slice(0, cfg.first)


def windows(grids: np.ndarray, ego: np.ndarray, start: int, stop: int, seq_len: int,
            stride: int) -> dict[str, np.ndarray]:
    """Sequences of `seq_len` scans starting every `stride` scans inside [start, stop), as the
    uint8 dataset dict of experiments.tracking; each sequence's first ego is the identity."""
    starts = np.arange(start, stop - seq_len + 1, stride)
    idx = starts[:, None] + np.arange(seq_len)
    seq_ego = ego[idx].astype(np.float32)
    seq_ego[:, 0] = 0.0
    return {"visibility": grids[idx, ..., 0].astype(np.uint8),
            "occupancy": grids[idx, ..., 1].astype(np.uint8), "ego": seq_ego,
            "start": starts}


def split(cfg: Config, rec: recording.Recording) -> dict[str, dict]:
    """Train / validation / test sequences of one recording, in time order without overlap."""
    n = len(rec)
    grids = np.asarray(rec.grids(tracker_config(cfg, MODELS[0]).grid))
    ego = np.asarray(rec.ego())
    n_test, n_val = int(round(cfg.test_fraction * n)), int(round(cfg.val_fraction * n))
    bounds = (0, n - n_test - n_val, n - n_test, n)
    data = {"train": windows(grids, ego, bounds[0], bounds[1], cfg.seq_len, cfg.train_stride),
            "val": windows(grids, ego, bounds[1], bounds[2], cfg.seq_len, cfg.test_stride),
            "test": windows(grids, ego, bounds[2], bounds[3], cfg.seq_len, cfg.test_stride)}
    for name, part in data.items():
        if len(part["ego"]) < 1:
            raise ValueError(f"recording {rec.name!r} ({n} scans) is too short for one {name} "
                             f"sequence of {cfg.seq_len} scans")
    return data


def baseline_probs(cfg: Config, test: dict) -> dict[str, np.ndarray]:
    return tracking.memory_baselines(test, cfg.shown_mask, cfg.cell_size, cfg.sensor_cell)


def interval_table(f1: np.ndarray, blanked: np.ndarray) -> dict:
    """Mean and 95% interval (normal approximation over sequences) of F1 at every blanked
    horizon h1, h2, ... and over all blanked steps."""
    row = {}
    for h, t in enumerate(np.nonzero(blanked)[0], start=1):
        row.update(_interval(f1[:, t], f"h{h}"))
    row.update(_interval(f1[:, blanked].mean(1), "blanked"))
    return row


def _interval(x: np.ndarray, name: str) -> dict:
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return {f"{name}_mean": float(x.mean()), f"{name}_ci95": float(half)}


def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    blanked = ~cfg.shown_mask
    curves, tables, info = {}, {"blanked_mean_f1": {}, "horizon_f1": {}, "vo_minus": {}}, {}
    for path in cfg.log:
        rec = load_log(cfg, path)
        data = split(cfg, rec)
        probs, f1s = baseline_probs(cfg, data["test"]), {}
        info[rec.name] = {"scans": len(rec), "timestamps": rec.meta.get("timestamps"),
                          "sequences": {k: len(v["ego"]) for k, v in data.items()},
                          "median_step_m": float(np.median(np.hypot(*rec.ego()[1:, :2].T))),
                          "models": {}}
        for model in MODELS:
            tcfg = tracker_config(cfg, model)
            params, runs = tracking.train_and_select(
                cfg, tcfg, data, cfg.shown_mask,
                pathlib.Path(cfg.ckpt_root) / EXPERIMENT / cfg.preset / f"{rec.name}_{model}")
            probs[model] = tracking.predict_probs(tcfg, params, data["test"], cfg.shown_mask)
            info[rec.name]["models"][model] = {"params": dt.count_params(params), "runs": runs}
            _save_bundle(cfg, tcfg, params, rec, runs, out / "bundles" / f"{rec.name}_{model}")
        for name in (*MODELS, *BASELINES):
            f1s[name] = tracking.f1_per_frame(probs[name], data["test"])
            mean, std = metrics.f1_curve(f1s[name])
            curves[f"{rec.name}/{name}"] = results.curve(mean, std, blanked)
            tables["blanked_mean_f1"].setdefault(rec.name, {})[name] = float(
                f1s[name][:, blanked].mean())
            tables["horizon_f1"][f"{rec.name}/{name}"] = interval_table(f1s[name], blanked)
        for other in ("GRU3_no_VO", *BASELINES):
            tables["vo_minus"][f"{rec.name}/{other}"] = interval_table(
                f1s["GRU3_VO"] - f1s[other], blanked)
        figures.plot_f1_curves(out / f"f1_{rec.name}.png",
                               {m: curves[f"{rec.name}/{m}"] for m in (*MODELS, *BASELINES)},
                               f"{rec.name}: F1 on {len(data['test']['ego'])} test sequences "
                               f"(mean \u00b11 std)")
        figures.plot_example_sequences(out, data["test"], probs, rec.name, cfg.shown_mask,
                                       cfg.n_examples, every=1, sensor_cell=cfg.sensor_cell)
    runtime = time.perf_counter() - t0
    seeds = [cfg.data_seed, *range(cfg.init_seed, cfg.init_seed + cfg.runs)]
    path = results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset, seeds=seeds,
                                 runtime_s=runtime, curves=curves, tables=tables, config=cfg,
                                 extra={"logs": info, "f1_convention": "per frame, visible cells"
                                        ", vs observed occupancy; frames without occupied cells "
                                        "score 0; 95% intervals: 1.96 std / sqrt(sequences)"})
    print(json.dumps(tables["blanked_mean_f1"], indent=1))
    print(f"metrics: {path}\nfigures: {sorted(str(p) for p in out.glob('*.png'))}")
    return json.loads(path.read_text())


def _save_bundle(cfg: Config, tcfg, params, rec, runs, path: pathlib.Path) -> None:
    best = tracking.best_run(runs)
    period = float(np.median(np.diff(rec.times)))
    bundle.save(path, tcfg, jax.device_get(params), step_period=period, scan=rec.scan,
                provenance={"experiment": EXPERIMENT, "preset": cfg.preset,
                            "command": results.command_line(), "recording": rec.name,
                            "timestamps": rec.meta.get("timestamps"),
                            "train_fraction": 1 - cfg.val_fraction - cfg.test_fraction,
                            "seq_len": cfg.seq_len, "shown": cfg.shown,
                            "steps_run": best["steps_run"], "best_step": best["best_step"],
                            "best_val_loss": best["best_val_loss"]})


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
