"""Chapter 4 architecture study: the twelve trackers of Fig 4.8 trained self-supervised on the
static-laser junction of `sims.intersection`, beside two classical baselines (the model-free
tracking pipeline, tuned on training sequences only, and the last observed state). Reproduces
Fig 4.8 (a, b, c: F1 mean +-1 std over the 10 blanked steps = 1.25 s), Fig 4.9 (the output with
no input: the learned static map) and a TP/FP/FN sequence.

    python -m experiments.static_intersection            # 'quick' (about 1 h 55 min on 2 CPU cores)
    python -m experiments.static_intersection smoke      # seconds; used by the tests
    python -m experiments.static_intersection paper      # thesis scale (GPU advised)
    python -m experiments.static_intersection converged --models RNN16_encoder GRU3DilConv_16

`quick` is not the thesis grid: 50 x 50 cells of 0.4 m (the same 20 x 20 m area), 20-frame
sequences (one 10 shown / 10 blanked period), 300 training sequences, Adam, up to 600 steps per
GRU and 1500 per sigmoid RNN (3000 for the smallest, RNN16_encoder: they learn to copy their
input several times more slowly), two models at a time (`--jobs`). `converged` trains every
model up to 1500 steps with patience 6; `long` does so on the ideal junction
(`--ideal-junction`). Costs and deviations: docs/chapter4.md.

Writes results/static_intersection/<preset>/metrics.json (docs/results_format.md; curves
`intersection/<model>`, `intersection/model_free_tracker`, `intersection/last_observed`) and the
figures beside it. Training resumes from the orbax checkpoints under
`checkpoints/static_intersection/<preset>/`.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import time
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from dtrack import baselines, metrics
from dtrack import filter as dt
from experiments import figures, results, tracking
from sims import datasets
from sims import intersection as si

EXPERIMENT = "static_intersection"
ARCHITECTURES = ("RNN16_encoder", "RNN48_encoder", "RNN48", "RNN48_split", "GRU3_16_ker3",
                 "GRU3_16_ker5", "GRU3_16_ker7", "GRU3DilConv_16", "GRU3DilConv_16_A",
                 "GRU3DilConvBias_16", "GRU3DilConv_48", "GRU3DilConvBias_48")
"""The twelve trackers of Fig 4.8 (dtrack.configs names)."""
PANELS = {  # thesis Fig 4.8
    "a": ("capacity and memory unit",
          ("RNN16_encoder", "RNN48_encoder", "RNN48", "RNN48_split", "GRU3_16_ker5")),
    "b": ("receptive field and dilation",
          ("GRU3_16_ker3", "GRU3_16_ker5", "GRU3_16_ker7", "GRU3DilConv_16", "GRU3DilConv_16_A")),
    "c": ("static biases and full-state decoding",
          ("GRU3DilConv_16", "GRU3DilConvBias_16", "GRU3DilConv_48", "GRU3DilConvBias_48")),
}
BASELINES = ("model_free_tracker", "last_observed")
TRANSFER_MODELS = ("GRU3DilConvBias_48", "GRU3DilConv_48", "GRU3DilConvBias_16")  # Table 4.1
RNNS = tuple(n for n in ARCHITECTURES if any(s.kind == "rnn" for s in dt.build(n).layers))
"""The sigmoid RNNs of Fig 4.8a (original Deep Tracking cells); `Config.rnn_steps` budgets them."""


@dataclass(frozen=True)
class Config(tracking.TrainingFields):
    preset: str = "quick"
    """Name of the preset; results go to <out>/static_intersection/<preset>/."""
    models: tuple[str, ...] = ARCHITECTURES
    """Fig 4.8 architectures to train (dtrack.configs names)."""
    grid_size: int = 100
    """Grid cells per side (thesis: 100)."""
    cell_size: float = 0.2
    """Metres per cell (thesis: 0.2; 20 x 20 m around the sensor)."""
    n_train: int = 780
    """Training sequences (thesis: 65 min at 8 Hz = 31200 frames = 780 x 40)."""
    n_val: int = 60
    """Validation sequences for early stopping (separate simulator keys)."""
    n_test: int = 75
    """Test sequences (thesis: 10 min = 3000 frames = 75 x 40)."""
    seq_len: int = 40
    """Frames per sequence (thesis: 40, at 8 Hz)."""
    shown: int = 10
    """Frames shown per period (thesis: 10)."""
    blanked: int = 10
    """Frames blanked per period (thesis: 10 = 1.25 s)."""
    steps: int = 100000
    """Maximum optimiser steps per model (early stopping ends most runs sooner)."""
    eval_every: int = 1000
    """Steps between validation passes."""
    ckpt_every: int = 1000
    """Steps between orbax checkpoints."""
    n_tune: int = 40
    """Training sequences the model-free tracker's parameters are tuned on."""
    static_map_steps: int = 20
    """Fig 4.9: filter steps run on all-blanked input before showing the output."""
    rnn_steps: int | None = None
    """Step budget of the sigmoid RNNs (RNNS: Fig 4.8a's RNN16_encoder, RNN48_encoder, RNN48,
    RNN48_split); None = `steps`. They learn several times more slowly than the GRUs (quick at
    200 steps: shown-frame F1 0.45-0.92 against 0.98-0.99), so `quick` gives them 1500."""
    rnn_patience: int | None = None
    """Early-stopping patience (validations) of the sigmoid RNNs; None = `patience`."""
    model_steps: tuple[str, ...] = ()
    """Step budgets of single models as NAME=STEPS, over `rnn_steps` and `steps`
    (`--model-steps RNN16_encoder=3000`, quick's entry): one model trained on without retraining
    the others."""
    ideal_junction: bool = False
    """Simulate `sims.intersection.IntersectionParams.ideal()`: one size and speed range per
    class and an ideal laser (the junction before per-agent sizes, runners, slow cyclists and
    laser artefacts; `long` keeps it, the setting its results were trained on)."""
    train_only: bool = False
    """Train `models` (or restore them), write their bundles and stop: no evaluation, no
    metrics. Bundles go to <ckpt_root>/static_intersection/<preset>/bundles/<model> (always
    written; the semantics study reads them)."""

    def __post_init__(self):
        super().__post_init__()
        tracking.require_counts(self, ("grid_size", "n_train", "n_val", "n_test", "seq_len",
                                       "blanked", "n_tune", "static_map_steps"))
        tracking.require_shown(self)
        for name in ("rnn_steps", "rnn_patience"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1 or None, got "
                                 f"{getattr(self, name)}")
        self.step_budgets  # raises on a malformed --model-steps entry
        if not self.cell_size > 0:
            raise ValueError(f"--cell-size must be > 0, got {self.cell_size}")
        if not self.blanked_mask.any():
            raise ValueError(f"--seq-len {self.seq_len} leaves no blanked frame after "
                             f"--shown {self.shown}")
        unknown = set(self.models) - set(ARCHITECTURES)
        if unknown or not self.models:
            raise ValueError(f"--models must be a non-empty subset of the Fig 4.8 names; unknown "
                             f"{sorted(unknown)}; known: {list(ARCHITECTURES)}")

    def model_config(self, name: str) -> "Config":
        """The config model `name` trains under: `rnn_steps` / `rnn_patience` replace `steps` /
        `patience` for the sigmoid RNNs (RNNS), and a `model_steps` entry replaces the step
        budget of its model; every other field, the seeds and optimiser among them, is shared,
        so a budget only decides where one trajectory stops."""
        steps, patience = self.steps, self.patience
        if name in RNNS:
            steps, patience = self.rnn_steps or steps, self.rnn_patience or patience
        steps = self.step_budgets.get(name, steps)
        if (steps, patience) == (self.steps, self.patience):
            return self
        return dataclasses.replace(self, steps=steps, patience=patience)

    experiment: ClassVar[str] = EXPERIMENT

    @property
    def step_budgets(self) -> dict[str, int]:
        """`model_steps` as {model: steps}."""
        budgets = {}
        for entry in self.model_steps:
            name, _, steps = entry.partition("=")
            if name not in ARCHITECTURES or not steps.isdigit() or int(steps) < 1:
                raise ValueError(f"--model-steps entries must be NAME=STEPS with a Fig 4.8 name "
                                 f"and STEPS >= 1, got {entry!r}; names: {list(ARCHITECTURES)}")
            budgets[name] = int(steps)
        return budgets

    @property
    def shown_mask(self) -> np.ndarray:
        return tracking.schedule(self.seq_len, self.shown, self.blanked)

    @property
    def blanked_mask(self) -> np.ndarray:
        return ~self.shown_mask

    @property
    def horizon(self) -> np.ndarray:
        """Steps since the input was last shown, (T,) int, 0 where shown (1..blanked after)."""
        h, count = np.zeros(self.seq_len, int), 0
        for t, shown in enumerate(self.shown_mask):
            count = 0 if shown else count + 1
            h[t] = count
        return h

    @property
    def sim(self) -> si.IntersectionConfig:
        return si.IntersectionConfig(grid_size=self.grid_size, cell_size=self.cell_size,
                                     seq_len=self.seq_len)

    @property
    def split_sizes(self) -> dict[str, int]:
        return {"train": self.n_train, "val": self.n_val, "test": self.n_test}

    @property
    def sim_params(self) -> si.IntersectionParams:
        return si.IntersectionParams.ideal() if self.ideal_junction else si.IntersectionParams()


