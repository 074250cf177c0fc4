"""Planning with predictions (beyond the thesis, chapter 7's open step): a robot re-plans every step
with space-time A* over a cost volume from what it predicts, in the crossing world where moving
objects cross its route; paths that stay where the robot will still localise, in the rendered
teach-and-repeat park; and how far a deep ensemble of trackers can be trusted (calibration).

    python -m experiments.planning            # 'quick' preset (about 25 min on 2 CPU cores)
    python -m experiments.planning smoke      # under a minute: tiny model, 2 episodes, tiny renders
    python -m experiments.planning paper      # GRU3 16 maps 7x7, K = 5, 300 episodes (GPU advised)
    python -m experiments.planning quick --no-envelope --episodes 100   # override any field

Writes results/planning/<preset>/metrics.json with tables `crossing` (rows current_scan,
last_observed_warped, model_free, deep_tracker, deep_tracker_risk, oracle), `envelope` (rows
shortest, envelope_aware) and `calibration` (rows single, ensemble), and the figures beside it:
the cost volume over time with the planned path (`cost_volume.png`), the crossing outcomes
(`crossing.png`), both envelope paths on the failure map (`envelope.png`) and reliability
diagrams (`reliability.png`). The tracker is GRU3_VO trained self-supervised on scripted crossing
sequences as a K-member ensemble (one compile); `deep_tracker` plans on the ensemble mean and
`deep_tracker_risk` on mean + beta * spread; `single` is member 0. Training resumes from the orbax
checkpoints under `checkpoints/planning/<preset>/`; the park's renders are cached like
`experiments.localisation`'s (docs/planning.md).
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

from dtrack import calibration, ensemble
from dtrack import filter as dt
from dtrack.configs import with_features
from dtrack.train import padded_chunks, sequence_batch
import gpenv
from experiments import results, tracking
from experiments import envelope_study as study
from gpenv import costmap, features
from gpenv import envelope as route_envelope
from planner import astar, closedloop, envelope, predictors
from sims import datasets
from sims import crossing as cr
from sims.teach_repeat import runs
from sims.teach_repeat.collect import collect_route, run_scene, vocabulary_descriptors
from sims.teach_repeat.localiser import localise
from sims.teach_repeat.park import build_park
from sims.teach_repeat.renderer import render
from sims.teach_repeat.routes import ROUTES, sample_route

EXPERIMENT = "planning"
PLANNERS = ("current_scan", "last_observed_warped", "model_free", "deep_tracker",
            "deep_tracker_risk", "oracle")


@dataclass(frozen=True)
class Config(tracking.TrainingFields):
    preset: str = "quick"
    """Name of the preset; results go to <out>/planning/<preset>/."""
    grid_size: int = 45
    """Robot-centred grid, cells of 1 unit."""
    n_beams: int = 720
    """Laser beams over 360 deg."""
    route_half: float = 8.0
    """Start at x = -route_half, goal at +route_half (units)."""
    n_train: int = 300
    """Scripted training sequences for the trackers."""
    n_val: int = 40
    """Validation sequences (early stopping and the temperature fit)."""
    n_test: int = 60
    """Test sequences of the calibration table."""
    seq_len: int = 20
    """Frames per training sequence."""
    shown: int = 10
    """Frames shown before the input is blanked."""
    features: int = 8
    """Feature maps per GRU layer."""
    kernel: int = 5
    """Kernel size of the GRU convolutions."""
    members: int = 4
    """Ensemble members K, trained together."""
    episodes: int = 40
    """Crossing episodes per planner (the same seeded worlds for every planner)."""
    max_steps: int = 40
    """Time limit of an episode, steps (the straight route takes 16)."""
    horizon: int = 8
    """Predicted steps in the cost volume."""
    robot_radius: int = 1
    """Inflation of predicted occupancy, cells."""
    beta: float = 1.0
    """Weight of the ensemble spread in the risk-averse planner."""
    collision_weight: float = 10.0
    """Planner cost per unit of collision risk."""
    block: float = 0.6
    """Risk at which a cell is forbidden. This and the two weights above were chosen on episode
    seed 1 (never the evaluated seed 0) with a small ensemble."""
    episode_seed: int = 0
    """Seed of the crossing episodes."""
    envelope: bool = True
    """Run the envelope study (renders the park: minutes at the quick resolution, cached)."""
    envelope_preset: str = "quick"
    """Preset of `experiments.envelope_study.SETTINGS` (experiments.localisation's presets) whose
    rendering, vocabulary and GP settings it uses."""
    envelope_offsets: tuple[float, ...] | None = None
    """Repeat offsets [m] the envelope GP is trained on (None: the localisation preset's)."""
    render_cache: pathlib.Path | None = study.StudyFields.cache_dir
    """Folder of the park's cached renders (by default the one experiments.localisation uses);
    None: no cache."""
    envelope_gap: float = 30.0
    """Largest distance along the route between A and B, metres."""
    envelope_weight: float = 4.0
    """Planner cost per cell per unit of localisation-failure probability (envelope-aware)."""

    def __post_init__(self):
        super().__post_init__()
        tracking.require_counts(self, ("n_train", "n_test", "members", "episodes", "max_steps",
                                       "horizon"))
        tracking.require_shown(self)
        if self.envelope_preset not in study.SETTINGS:
            raise ValueError(f"--envelope-preset must be one of "
                             f"{sorted(study.SETTINGS)}, "
                             f"got {self.envelope_preset!r}")
        if not 2 < 2 * self.route_half < self.grid_size - 2:
            raise ValueError(f"--route-half must keep the goal inside the grid: 1 < route_half "
                             f"< {(self.grid_size - 2) / 2}, got {self.route_half}")

    experiment: ClassVar[str] = EXPERIMENT

    @property
    def shown_mask(self) -> np.ndarray:
        return tracking.schedule(self.seq_len, self.shown, self.seq_len - self.shown)

    @property
    def sim(self) -> cr.CrossingConfig:
        return cr.CrossingConfig(grid_size=self.grid_size, n_beams=self.n_beams,
                                 seq_len=self.seq_len)

    @property
    def world(self) -> cr.CrossingParams:
        return cr.CrossingParams(start_x=-self.route_half, goal_x=self.route_half)

    @property
    def tracker(self) -> dt.TrackerConfig:
        base = dt.build("GRU3_VO", grid_shape=(self.grid_size,) * 2, cell_size=1.0)
        return with_features(base, self.features, self.kernel)

    @property
    def loop(self) -> closedloop.LoopConfig:
        c = (self.grid_size - 1) // 2
        return closedloop.LoopConfig(horizon=self.horizon, max_steps=self.max_steps,
                                     robot_radius=self.robot_radius, sensor_cell=(c, c),
                                     planner=astar.PlannerConfig(
                                         collision_weight=self.collision_weight, block=self.block))


PRESETS = {
    "smoke": ("Well under a minute: tiny grid, model and data, 2 episodes.",
              Config(preset="smoke", grid_size=25, n_beams=90, route_half=6.0, n_train=4,
                     n_val=2, n_test=2, seq_len=6, shown=3, features=2, kernel=3, members=2,
                     steps=2, batch_size=2, eval_every=2, ckpt_every=2, episodes=2,
                     max_steps=20, horizon=4, progress=False, envelope_preset="smoke",
                     envelope_offsets=(-1.0, 0.0, 1.0))),
    "quick": ("Default, about 25 min on 2 CPU cores (12 training): GRU3 8 maps 5x5, K = 4 (about "
              "3-4 s per training step on one core), Adam, 40 episodes per planner.",
              Config(preset="quick", n_train=240, n_val=32, n_test=48, seq_len=16, shown=8,
                     steps=250, batch_size=4, optimizer="adam", learning_rate=3e-3,
                     eval_every=50, patience=3, ckpt_every=50)),
    "paper": ("GRU3 16 maps 7x7, K = 5, 800 sequences, 300 episodes per planner.",
              Config(preset="paper", n_train=800, n_val=100, n_test=200, features=16, kernel=7,
                     members=5, steps=4000, batch_size=4, optimizer="adam", learning_rate=1e-3,
                     eval_every=250, ckpt_every=250, episodes=300, max_steps=60,
                     envelope_preset="paper")),
}


def make_datasets(cfg: Config) -> dict[str, dict]:
    sample = lambda keys: cr.sample_batch(keys, cfg.sim, cfg.world)
    chunk = min(32, max(cfg.n_train, cfg.n_val, cfg.n_test))
    train_keys = cr.dataset_keys(cfg.data_seed, "train", cfg.n_train + cfg.n_val)
    return {"train": datasets.materialise(sample, train_keys[:cfg.n_train], chunk=chunk),
            "val": datasets.materialise(sample, train_keys[cfg.n_train:], chunk=chunk),
            "test": datasets.materialise(sample, cr.dataset_keys(cfg.data_seed, "test",
                                                                 cfg.n_test), chunk=chunk)}


def train_ensemble(cfg: Config, data: dict):
    """The K-member GRU3_VO ensemble, trained together (or restored from its checkpoints)."""
    tcfg, shown = cfg.tracker, cfg.shown_mask
    params = ensemble.init_params(jax.random.key(cfg.init_seed), tcfg, cfg.members)
    make = lambda split, idx: sequence_batch(data[split], idx, shown)
    ckpt = (pathlib.Path(cfg.ckpt_root) / EXPERIMENT / cfg.preset / f"ensemble_K{cfg.members}")
    finger = {**tracking.fingerprint(tcfg, data["train"], data["val"], shown,
                                     data_seed=cfg.data_seed), "members": cfg.members}
    return ensemble.fit(tcfg, params, make, cfg.n_train, cfg.n_val, cfg.train_config(0),
                        remat=cfg.remat, ckpt_dir=ckpt.resolve(), progress=cfg.progress,
                        desc=f"GRU3_VO ensemble K={cfg.members}", fingerprint=finger)


def member_logits(tcfg: dt.TrackerConfig, params: dict, data: dict, shown: np.ndarray,
                  batch_size: int = 8) -> np.ndarray:
    """Occupancy logits `(K, N, T, H, W)` of every member on every sequence of `data`."""
    n, out = len(data["ego"]), []
    for idx, real in padded_chunks(n, min(batch_size, n)):
        logits = _logits(tcfg, params, sequence_batch(data, idx, shown))
        out.append(np.asarray(logits)[:, :real])
    return np.concatenate(out, 1)


@functools.partial(jax.jit, static_argnums=0)
def _logits(tcfg, params, batch):
    return ensemble.sequence_loss(tcfg, params, batch)[1]["logits"]


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(z, np.float64)))


