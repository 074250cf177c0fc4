"""Glue shared by the tracking experiments: datasets held as compact host arrays, training a
`dtrack` filter with `dtrack.train.fit`, and scoring it per time step with `dtrack.metrics`.

A dataset is a dict of numpy arrays with a leading sequence axis: `visibility`, `occupancy`
(N, T, H, W) uint8, `ego` (N, T, 3) float32, plus optional label maps and, for the chapter 6
experiments, the road `layout` (N, H, W, C) uint8 and its `layout_id` (N,). Batches are cast to float32
on the fly, so 800 sequences of 20 x 45 x 45 take ~65 MB.
"""
from __future__ import annotations

import hashlib
import os
import pathlib
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Callable, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from dtrack import filter as dt
from dtrack import baselines, bundle, metrics, train
from dtrack.train import sequence_batch
from dtrack.bundle import config_to_json


@dataclass(frozen=True)
class OptimiserFields:
    """The optimiser, validation, checkpoint and output fields of every training experiment's
    `Config` (it subclasses this and redeclares a field to change its default). Defaults are the
    thesis's schedule: Adagrad 0.01, batch 1, early stopping on the validation loss."""

    steps: int = 20000
    """Maximum optimiser steps per run."""
    batch_size: int = 1
    """Sequences per step (thesis: 1)."""
    optimizer: str = "adagrad"
    """'adagrad' (thesis), 'adam' or 'sgd'."""
    learning_rate: float = 0.01
    """Learning rate (thesis: Adagrad 0.01)."""
    grad_clip: float | None = None
    """Optional global-norm gradient clip."""
    eval_every: int = 500
    """Steps between validation passes."""
    patience: int = 10
    """Validation passes without improvement before early stopping."""
    ckpt_every: int = 500
    """Steps between orbax checkpoints."""
    out: str = "results"
    """Root folder of the results."""
    ckpt_root: str = "checkpoints"
    """Root folder of the training checkpoints (resume by rerunning the same command)."""
    progress: bool = True
    """Show a progress bar with loss and ETA."""
    coordinator: str | None = None
    """Multi-host training: 'host:port' of process 0's coordinator (or JAX_COORDINATOR_ADDRESS);
    every process runs the same command and trains its shard of each batch (docs/distributed.md)."""
    num_processes: int | None = None
    """Multi-host training: processes in the run (or JAX_NUM_PROCESSES)."""
    process_id: int | None = None
    """Multi-host training: this process's index, 0 to num_processes - 1 (or JAX_PROCESS_ID)."""

    experiment: ClassVar[str] = ""
    """The experiment's name (its module's `EXPERIMENT`), set by each `Config`."""

    @property
    def out_dir(self) -> pathlib.Path:
        """<out>/<experiment>/<preset>/: where the experiment writes its results."""
        return pathlib.Path(self.out) / self.experiment / self.preset

    def __post_init__(self):
        distributed_settings(self)  # the flags' values, checked at parse time
        require_counts(self, ("steps", "batch_size", "eval_every", "ckpt_every"))
        try:  # every TrainConfig check, at parse time and under the flag's name
            self.optimiser_config()
        except ValueError as err:
            field = str(err).split(" ", 1)[0].removeprefix("TrainConfig.")
            raise ValueError(str(err).replace(f"TrainConfig.{field}", flag(field), 1)) from None
        for name in ("out", "ckpt_root"):
            writable_folder(getattr(self, name), flag(name))

    def optimiser_config(self, *, seed: int = 0, steps: int | None = None,
                         batch_size: int | None = None) -> train.TrainConfig:
        """`dtrack.train.TrainConfig` of these fields; `steps` / `batch_size` replace the
        fields' values where given (an experiment with a second training stage)."""
        return train.TrainConfig(steps=steps or self.steps,
                                 batch_size=batch_size or self.batch_size,
                                 optimizer=self.optimizer, learning_rate=self.learning_rate,
                                 grad_clip=self.grad_clip, eval_every=self.eval_every,
                                 patience=self.patience, ckpt_every=self.ckpt_every,
                                 log_every=min(50, self.eval_every), seed=seed)