_QUICK = Config(preset="quick", grid_size=50, cell_size=0.4, n_train=300, n_val=16, n_test=100,
                seq_len=20, steps=600, batch_size=2, optimizer="adam", learning_rate=3e-3,
                grad_clip=1.0, eval_every=50, patience=3, ckpt_every=50, n_tune=40,
                rnn_steps=1500, rnn_patience=6, model_steps=("RNN16_encoder=3000",), jobs=2)
PRESETS = {
    "smoke": ("Seconds: a 24 x 24 grid of 0.8 m, 8-frame sequences, two models, a few steps.",
              Config(preset="smoke", models=("RNN16_encoder", "GRU3DilConvBias_16"),
                     grid_size=24, cell_size=0.8, n_train=6, n_val=2, n_test=4, seq_len=8,
                     shown=4, blanked=4, steps=4, batch_size=2, optimizer="adam",
                     learning_rate=3e-3, eval_every=2, ckpt_every=2, n_tune=2,
                     static_map_steps=3, progress=False, rnn_steps=6)),
    "quick": ("Default, ~1 h 55 min on 2 cores: 50 x 50 cells of 0.4 m (the thesis area "
              "at half resolution), one 10/10 period, 300 training sequences, Adam, up to 600 "
              "steps per GRU and 1500 per sigmoid RNN (3000 for RNN16_encoder).", _QUICK),
    "converged": ("The quick study trained on until the validation loss has not improved for "
                  "300 steps (at most 1500 steps; 5-60 min per model on 2 CPU cores, hours for "
                  "all twelve: choose --models).",
                  dataclasses.replace(_QUICK, preset="converged", steps=1500, patience=6,
                                      rnn_steps=None, rnn_patience=None, model_steps=())),
    "long": ("The quick study on the ideal junction trained on to early stopping (at most 1500 "
             "steps; 5-45 min per model on 2 CPU cores, hours for all twelve: choose --models).",
             dataclasses.replace(_QUICK, preset="long", steps=1500, ideal_junction=True,
                                 rnn_steps=None, rnn_patience=None, model_steps=())),
    "transfer": ("The trackers the semantics study reads (thesis 4.3: pre-trained until "
                 "convergence): quick's junction and schedule, GRU3DilConvBias_48, "
                 "GRU3DilConv_48 and GRU3DilConvBias_16 trained up to 600 steps with "
                 "patience 6 (quick: 3); about 20 min on 2 CPU cores.",
                 dataclasses.replace(_QUICK, preset="transfer", models=TRANSFER_MODELS,
                                     steps=600, patience=6, model_steps=())),
    "paper": ("Thesis scale: 100 x 100 at 0.2 m, 40 frames (10/10 twice), 65 min train / 10 min "
              "test at 8 Hz, Adagrad 0.01, batch 1, early stopping.",
              Config(preset="paper")),
}


