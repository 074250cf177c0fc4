"""Chapter 6: tracking in context. Baseline, Static Biases, Dynamic Biases and Dynamic Kernels
(thesis Table 6.2) trained on the RoadLayouts simulator and scored on unseen test layouts and on
fresh sequences of the training layouts. Reproduces Fig 6.15/6.16 (F1 mean +-1 std per step, 3
shown / 17 blanked), the Static Biases overfitting of Fig 6.18 (test versus train layouts) and
qualitative TP/FP/FN sequences over the layout (Fig 6.10, 6.11).

    python -m experiments.road_layout            # 'quick' preset (about 30 min on 2 CPU cores)
    python -m experiments.road_layout smoke      # seconds; used by the tests
    python -m experiments.road_layout paper      # thesis scale (GPU advised)
    python -m experiments.road_layout quick --steps 400 --runs 3   # override any field

`quick` differs from `paper` (the thesis) in: one run per model instead of three, 20-frame
sequences (one 3 shown / 17 blanked period, the span the thesis plots) instead of 40 (two
periods), 408 / 128 train / test sequences instead of 2040 / 400, Adam 5e-3 with batch 1 for 500
steps instead of Adagrad 0.01 with batch 1 to convergence. Models, grid, simulator and schedule
are the thesis's. Both layout sources (RoadLayouts and the Helsinki OSM stand-in) and all four
models run in one command, two models at a time (`--jobs`).

Writes results/road_layout/<preset>/metrics.json (docs/results_format.md; curves
`{roadlayouts,osm}_{test,train}/<model>`, tables `blanked_mean_f1`, `epochs_to_converge`) and
the figures beside it. Training resumes from the orbax checkpoints under
`checkpoints/road_layout/<preset>/`.
"""
from __future__ import annotations

import functools
import json
import pathlib
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from dtrack import filter as dt
from dtrack import metrics
from dtrack.configs import CONTEXT_NAMES, with_features
from experiments import figures, results, tracking
from sims import datasets
from sims import road_layouts as rl

EXPERIMENT = "road_layout"


@dataclass(frozen=True)
class Config(tracking.TrainingFields):
    preset: str = "quick"
    """Name of the preset; results go to <out>/road_layout/<preset>/."""
    models: tuple[str, ...] = CONTEXT_NAMES
    """Chapter 6 trackers (thesis Table 6.2)."""
    runs: int = 3
    """Independent initialisations per model (thesis: 3); the best validation loss is scored."""
    n_train: int = 2040
    """Training sequences, spread equally over the 17 training layouts (thesis: 2040)."""
    n_val: int = 170
    """Validation sequences on the training layouts (early stopping)."""
    n_test: int = 400
    """Test sequences on the 8 unseen test layouts (thesis: 400)."""
    n_train_eval: int = 170
    """Fresh sequences on the training layouts, scored like the test set (overfitting check)."""
    seq_len: int = 40
    """Frames per sequence (thesis: 40)."""
    shown: int = 3
    """Frames shown at the start of every period (thesis: 3)."""
    blanked: int = 17
    """Frames blanked after them (thesis: 17; two periods per 40 frames)."""
    features: int = 9
    """GRU maps per layer (thesis: 9)."""
    kernel: int = 5
    """Kernel of the GRU convolutions (thesis: 5)."""
    steps: int = 40000
    """Maximum optimiser steps per run."""
    eval_every: int = 1000
    """Steps between validation passes."""
    ckpt_every: int = 1000
    """Steps between orbax checkpoints."""
    layouts: tuple[str, ...] = ("roadlayouts", "osm")
    """Layout sources: 'roadlayouts' (thesis 6.3.1) and 'osm' (Helsinki OpenStreetMap, the
    stand-in for GoogleStreetMaps and Oxford OSM; needs the optional pyrosm)."""
    osm_shown: int = 3
    """OSM: frames shown per period (thesis: 3)."""
    osm_blanked: int = 7
    """OSM: frames blanked per period (thesis: 7; four periods per 40 frames)."""
    osm_border: int = 5
    """OSM: cells of the grid border kept visible while blanked (thesis: 5)."""
    osm_layers: int = 3
    """OSM: GRU layers (thesis: 3)."""
    osm_n_train: int = 6684
    """OSM training sequences (thesis: 6684)."""
    osm_n_val: int = 300
    """OSM validation sequences (training segments)."""
    osm_n_test: int = 1671
    """OSM test sequences on the test tiles (thesis: 1671)."""
    osm_n_train_eval: int = 300
    """OSM fresh sequences on training segments, scored like the test set."""
    examples: tuple[str, ...] = ("test_6", "test_2", "test_1")
    """Test layouts of the qualitative figures (staircase of turns, hairpin, 45 deg bend)."""

    def __post_init__(self):
        super().__post_init__()
        tracking.require_counts(self, ("n_train", "n_val", "n_test", "n_train_eval", "features",
                                       "shown", "blanked"))
        if self.seq_len < self.shown + self.blanked:
            raise ValueError(f"--seq-len must hold one period, >= {self.shown + self.blanked}")
        if "osm" in self.layouts:
            tracking.require_examples("--osm-n-train", self.osm_n_train, self.batch_size)
        if self.kernel % 2 == 0:
            raise ValueError(f"--kernel must be odd, got {self.kernel}")
        unknown = set(self.models) - set(CONTEXT_NAMES)
        if unknown:
            raise ValueError(f"--models has unknown names {sorted(unknown)}; known: "
                             f"{CONTEXT_NAMES}")
        if not self.layouts or set(self.layouts) - {"roadlayouts", "osm"}:
            raise ValueError(f"--layouts must be a non-empty subset of (roadlayouts, osm), got "
                             f"{self.layouts}")
        bad = set(self.examples) - {n for n in rl.LAYOUT_NAMES if n.startswith("test")}
        if bad:
            raise ValueError(f"--examples must name test layouts, got {sorted(bad)}")

    experiment: ClassVar[str] = EXPERIMENT

    @property
    def shown_mask(self) -> np.ndarray:
        return tracking.schedule(self.seq_len, self.shown, self.blanked)

    @property
    def sim(self) -> rl.RoadLayoutsConfig:
        return rl.RoadLayoutsConfig(seq_len=self.seq_len)


