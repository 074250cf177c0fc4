"""A generic, resumable training loop for any `loss_fn(params, batch, key) -> (loss, aux)`.

One jitted, state-donating `train_step` compiled once; validation every `eval_every` steps with
early stopping on the validation loss; orbax checkpoints from which an interrupted run resumes and
ends with params bit-identical to an uninterrupted one, because the batch and the PRNG key of every
step are functions of `(seed, step)` alone.

Data parallel: the batch of every step is split along its leading axis over a mesh of every
device (`DataParallel`, all processes' devices in a multi-host run, each process making only its
own rows), the params and optimiser state are replicated, and the gradient of the mean loss is
then the mean over the global batch. One device is the same code path and bit-identical to a
run without a mesh; see docs/distributed.md.

Steps are counted from 1: "step k" is the k-th optimiser update, after which `state.step == k`;
history entries, checkpoints and error messages all use this count. Checkpoints are verified on
restore and tied to the run (see `dtrack.checkpoints` and docs/reliability.md).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
import pathlib
import time
import warnings
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from dtrack.checkpoints import CheckpointError, Checkpoints, CheckpointWarning  # noqa: F401
from dtrack.tracing import CountingJit

PyTree = Any
LossFn = Callable[[PyTree, PyTree, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]
MakeBatch = Callable[[str, np.ndarray], PyTree]

DATA_AXIS = "data"
"""Mesh axis name of the batch dimension."""
OPTIMIZERS = ("adagrad", "adam", "sgd")
_RESERVED_METRICS = ("loss", "grad_norm")
# Config fields that decide the trajectory: a checkpoint only resumes a run that agrees on them.
_TRAJECTORY_FIELDS = ("batch_size", "optimizer", "learning_rate", "grad_clip", "seed",
                      "eval_every", "log_every")


def _require_ratio(name, value):
    if value is not None and not (isinstance(value, numbers.Real) and 1 < value < math.inf):
        raise ValueError(f"TrainConfig.{name} must be a finite number > 1 or None, got {value!r}")


def _require_int(name, value, minimum, allow_none=False):
    if allow_none and value is None:
        return
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < minimum:
        none = " or None" if allow_none else ""
        raise ValueError(f"TrainConfig.{name} must be an integer >= {minimum}{none}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of `fit`; the defaults follow the thesis (Adagrad, lr 0.01, batch 1)."""

    steps: int = 1000
    """Total optimiser steps of the run (a resumed run counts the steps already done)."""
    batch_size: int = 1
    """Training examples per step; an epoch is `n_train // batch_size` steps (the rest dropped)."""
    optimizer: str = "adagrad"
    """One of 'adagrad', 'adam', 'sgd'."""
    learning_rate: float = 0.01
    """Optimiser step size."""
    grad_clip: float | None = None
    """Clip gradients to this global norm before the optimiser; None disables clipping."""
    eval_every: int = 100
    """Steps between validation passes (validation happens only at multiples of it)."""
    patience: int | None = 10
    """Stop after this many validations without a new best validation loss; None never stops."""
    ckpt_every: int = 500
    """Steps between checkpoints (one is also written at the end)."""
    log_every: int = 50
    """Steps per logged train-loss window (a window mean is one history entry)."""
    seed: int = 0
    """Seed of the epoch shuffles and of the per-step PRNG keys given to `loss_fn`."""
    max_to_keep: int = 2
    """Checkpoints kept on disk."""
    max_loss_ratio: float | None = 1e3
    """Divergence guard: stop when a log window's mean loss exceeds this multiple of the first
    step's loss (checked when that loss is > 0); None disables it."""
    max_grad_ratio: float | None = 1e6
    """Divergence guard: stop when a log window's mean gradient norm exceeds this multiple of the
    first step's; None disables it."""

    def __post_init__(self):
        _require_int("steps", self.steps, 1)
        _require_int("batch_size", self.batch_size, 1)
        _require_int("eval_every", self.eval_every, 1)
        _require_int("patience", self.patience, 1, allow_none=True)
        _require_int("ckpt_every", self.ckpt_every, 1)
        _require_int("log_every", self.log_every, 1)
        _require_int("seed", self.seed, 0)
        _require_int("max_to_keep", self.max_to_keep, 1)
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"TrainConfig.optimizer must be one of {OPTIMIZERS}, "
                             f"got {self.optimizer!r}")
        if not (isinstance(self.learning_rate, numbers.Real) and 0 < self.learning_rate < math.inf):
            raise ValueError(f"TrainConfig.learning_rate must be a finite number > 0, "
                             f"got {self.learning_rate!r}")
        if self.grad_clip is not None and not (
            isinstance(self.grad_clip, numbers.Real) and 0 < self.grad_clip < math.inf
        ):
            raise ValueError(f"TrainConfig.grad_clip must be a finite number > 0 or None, "
                             f"got {self.grad_clip!r}")
        _require_ratio("max_loss_ratio", self.max_loss_ratio)
        _require_ratio("max_grad_ratio", self.max_grad_ratio)


