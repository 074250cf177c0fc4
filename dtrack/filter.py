"""The public, pure-functional Deep Tracking filter: what a robot imports.

    import jax
    from dtrack import filter as dt

    cfg = dt.build("GRU3_VO", grid_shape=(45, 45), cell_size=1.0)
    params = dt.init_params(jax.random.key(0), cfg)        # or restore trained ones
    state = dt.init_state(cfg)
    for obs, ego in stream:                                  # obs (45, 45, 2), ego (3,)
        state, occupancy = dt.step(cfg, params, state, obs, ego)
    future = dt.predict(cfg, params, state, n_steps=10, ego=planned_motion)  # (10, 45, 45)

Frames and shapes (see docs/conventions.md):
  * `obs` is `(..., H, W, 2)`: channel 0 visibility, channel 1 occupancy, float in {0, 1}; rows
    run against the sensor's X axis (X forward = up), columns along Y (right). A blanked (missing)
    input is all zeros, which is how `predict` rolls the filter forward.
  * `ego` is `(..., 3)` = (dx, dy, dtheta): the sensor pose at this step in the sensor frame of the
    previous step (T_{t-1,t}), metres and radians. Models with `ego_warp` first move their hidden
    state into the new frame by bilinear sampling (thesis Algorithm 3), then update it.
  * Outputs are occupancy probabilities `(..., H, W)` (`*_logits` variants give logits).
  * Leading batch dims are allowed everywhere and handled natively (no vmap needed).
  * `layout` is `(..., H, W, C_layout)`: the road-layout image of the layout-conditioned models
    of chapter 6 (`CONTEXT_NAMES`: DynamicBiases, DynamicKernels), on the same grid as `obs` and
    constant over a sequence; required by them, ignored by the others.

    cfg = dt.build("DynamicKernels", grid_shape=(63, 63), cell_size=1.0)
    probs, state = dt.run(cfg, params, obs_seq, layout=layout)   # (T, 63, 63, 2), (63, 63, 2)

Everything is a pure function of `(cfg, params, state, inputs)`; `cfg` is a hashable
`TrackerConfig` (static under jit). The time loop of `run` is a visible `lax.scan`.
"""
from __future__ import annotations

import contextlib
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dtrack import cell as _cell
from dtrack.configs import CONTEXT_NAMES, NAMES, TrackerConfig, build
from dtrack.tracing import CountingJit
from dtrack.warp import warp as _warp

State = tuple  # per layer (..., H, W, C_l)

__all__ = ["NAMES", "CONTEXT_NAMES", "TrackerConfig", "build", "init_params", "init_state", "step",
           "step_logits", "run", "run_logits", "run_hidden", "predict", "blank_inputs",
           "batch_inputs", "sequence_loss", "count_params", "debug_checks", "set_debug_checks",
           "trace_counts", "step_unchecked", "run_unchecked", "check_cfg", "check_key",
           "check_obs", "check_params", "check_ego", "check_state"]


def init_params(key: jax.Array, cfg: TrackerConfig) -> dict:
    """Freshly initialised parameters of the tracker `cfg` (a pytree of float32 arrays)."""
    check_cfg(cfg)
    check_key(key)
    return _cell.init_cell(key, cfg)


def count_params(params: dict) -> int:
    return _cell.count_params(params)


def init_state(cfg: TrackerConfig, batch_shape: tuple[int, ...] = ()) -> State:
    """The empty belief: zero hidden maps, one `(*batch_shape, H, W, C_l)` array per layer."""
    check_cfg(cfg)
    if not isinstance(batch_shape, (tuple, list)) or not all(
            isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 0
            for n in batch_shape):
        raise TypeError(f"batch_shape must be a tuple of integers >= 0, got {batch_shape!r}")
    return tuple(jnp.zeros((*batch_shape, *cfg.grid_shape, c), jnp.float32)
                 for c in cfg.hidden_features)