def calibration_table(cfg: Config, params: dict, data: dict) -> tuple[dict, dict]:
    """Rows `single` (member 0) and `ensemble` (mean of the members' probabilities): calibration
    on the visible cells of the blanked test steps, before and after a temperature fitted on
    validation, blanked-step F1, and the cost of one filter step. Also the reliability diagrams."""
    shown = cfg.shown_mask
    logits = {split: member_logits(cfg.tracker, params, data[split], shown)
              for split in ("val", "test")}
    mean_logit = lambda z: calibration.prob_to_logit(_sigmoid(z).mean(0))
    variants = {"single": {s: z[0] for s, z in logits.items()},
                "ensemble": {s: np.asarray(mean_logit(z)) for s, z in logits.items()}}
    table, diagrams = {}, {}
    blank_vis = lambda d: d["visibility"] * (~shown)[None, :, None, None]
    for name, z in variants.items():
        temp = calibration.fit_temperature(z["val"], data["val"]["occupancy"],
                                           blank_vis(data["val"]))
        test = data["test"]
        row = calibration.report(z["test"], test["occupancy"], test["visibility"], shown)
        after = calibration.report(z["test"], test["occupancy"], test["visibility"], shown, temp)
        row.update({f"{k}_ts": v for k, v in after.items()})
        f1 = tracking.f1_per_frame(_sigmoid(z["test"]), test)
        row.update(temperature=temp, f1_blanked=float(f1[:, ~shown].mean()))
        table[name] = row
        mask = blank_vis(test)
        diagrams[name] = (calibration.reliability(_sigmoid(z["test"]), test["occupancy"],
                                                  mask),
                          calibration.reliability(_sigmoid(z["test"] / temp),
                                                  test["occupancy"], mask))
    table["single"]["step_ms"], table["ensemble"]["step_ms"] = _step_costs(cfg, params)
    return table, diagrams