@struct.dataclass
class TrainState:
    """Everything a resumed run needs; a pytree, donated to and returned by `train_step`."""

    step: jax.Array  # () int32, optimiser updates done
    params: PyTree
    opt_state: PyTree
    key: jax.Array  # (2,) uint32, step k's loss_fn key is fold_in(key, k - 1)
    best_params: PyTree  # params at best_step (a copy of the initial params before any eval)
    best_val: jax.Array  # () float32, best validation loss so far, inf before the first eval
    best_step: jax.Array  # () int32, step of best_params, 0 before the first eval
    evals_since_best: jax.Array  # () int32, validations since best_val last improved
    log_sums: dict[str, jax.Array]  # name -> () float32, scalar metrics summed over the window
    log_count: jax.Array  # () int32, steps in the current log window
    bad_step: jax.Array  # () int32, first step whose loss or gradient was non-finite, 0 if none
    bad_loss: jax.Array  # () float32, loss at bad_step
    bad_grad_norm: jax.Array  # () float32, gradient global norm at bad_step


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What `fit` returns."""

    params: PyTree
    """Best params by validation loss; the last params if n_val == 0 or no validation happened."""
    state: TrainState
    """Final training state (its `params` are the last ones, not the best)."""
    history: dict[str, np.ndarray]
    """'train_step' and 'train/<name>' (window means of every scalar metric, 'train/loss' among
    them) per log step; 'val_step' and 'val/loss' per validation. Covers resumed parts too."""
    best_step: int
    """Step of `params`."""
    best_val: float
    """Validation loss of `params`, NaN if they were never validated."""
    stopped_early: bool
    """True if `patience` validations passed without improvement (now or in a resumed run)."""
    steps_run: int
    """Optimiser steps done in total (`state.step`)."""
    resumed_from: int
    """Step of the checkpoint this call started from, 0 for a fresh run."""
    wall_time: float
    """Seconds spent in this call."""
    traces: dict[str, int]
    """Times `train_step` and `eval_step` were traced (compiled) in this call."""
    damaged_checkpoints: tuple[str, ...] = ()
    """`'<step>: <reason>'` of damaged checkpoint steps set aside before resuming (also warned)."""
    train_time: float = math.nan
    """Seconds of step loop over every call that built this run (resumes included), as
    recorded with the newest checkpoint and this call's loop."""
    n_devices: int = 1
    """Devices the batch of this call was split over (all processes' devices together)."""