# ----------------------------------------------------------------------------- validation
# The public functions check their inputs on the host: shapes, dtypes, params against the
# config's tree, and the values of concrete arrays after the float32 cast the filter applies.
# Inside a caller's jax.jit the values are tracers; `debug_checks` checks those (and the outputs)
# with host callbacks, at the cost of a device-to-host copy per call (docs/reliability.md).
_DEBUG = [os.environ.get("DTRACK_DEBUG_CHECKS", "0") not in ("", "0")]


def set_debug_checks(enabled: bool) -> None:
    """Turn the debug checks on or off (also `DTRACK_DEBUG_CHECKS=1`): NaN/inf and range checks
    of traced inputs, and NaN/inf checks of every output, raised as errors even under jax.jit.
    Read when a function is traced: jit your own functions after turning it on."""
    _DEBUG[0] = bool(enabled)


@contextlib.contextmanager
def debug_checks(enabled: bool = True):
    """`with dt.debug_checks(): ...` runs the block with `set_debug_checks(enabled)`."""
    before = _DEBUG[0]
    set_debug_checks(enabled)
    try:
        yield
    finally:
        set_debug_checks(before)


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_cfg(cfg) -> None:
    if not isinstance(cfg, TrackerConfig):
        raise TypeError(f"cfg must be a TrackerConfig (from dtrack.filter.build(name, ...)), "
                        f"got {type(cfg).__name__}")


def check_key(key) -> None:
    dtype = getattr(key, "dtype", None)
    typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)
    raw = dtype == np.uint32 and tuple(np.shape(key)) == (2,)
    if not (typed or raw) or (typed and np.shape(key) != ()):
        raise TypeError(f"key must be one PRNG key (jax.random.key(seed)), got "
                        f"{type(key).__name__} {getattr(key, 'shape', '')}")


def _check_dtype(x, name: str) -> None:
    dtype = x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype
    if not (np.issubdtype(dtype, np.bool_) or np.issubdtype(dtype, np.integer)
            or np.issubdtype(dtype, np.floating)):
        raise TypeError(f"{name} must hold real numbers (bool, int or float), got dtype {dtype}")