def _step_costs(cfg: Config, params: dict) -> tuple[float, float]:
    """Median wall time (ms) of one filter step (`ensemble.step`, input checks included) of one
    member and of the whole ensemble."""
    tcfg = cfg.tracker
    obs, ego = jnp.zeros((*tcfg.grid_shape, 2)), jnp.zeros(3)
    costs = []
    for p in (ensemble.stack([ensemble.member(params, 0)]), params):
        state = ensemble.init_state(tcfg, ensemble.size(p))
        costs.append(1e3 * tracking.timed(ensemble.step, tcfg, p, state, obs, ego, repeats=3))
    return costs[0], costs[1]


def make_predictor(cfg: Config, name: str, params: dict):
    """The predictor of planner row `name`, and the spread weight it plans with."""
    shape = (cfg.grid_size,) * 2
    if name == "current_scan":
        return predictors.CurrentScan(), 0.0
    if name == "last_observed_warped":
        return predictors.LastObservedWarped(shape, window=16), 0.0
    if name == "model_free":  # the world frame: midway along the route, placed by odometry
        return predictors.ModelFree(shape, anchor=(cfg.route_half, 0.0, 0.0)), 0.0
    if name in ("deep_tracker", "deep_tracker_risk"):
        return (predictors.DeepEnsemble(cfg.tracker, params, name),
                cfg.beta if name == "deep_tracker_risk" else 0.0)
    if name == "oracle":
        return predictors.Oracle(), 0.0
    raise ValueError(f"unknown planner {name!r}; known: {PLANNERS}")