class DataParallel:
    """The mesh `fit` trains on: one axis `DATA_AXIS` over `devices` (all of `jax.devices()`,
    i.e. every process's, by default), ordered by process so that each process owns one
    contiguous block of a batch's rows. Batches are split along their leading axis; the
    training state is replicated."""

    def __init__(self, devices: Sequence[jax.Device] | None = None):
        devices = sorted(jax.devices() if devices is None else devices,
                         key=lambda d: (d.process_index, d.id))
        if not devices:
            raise ValueError("devices must hold at least one device, got none")
        self.mesh = Mesh(np.array(devices), (DATA_AXIS,))
        self.replicated = NamedSharding(self.mesh, PartitionSpec())
        self.split = NamedSharding(self.mesh, PartitionSpec(DATA_AXIS))
        self.n_devices = len(devices)
        self.n_processes = len({d.process_index for d in devices})

    def check_batch_size(self, batch_size: int) -> None:
        """ValueError unless `batch_size` splits evenly over the devices."""
        if batch_size % self.n_devices:
            raise ValueError(f"batch_size must be divisible by the device count "
                             f"({self.n_devices}), got batch_size={batch_size}; pick a multiple "
                             f"of {self.n_devices} or fewer devices")

    def replicate(self, tree: PyTree) -> PyTree:
        """`tree` copied to every device of the mesh."""
        return jax.device_put(tree, self.replicated)

    def rows(self, n: int) -> slice:
        """The rows of an `n`-example batch that this process's devices hold (all of them with
        one process); `n` must be divisible by the device count."""
        if self.n_processes == 1:
            return slice(0, n)
        spans = [idx[0].indices(n)[:2]
                 for idx in self.split.addressable_devices_indices_map((n,)).values()]
        start, stop = min(a for a, _ in spans), max(b for _, b in spans)
        assert stop - start == sum(b - a for a, b in spans), spans  # contiguous by construction
        return slice(start, stop)

    def batch(self, make_batch: MakeBatch, split: str, indices: np.ndarray,
              local: PyTree | None = None) -> PyTree:
        """The device batch of examples `indices`: split over the devices when their number
        divides it, else replicated (a short last validation batch). Each process calls
        `make_batch` on its own rows only; `local` is that host batch when already made."""
        n = len(indices)
        if n % self.n_devices:
            return self.replicate(make_batch(split, indices) if local is None else local)
        mine = indices if self.n_processes == 1 else indices[self.rows(n)]
        return self.place(make_batch(split, mine) if local is None else local, n, len(mine))

    def place(self, host: PyTree, n: int, n_local: int) -> PyTree:
        """Device arrays of a host batch of this process's `n_local` rows of `n`: every leaf
        whose leading axis has length `n_local` is split over the devices, the others (shared
        by all examples, e.g. a schedule) are replicated."""

        def leaf(x):
            shape = np.shape(x)
            if not shape or shape[0] != n_local:
                return jax.device_put(x, self.replicated)
            if self.n_processes == 1:
                return jax.device_put(x, self.split)
            return jax.make_array_from_process_local_data(self.split, np.asarray(x),
                                                          (n, *shape[1:]))

        return jax.tree.map(leaf, host)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """The optimiser of `cfg`, behind a global-norm clip when `cfg.grad_clip` is set."""
    tx = {"adagrad": optax.adagrad, "adam": optax.adam, "sgd": optax.sgd}[cfg.optimizer]
    tx = tx(cfg.learning_rate)
    if cfg.grad_clip is not None:
        tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), tx)
    return tx


@functools.lru_cache(maxsize=4)
def _epoch_permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    perm = np.random.default_rng((seed, epoch)).permutation(n)
    perm.flags.writeable = False
    return perm


def batch_indices(seed: int, step: int, n_train: int, batch_size: int) -> np.ndarray:
    """Indices of the training examples of step `step` (>= 1), a function of its arguments only.

    Epoch `e` visits the examples in the order `default_rng((seed, e)).permutation(n_train)`, in
    `n_train // batch_size` batches; the last `n_train % batch_size` of that order are skipped.
    """
    steps_per_epoch = n_train // batch_size
    epoch, j = divmod(step - 1, steps_per_epoch)
    return _epoch_permutation(seed, epoch, n_train)[j * batch_size:(j + 1) * batch_size].copy()


def padded_chunks(n: int, chunk: int):
    """Index arrays `(chunk,)` covering 0..n-1 in order, the last one padded by repeating its
    last index so that every call has one shape (one compilation), with how many are real."""
    for start in range(0, n, chunk):
        idx = np.arange(start, min(start + chunk, n))
        yield np.concatenate([idx, np.full(chunk - len(idx), idx[-1])]), len(idx)


def sequence_batch(data: Mapping[str, np.ndarray], idx: np.ndarray, shown: np.ndarray,
                   keep: np.ndarray | None = None) -> dict:
    """The float32 batch of `dtrack.filter.sequence_loss` made of rows `idx` of a dataset of
    `visibility`, `occupancy` `(N, T, H, W)` and `ego` `(N, T, 3)` (and `layout` `(N, H, W, C)`
    where it has one), on the schedule `shown` `(T,)`; `keep` `(T, H, W)` bool: cells that stay
    visible while blanked."""
    batch = {"visibility": data["visibility"][idx].astype(np.float32),
             "occupancy": data["occupancy"][idx].astype(np.float32),
             "ego": data["ego"][idx].astype(np.float32), "shown": shown}
    if "layout" in data:
        batch["layout"] = data["layout"][idx].astype(np.float32)
    if keep is not None:
        batch["keep"] = keep
    return batch


def _scalar_names(metrics_shape: dict) -> tuple[str, ...]:
    return tuple(sorted(k for k, v in metrics_shape.items() if getattr(v, "shape", None) == ()))


def _keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """Independent base keys of the training steps and of the validation passes."""
    train_key, eval_key = jax.random.split(jax.random.PRNGKey(seed))
    return train_key, eval_key


def _i32(value) -> jax.Array:
    return jnp.array(value, jnp.int32)


def _f32(value) -> jax.Array:
    return jnp.array(value, jnp.float32)