DISTRIBUTED_ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
                   "process_id": "JAX_PROCESS_ID"}
"""The environment variable each multi-host field falls back to."""


def distributed_settings(cfg) -> dict | None:
    """`{coordinator, num_processes, process_id}` of a multi-host run from `cfg`'s fields, else
    from the environment (`DISTRIBUTED_ENV`); None for a single-process run. ValueError naming
    the flag (or variable) when they are incomplete or out of range."""
    values, source = {}, {}
    for field, var in DISTRIBUTED_ENV.items():
        value = getattr(cfg, field, None)
        source[field] = flag(field)
        if value is None and os.environ.get(var):
            value, source[field] = os.environ[var], var
            if field != "coordinator":
                try:
                    value = int(value)
                except ValueError:
                    raise ValueError(f"{var} must be an integer, got {value!r}") from None
        values[field] = value
    if all(v is None for v in values.values()):
        return None
    missing = [f"{flag(f)} (or {DISTRIBUTED_ENV[f]})" for f, v in values.items() if v is None]
    if missing:
        raise ValueError(f"multi-host training needs --coordinator, --num-processes and "
                         f"--process-id together; missing {', '.join(missing)}")
    host, _, port = str(values["coordinator"]).rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"{source['coordinator']} must be 'host:port', got "
                         f"{values['coordinator']!r}")
    n, k = values["num_processes"], values["process_id"]
    if n < 1:
        raise ValueError(f"{source['num_processes']} must be >= 1, got {n}")
    if not 0 <= k < n:
        raise ValueError(f"{source['process_id']} must be in 0..{n - 1} "
                         f"({source['num_processes']}={n}), got {k}")
    if getattr(cfg, "jobs", 1) > 1:
        raise ValueError(f"--jobs must be 1 in a multi-host run (every process trains every "
                         f"model together), got {cfg.jobs}")
    return values


def init_distributed(cfg) -> bool:
    """Join the multi-host run `cfg` (or the environment) describes, once, before any JAX
    computation: `jax.distributed.initialize`, after which `jax.devices()` holds every
    process's devices and `dtrack.train.fit` splits each batch over them. `results.preset_cli`
    calls it for every training CLI. Returns True in a multi-host run."""
    settings = distributed_settings(cfg)
    if settings is None:
        return False
    if not jax.distributed.is_initialized():
        jax.distributed.initialize(settings["coordinator"], settings["num_processes"],
                                   settings["process_id"])
    return True


def flag(field: str) -> str:
    """The command-line flag of a config field: `ckpt_root` -> `--ckpt-root`."""
    return "--" + field.replace("_", "-")