# ----------------------------------------------------------------------------- data
@functools.lru_cache(maxsize=2)
def make_datasets(cfg: Config) -> dict[str, dict]:
    """Train / val / test splits of the junction (cached per config)."""
    return datasets.junction_splits(cfg.sim, cfg.sim_params, cfg.data_seed, cfg.split_sizes)


def data_spec(cfg: Config) -> dict:
    """`sims.datasets` description of `make_datasets(cfg)` (recorded in the trackers' bundles)."""
    return datasets.junction_spec(cfg.sim, cfg.sim_params, cfg.data_seed, cfg.split_sizes)


def base_rate(data: dict) -> float:
    """Fraction of visible cells that are occupied (initialises the decoder bias)."""
    return float(data["occupancy"].sum() / max(data["visibility"].sum(), 1))


def tracker_config(cfg: Config, name: str, prior: float = 0.02) -> dt.TrackerConfig:
    return dt.build(name, grid_shape=(cfg.grid_size, cfg.grid_size), cell_size=cfg.cell_size,
                    prior_occupancy=round(prior, 4))


def _ckpt_base(cfg: Config, name: str) -> pathlib.Path:
    return pathlib.Path(cfg.ckpt_root) / EXPERIMENT / cfg.preset / name


def trained_tracker(cfg: Config, name: str) -> tuple[dt.TrackerConfig, dict, list[dict]]:
    """The trained tracker `name` of preset `cfg`: restored from its checkpoints, trained (and
    checkpointed) if absent. Returns `(tracker config, params, per-run training summaries)`."""
    data = make_datasets(cfg)
    tcfg = tracker_config(cfg, name, base_rate(data["train"]))
    params, runs = tracking.train_and_select(cfg.model_config(name), tcfg, data, cfg.shown_mask,
                                             _ckpt_base(cfg, name))
    return tcfg, params, runs