def _strong_copy(x) -> jax.Array:
    # A fresh, non-weakly-typed buffer: the caller's arrays are never donated, and the first
    # step's output has the same types as its input (no second compile).
    x = jnp.asarray(x)
    return jnp.array(x, dtype=x.dtype)


def init_state(params: PyTree, tx: optax.GradientTransformation, seed: int,
               log_names: tuple[str, ...], parallel: DataParallel | None = None) -> TrainState:
    """Fresh state at step 0, replicated over `parallel`'s mesh when given (as `fit` does);
    `log_names` are the scalar metrics summed per log window."""
    params = jax.tree.map(_strong_copy, params)
    state = TrainState(
        step=_i32(0), params=params, opt_state=tx.init(params), key=_keys(seed)[0],
        best_params=jax.tree.map(jnp.copy, params), best_val=_f32(jnp.inf), best_step=_i32(0),
        evals_since_best=_i32(0), log_sums={name: _f32(0) for name in log_names},
        log_count=_i32(0), bad_step=_i32(0), bad_loss=_f32(0), bad_grad_norm=_f32(0),
    )
    return state if parallel is None else parallel.replicate(state)


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation, log_every: int,
                    parallel: DataParallel | None = None) -> CountingJit:
    """`train_step(state, batch) -> (state, metrics)`, jitted with the state donated.

    Its outputs are replicated over `parallel`'s mesh (all devices by default); the batch comes
    split over it (`DataParallel.batch`), so `loss_fn`'s mean, and the gradient, are over the
    global batch, XLA inserting the cross-device reduction.

    The PRNG key of `loss_fn` is derived inside from `(state.key, state.step)`, so the step
    needs no key argument and a resumed run draws the same keys. Non-finite loss or gradients
    set `bad_step` once (the first occurrence) without any host transfer; `fit` reads it at its
    sync points. `metrics` are `{'loss', 'grad_norm', **aux}` of this step.
    """

    def train_step(state: TrainState, batch: PyTree):
        key = jax.random.fold_in(state.key, state.step)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes float decays, int32 counts
            updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        step = state.step + 1
        grad_norm = optax.tree.norm(grads)
        metrics = {**aux, "loss": loss, "grad_norm": grad_norm}
        new_window = state.step % log_every == 0
        log_sums = {k: jnp.where(new_window, 0.0, s) + metrics[k].astype(jnp.float32)
                    for k, s in state.log_sums.items()}
        first_bad = (state.bad_step == 0) & ~(jnp.isfinite(loss) & jnp.isfinite(grad_norm))
        state = state.replace(
            step=step, params=params, opt_state=opt_state, log_sums=log_sums,
            log_count=jnp.where(new_window, 0, state.log_count) + 1,
            bad_step=jnp.where(first_bad, step, state.bad_step),
            bad_loss=jnp.where(first_bad, loss.astype(jnp.float32), state.bad_loss),
            bad_grad_norm=jnp.where(first_bad, grad_norm.astype(jnp.float32),
                                    state.bad_grad_norm),
        )
        return state, metrics

    parallel = parallel or DataParallel()
    return CountingJit(train_step, donate_argnums=0, out_shardings=parallel.replicated)


def _record_eval(state: TrainState, val_loss: jax.Array) -> TrainState:
    """Keep the params if `val_loss` beats the best so far; count validations since the best."""
    improved = val_loss < state.best_val
    pick = functools.partial(jnp.where, improved)
    return state.replace(
        best_params=jax.tree.map(pick, state.params, state.best_params),
        best_val=pick(val_loss.astype(jnp.float32), state.best_val),
        best_step=pick(state.step, state.best_step),
        evals_since_best=jnp.where(improved, 0, state.evals_since_best + 1),
    )


def evaluate(eval_step: Callable, params: PyTree, make_batch: MakeBatch, n_val: int,
             batch_size: int, key: jax.Array, parallel: DataParallel | None = None) -> jax.Array:
    """Mean validation loss over examples `0..n_val-1`, batch losses weighted by batch size.

    Batches are split over `parallel`'s mesh (all devices by default) when the device count
    divides them, else replicated. Returns a replicated device scalar (no host sync); the last
    batch may be smaller (one more compile).
    """
    parallel = parallel or DataParallel()
    total = parallel.replicate(jnp.zeros((), jnp.float32))
    for i, start in enumerate(range(0, n_val, batch_size)):
        indices = np.arange(start, min(start + batch_size, n_val))
        batch = parallel.batch(make_batch, "val", indices)
        loss = eval_step(params, batch, jax.random.fold_in(key, i))
        total = total + loss.astype(jnp.float32) * len(indices)
    return total / n_val