def writable_folder(path: str, name: str) -> None:
    """ValueError naming `name` unless `path` is, or can be created as, a writable folder."""
    where = pathlib.Path(path).expanduser().absolute()
    for parent in (where, *where.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{name} {path!r}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise ValueError(f"{name} {path!r}: the folder {parent} is not writable")
            return


def require_examples(name: str, n: int, batch: int, batch_name: str = "--batch-size") -> None:
    """ValueError unless `n` training examples fill at least one batch of `batch`."""
    if n < batch:
        raise ValueError(f"{name} ({n}) must be >= {batch_name} ({batch}): one step needs a "
                         f"full batch of training sequences")


def require_counts(cfg, names: tuple[str, ...]) -> None:
    """ValueError naming the flag where one of `cfg`'s count fields `names` is below 1."""
    for name in names:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{flag(name)} must be >= 1, got {getattr(cfg, name)}")


def require_shown(cfg) -> None:
    """ValueError unless `cfg.shown` frames leave at least one of `cfg.seq_len` blanked."""
    if not 1 <= cfg.shown < cfg.seq_len:
        raise ValueError(f"--shown must be in [1, seq_len - 1] = [1, {cfg.seq_len - 1}], "
                         f"got {cfg.shown}")


@dataclass(frozen=True)
class TrainingFields(OptimiserFields):
    """`OptimiserFields` plus the seeds and run count of the tracking experiments."""

    runs: int = 1
    """Independent initialisations per model; the run with the best validation loss is
    evaluated and every run is listed in the tables."""
    data_seed: int = 0
    """Seed of the simulated datasets (train/val/test keys never overlap)."""
    init_seed: int = 0
    """Run r initialises with key(init_seed + r) and shuffles with seed init_seed + r."""
    jobs: int = 1
    """Models trained at once, each in its own process of one XLA thread (one per core is the
    fastest); results agree with `--jobs 1` to float rounding, not bit for bit."""
    remat: bool = False
    """Rematerialise every filter step in the backward pass (`jax.checkpoint`): a training step
    holds the carried states instead of every step's activations, for about one more forward
    pass of time (long sequences at the paper presets' resolution)."""

    def __post_init__(self):
        super().__post_init__()
        require_counts(self, ("runs", "jobs"))
        for name in ("data_seed", "init_seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{flag(name)} must be >= 0, got {getattr(self, name)}")
        if hasattr(self, "n_train"):
            require_examples("--n-train", self.n_train, self.batch_size)
        if getattr(self, "n_val", 0) < 0:
            raise ValueError(f"--n-val must be >= 0, got {self.n_val}")

    def train_config(self, run: int) -> train.TrainConfig:
        """`dtrack.train.TrainConfig` of run `run` (its shuffling seed is init_seed + run)."""
        return self.optimiser_config(seed=self.init_seed + run)


def observations(data: dict, shown: np.ndarray) -> np.ndarray:
    """Tracker inputs `(N, T, H, W, 2)` float32 of a dataset, all zeros where the input is
    blanked (`shown (T,)` False), as the baselines take them."""
    obs = np.stack([data["visibility"], data["occupancy"]], -1).astype(np.float32)
    return np.asarray(dt.blank_inputs(obs, np.asarray(shown)))


def memory_baselines(data: dict, shown: np.ndarray, cell_size: float,
                     sensor_cell: tuple[float, float]) -> dict[str, np.ndarray]:
    """Occupancy `(N, T, H, W)` of the two model-free memories on every sequence of `data`:
    `last_observed` (each cell's last observation, in grid cells) and `last_observed_warped`
    (the same memory kept in the current frame by the ego-motion)."""
    obs = observations(data, shown)
    return {"last_observed": np.stack([baselines.last_observed(o) for o in obs]),
            "last_observed_warped": np.stack([
                baselines.last_observed_warped(o, e, cell_size=cell_size, sensor_cell=sensor_cell)
                for o, e in zip(obs, data["ego"])])}


def schedule(seq_len: int, shown: int, blanked: int) -> np.ndarray:
    """Repeating show/blank schedule (thesis: 10 shown / 10 blanked); True where shown."""
    period = np.arange(seq_len) % (shown + blanked)
    return period < shown


def digest(arrays: dict) -> str:
    """sha256 of named arrays (names, dtypes, shapes and bytes): the identity of a dataset."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def fingerprint(tcfg: dt.TrackerConfig, train_data: dict, val_data: dict, shown: np.ndarray,
                keep: np.ndarray | None = None, data_seed: int | None = None) -> dict:
    """What identifies a tracker's training run beyond its `TrainConfig` (`dtrack.train.fit`
    stores it with the checkpoints): the data seed, the identity (sha256) of the training and
    validation sequences, the show/blank schedule, the kept cells and the model config."""
    fields = ("visibility", "occupancy", "ego", "layout")
    return {"data_seed": data_seed,
            "data": digest({f"{split}/{k}": v for split, d in (("train", train_data),
                                                                ("val", val_data))
                            for k, v in d.items() if k in fields}),
            "shown": [bool(s) for s in np.asarray(shown)],
            "keep": None if keep is None else digest({"keep": np.asarray(keep, bool)}),
            "model": config_to_json(tcfg)}


def train_tracker(cfg: dt.TrackerConfig, init_key: jax.Array, train_data: dict, val_data: dict,
                  shown: np.ndarray, train_cfg: train.TrainConfig,
                  ckpt_dir: pathlib.Path | None, progress: bool = True,
                  keep: np.ndarray | None = None, data_seed: int | None = None,
                  desc: str = "fit", remat: bool = False) -> train.FitResult:
    """Self-supervised training of `cfg` (loss on visible cells, blanked inputs), resumable;
    the checkpoints carry `fingerprint(...)` of the run. An empty `val_data` (no sequences)
    trains without validation."""
    params = dt.init_params(init_key, cfg)

    def loss_fn(p, batch, key):
        del key
        loss, _ = dt.sequence_loss(cfg, p, batch, remat=remat)
        return loss, {}

    def make_batch(split, idx):
        return sequence_batch(train_data if split == "train" else val_data, idx, shown, keep)

    n_val = len(val_data["ego"]) if "ego" in val_data else 0  # materialise() of no keys is {}
    return train.fit(params, loss_fn, make_batch, len(train_data["ego"]), n_val, train_cfg,
                     ckpt_dir=ckpt_dir, progress=progress, desc=desc,
                     fingerprint=fingerprint(cfg, train_data, val_data, shown, keep, data_seed))


def train_and_select(cfg, tcfg: dt.TrackerConfig, data: dict, shown: np.ndarray,
                     ckpt_base: pathlib.Path, keep: np.ndarray | None = None, label: str = ""):
    """Train `cfg.runs` initialisations of `tcfg` (run r: key `cfg.init_seed + r`, checkpoints in
    `ckpt_base`_run<r>); return the params of the best validation loss and a summary of every run
    (steps and epochs to the best validation loss = convergence).

    `cfg` is an experiment config with `runs`, `init_seed`, `batch_size`, `progress` and
    `train_config(run)`.
    """
    best, summaries = None, []
    n_train = len(data["train"]["ego"])
    for run in range(cfg.runs):
        ckpt = pathlib.Path(f"{ckpt_base}_run{run}").resolve()
        fit = train_tracker(tcfg, jax.random.key(cfg.init_seed + run), data["train"],
                            data["val"], shown, cfg.train_config(run), ckpt,
                            progress=cfg.progress, keep=keep,
                            data_seed=getattr(cfg, "data_seed", None),
                            desc=f"{label or tcfg.name} run {run}",
                            remat=getattr(cfg, "remat", False))
        summaries.append({"run": run, "best_val_loss": fit.best_val, "best_step": fit.best_step,
                          "epochs_to_converge": fit.best_step * cfg.batch_size / n_train,
                          "steps_run": fit.steps_run, "stopped_early": fit.stopped_early,
                          "train_wall_s": fit.train_time, "resumed_from_step": fit.resumed_from})
        if best is None or (fit.best_val or np.inf) < (best.best_val or np.inf):
            best = fit
    return best.params, summaries


def bundle_dir(ckpt_root: str | pathlib.Path, experiment: str, preset: str) -> pathlib.Path:
    """Where experiment `experiment`'s preset `preset` writes the bundles of its trained trackers
    (one `dtrack.bundle` folder per model name, beside its checkpoints); studies that reuse a
    trained tracker (the semantic heads) read it from there."""
    return pathlib.Path(ckpt_root) / experiment / preset / "bundles"


def best_run(runs: list[dict]) -> dict:
    """The run summary of `train_and_select` with the lowest validation loss (None or NaN, a run
    never validated or diverged, ranks last)."""
    return min(runs, key=lambda r: np.inf if r["best_val_loss"] is None
               or r["best_val_loss"] != r["best_val_loss"] else r["best_val_loss"])


def save_tracker_bundle(path: pathlib.Path, tcfg: dt.TrackerConfig, params: dict,
                        runs: list[dict], *, step_period: float, experiment: str, preset: str,
                        data: dict, shown: np.ndarray, command: str) -> pathlib.Path:
    """`dtrack.bundle.save` of a simulator-trained tracker; provenance `data` is the
    `sims.datasets` spec of its training data and `shown` its input schedule, so a later study
    rebuilds the same sequences from the bundle alone."""
    best = best_run(runs)
    return bundle.save(path, tcfg, jax.device_get(params), step_period=step_period,
                       provenance={"experiment": experiment, "preset": preset,
                                   "command": command, "data": data,
                                   "shown": [bool(v) for v in np.asarray(shown)],
                                   "steps_run": best["steps_run"],
                                   "best_step": best["best_step"],
                                   "best_val_loss": best["best_val_loss"]})


def trained_bundles(experiment: str, preset: str, names: tuple[str, ...], args: tuple[str, ...],
                    *, ckpt_root: str, out: str, progress: bool,
                    flag: str = "preset") -> dict[str, bundle.Bundle]:
    """The bundles `names` of `experiment`'s preset `preset` under `ckpt_root`. If any is
    missing, the experiment's own command trains them first, in a subprocess:
    `python -m experiments.<experiment> <preset> --train-only <args>`, where `args` selects
    the models (it restores whatever checkpoints it finds). One study's command so runs both
    stages without importing the other experiment. `flag` names the caller's option that chose
    `preset`, for the error raised when that command fails (an unknown preset, say)."""
    folder = bundle_dir(ckpt_root, experiment, preset)
    if any(not (folder / n / "bundle.json").is_file() for n in names):
        cmd = [sys.executable, "-m", f"experiments.{experiment}", preset, "--train-only",
               *args, "--ckpt-root", str(ckpt_root), "--out", str(out),
               "--progress" if progress else "--no-progress"]
        print(f"training trackers first: python {' '.join(cmd[1:])}", flush=True)
        done = subprocess.run(cmd)
        if done.returncode != 0:
            raise RuntimeError(f"{flag} {preset!r}: python {' '.join(cmd[1:])} failed with exit "
                               f"status {done.returncode} (its message is printed above)")
        absent = [n for n in names if not (folder / n / "bundle.json").is_file()]
        if absent:
            raise RuntimeError(f"python {' '.join(cmd[1:])} wrote no bundle {absent} in {folder}")
    return {n: bundle.load(folder / n) for n in names}


def run_parallel(fn: Callable, tasks: list[tuple], jobs: int) -> list:
    """`[fn(*task) for task in tasks]`, in up to `jobs` fresh processes, each pinned to its own
    core where the machine has enough (`fn` must be a module-level function and its arguments
    picklable); in this process when `jobs <= 1`.

    The training experiments pass a function that trains one model into its checkpoint folder:
    the main process then restores the finished runs instead of training them. XLA:CPU runs a
    small convolutional network on one core about as fast as on two, so `jobs` processes on
    `jobs` cores train `jobs` models at once."""
    if jobs <= 1 or len(tasks) <= 1:
        return [fn(*task) for task in tasks]
    import concurrent.futures
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    counter = ctx.Value("i", 0)
    cores = sorted(os.sched_getaffinity(0))
    with concurrent.futures.ProcessPoolExecutor(
            min(jobs, len(tasks)), mp_context=ctx, initializer=_pin_worker,
            initargs=(counter, cores)) as pool:
        return list(pool.map(fn, *zip(*tasks)))


def _pin_worker(counter, cores: list[int]) -> None:
    """Worker initialiser: the next core of `cores` (round robin over the workers)."""
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    os.sched_setaffinity(0, {cores[index % len(cores)]})


def predict_probs(cfg: dt.TrackerConfig, params: dict, data: dict, shown: np.ndarray,
                   batch_size: int = 16, keep: np.ndarray | None = None) -> np.ndarray:
    """Occupancy probabilities (N, T, H, W) of the filter on every sequence of `data`."""
    fn = jax.jit(lambda p, b: jax.nn.sigmoid(dt.sequence_loss(cfg, p, b)[1]["logits"]))
    out = []
    for start in range(0, len(data["ego"]), batch_size):
        idx = np.arange(start, min(start + batch_size, len(data["ego"])))
        out.append(np.asarray(fn(params, sequence_batch(data, idx, shown, keep))))
    return np.concatenate(out)


def f1_per_frame(prob: np.ndarray, data: dict) -> np.ndarray:
    """Per-frame F1 (N, T) against the observed occupancy on visible cells (thesis metric; a
    frame with no occupied cell scores 0)."""
    scores = metrics.frame_scores(jnp.asarray(prob), data["occupancy"].astype(np.float32),
                                  data["visibility"].astype(np.float32))
    return np.asarray(scores.f1)


def timed(fn: Callable, *args, repeats: int = 5) -> float:
    """Median wall time (s) of a jitted call after one warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))