def save_bundle(cfg: Config, name: str, tcfg: dt.TrackerConfig, params: dict,
                runs: list[dict]) -> pathlib.Path:
    """Bundle of trained tracker `name` with its data spec (`tracking.bundle_dir`)."""
    return tracking.save_tracker_bundle(
        tracking.bundle_dir(cfg.ckpt_root, EXPERIMENT, cfg.preset) / name, tcfg, params, runs,
        step_period=cfg.sim_params.dt, experiment=EXPERIMENT, preset=cfg.preset,
        data=data_spec(cfg), shown=cfg.shown_mask, command=results.command_line())


def _train_only(cfg: Config, name: str) -> None:
    trained_tracker(cfg, name)


# ----------------------------------------------------------------------------- evaluation
def tune_model_free(cfg: Config, train_data: dict) -> tuple[baselines.TrackerParams, dict]:
    """Pick the model-free tracker's parameters by blanked-step F1 on `n_tune` TRAINING
    sequences, over `dtrack.baselines.tuning_grid`."""
    n = min(cfg.n_tune, len(train_data["ego"]))
    sub = {k: v[:n] for k, v in train_data.items()}
    grid = baselines.tuning_grid(cfg.cell_size)
    best, scores = baselines.tune(tracking.observations(sub, cfg.shown_mask), sub["occupancy"],
                                  sub["visibility"], grid, frames=cfg.blanked_mask,
                                  return_scores=True)
    tried = [{**{k: getattr(c, k) for k in ("gate", "cluster_radius", "delete_misses")},
              "blanked_mean_f1": float(s)} for c, s in zip(grid, scores)]
    return best, {"chosen": dataclasses.asdict(best), "candidates": tried,
                  "tuned_on": f"{n} training sequences"}


def run_baselines(cfg: Config, data: dict) -> tuple[dict, dict]:
    """Probabilities `(N, T, H, W)` of both baselines on the test split, and tuning info."""
    params, info = tune_model_free(cfg, data["train"])
    obs = tracking.observations(data["test"], cfg.shown_mask)
    t0 = time.perf_counter()
    tracked = np.stack([baselines.track(o, params) for o in obs])
    info["test_s_per_sequence"] = (time.perf_counter() - t0) / len(obs)
    last = np.stack([baselines.last_observed(o) for o in obs])
    return {"model_free_tracker": tracked, "last_observed": last}, info


def static_map(tcfg: dt.TrackerConfig, params: dict, steps: int) -> np.ndarray:
    """Fig 4.9: occupancy probabilities `(H, W)` after `steps` updates with no input at all."""
    obs = jnp.zeros((steps, *tcfg.grid_shape, 2), jnp.float32)
    probs, _ = dt.run(tcfg, params, obs)
    return np.asarray(probs[-1])