def _host_f32(x) -> np.ndarray:
    """The values the filter computes with: `x` cast to float32 on the host (1e39 -> inf)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.asarray(x, np.float32)


def _check_values(x, name: str, checks) -> None:
    """`checks(host_float32, name)` now for a concrete `x`, in a host callback under
    debug_checks for a traced one (the error then surfaces when the computation runs)."""
    if _concrete(x):
        checks(_host_f32(x), name)
    elif _DEBUG[0]:
        jax.debug.callback(functools.partial(checks, name=name),
                           jnp.asarray(x).astype(jnp.float32))


def _finite(x: np.ndarray, name: str, what: str = "values") -> None:
    bad = x.size - int(np.count_nonzero(np.isfinite(x)))
    if bad:
        raise ValueError(f"{name} contains NaN or infinite {what}: {bad} of them after the "
                         f"cast to float32, the filter's dtype")


def _obs_values(x: np.ndarray, name: str) -> None:
    _finite(x, name)
    if x.size and (x.min() < 0 or x.max() > 1):
        raise ValueError(f"{name} has values outside [0, 1] (min {x.min():g}, max {x.max():g}); "
                         f"visibility and occupancy are grids in [0, 1]")
    if x.shape[-1] == 2:
        bad = int(np.count_nonzero((x[..., 1] > 0) & (x[..., 0] == 0)))
        if bad:
            raise ValueError(f"{name} has occupancy on {bad} invisible cells (channel 1 > 0 "
                             f"where channel 0 is 0); occupancy is observed on visible cells "
                             f"only")


def check_obs(cfg: TrackerConfig, obs, name: str = "obs", time_axis: bool = False) -> None:
    check_cfg(cfg)
    obs_shape = tuple(np.shape(obs))
    want = (*cfg.grid_shape, cfg.input_channels)
    min_rank = 4 if time_axis else 3
    if len(obs_shape) < min_rank or obs_shape[-3:] != want:
        lead = "(..., T, " if time_axis else "(..., "
        raise ValueError(f"{name} must have shape {lead}{want[0]}, {want[1]}, {want[2]}) for "
                         f"model {cfg.name!r} (visibility, occupancy last), got {obs_shape}")
    _check_dtype(obs, name)
    _check_values(obs, name, _obs_values)


@functools.lru_cache(maxsize=32)
def _param_shapes(cfg: TrackerConfig) -> dict[str, tuple[int, ...]]:
    ref = jax.eval_shape(lambda: init_params(jax.random.key(0), cfg))
    return {jax.tree_util.keystr(p): tuple(x.shape)
            for p, x in jax.tree_util.tree_flatten_with_path(ref)[0]}


def check_params(cfg: TrackerConfig, params) -> None:
    """params: the tree and shapes `init_params(key, cfg)` gives, floating point."""
    want = _param_shapes(cfg)
    got = {jax.tree_util.keystr(p): x
           for p, x in jax.tree_util.tree_flatten_with_path(params)[0]}
    hint = f"they are not the params of model {cfg.name!r} (init_params(key, cfg) gives them)"
    for path, shape in want.items():
        if path not in got:
            raise ValueError(f"params has no leaf params{path} (shape {shape}): {hint}")
        if tuple(np.shape(got[path])) != shape:
            raise ValueError(f"params{path} has shape {tuple(np.shape(got[path]))}, model "
                             f"{cfg.name!r} needs {shape}: {hint}")
        dtype = got[path].dtype if hasattr(got[path], "dtype") else np.asarray(got[path]).dtype
        if not np.issubdtype(dtype, np.floating):
            raise TypeError(f"params{path} must be floating point, got dtype {dtype}")
    extra = sorted(set(got) - set(want))
    if extra:
        raise ValueError(f"params has leaves model {cfg.name!r} does not use: "
                         f"{', '.join('params' + e for e in extra[:3])}; {hint}")
    if _DEBUG[0]:
        for path, leaf in got.items():
            _check_values(leaf, f"params{path}", _finite)


def _check_outputs(where: str, outputs) -> None:
    """Under debug_checks: FloatingPointError (a JaxRuntimeError carrying it under jit) when
    the filter produced NaN or inf from checked inputs (extreme params, say)."""
    if not _DEBUG[0]:
        return
    for leaf in jax.tree.leaves(outputs):
        _check_values(leaf, where, _non_finite_output)


def _non_finite_output(x: np.ndarray, name: str) -> None:
    if not np.isfinite(x).all():
        raise FloatingPointError(f"{name} produced {x.size - np.isfinite(x).sum()} NaN or "
                                 f"infinite values from finite inputs (debug check); check the "
                                 f"params")


def _ego_values(x: np.ndarray, name: str) -> None:
    _finite(x, name, "values (dx [m], dy [m], dtheta [rad])")


def check_ego(cfg: TrackerConfig, ego, lead: tuple[int, ...], name: str = "ego") -> None:
    if ego is None:
        if cfg.ego_warp:
            raise ValueError(f"model {cfg.name!r} warps its state by the ego-motion: pass {name} "
                             f"with shape {lead + (3,)} (dx, dy, dtheta per step)")
        return
    if tuple(np.shape(ego)) != lead + (3,):
        raise ValueError(f"{name} must have shape {lead + (3,)} = (dx [m], dy [m], dtheta [rad]) "
                         f"matching the observations, got {tuple(np.shape(ego))}")
    _check_dtype(ego, name)
    _check_values(ego, name, _ego_values)


def _check_layout(cfg: TrackerConfig, layout, lead: tuple[int, ...]) -> None:
    if cfg.dynamic == "none":
        return
    want = (*cfg.grid_shape, cfg.layout_channels)
    if layout is None:
        raise ValueError(f"model {cfg.name!r} is conditioned on the road layout: pass layout with "
                         f"shape {want} (or batched {lead + want})")
    shape = tuple(np.shape(layout))
    try:
        ok = shape[-3:] == want and np.broadcast_shapes(shape[:-3], lead) == lead
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"layout must have shape (..., {want[0]}, {want[1]}, {want[2]}) "
                         f"broadcastable to the observations' batch {lead}, got "
                         f"{tuple(np.shape(layout))}")
    _check_dtype(layout, "layout")
    _check_values(layout, "layout", _finite)


def _layout(cfg: TrackerConfig, layout):
    return None if cfg.dynamic == "none" else jnp.asarray(layout, jnp.float32)


def check_state(cfg: TrackerConfig, state, lead: tuple[int, ...]) -> None:
    want = tuple(lead + (*cfg.grid_shape, c) for c in cfg.hidden_features)
    if not isinstance(state, (tuple, list)):
        raise TypeError(f"state must be a tuple of per-layer arrays of shapes {want} (from "
                        f"init_state(cfg, batch_shape)), got {type(state).__name__}")
    shapes = tuple(tuple(np.shape(h)) for h in state)
    if shapes != want:
        raise ValueError(f"state must be per-layer arrays of shapes {want} for model {cfg.name!r}"
                         f", got {shapes}; create it with init_state(cfg, batch_shape)")
    for i, h in enumerate(state):
        _check_dtype(h, f"state[{i}]")
        if _DEBUG[0]:
            _check_values(h, f"state[{i}]", _finite)


# ----------------------------------------------------------------------------- core maths
def _warp_state(cfg: TrackerConfig, state: State, ego: jax.Array) -> State:
    """Move every hidden map into the new sensor frame (one bilinear warp of the stacked maps)."""
    stacked = jnp.concatenate(state, -1)
    lead = stacked.shape[:-3]
    flat = stacked.reshape((-1,) + stacked.shape[-3:])
    warped = jax.vmap(lambda h, e: _warp(h, e, cell_size=cfg.cell_size,
                                         origin=cfg.sensor_cell))(
        flat, ego.reshape(-1, 3))
    warped = warped.reshape(lead + warped.shape[1:])
    splits = np.cumsum(cfg.hidden_features)[:-1].tolist()
    return tuple(jnp.split(warped, splits, axis=-1))


def _update(cfg: TrackerConfig, params: dict, state: State, obs: jax.Array,
            ego: jax.Array | None, ctx: tuple | None) -> tuple[State, jax.Array]:
    if cfg.ego_warp:
        state = _warp_state(cfg, state, ego)
    state = _cell.cell_update(params, state, obs, cfg, ctx)
    return state, _cell.decode(params, state, cfg)


def step_unchecked(cfg: TrackerConfig, params: dict, state: State, obs: jax.Array,
                   ego: jax.Array | None, layout: jax.Array | None = None
                   ) -> tuple[State, jax.Array]:
    """`step_logits` without its input checks or jit: the traced update, for composing into a
    larger jitted program (`dtrack.ensemble` maps it over members) after checking the inputs
    with the `check_*` functions."""
    return _update(cfg, params, state, obs, ego, _cell.context(params, layout, cfg))


def run_unchecked(cfg: TrackerConfig, params: dict, state: State, obs: jax.Array,
                  ego: jax.Array | None, unroll: bool | int = 1,
                  layout: jax.Array | None = None, hidden: bool = False, remat: bool = False):
    """`run_logits` without its input checks or jit.

    obs (..., T, H, W, C) -> `(logits (..., T, H, W), final_state)`; with `hidden` also the
    state h_t of every step, all layers stacked along channels: `(logits, hidden (..., T, H, W,
    sum C_l), final_state)`. The time loop is a lax.scan (`unroll` only exists for the
    scan-versus-unrolled benchmark). The layout context is computed once, before the scan.

    remat: rematerialise every step in the backward pass (`jax.checkpoint` of the scan body):
    a gradient then keeps only the T carried states instead of every step's activations and
    recomputes one step's forward pass per backward step (long sequences at high resolution;
    `experiments.benchmark_tracking` table `paper_memory` measures both costs). Values equal
    those without it to float rounding."""
    t_axis = obs.ndim - 4
    xs = (jnp.moveaxis(obs, t_axis, 0),
          None if ego is None else jnp.moveaxis(ego, ego.ndim - 2, 0))
    ctx = _cell.context(params, layout, cfg)

    def body(carry, x):
        carry, logits = _update(cfg, params, carry, x[0], x[1], ctx)
        return carry, ((logits, jnp.concatenate(carry, -1)) if hidden else (logits,))

    state, ys = lax.scan(jax.checkpoint(body) if remat else body, state, xs, unroll=unroll)
    return (*(jnp.moveaxis(y, 0, t_axis) for y in ys), state)


_step_jit = CountingJit(step_unchecked, static_argnums=0)
_run_jit = CountingJit(run_unchecked, static_argnums=(0, 5, 7))


def trace_counts() -> dict[str, int]:
    """How often `step` and the sequence functions (`run`, `run_logits`, `run_hidden`) have
    been traced, i.e. compiled, in this process: one per new config, shape or dtype; new values
    of the same ones reuse the program."""
    return {"step": _step_jit.traces, "run": _run_jit.traces}


# ----------------------------------------------------------------------------- public API
def step_logits(cfg: TrackerConfig, params: dict, state: State, obs, ego=None, layout=None):
    """Like `step` but returns occupancy logits."""
    check_obs(cfg, obs)
    lead = tuple(np.shape(obs))[:-3]
    check_state(cfg, state, lead)
    check_ego(cfg, ego, lead)
    _check_layout(cfg, layout, lead)
    check_params(cfg, params)
    ego = None if not cfg.ego_warp else jnp.asarray(ego, jnp.float32)
    out = _step_jit(cfg, params, tuple(state), jnp.asarray(obs, jnp.float32), ego,
                    _layout(cfg, layout))
    _check_outputs("step", out)
    return out


def step(cfg: TrackerConfig, params: dict, state: State, obs, ego=None, layout=None):
    """One filter update: returns `(new_state, occupancy probabilities (..., H, W))`.

    Args:
      state: from `init_state` or a previous `step`.
      obs: `(..., H, W, 2)` visibility and occupancy grids of this time step (zeros = no input).
      ego: `(..., 3)` motion since the previous step (required for `ego_warp` models, ignored
        by the others).
      layout: `(..., H, W, C_layout)` road layout (required for the layout-conditioned models,
        ignored by the others). `run` computes its filters once per sequence; `step` every call.
    """
    state, logits = step_logits(cfg, params, state, obs, ego, layout)
    return state, jax.nn.sigmoid(logits)


def _sequence_args(cfg: TrackerConfig, obs, ego, state, layout) -> tuple:
    """Checks the inputs of a whole-sequence call; returns them ready for `run_unchecked`."""
    check_obs(cfg, obs, time_axis=True)
    shape = tuple(np.shape(obs))
    lead = shape[:-4]
    check_ego(cfg, ego, shape[:-3])
    if state is None:
        state = init_state(cfg, lead)
    check_state(cfg, state, lead)
    _check_layout(cfg, layout, lead)
    ego = None if not cfg.ego_warp else jnp.asarray(ego, jnp.float32)
    return tuple(state), jnp.asarray(obs, jnp.float32), ego, _layout(cfg, layout)


def run_logits(cfg: TrackerConfig, params: dict, obs, ego=None, state: State | None = None,
               layout=None):
    """Filter a whole sequence: obs `(..., T, H, W, 2)`, ego `(..., T, 3)`, layout
    `(..., H, W, C_layout)` -> `(logits (..., T, H, W), final_state)`."""
    state, obs, ego, layout = _sequence_args(cfg, obs, ego, state, layout)
    check_params(cfg, params)
    out = _run_jit(cfg, params, state, obs, ego, 1, layout)
    _check_outputs("run", out)
    return out


def run(cfg: TrackerConfig, params: dict, obs, ego=None, state: State | None = None,
        layout=None):
    """Filter a whole sequence with `lax.scan`; returns `(probabilities (..., T, H, W), state)`.
    Equal to calling `step` in a Python loop."""
    logits, state = run_logits(cfg, params, obs, ego, state, layout)
    return jax.nn.sigmoid(logits), state


def run_hidden(cfg: TrackerConfig, params: dict, obs, ego=None, state: State | None = None,
               layout=None):
    """Filter a whole sequence like `run_logits` and also return the hidden state of every
    step: `(logits (..., T, H, W), hidden (..., T, H, W, sum C_l), final_state)`, where
    `hidden[..., t, :, :, :]` is the updated state h_t (all layers concatenated in layer order,
    48 maps for 3 x 16) from which `logits[..., t, :, :]` is decoded."""
    state, obs, ego, layout = _sequence_args(cfg, obs, ego, state, layout)
    check_params(cfg, params)
    out = _run_jit(cfg, params, state, obs, ego, 1, layout, True)
    _check_outputs("run_hidden", out)
    return out


def predict(cfg: TrackerConfig, params: dict, state: State, n_steps: int, ego=None,
            layout=None):
    """Predict `n_steps` ahead from `state` with blanked (all-zero) inputs.

    ego: `(..., n_steps, 3)` expected motion of the sensor for each future step (e.g. from the
      planner); required for `ego_warp` models. Returns probabilities `(..., n_steps, H, W)`.
    """
    check_cfg(cfg)
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"n_steps must be >= 1 (an integer), got {n_steps!r}")
    lead = tuple(np.shape(state[0]))[:-3] if isinstance(state, (tuple, list)) and state else ()
    check_state(cfg, state, lead)
    obs = jnp.zeros((*lead, int(n_steps), *cfg.grid_shape, cfg.input_channels), jnp.float32)
    probs, _ = run(cfg, params, obs, ego, state, layout)
    return probs


def blank_inputs(obs: jax.Array, shown: jax.Array, keep: jax.Array | None = None) -> jax.Array:
    """Zero the inputs of the steps where `shown` (T,) is False; obs `(..., T, H, W, C)`.
    With `keep` `(T, H, W)` bool, the cells where it is True stay as observed at blanked steps
    too (the OSM schedule keeps a 5-cell border visible)."""
    mask = shown[:, None, None]
    if keep is not None:
        mask = jnp.logical_or(mask, keep)
    return obs * jnp.broadcast_to(mask[..., None], jnp.shape(obs)).astype(obs.dtype)


def batch_inputs(batch: dict) -> jax.Array:
    """The filter's inputs `(B, T, H, W, 2)` of a training batch (see `sequence_loss`), blanked
    on its schedule."""
    obs = jnp.stack([batch["visibility"], batch["occupancy"]], -1)
    return blank_inputs(obs, batch["shown"], batch.get("keep"))


def sequence_loss(cfg: TrackerConfig, params: dict, batch: dict,
                  unroll: bool | int = 1, remat: bool = False) -> tuple[jax.Array, dict]:
    """Self-supervised tracking loss (thesis 2.2.5): the filter sees the observations where
    `batch['shown']` is True and all-zero inputs elsewhere; the loss at *every* step is the binary
    cross-entropy against the observed occupancy, counted only on cells visible in that
    (un-blanked) frame.

    batch: `visibility`, `occupancy` `(B, T, H, W)`, `shown` `(T,)` bool, `ego` `(B, T, 3)`, and
      `layout` `(B, H, W, C_layout)` for the layout-conditioned models. Optional `keep`
      `(T, H, W)`: where True, the input stays visible at blanked steps (the OSM schedule keeps a
      5-cell border).
    remat: rematerialise every filter step in the backward pass (see `run_unchecked`).
    Returns the mean loss and `{'logits': (B, T, H, W)}`. Not input-checked: it is jitted inside
    the training loop; `experiments` build the batches.
    """
    from dtrack.losses import masked_bce

    vis, occ = batch["visibility"], batch["occupancy"]
    obs = batch_inputs(batch)
    state = init_state(cfg, vis.shape[:-3])
    ego = batch.get("ego") if cfg.ego_warp else None
    logits, _ = run_unchecked(cfg, params, state, obs, ego, unroll, batch.get("layout"),
                              remat=remat)
    return masked_bce(logits, occ, vis), {"logits": logits}
