"""Chapter 5 synthetic experiments: tracking from a moving sensor with and without the ego-motion
warp of the hidden state (GRU3_VO vs GRU3_no_VO) on Dataset 1 (static objects) and Dataset 2
(static and dynamic objects). Reproduces Fig 5.12 / 5.15 (right: F1 mean +-1 std per time step,
inputs blanked after step 10) and Fig 5.13 / 5.16 (qualitative TP/FP/FN sequences).

    python -m experiments.moving_sensor            # 'quick' preset (about 23 min on 2 CPU cores)
    python -m experiments.moving_sensor smoke      # seconds; used by the tests
    python -m experiments.moving_sensor paper      # thesis scale (GPU advised)
    python -m experiments.moving_sensor quick --steps 800 --runs 2   # override any field

Writes results/moving_sensor/<preset>/metrics.json (docs/results_format.md; curves
`dataset{1,2}/GRU3_{VO,no_VO}` and the model-free baselines `dataset{1,2}/last_observed{,_warped}`)
and the figures beside it. Training is resumable: rerunning the same command continues from the
orbax checkpoints under `checkpoints/moving_sensor/<preset>/`.
"""
from __future__ import annotations

import json
import pathlib
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from dtrack import metrics
from dtrack import filter as dt
from dtrack.configs import with_features
from experiments import figures, results, tracking
from sims import datasets
from sims import moving_sensor as ms

EXPERIMENT = "moving_sensor"


@dataclass(frozen=True)
class Config(tracking.TrainingFields):
    preset: str = "quick"
    """Name of the preset; results go to <out>/moving_sensor/<preset>/."""
    datasets: tuple[int, ...] = (1, 2)
    """Synthetic datasets of thesis 5.3.1: 1 = static objects, 2 = static and dynamic."""
    models: tuple[str, ...] = ("GRU3_VO", "GRU3_no_VO")
    """Named trackers (dtrack.configs); thesis: GRU3 with / without the ego-motion warp."""
    n_train: int = 800
    """Training sequences (thesis: 800)."""
    n_val: int = 100
    """Validation sequences for early stopping, drawn from further training keys."""
    n_test: int = 200
    """Test sequences (thesis: 200)."""
    seq_len: int = 20
    """Frames per sequence (thesis: 20)."""
    shown: int = 10
    """Frames shown before the input is blanked (thesis: 10)."""
    features: int = 16
    """Feature maps per GRU layer (thesis: 16)."""
    kernel: int = 7
    """Kernel size of the GRU convolutions (thesis GRU3: 7)."""
    n_examples: int = 2
    """Qualitative test sequences drawn per dataset."""
    train_only: bool = False
    """Train `models` on `datasets` (or restore them), write their bundles and stop: no
    evaluation, no metrics. Bundles go to <ckpt_root>/moving_sensor/<preset>/bundles/
    dataset<d>_<model> (always written; the semantics study reads them)."""

    def __post_init__(self):
        super().__post_init__()
        tracking.require_counts(self, ("n_train", "n_test", "seq_len", "features"))
        tracking.require_shown(self)
        if self.kernel % 2 == 0:
            raise ValueError(f"--kernel must be odd, got {self.kernel}")
        if set(self.datasets) - {1, 2} or not self.datasets:
            raise ValueError(f"--datasets must be a non-empty subset of (1, 2), got {self.datasets}")
        unknown = set(self.models) - set(dt.NAMES)
        if unknown:
            raise ValueError(f"--models has unknown names {sorted(unknown)}; known: {dt.NAMES}")

    experiment: ClassVar[str] = EXPERIMENT

    @property
    def shown_mask(self) -> np.ndarray:
        return tracking.schedule(self.seq_len, self.shown, self.seq_len - self.shown)

    @property
    def split_sizes(self) -> dict[str, int]:
        return {"train": self.n_train, "val": self.n_val, "test": self.n_test}


PRESETS = {
    "smoke": ("Seconds: tiny data and model, checks the whole pipeline.",
              Config(preset="smoke", n_train=8, n_val=4, n_test=6, seq_len=8, shown=4,
                     features=4, kernel=3, steps=6, batch_size=2, eval_every=3, ckpt_every=3,
                     n_examples=1, progress=False)),
    "quick": ("Default, minutes on 2 CPU cores: GRU3 with 8 maps and 5x5 kernels, Adam.",
              Config(preset="quick", n_train=400, n_val=40, n_test=100, features=8, kernel=5,
                     steps=500, batch_size=4, optimizer="adam", learning_rate=3e-3,
                     grad_clip=1.0, eval_every=100, patience=4, ckpt_every=100, jobs=2)),
    "paper": ("Thesis scale: 800/200 sequences, GRU3 16 maps 7x7, Adagrad 0.01, batch 1, "
              "five runs per model.",
              Config(preset="paper", runs=5)),
}


BASELINES = ("last_observed", "last_observed_warped")


def sim_config(cfg: Config, dataset: int) -> ms.MovingSensorConfig:
    return ms.MovingSensorConfig(dataset=dataset, seq_len=cfg.seq_len)