def _raise_if_bad(state: TrainState, cfg: TrainConfig, last_ckpt: int | None) -> None:
    bad = jax.device_get((state.bad_step, state.bad_loss, state.bad_grad_norm))
    bad_step, loss, grad_norm = (x.item() for x in bad)
    if bad_step:
        saved = f" The last checkpoint is step {last_ckpt}." if last_ckpt else ""
        raise FloatingPointError(
            f"non-finite training loss at step {bad_step}: loss={loss}, gradient norm={grad_norm}. "
            f"Try a lower learning_rate (now {cfg.learning_rate}) or set grad_clip "
            f"(now {cfg.grad_clip}), and check the data of that step "
            f"(train.batch_indices(seed={cfg.seed}, step={bad_step}, ...)).{saved}"
        )


def _validate_fit_args(n_train, n_val, cfg, val_batch_size):
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    if isinstance(n_train, bool) or isinstance(n_val, bool):
        raise ValueError(f"n_train and n_val must be integers, got {n_train!r}, {n_val!r}")
    if not isinstance(n_train, numbers.Integral) or n_train < cfg.batch_size:
        raise ValueError(f"n_train must be an integer >= batch_size ({cfg.batch_size}), "
                         f"got {n_train!r}")
    if not isinstance(n_val, numbers.Integral) or n_val < 0:
        raise ValueError(f"n_val must be an integer >= 0, got {n_val!r}")
    if val_batch_size is not None and (not isinstance(val_batch_size, numbers.Integral)
                                       or val_batch_size < 1):
        raise ValueError(f"val_batch_size must be an integer >= 1 or None, got {val_batch_size!r}")


def _log_names(loss_fn, params, batch) -> tuple[str, ...]:
    """Scalar metric names of `loss_fn`, checked on shapes only (nothing runs)."""
    loss, aux = jax.eval_shape(loss_fn, params, batch, jax.random.PRNGKey(0))
    if getattr(loss, "shape", None) != ():
        raise ValueError(f"loss_fn must return (scalar loss, aux dict), got loss of shape "
                         f"{getattr(loss, 'shape', type(loss))}")
    if not isinstance(aux, dict) or set(aux) & set(_RESERVED_METRICS):
        raise ValueError(f"loss_fn's aux must be a dict without the keys {_RESERVED_METRICS}, "
                         f"got {aux if not isinstance(aux, dict) else sorted(aux)}")
    return _scalar_names({**aux, "loss": loss, "grad_norm": loss})


def _check_init_params(params) -> None:
    """init_params: a non-empty pytree of finite floating-point arrays."""
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    if not leaves:
        raise ValueError("init_params has no array leaves")
    for path, leaf in leaves:
        name = f"init_params{jax.tree_util.keystr(path)}"
        dtype = getattr(leaf, "dtype", None) or np.asarray(leaf).dtype
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"{name} must be a floating-point array, got dtype {dtype}")
        if not np.isfinite(np.asarray(jax.device_get(leaf))).all():
            raise ValueError(f"{name} contains NaN or infinite values")


