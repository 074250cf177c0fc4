"""Deep ensembles of trackers as one batched computation: K initialisations of one architecture
stacked along a leading member axis, trained together by one jitted step and run together
(vmapped on accelerators, a compiled loop over the members on CPU: see `strategy`).

    params = ensemble.init_params(jax.random.key(0), cfg, k=4)      # every leaf (4, ...)
    fit = ensemble.fit(cfg, params, make_batch, n_train, n_val, train_cfg)   # one compile
    state = ensemble.init_state(cfg, 4)
    state, probs = ensemble.step(cfg, fit.params, state, obs, ego)  # probs (4, H, W)
    future = ensemble.predict(cfg, fit.params, state, 10)           # (4, 10, H, W)
    mean, spread = ensemble.mean_and_spread(future)                 # (10, H, W) each

The training loss is the sum of the members' losses, so each member receives exactly its own
gradient: with Adam, Adagrad or SGD the members train as they would alone (a global-norm
`grad_clip` is the exception, it clips the members' joint norm). Members see the same batches;
their diversity comes from their initialisations, as in Lakshminarayanan et al. (2017).
The ensemble's prediction is the mean of the members' probabilities; its spread is their
standard deviation, the epistemic term a risk-averse planner pays for.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dtrack import filter as dt
from dtrack.configs import TrackerConfig

__all__ = ["strategy", "set_strategy", "init_params", "stack", "member", "size", "init_state",
           "sequence_loss", "run_logits", "step", "predict", "mean_and_spread", "fit"]


def _check_k(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k (ensemble members) must be an integer >= 1, got {k!r}")
    return int(k)


def init_params(key: jax.Array, cfg: TrackerConfig, k: int) -> dict:
    """K fresh initialisations of `cfg`, member m from `fold_in(key, m)`: leaves `(k, ...)`."""
    k = _check_k(k)
    dt.check_cfg(cfg)
    dt.check_key(key)
    return _init_members(key, cfg, k)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _init_members(key, cfg, k):
    keys = jax.vmap(lambda m: jax.random.fold_in(key, m))(jnp.arange(k))
    return jax.vmap(lambda kk: dt.init_params(kk, cfg))(keys)


def stack(members: list[dict]) -> dict:
    """The ensemble of single-model params `members` (each as `dt.init_params` gives)."""
    if not members:
        raise ValueError("members must hold at least one params tree, got none")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *members)


def size(params: dict) -> int:
    """Number of members K of ensemble params (the leading axis of every leaf)."""
    leaves = jax.tree.leaves(params)
    if not leaves:
        raise ValueError("params has no array leaves")
    return int(np.shape(leaves[0])[0])


def member(params: dict, m: int) -> dict:
    """Member m's params, a single-model tree for `dtrack.filter`."""
    return jax.tree.map(lambda x: x[m], params)


def _check_params(cfg: TrackerConfig, params: dict) -> int:
    """params: an ensemble of `cfg` (every leaf with one leading K axis); returns K."""
    leaves = jax.tree.leaves(params)
    ks = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if len(ks) != 1 or None in ks:
        raise ValueError(f"params must be ensemble params with one leading member axis K on "
                         f"every leaf (ensemble.init_params(key, cfg, k)), got leading sizes "
                         f"{sorted(ks, key=str)}")
    dt.check_params(cfg, member(params, 0))
    return ks.pop()


def init_state(cfg: TrackerConfig, k: int, batch_shape: tuple[int, ...] = ()) -> dt.State:
    """The empty belief of every member: per layer `(k, *batch_shape, H, W, C_l)` zeros."""
    return dt.init_state(cfg, (_check_k(k), *batch_shape))


def strategy() -> str:
    """How the members are batched: 'vmap' on accelerators; on CPU 'map' (a `lax.map`, one
    compiled loop over the members), because vmapping the filter's convolutions over their
    kernels lowers to grouped convolutions that XLA:CPU runs about 5x slower per member than
    the single model (quick-size GRU3_VO, K = 4: 17.7 s against 4 x 0.82 s per training step)."""
    return _STRATEGY[0] or ("map" if jax.default_backend() == "cpu" else "vmap")


_STRATEGY = [None]


def set_strategy(name: str | None) -> None:
    """Force 'vmap' or 'map' (None: by backend, see `strategy`); read when a function is traced."""
    if name not in (None, "vmap", "map"):
        raise ValueError(f"strategy must be 'vmap', 'map' or None, got {name!r}")
    _STRATEGY[0] = name


def _over_members(fn, *members, how: str | None = None):
    """`fn(*member_m)` for every member m of the pytrees `members` (leading axis K), stacked;
    `how` is the strategy ('vmap' or 'map', default `strategy()`)."""
    if (how or strategy()) == "vmap":
        return jax.vmap(fn)(*members)
    return jax.lax.map(lambda xs: fn(*xs), members)