_QUICK_OSM = dict(osm_n_train=400, osm_n_val=30, osm_n_test=100, osm_n_train_eval=60)
PRESETS = {
    "smoke": ("Seconds: tiny data and model, checks the whole pipeline.",
              Config(preset="smoke", layouts=("roadlayouts",), runs=1, n_train=6, n_val=2,
                     n_test=4, n_train_eval=4, seq_len=6, shown=2, blanked=4, osm_shown=2,
                     osm_blanked=1, osm_n_train=4, osm_n_val=2, osm_n_test=4,
                     osm_n_train_eval=4, osm_layers=1, features=2, kernel=3, steps=2,
                     batch_size=2, eval_every=2, ckpt_every=2, examples=("test_0",),
                     progress=False)),
    "quick": ("Default, about 30 min on 2 CPU cores: RoadLayouts and OSM, one run per model, "
              "20-frame sequences, Adam, 500 steps, two models at a time.",
              Config(preset="quick", runs=1, n_train=408, n_val=34,
                     n_test=128, n_train_eval=102, seq_len=20, steps=500, batch_size=1,
                     optimizer="adam", learning_rate=5e-3, grad_clip=1.0, eval_every=100,
                     patience=4, ckpt_every=100, jobs=2, **_QUICK_OSM)),
    "paper": ("Thesis scale: 2040/400 RoadLayouts and 6684/1671 OSM sequences of 40 frames, "
              "3 runs, Adagrad 0.01, batch 1.",
              Config(preset="paper")),
}


@dataclass(frozen=True)
class Layouts:
    """One layout source (RoadLayouts or OSM) as the experiment sees it."""

    name: str
    grid_shape: tuple[int, int]
    cell_size: float
    layout_channels: int
    layers: int
    shown: np.ndarray  # (T,) bool
    keep: np.ndarray | None  # (T, H, W) bool: cells kept visible while blanked
    sample: object  # (keys (B, 2), ids (B,)) -> sims Sequence
    dataset: object  # (seed, split, n) -> (keys, ids)
    counts: dict  # split -> number of sequences
    sensor: tuple[float, float]