def _fingerprint(fingerprint) -> dict:
    """The caller's run fingerprint as plain JSON (tuples become lists, as in the record)."""
    if fingerprint is None:
        return {}
    if not isinstance(fingerprint, Mapping) or not all(isinstance(k, str) for k in fingerprint):
        raise TypeError(f"fingerprint must be a mapping of str to JSON values, got "
                        f"{type(fingerprint).__name__}")
    for k, v in fingerprint.items():
        try:
            json.dumps(v, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise TypeError(f"fingerprint[{k!r}] must be a finite JSON value (number, string, "
                            f"list, dict): {err}") from None
    return json.loads(json.dumps(dict(fingerprint), sort_keys=True))


def fit(
    init_params: PyTree,
    loss_fn: LossFn,
    make_batch: MakeBatch,
    n_train: int,
    n_val: int,
    cfg: TrainConfig,
    *,
    ckpt_dir: str | pathlib.Path | None = None,
    progress: bool = True,
    desc: str = "fit",
    val_batch_size: int | None = None,
    fingerprint: Mapping[str, Any] | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> FitResult:
    """Train `init_params` on `loss_fn`, resuming from `ckpt_dir` if it holds a checkpoint.

    Args:
      init_params: initial parameter pytree (copied, never modified).
      loss_fn: `(params, batch, key) -> (loss, aux)`, pure and jittable; `loss` a scalar, `aux` a
        dict of metrics (its scalar entries are averaged per log window into the history).
      make_batch: `(split, indices) -> batch`, split 'train' or 'val', `indices` a numpy int
        array; the batch pytree may be numpy or device arrays.
      n_train: training examples; step k uses `batch_indices(cfg.seed, k, n_train, batch_size)`.
      n_val: validation examples, all scored every `cfg.eval_every` steps; 0 disables validation
        and early stopping (the result then holds the last params).
      cfg: hyper-parameters.
      ckpt_dir: checkpoint directory; None trains without checkpoints.
      progress: show a tqdm bar (window-mean loss, last validation loss, ETA).
      desc: the bar's label (what is being trained, on what).
      val_batch_size: examples per validation batch, `cfg.batch_size` by default.
      fingerprint: what identifies the run beyond `cfg` and the sizes, which `fit` cannot see
        (data seed and identity, schedule, model config): JSON values by name, stored with the
        checkpoints; resuming under another fingerprint is a ValueError naming the field.
      devices: the devices the batch is split over (`DataParallel`), all of `jax.devices()`
        by default, every process's in a multi-host run (`jax.distributed.initialize`), where
        each process makes only its own rows of each batch. The count is recorded with the
        checkpoints; resuming under another count warns (the trajectory then agrees to float
        rounding, not bit for bit). The returned params are this process's local copy.

    Raises:
      FloatingPointError: a training loss or gradient, or a validation loss, is non-finite; the
        message names the first bad step. Checked at every log, validation and checkpoint step and
        at the end; nothing after the bad step is checkpointed. Also raised, with the window, when
        a log window's mean loss or gradient norm exceeds `cfg.max_loss_ratio` /
        `cfg.max_grad_ratio` times the first step's (divergence that stays finite).
      ValueError: invalid arguments (a batch_size the device count does not divide among
        them); a checkpoint from a run with other settings, fingerprint or
        model, or past `cfg.steps`; `CheckpointError` (a ValueError) when every checkpoint step
        is damaged. A damaged newest step is set aside with a `CheckpointWarning` and the newest
        good one restored.
    """
    start_time = time.perf_counter()
    _validate_fit_args(n_train, n_val, cfg, val_batch_size)
    if not (callable(loss_fn) and callable(make_batch)):
        raise TypeError("loss_fn and make_batch must be callables")
    _check_init_params(init_params)
    val_batch_size = val_batch_size or cfg.batch_size
    parallel = DataParallel(devices)
    parallel.check_batch_size(cfg.batch_size)
    tx = make_optimizer(cfg)
    first_batch = make_batch("train", batch_indices(cfg.seed, 1, n_train, cfg.batch_size))
    log_names = _log_names(loss_fn, init_params, first_batch)
    # One process makes the whole first batch: it is step 1's. Several make their own rows.
    first_batch = (parallel.place(first_batch, cfg.batch_size, cfg.batch_size)
                   if parallel.n_processes == 1 else None)
    make_init = functools.partial(init_state, tx=tx, seed=cfg.seed, log_names=log_names)
    run_id = {k: _json_number(getattr(cfg, k)) for k in _TRAJECTORY_FIELDS}
    run_id.update(n_train=int(n_train), n_val=int(n_val), val_batch_size=int(val_batch_size),
                  fingerprint=_fingerprint(fingerprint))
    history = {"train_step": [], **{f"train/{name}": [] for name in log_names},
               "val_step": [], "val/loss": []}
    ckpts = Checkpoints(ckpt_dir, cfg.max_to_keep) if ckpt_dir is not None else None
    guard, damaged = None, ()
    try:
        abstract = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=parallel.replicated),
            jax.eval_shape(make_init, init_params))
        restored = ckpts.restore(abstract, run_id, cfg.steps) if ckpts else None
        if restored is None:
            state, resumed_from, earlier = make_init(init_params, parallel=parallel), 0, 0.0
        else:
            state, history, resumed_from = restored.state, restored.record["history"], restored.step
            guard, damaged, first_batch = _guard_of(restored.record), restored.damaged, None
            earlier = float(restored.record.get("train_time_s", 0.0))
            _warn_device_count(restored, parallel.n_devices, ckpts.directory)
        loop = _Loop(cfg, loss_fn, tx, make_batch, n_train, n_val, val_batch_size, ckpts,
                     history, run_id, progress, guard, earlier, desc, parallel)
        state, stopped_early = loop.run(state, first_batch)
    finally:
        if ckpts:
            ckpts.close()
    result = _result(state, history, n_val, stopped_early, resumed_from, start_time, loop.traces)
    if parallel.n_processes > 1:  # a local copy, usable with this process's own arrays
        result = dataclasses.replace(result, params=jax.tree.map(
            lambda x: x.addressable_data(0), result.params))
    return dataclasses.replace(result, damaged_checkpoints=damaged, train_time=loop.train_time,
                               n_devices=parallel.n_devices)