def crossing_study(cfg: Config, params: dict) -> tuple[dict, dict, tuple | None]:
    """Every planner on the same seeded crossing episodes: the table rows, the raw outcomes and
    a cost-volume snapshot of the deep tracker on episode 0."""
    keys = cr.dataset_keys(cfg.episode_seed, "episodes", cfg.episodes)
    rows, outcomes, snapshot = {}, {}, None
    for name in PLANNERS:
        predictor, beta = make_predictor(cfg, name, params)
        loop = dataclasses.replace(cfg.loop, beta=beta)
        eps = []
        for i in range(cfg.episodes):
            world = cr.Episode(keys[i], cfg.sim, cfg.world, cfg.horizon)
            record = 3 if (i == 0 and name == "deep_tracker") else None
            eps.append(closedloop.run_episode(world, predictor, loop, record_step=record))
            if record is not None:
                snapshot = eps[-1].snapshot
        rows[name] = closedloop.summarise(eps)
        outcomes[name] = [{"collided": e.collided, "reached": e.reached, "steps": e.steps,
                           "path_length": e.path_length, "failed_plans": e.failed_plans}
                          for e in eps]
        print(f"crossing {name}: {json.dumps(rows[name])}", flush=True)
    return rows, outcomes, snapshot


def envelope_study(cfg: Config) -> tuple[dict, dict]:
    """Shortest against envelope-aware paths between two points of taught Route A of the rendered
    park, where cutting across the route saves the most among those where the route itself is
    predicted to localise: the fraction of each path where
    localisation is predicted to fail (P(matches < 25) > 0.5 from the GP in its sqrt target space)
    and where the ORB/PnP localiser, on views rendered along it under a new appearance, actually
    fails (fewer than 25 inliers against the nearest keyframe). Returns the table rows and what
    the figure draws."""
    lcfg = study.SETTINGS[cfg.envelope_preset]
    col = lcfg.collect if cfg.envelope_offsets is None else dataclasses.replace(
        lcfg.collect, offsets=tuple(cfg.envelope_offsets))
    cache = None if cfg.render_cache is None else pathlib.Path(cfg.render_cache).expanduser()
    world = build_park(col.world_seed, n_far_trees=col.n_far_trees)
    desc, _ = vocabulary_descriptors(col, cache_dir=cache, world=world)
    vocab = features.build_vocabulary(desc, lcfg.n_words, iterations=lcfg.vocab_iterations,
                                      seed=lcfg.seed)
    taught, repeats = collect_route("A", col, cache_dir=cache, world=world)
    data = route_envelope.route_data("A", taught, repeats, vocab, lcfg.use_idf)
    fitted = study.fit_model("bow", data, dataclasses.replace(lcfg, target="sqrt"))

    def target_space(x):  # the predictive distribution of sqrt(matches), noise included
        p = gpenv.predict(fitted, x)
        return p.mean, p.std_noisy

    cmap = costmap.envelope_costmap(target_space, data.path, data.keyframe_s,
                                    keyframe_bow=data.keyframe_bow, cell_size=lcfg.costmap_cell,
                                    max_offset=lcfg.costmap_max_offset)
    p_fail = envelope.failure_map(cmap, lcfg.threshold, "sqrt")
    on_route = envelope.failure_at(p_fail, cmap, data.path.dense_xy) < 0.5
    s_ab = envelope.shortcut(data.path.dense_xy, data.path.dense_s, cfg.envelope_gap, on_route)
    a, b = data.path.position(np.asarray(s_ab))
    route = sample_route(ROUTES["A"])
    scene, seed = run_scene("A", len(col.offsets) + 1, col, world)  # an appearance never taught
    rows, drawn = {}, {"cmap": cmap, "p_fail": p_fail, "taught": data.path.dense_xy, "paths": {}}
    for name, weight in (("shortest", 0.0), ("envelope_aware", cfg.envelope_weight)):
        xy, plan = envelope.plan_between(p_fail, cmap, a, b, weight)
        poses = envelope.along(xy, lcfg.repeat_spacing)
        predicted = envelope.failure_at(p_fail, cmap, poses[:, :2])
        s, _ = runs.project(route, poses[:, :2])
        nearest = np.argmin(np.abs(s[:, None] - taught.s[None]), 1)
        inliers = np.array([
            localise(taught.keyframe(k), render(scene, col.camera, pose,
                                                seed=seed * 100003 + i).gray,
                     col.camera, col.localiser, seed=seed + i).n_inliers
            for i, (pose, k) in enumerate(zip(poses, nearest))])
        rows[name] = {"predicted_failure_frac": float(np.mean(predicted > 0.5)),
                      "actual_failure_frac": float(np.mean(inliers < lcfg.threshold)),
                      "path_length": plan.length * cmap.cell_size,
                      "predicted_failure_prob_mean": float(np.mean(predicted)),
                      "frames": int(len(poses))}
        drawn["paths"][name] = (poses, inliers < lcfg.threshold)
        print(f"envelope {name}: {json.dumps(rows[name])}", flush=True)
    return rows, drawn