def layouts_of(cfg: Config, name: str) -> Layouts:
    if name == "roadlayouts":
        sim, params = cfg.sim, rl.RoadLayoutsParams()
        return Layouts(name, sim.grid.shape, sim.grid.cell_size, 2, 2, cfg.shown_mask, None,
                       lambda k, i: rl.sample_batch(k, i, sim, params),
                       lambda seed, split, n: rl.dataset(seed, split, n, sim),
                       {"train": cfg.n_train, "val": cfg.n_val, "train_eval": cfg.n_train_eval,
                        "test": cfg.n_test}, sim.grid.centre)
    from sims import osm  # needs the optional pyrosm (pip install -e '.[osm]')

    sim, params = osm.OsmConfig(seq_len=cfg.seq_len), osm.OsmParams()
    h, w = sim.grid.shape
    shown = tracking.schedule(cfg.seq_len, cfg.osm_shown, cfg.osm_blanked)
    border = np.ones((h, w), bool)
    border[cfg.osm_border:h - cfg.osm_border, cfg.osm_border:w - cfg.osm_border] = False
    return Layouts(name, sim.grid.shape, sim.cell_size, len(osm.LAYOUT_CHANNELS), cfg.osm_layers,
                   shown, np.broadcast_to(border, (cfg.seq_len, h, w)),
                   lambda k, i: osm.sample_batch(k, i, sim, params),
                   lambda seed, split, n: osm.dataset(seed, split, n, sim),
                   {"train": cfg.osm_n_train, "val": cfg.osm_n_val,
                    "train_eval": cfg.osm_n_train_eval, "test": cfg.osm_n_test}, sim.grid.centre)


def tracker_config(cfg: Config, name: str, lay: Layouts) -> dt.TrackerConfig:
    base = dt.build(name, grid_shape=lay.grid_shape, cell_size=lay.cell_size)
    layers = tuple(base.layers[0] for _ in range(lay.layers))
    extra = {"layout_channels": lay.layout_channels} if base.dynamic != "none" else {}
    return with_features(base.replace(layers=layers, **extra), cfg.features, cfg.kernel)


def make_datasets(cfg: Config, lay: Layouts, chunk: int = 32) -> dict[str, dict]:
    """train / val / train_eval sequences on the training layouts (consecutive, disjoint keys)
    and test sequences on the test layouts, as compact host arrays (`datasets.materialise`
    always runs the simulator on `chunk` sequences, so it compiles once)."""

    def split(name, n):
        keys, ids = lay.dataset(cfg.data_seed, name, n)
        return datasets.materialise(lay.sample, keys, np.asarray(ids), chunk=chunk)

    c = lay.counts
    fit = split("train", c["train"] + c["val"] + c["train_eval"])
    cuts = np.cumsum([c["train"], c["val"]])
    parts = {k: {f: v[lo:hi] for f, v in fit.items()}
             for k, lo, hi in (("train", 0, cuts[0]), ("val", cuts[0], cuts[1]),
                               ("train_eval", cuts[1], None))}
    return {**parts, "test": split("test", c["test"])}


@functools.lru_cache(maxsize=1)
def layout_data(cfg: Config, name: str) -> tuple[Layouts, dict[str, dict]]:
    """The layout source `name` and its datasets (cached: a worker process trains several
    models on them)."""
    lay = layouts_of(cfg, name)
    return lay, make_datasets(cfg, lay)


def train_model(cfg: Config, name: str, model: str):
    """Train (or restore from its checkpoints) `model` on layout source `name`: best params,
    run table."""
    lay, data = layout_data(cfg, name)
    return tracking.train_and_select(
        cfg, tracker_config(cfg, model, lay), data, lay.shown,
        pathlib.Path(cfg.ckpt_root) / EXPERIMENT / cfg.preset / f"{name}_{model}", keep=lay.keep,
        label=f"{name} {model}")


def _train_only(cfg: Config, name: str, model: str) -> None:
    train_model(cfg, name, model)