def filter_timing(tcfg: dt.TrackerConfig, params: dict, horizon: int) -> dict:
    """Wall time of one filter step and of a `horizon`-step blanked prediction (thesis: 4 ms and
    130 ms for 3 s on a GTX Titan)."""
    state = dt.init_state(tcfg)
    obs = jnp.zeros((*tcfg.grid_shape, 2), jnp.float32)
    step = jax.jit(lambda s: dt.step(tcfg, params, s, obs)[1])
    pred = jax.jit(lambda s: dt.predict(tcfg, params, s, horizon))
    return {"step_ms": 1e3 * tracking.timed(step, state),
            f"predict_{horizon}_steps_ms": 1e3 * tracking.timed(pred, state)}


# ----------------------------------------------------------------------------- main
def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    data = make_datasets(cfg)
    test, blanked = data["test"], cfg.blanked_mask
    curves, probs, f1s = {}, {}, {}
    tables = {"blanked_mean_f1": {}, "shown_mean_f1": {}, "params": {}, "epochs_to_converge": {},
              "steps_run": {}, "train_wall_s": {}, "timing_ms": {}, "f1_by_horizon": {}}
    training, trained = {}, {}
    order = sorted(cfg.models, key=lambda m: m not in RNNS)  # the longest runs first
    tracking.run_parallel(_train_only, [(cfg, name) for name in order], cfg.jobs)
    if cfg.train_only:
        return {"bundles": [str(save_bundle(cfg, name, *trained_tracker(cfg, name)))
                            for name in cfg.models]}
    for name in cfg.models:
        tcfg, params, runs = trained_tracker(cfg, name)
        save_bundle(cfg, name, tcfg, params, runs)
        trained[name] = (tcfg, params)
        probs[name] = tracking.predict_probs(tcfg, params, test, cfg.shown_mask)
        f1s[name] = tracking.f1_per_frame(probs[name], test)
        best = tracking.best_run(runs)
        tables["params"][name] = dt.count_params(params)
        tables["epochs_to_converge"][name] = best["epochs_to_converge"]
        tables["steps_run"][name] = best["steps_run"]
        tables["train_wall_s"][name] = sum(r["train_wall_s"] for r in runs)
        tables["timing_ms"][name] = filter_timing(tcfg, params, cfg.blanked)
        training[name] = runs
    t_base = time.perf_counter()
    base_probs, tuning = run_baselines(cfg, data)
    tuning["wall_s"] = time.perf_counter() - t_base
    for name, p in base_probs.items():
        probs[name], f1s[name] = p, tracking.f1_per_frame(p, test)
    for name, f1 in f1s.items():
        mean, std = metrics.f1_curve(f1)
        curves[f"intersection/{name}"] = results.curve(mean, std, blanked)
        tables["blanked_mean_f1"][name] = float(f1[:, blanked].mean())
        tables["shown_mean_f1"][name] = float(f1[:, ~blanked].mean())
        tables["f1_by_horizon"][name] = horizon_means(cfg, f1)
    tables["beats_model_free_beyond_step_1"] = beats_baseline(cfg, tables["f1_by_horizon"])
    _figures(cfg, out, curves, tables, trained, test, probs, data["train"])
    runtime = time.perf_counter() - t0
    seeds = [cfg.data_seed, *range(cfg.init_seed, cfg.init_seed + cfg.runs)]
    path = results.write_metrics(
        out, experiment=EXPERIMENT, preset=cfg.preset, seeds=seeds, runtime_s=runtime,
        curves=curves, tables=tables, config=cfg,
        extra={"training": training, "model_free_tuning": tuning,
               "grid": f"{cfg.grid_size} x {cfg.grid_size} cells of {cfg.cell_size} m"
                       + (" (thesis: 100 x 100 of 0.2 m)" if cfg.grid_size != 100 else ""),
               "f1_convention": "per frame, visible cells, vs observed occupancy; frames "
                                "without occupied cells score 0; f1_by_horizon[k] = mean over "
                                "blanked frames k steps after the last shown one"})
    print(json.dumps({k: tables[k] for k in ("blanked_mean_f1", "params")}, indent=1))
    print(f"metrics: {path}\nfigures: {sorted(str(p) for p in out.glob('*.png'))}")
    return json.loads(path.read_text())