def _warn_device_count(restored, n_devices: int, where) -> None:
    """Warn when the checkpoint was written by a run on another device count (records without
    a count predate data parallelism: one device)."""
    saved = int(restored.record.get("n_devices", 1))
    if saved != n_devices:
        warnings.warn(
            f"checkpoint step {restored.step} in {where} was written by a run on {saved} "
            f"device(s), this run has {n_devices}: it resumes with the same batches and keys, but "
            f"the gradient reductions differ, so it matches an uninterrupted run to float "
            f"rounding, not bit for bit", CheckpointWarning, stacklevel=3)


def _guard_of(record: dict) -> dict | None:
    """The divergence guard's reference of a restored run: its first step's loss and gradient
    norm, or (records written before the guard) its first logged window."""
    if isinstance(record.get("guard"), dict):
        return record["guard"]
    history = record["history"]
    if history.get("train/loss") and history.get("train/grad_norm"):
        return {"step": int(history["train_step"][0]), "loss": history["train/loss"][0],
                "grad_norm": history["train/grad_norm"][0]}
    return None


class _Loop:
    """The step loop of `fit`: train, log, validate, checkpoint, with host syncs only there."""

    def __init__(self, cfg, loss_fn, tx, make_batch, n_train, n_val, val_batch_size, ckpts,
                 history, run_id, progress, guard, earlier_time=0.0, desc="fit", parallel=None):
        self.desc, self.parallel = desc, parallel or DataParallel()
        self.cfg, self.make_batch, self.n_train, self.n_val = cfg, make_batch, n_train, n_val
        self.earlier_time, self.start = earlier_time, time.perf_counter()
        self.val_batch_size, self.ckpts, self.history = val_batch_size, ckpts, history
        self.run_id, self.progress = run_id, progress
        self.guard, self.first_metrics = guard, None  # the guard's reference, once it is read
        self.train_step = make_train_step(loss_fn, tx, cfg.log_every, self.parallel)
        replicated = self.parallel.replicated
        self.eval_step = CountingJit(functools.partial(_loss_only, loss_fn),
                                     out_shardings=replicated)
        self.record_eval = jax.jit(_record_eval, donate_argnums=0, out_shardings=replicated)
        self.eval_key = _keys(cfg.seed)[1]
        self.postfix = {}

    @property
    def traces(self) -> dict[str, int]:
        return {"train_step": self.train_step.traces, "eval_step": self.eval_step.traces}

    def run(self, state: TrainState, first_batch) -> tuple[TrainState, bool]:
        cfg = self.cfg
        step = int(state.step)
        stopped = self._patience_exhausted(int(state.evals_since_best))
        bar = tqdm(total=cfg.steps, initial=step, disable=not self.progress, unit="step",
                   desc=self.desc, dynamic_ncols=True)
        try:
            batch = first_batch
            while step < cfg.steps and not stopped:
                if batch is None:
                    batch = self.parallel.batch(
                        self.make_batch, "train",
                        batch_indices(cfg.seed, step + 1, self.n_train, cfg.batch_size))
                state, metrics = self.train_step(state, batch)
                if self.guard is None and self.first_metrics is None:
                    self.first_metrics = (step + 1, metrics["loss"], metrics["grad_norm"])
                batch, step = None, step + 1
                bar.update()
                state, stopped = self._sync_point(state, step, bar)
            _raise_if_bad(state, cfg, self.last_ckpt)
            self._save(step, state)
        finally:
            bar.close()
        return state, stopped

    def _sync_point(self, state, step, bar):
        """Host work of step `step`, if it is a log, validation, checkpoint or final step."""
        cfg = self.cfg
        log = step % cfg.log_every == 0
        val = self.n_val > 0 and step % cfg.eval_every == 0
        ckpt = self.ckpts is not None and step % cfg.ckpt_every == 0
        if not (log or val or ckpt or step == cfg.steps):
            return state, False
        _raise_if_bad(state, cfg, self.last_ckpt)
        self._read_guard()
        if log:
            self._log(state, step)
            self._check_divergence(step)
        stopped = False
        if val:
            state, stopped = self._validate(state, step)
        if ckpt or stopped:
            self._save(step, state)
        bar.set_postfix(self.postfix, refresh=False)
        return state, stopped

    def _log(self, state, step):
        sums, count = jax.device_get((state.log_sums, state.log_count))
        self.history["train_step"].append(step)
        for name, total in sums.items():
            self.history[f"train/{name}"].append(float(total) / int(count))
        self.postfix["loss"] = f"{self.history['train/loss'][-1]:.4g}"

    def _validate(self, state, step):
        val = evaluate(self.eval_step, state.params, self.make_batch, self.n_val,
                       self.val_batch_size, self.eval_key, self.parallel)
        state = self.record_eval(state, val)
        val, since = (x.item() for x in jax.device_get((val, state.evals_since_best)))
        if not math.isfinite(val):
            raise FloatingPointError(
                f"non-finite validation loss at step {step}: {val} (training loss and gradients "
                f"were finite). Check the validation data, or try a lower learning_rate "
                f"(now {self.cfg.learning_rate}) or set grad_clip (now {self.cfg.grad_clip}).")
        self.history["val_step"].append(step)
        self.history["val/loss"].append(val)
        self.postfix["val"] = f"{val:.4g}"
        return state, self._patience_exhausted(since)

    def _read_guard(self):
        """The first step's loss and gradient norm (device scalars kept since that step)."""
        if self.guard is None and self.first_metrics is not None:
            step, loss, grad_norm = self.first_metrics
            loss, grad_norm = (float(x) for x in jax.device_get((loss, grad_norm)))
            self.guard = {"step": int(step), "loss": loss, "grad_norm": grad_norm}

    def _check_divergence(self, step):
        """FloatingPointError when this log window's mean loss or gradient norm has grown past
        its bound relative to the first step: divergence that stays finite."""
        cfg, ref = self.cfg, self.guard
        if ref is None:
            return
        for name, ratio, field in (("loss", cfg.max_loss_ratio, "max_loss_ratio"),
                                   ("gradient norm", cfg.max_grad_ratio, "max_grad_ratio")):
            key = "loss" if name == "loss" else "grad_norm"
            value, first = self.history[f"train/{key}"][-1], ref[key]
            if ratio is None or not first > 0 or not value > ratio * first:
                continue
            start = step - (step - 1) % cfg.log_every
            saved = f" The last checkpoint is step {self.last_ckpt}." if self.last_ckpt else ""
            raise FloatingPointError(
                f"training diverged by step {step}: the mean {name} of steps {start}-{step} is "
                f"{value:.4g}, more than {ratio:g} x its value at step {ref['step']} ({first:.4g}; "
                f"TrainConfig.{field}). Try a lower learning_rate (now {cfg.learning_rate}) or set "
                f"grad_clip (now {cfg.grad_clip}), and check the data of those steps "
                f"(train.batch_indices(seed={cfg.seed}, step={start}, ...)).{saved}")

    @property
    def train_time(self) -> float:
        """Loop seconds of this call plus those recorded by the calls it resumed."""
        return self.earlier_time + time.perf_counter() - self.start

    @property
    def last_ckpt(self) -> int | None:
        return self.ckpts.last_saved if self.ckpts is not None else None

    def _patience_exhausted(self, evals_since_best: int) -> bool:
        patience = self.cfg.patience
        return self.n_val > 0 and patience is not None and evals_since_best >= patience

    def _save(self, step, state):
        if self.ckpts is not None:
            # Every process takes part (orbax synchronises them); process 0 alone writes.
            # The device count is not part of the run's identity: resuming on another warns.
            self.ckpts.save(step, state, {"run": self.run_id, "history": self.history,
                                          "guard": self.guard, "train_time_s": self.train_time,
                                          "n_devices": self.parallel.n_devices,
                                          "n_processes": self.parallel.n_processes})


def _json_number(value):
    """Plain Python numbers for the JSON record (NumPy scalars pass the config checks too)."""
    if isinstance(value, numbers.Integral):
        return int(value)
    return float(value) if isinstance(value, numbers.Real) else value


def _loss_only(loss_fn, params, batch, key):
    return loss_fn(params, batch, key)[0]


def _result(state, history, n_val, stopped_early, resumed_from, start_time, traces) -> FitResult:
    step, best_step, best_val = (x.item() for x in
                                 jax.device_get((state.step, state.best_step, state.best_val)))
    if n_val == 0 or best_step == 0:
        params, best_step, best_val = state.params, step, math.nan
    else:
        params = state.best_params
    return FitResult(
        params=params, state=state, history={k: np.asarray(v) for k, v in history.items()},
        best_step=best_step, best_val=best_val, stopped_early=stopped_early, steps_run=step,
        resumed_from=resumed_from, wall_time=time.perf_counter() - start_time, traces=traces,
    )