def skipped_envelope() -> dict:
    """The envelope table's rows when the study is switched off (`--no-envelope`): NaN."""
    nan = float("nan")
    return {row: {"predicted_failure_frac": nan, "actual_failure_frac": nan, "path_length": nan}
            for row in ("shortest", "envelope_aware")}


def plot_envelope(path: pathlib.Path, drawn: dict) -> None:
    """P(localisation fails) around the taught route with both paths; crosses where the real
    localiser failed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    im = ax.imshow(drawn["p_fail"], extent=drawn["cmap"].extent, cmap="viridis", vmin=0, vmax=1)
    ax.plot(*drawn["taught"].T, "w--", lw=1, label="taught route")
    for (name, (poses, failed)), colour in zip(drawn["paths"].items(), ("#d62728", "#ff7f0e")):
        ax.plot(poses[:, 0], poses[:, 1], "-", color=colour, lw=1.5, label=name)
        ax.plot(poses[failed, 0], poses[failed, 1], "x", color=colour, ms=5)
    fig.colorbar(im, ax=ax, label="P(matches < 25)")
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]")
    ax.legend(fontsize=8)
    ax.set_title("paths A to B; x: the localiser failed there")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_cost_volume(path: pathlib.Path, snapshot, horizon: int) -> None:
    """The collision risk of each predicted step with the planned path, cell by cell."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    volume, cells = snapshot
    n = min(horizon, 4)
    fig, axes = plt.subplots(1, n, figsize=(3 * n, 3.2))
    for t, ax in enumerate(np.atleast_1d(axes)):
        ax.imshow(volume[t], cmap="magma", vmin=0, vmax=1)
        if cells is not None:
            ax.plot(cells[:, 1], cells[:, 0], "c-", lw=1)
            if t + 1 < len(cells):
                ax.plot(cells[t + 1, 1], cells[t + 1, 0], "co", ms=4)
        ax.set_title(f"risk at step +{t + 1}")
        ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_reliability(path: pathlib.Path, diagrams: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(diagrams), figsize=(4 * len(diagrams), 4))
    for ax, (name, (before, after)) in zip(np.atleast_1d(axes), diagrams.items()):
        ax.plot([0, 1], [0, 1], "k:", lw=1)
        for r, label in ((before, "as predicted"), (after, "temperature scaled")):
            full = r.count > 0
            ax.plot(r.confidence[full], r.frequency[full], "o-", ms=3,
                    label=f"{label} (ECE {r.ece:.4f})")
        ax.set_xlabel("predicted occupancy")
        ax.set_ylabel("observed frequency")
        ax.set_title(f"{name}: visible cells, blanked steps")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_crossing(path: pathlib.Path, rows: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rows)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    col = [rows[n]["collision_rate"] for n in names]
    ci = np.array([rows[n]["collision_ci95"] for n in names])
    ax.bar(x - 0.2, col, 0.4, yerr=[np.subtract(col, ci[:, 0]), ci[:, 1] - col],
           label="collision rate (95% CI)", color="#d62728")
    ax.bar(x + 0.2, [rows[n]["success_rate"] for n in names], 0.4, label="success rate",
           color="#2ca02c")
    ax.set_xticks(x, names, rotation=20, fontsize=8)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    data = make_datasets(cfg)
    fit = train_ensemble(cfg, data)
    cal, diagrams = calibration_table(cfg, fit.params, data)
    crossing, outcomes, snapshot = crossing_study(cfg, fit.params)
    env, drawn = envelope_study(cfg) if cfg.envelope else (skipped_envelope(), None)
    tables = {"crossing": crossing, "envelope": env, "calibration": cal}
    if drawn is not None:
        plot_envelope(out / "envelope.png", drawn)
    if snapshot is not None:
        plot_cost_volume(out / "cost_volume.png", snapshot, cfg.horizon)
    plot_reliability(out / "reliability.png", diagrams)
    plot_crossing(out / "crossing.png", crossing)
    extra = {"training": {"best_step": fit.best_step, "best_val_loss": fit.best_val,
                          "steps_run": fit.steps_run, "train_wall_s": fit.train_time,
                          "params_per_member": dt.count_params(ensemble.member(fit.params, 0))},
             "episodes": outcomes,
             "notes": {"deep_tracker": "ensemble mean; deep_tracker_risk: mean + beta * spread",
                       "single": "ensemble member 0 (trained jointly, identical to alone)",
                       "envelope": ("shortest and envelope-aware A* on Route A's target-space "
                                    "envelope map; obstacles of the park are not modelled")}}
    path = results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset,
                                 seeds=[cfg.data_seed, cfg.init_seed, cfg.episode_seed],
                                 runtime_s=time.perf_counter() - t0, tables=tables, config=cfg,
                                 extra=extra)
    print(json.dumps(results.json_safe(tables), indent=1))
    print(f"metrics: {path}\nfigures: {sorted(str(p) for p in out.glob('*.png'))}")
    return json.loads(path.read_text())


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