def run_layouts(cfg: Config, name: str, out: pathlib.Path) -> dict:
    """Train and score every model on one layout source; curves, tables, training summaries."""
    lay, data = layout_data(cfg, name)
    blanked = ~lay.shown
    res = {"curves": {}, "tables": {k: {} for k in ("blanked_mean_f1", "shown_mean_f1",
                                                   "epochs_to_converge")}, "training": {}}
    probs = {}
    for model in cfg.models:
        tcfg = tracker_config(cfg, model, lay)
        params, runs = train_model(cfg, name, model)
        res["training"][f"{name}/{model}"] = {"params": dt.count_params(params), "runs": runs}
        res["tables"]["epochs_to_converge"].setdefault(name, {})[model] = float(
            np.mean([r["epochs_to_converge"] for r in runs]))
        for split in ("test", "train"):
            subset = data["test" if split == "test" else "train_eval"]
            prob = tracking.predict_probs(tcfg, params, subset, lay.shown, keep=lay.keep)
            f1 = tracking.f1_per_frame(prob, subset)
            key = f"{name}_{split}"
            mean, std = metrics.f1_curve(f1)
            res["curves"][f"{key}/{model}"] = results.curve(mean, std, blanked)
            res["tables"]["blanked_mean_f1"].setdefault(key, {})[model] = float(
                f1[:, blanked].mean())
            res["tables"]["shown_mean_f1"].setdefault(key, {})[model] = float(
                f1[:, ~blanked].mean())
            if split == "test":
                probs[model] = prob
    for split in ("test", "train"):
        key = f"{name}_{split}"
        figures.plot_f1_curves(out / f"f1_{key}.png",
                               {m: res["curves"][f"{key}/{m}"] for m in cfg.models},
                               f"{name}, {split} layouts: F1 (mean \u00b11 std, "
                               f"{lay.counts['test' if split == 'test' else 'train_eval']} seq.)")
    _plot_examples(cfg, lay, data["test"], probs, out)
    return res


def main(cfg: Config) -> dict:
    """Trains every model on every layout source of `cfg.layouts` (`cfg.jobs` at a time), then
    scores them: one metrics.json for the whole study."""
    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    tracking.run_parallel(_train_only, [(cfg, n, m) for n in cfg.layouts for m in cfg.models],
                          cfg.jobs)
    res = {"curves": {}, "tables": {}, "training": {}}
    for name in cfg.layouts:
        part = run_layouts(cfg, name, out)
        res["curves"].update(part["curves"])
        res["training"].update(part["training"])
        for table, rows in part["tables"].items():
            res["tables"].setdefault(table, {}).update(rows)
    seeds = [cfg.data_seed, *range(cfg.init_seed, cfg.init_seed + cfg.runs)]
    extra = {"training": res["training"],
             "f1_convention": "per frame, visible cells, vs observed occupancy; frames without "
             "occupied cells score 0"}
    if "osm" in cfg.layouts:
        from sims import osm
        extra["osm_network"] = osm.build(osm.OsmConfig(seq_len=cfg.seq_len)).stats
    path = results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset, seeds=seeds,
                                 runtime_s=time.perf_counter() - t0, curves=res["curves"],
                                 tables=res["tables"], config=cfg, extra=extra)
    print(json.dumps(res["tables"], indent=1))
    print(f"metrics: {path}\nfigures: {sorted(str(p) for p in out.glob('*.png'))}")
    return json.loads(path.read_text())


def _examples(cfg: Config, lay: Layouts, test: dict) -> dict[str, int]:
    """Qualitative test sequences: the layouts of `cfg.examples` (RoadLayouts), or the first
    reference frames with a T-junction and with a 4-way junction in the grid (OSM)."""
    picks = {}
    if lay.name == "roadlayouts":
        for layout_name in cfg.examples:
            hits = np.nonzero(test["layout_id"] == rl.LAYOUT_NAMES.index(layout_name))[0]
            if len(hits):
                picks[layout_name] = int(hits[0])
        return picks
    from sims import osm

    junction = osm.build(osm.OsmConfig(seq_len=cfg.seq_len)).junction[test["layout_id"]]
    for label, degree in (("T_junction", 3), ("4way_junction", 4)):
        hits = np.nonzero(junction == degree)[0]
        if len(hits):
            picks[label] = int(hits[0])
    return picks


def _plot_examples(cfg: Config, lay: Layouts, test: dict, probs: dict,
                   out: pathlib.Path) -> None:
    """Outcomes against every object (seen or not), so predictions in occlusion count."""
    for label, k in _examples(cfg, lay, test).items():
        unocc = test["unoccluded"][k].astype(np.float32)
        everywhere = np.ones_like(unocc)
        outcomes = {m: np.asarray(metrics.tp_fp_fn_image(p[k], unocc, everywhere))
                    for m, p in probs.items()}
        figures.plot_layout_sequence(
            out / f"sequence_{lay.name}_{label}.png", layout=test["layout"][k],
            visibility=test["visibility"][k], occupancy=test["occupancy"][k], unoccluded=unocc,
            shown=lay.shown, outcomes=outcomes, sensor=lay.sensor,
            title=f"{lay.name} {label}, test sequence {k}: TP/FP/FN vs every object")


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