def sequence_loss(cfg: TrackerConfig, params: dict, batch: dict,
                  remat: bool = False) -> tuple[jax.Array, dict]:
    """Sum over members of `dt.sequence_loss` on one shared `batch` (`remat`: rematerialise each
    filter step in the backward pass); aux `{'logits': (K, B, T, H, W), 'member_loss': (K,)}`.
    Not input-checked: it is jitted inside the training loop."""
    losses, aux = _over_members(lambda p: dt.sequence_loss(cfg, p, batch, remat=remat), params)
    return jnp.sum(losses), {"logits": aux["logits"], "member_loss": losses}


def _run_members(cfg, params, state, obs, ego):
    return _run_jit(cfg, strategy(), params, state, obs, ego)


def _step_members(cfg, params, state, obs, ego):
    return _step_jit(cfg, strategy(), params, state, obs, ego)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _run_jit(cfg, how, params, state, obs, ego):  # `how` static: each strategy compiles apart
    return _over_members(lambda p, s: dt.run_unchecked(cfg, p, s, obs, ego), params, state, how=how)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _step_jit(cfg, how, params, state, obs, ego):
    return _over_members(lambda p, s: dt.step_unchecked(cfg, p, s, obs, ego), params, state, how=how)


def _check_inputs(cfg, params, state, obs, ego, time_axis):
    k = _check_params(cfg, params)
    dt.check_obs(cfg, obs, time_axis=time_axis)
    shape = tuple(np.shape(obs))
    lead = shape[:-4] if time_axis else shape[:-3]
    dt.check_ego(cfg, ego, shape[:-3])
    state = init_state(cfg, k, lead) if state is None else state
    dt.check_state(cfg, state, (k, *lead))
    ego = None if not cfg.ego_warp else jnp.asarray(ego, jnp.float32)
    return tuple(state), jnp.asarray(obs, jnp.float32), ego


def run_logits(cfg: TrackerConfig, params: dict, obs, ego=None, state: dt.State | None = None):
    """Every member filters the sequence `obs (..., T, H, W, 2)`, `ego (..., T, 3)`: returns
    `(logits (K, ..., T, H, W), final state, per layer (K, ..., H, W, C_l))`."""
    state, obs, ego = _check_inputs(cfg, params, state, obs, ego, time_axis=True)
    return _run_members(cfg, params, state, obs, ego)


def step(cfg: TrackerConfig, params: dict, state: dt.State, obs, ego=None):
    """One update of every member: `(new state, probabilities (K, ..., H, W))`; obs `(..., H, W,
    2)` and ego `(..., 3)` are shared, `state` from `init_state(cfg, K)`."""
    state, obs, ego = _check_inputs(cfg, params, state, obs, ego, time_axis=False)
    state, logits = _step_members(cfg, params, state, obs, ego)
    return state, jax.nn.sigmoid(logits)


def predict(cfg: TrackerConfig, params: dict, state: dt.State, n_steps: int, ego=None):
    """Every member predicts `n_steps` ahead with blanked inputs: `(K, ..., n_steps, H, W)`.

    ego: `(..., n_steps, 3)` motion of each future step; None means zero motion (the frame stays
    fixed in the world at the current pose, so the prediction does not depend on a plan).
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    lead = tuple(np.shape(state[0]))[1:-3] if isinstance(state, (tuple, list)) and state else ()
    obs = jnp.zeros((*lead, int(n_steps), *cfg.grid_shape, cfg.input_channels), jnp.float32)
    if ego is None and cfg.ego_warp:
        ego = jnp.zeros((*lead, int(n_steps), 3), jnp.float32)
    logits, _ = run_logits(cfg, params, obs, ego, state)
    return jax.nn.sigmoid(logits)


def mean_and_spread(probs) -> tuple[jax.Array, jax.Array]:
    """Mean and standard deviation over the member axis 0 of `probs (K, ...)`."""
    probs = jnp.asarray(probs)
    if probs.ndim < 1:
        raise ValueError(f"probs must have a leading member axis (K, ...), got shape {probs.shape}")
    return jnp.mean(probs, 0), jnp.std(probs, 0)


def fit(cfg: TrackerConfig, params: dict, make_batch, n_train: int, n_val: int,
        train_cfg, remat: bool = False, **fit_kwargs):
    """Train the ensemble `params` with `dtrack.train.fit` (resumable, one jitted step for all K
    members). `make_batch(split, idx)` gives `dt.sequence_loss` batches; `fit_kwargs` go to
    `train.fit` (ckpt_dir, progress, desc, fingerprint). Early stopping follows the summed
    validation loss, so the members are kept from one common step. `train_cfg` is a
    `dtrack.train.TrainConfig`; `remat` as in `sequence_loss`; returns its `FitResult`."""
    from dtrack import train  # the training loop (optax, orbax) loads only when training

    _check_params(cfg, params)

    def loss_fn(p, batch, key):
        del key
        loss, aux = sequence_loss(cfg, p, batch, remat)
        return loss, {"member_loss_max": jnp.max(aux["member_loss"])}

    return train.fit(params, loss_fn, make_batch, n_train, n_val, train_cfg, **fit_kwargs)