def tracker_config(cfg: Config, name: str, dataset: int) -> dt.TrackerConfig:
    """Tracker `name` on the simulator's grid, with the preset's maps and kernel size."""
    grid = sim_config(cfg, dataset).grid
    base = dt.build(name, grid_shape=grid.shape, cell_size=grid.cell_size)
    return with_features(base, cfg.features, cfg.kernel)


def make_datasets(cfg: Config, dataset: int) -> dict[str, dict]:
    return datasets.moving_sensor_splits(sim_config(cfg, dataset), ms.MovingSensorParams(),
                                         cfg.data_seed, cfg.split_sizes)


def data_spec(cfg: Config, dataset: int) -> dict:
    """`sims.datasets` description of `make_datasets(cfg, dataset)` (recorded in bundles)."""
    return datasets.moving_sensor_spec(sim_config(cfg, dataset), ms.MovingSensorParams(),
                                       cfg.data_seed, cfg.split_sizes)


def evaluate(cfg: Config, tcfg: dt.TrackerConfig, params: dict, test: dict):
    prob = tracking.predict_probs(tcfg, params, test, cfg.shown_mask)
    f1 = tracking.f1_per_frame(prob, test)
    return prob, f1


def checkpoint_base(cfg: Config, dataset: int, model: str) -> pathlib.Path:
    return pathlib.Path(cfg.ckpt_root) / EXPERIMENT / cfg.preset / f"dataset{dataset}_{model}"


def train_model(cfg: Config, dataset: int, model: str, data: dict | None = None):
    """Train (or restore from its checkpoints) `model` on `dataset`: best params, run table."""
    data = make_datasets(cfg, dataset) if data is None else data
    return tracking.train_and_select(cfg, tracker_config(cfg, model, dataset), data,
                                     cfg.shown_mask, checkpoint_base(cfg, dataset, model),
                                     label=f"dataset{dataset} {model}")


def save_bundle(cfg: Config, dataset: int, model: str, params: dict,
                runs: list[dict]) -> pathlib.Path:
    """Bundle `dataset<d>_<model>` of a trained tracker with its data spec
    (`tracking.bundle_dir`); one filter step is one simulator step (`step_period` 1)."""
    return tracking.save_tracker_bundle(
        tracking.bundle_dir(cfg.ckpt_root, EXPERIMENT, cfg.preset) / f"dataset{dataset}_{model}",
        tracker_config(cfg, model, dataset), params, runs, step_period=1.0,
        experiment=EXPERIMENT, preset=cfg.preset, data=data_spec(cfg, dataset),
        shown=cfg.shown_mask, command=results.command_line())


def _train_only(cfg: Config, dataset: int, model: str) -> None:
    train_model(cfg, dataset, model)


def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    blanked = ~cfg.shown_mask
    curves, tables, runs_table, bundles = {}, {"blanked_mean_f1": {}, "shown_mean_f1": {}}, {}, []
    tracking.run_parallel(_train_only, [(cfg, d, m) for d in cfg.datasets for m in cfg.models],
                          cfg.jobs)
    for dataset in cfg.datasets:
        data = make_datasets(cfg, dataset)
        name = f"dataset{dataset}"
        probs = {}
        for model in cfg.models:
            params, runs = train_model(cfg, dataset, model, data)
            bundles.append(str(save_bundle(cfg, dataset, model, params, runs)))
            if cfg.train_only:
                continue
            probs[model] = evaluate(cfg, tracker_config(cfg, model, dataset), params,
                                    data["test"])[0]
            runs_table[f"{name}/{model}"] = {"params": dt.count_params(params), "runs": runs}
        if cfg.train_only:
            continue
        grid = sim_config(cfg, dataset).grid
        memories = tracking.memory_baselines(data["test"], cfg.shown_mask, grid.cell_size,
                                             grid.centre)
        for model, prob in {**probs, **memories}.items():
            f1 = tracking.f1_per_frame(prob, data["test"])
            mean, std = metrics.f1_curve(f1)
            curves[f"{name}/{model}"] = results.curve(mean, std, blanked)
            tables["blanked_mean_f1"].setdefault(name, {})[model] = float(f1[:, blanked].mean())
            tables["shown_mean_f1"].setdefault(name, {})[model] = float(f1[:, ~blanked].mean())
        figures.plot_f1_curves(out / f"f1_{name}.png",
                               {m: curves[f"{name}/{m}"] for m in (*cfg.models, *BASELINES)},
                               f"{name}: F1 on test sequences (mean \u00b11 std, "
                               f"{cfg.n_test} seq.)")
        figures.plot_example_sequences(out, data["test"], probs, name, cfg.shown_mask,
                                       cfg.n_examples)
    if cfg.train_only:
        return {"bundles": bundles}
    runtime = time.perf_counter() - t0
    seeds = [cfg.data_seed, *range(cfg.init_seed, cfg.init_seed + cfg.runs)]
    path = results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset, seeds=seeds,
                                 runtime_s=runtime, curves=curves, tables=tables, config=cfg,
                                 extra={"training": runs_table,
                                        "f1_convention": "per frame, visible cells, vs observed "
                                        "occupancy; frames without occupied cells score 0"})
    print(json.dumps(tables, indent=1))
    print(f"metrics: {path}\nfigures: {sorted(str(p) for p in out.glob('*.png'))}")
    return json.loads(path.read_text())


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