def horizon_means(cfg: Config, f1: np.ndarray) -> list[float]:
    """Mean F1 `(blanked,)` at prediction horizons 1..blanked (pooled over periods)."""
    h = cfg.horizon
    return [float(f1[:, h == k].mean()) for k in range(1, cfg.blanked + 1)]


def beats_baseline(cfg: Config, by_horizon: dict, baseline: str = "model_free_tracker") -> dict:
    """Per model: does it beat `baseline` at every horizon beyond the first step?"""
    ref = np.asarray(by_horizon[baseline])
    return {m: bool(np.all(np.asarray(v)[1:] > ref[1:])) for m, v in by_horizon.items()
            if m not in BASELINES}


def _figures(cfg, out, curves, tables, trained, test, probs, train_data) -> None:
    for panel, (title, models) in PANELS.items():
        chosen = [m for m in models if m in cfg.models]
        if not chosen:
            continue
        shown = {f"{m} ({tables['params'][m]:,} p., {tables['steps_run'][m]} steps)":
                 curves[f"intersection/{m}"] for m in chosen}
        shown.update({b.replace("_", " "): curves[f"intersection/{b}"] for b in BASELINES})
        figures.plot_f1_curves(out / f"fig4_8{panel}.png", _blanked_only(cfg, shown),
                               f"Fig 4.8({panel}): {title}", xlabel="blanked step (1/8 s)")
    _plot_static_maps(cfg, out, trained, train_data)
    vis = test["visibility"][0].astype(np.float32)
    occ = test["occupancy"][0].astype(np.float32)
    names = [m for m in ("GRU3DilConvBias_48", "GRU3DilConv_16", "RNN16_encoder")
             if m in probs][:2] or list(cfg.models)[:1]
    outcomes = {m: np.asarray(metrics.tp_fp_fn_image(probs[m][0], occ, vis))
                for m in [*names, "model_free_tracker"]}
    figures.plot_sequence(out / "sequence_test_0.png", visibility=vis, occupancy=occ,
                          shown=cfg.shown_mask, outcomes=outcomes, ego=test["ego"][0],
                          title="junction, test sequence 0: input, then TP/FP/FN per model")


def _blanked_only(cfg: Config, curves: dict) -> dict:
    """The curves on the first blanked period only (steps 1..blanked, Fig 4.8's x axis)."""
    idx = np.flatnonzero(cfg.blanked_mask)[:cfg.blanked]
    return {k: {f: [c[f][i] for i in idx] for f in ("f1_mean", "f1_std")} | {
        "blanked": [False] * len(idx)} for k, c in curves.items()}


def _plot_static_maps(cfg, out, trained, train_data) -> None:
    """Fig 4.9: log occupancy probability with no input, a static-bias model beside one
    without, and the time-averaged true occupancy of the training scenes for reference."""
    import matplotlib.pyplot as plt

    pick = [m for m in ("GRU3DilConvBias_48", "GRU3DilConvBias_16") if m in trained][:1]
    pick += [m for m in ("GRU3DilConv_48", "GRU3DilConv_16", *cfg.models)
             if m in trained and m not in pick][:1]
    maps = {m: static_map(*trained[m], cfg.static_map_steps) for m in pick}
    mean_truth = train_data["unoccluded"].mean(axis=(0, 1))
    fig, axes = plt.subplots(1, len(maps) + 1, figsize=(3.6 * (len(maps) + 1), 3.6))
    im = axes[0].imshow(np.log(np.clip(mean_truth, 1e-4, 1)), vmin=np.log(1e-4), vmax=0)
    axes[0].set_title("training scenes: log mean\ntrue occupancy", fontsize=9)
    for ax, (m, p) in zip(axes[1:], maps.items()):
        ax.imshow(np.log(np.clip(p, 1e-4, 1)), vmin=np.log(1e-4), vmax=0)
        ax.set_title(f"{m}: log p(occupied)\nafter {cfg.static_map_steps} steps, no input",
                     fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=list(axes), shrink=0.8, label="log probability")
    fig.suptitle("Fig 4.9: the network's output with no input (learned static map)", fontsize=10)
    fig.savefig(out / "fig4_9_static_map.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
