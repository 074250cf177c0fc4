"""Hyperparameter fit: maximise the log marginal likelihood with optax L-BFGS.

Design (what makes it fast and still reach the optimum):
  * per-block squared distances are computed once; every evaluation only rescales them;
  * the gradient is analytic (``gp.nll_and_grad``: one Cholesky and one K^-1 per evaluation,
    no autodiff through the Cholesky) and the value alone costs one Cholesky;
  * a data-driven start: median heuristic per block, signal and noise from the target variance;
  * restarts are honest but cheap: R starts (the data-driven one plus R-1 perturbed ones) are
    moved by a fixed number of Adam steps *in parallel with vmap on a random subset* of
    ``screen_size`` points, each result is scored by the full-data NLL (value only, one Cholesky),
    and full-data L-BFGS runs once, from the best of them. Adam, not L-BFGS, in the screen:
    under vmap every ``lax.cond`` of a line search runs both branches, which made a vmapped
    L-BFGS several times dearer per restart; the screen only has to find the basin;
  * fixed shapes and one jit per (N, R) so nothing recompiles across restarts or iterations.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gpenv.gp import (
    FitInfo,
    FittedGP,
    _build_fitted,
    constrain,
    nll_objective,
    nll_value,
    normalise_targets,
    unconstrain,
)
from gpenv.kernels import Blocks, GPParams, check_inputs, check_kernel, check_targets, run_in_float64, self_sq_dists


class ConvergenceWarning(RuntimeWarning):
    """``fit`` stopped at ``max_iter`` before its gtol / ftol rules were met."""


# ---------------------------------------------------------------------------------------------
# Optimiser (traceable)
# ---------------------------------------------------------------------------------------------


def lbfgs_minimise(u0, d2, y, *, kernel: str, noise_floor: float, max_iter: int, gtol: float, ftol: float):
    """Minimise NLL(u)/N with optax L-BFGS (zoom line search) in one ``lax.while_loop``.

    Stops when max |dNLL/du| < gtol (nats per log-unit), when an iteration lowers the NLL by less
    than ``ftol * max(|NLL|, 1)`` (scipy's L-BFGS-B rule), or after ``max_iter`` iterations.
    Returns (u, nll, grad_max, iterations, evaluations, converged). Vmappable over u0.
    """
    n = y.shape[0]

    def fun(u):  # per-point NLL keeps the first (unscaled) step of L-BFGS at a sane size
        return nll_objective(u, d2, y, kernel, noise_floor) / n

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(fun)

    def step(carry):
        u, state, _, _, k, evals = carry
        f, g = value_and_grad(u, state=state)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes float and int32 scalars
            updates, state = opt.update(g, state, u, value=f, grad=g, value_fn=fun)
        u = optax.apply_updates(u, updates)
        f_new = optax.tree.get(state, "value")
        g_new = optax.tree.get(state, "grad")
        ls_steps = optax.tree.get(state, "info").num_linesearch_steps
        small_grad = jnp.max(jnp.abs(g_new)) * n < gtol
        small_step = (f - f_new) * n <= ftol * jnp.maximum(jnp.abs(f_new) * n, 1.0)
        done = small_grad | small_step
        return u, state, f_new, done, k + 1, evals + ls_steps

    def cond(carry):
        _, _, _, done, k, _ = carry
        return (~done) & (k < max_iter)

    init = (u0, opt.init(u0), jnp.asarray(jnp.inf, u0.dtype), jnp.asarray(False), 0, 1)
    u, state, f, done, k, evals = jax.lax.while_loop(cond, step, init)
    g = optax.tree.get(state, "grad")
    return u, f * n, jnp.max(jnp.abs(g)) * n, k, evals, done


def adam_screen(u0, d2, y, *, kernel: str, noise_floor: float, steps: int, learning_rate: float):
    """``steps`` Adam steps on NLL(u)/N: straight-line code (no line search, no data-dependent
    branches), so under vmap every restart costs exactly ``steps`` evaluations. Returns u."""
    n = y.shape[0]
    opt = optax.adam(learning_rate)
    grad = jax.grad(lambda u: nll_objective(u, d2, y, kernel, noise_floor) / n)

    def step(carry, _):
        u, state = carry
        with jax.numpy_dtype_promotion("standard"):  # optax's Adam: float decay ** int32 count
            updates, state = opt.update(grad(u), state, u)
        return (optax.apply_updates(u, updates), state), None

    (u, _), _ = jax.lax.scan(step, (u0, opt.init(u0)), None, length=steps)
    return u


_TRACES = {"screen": 0, "full": 0}


def trace_counts() -> dict[str, int]:
    """How often the restart screen and the full-data L-BFGS of `fit` have been traced, i.e.
    compiled, in this process: new targets of the same shapes and settings reuse the programs."""
    return dict(_TRACES)


def _screen(U0, x_sub, y_sub, d2_full, y_full, blocks, kernel, noise_floor, steps, learning_rate):
    """Vmapped Adam of every restart on the subset, then the full-data NLL of each result."""
    _TRACES["screen"] += 1  # runs at trace time only
    d2_sub = self_sq_dists(x_sub, blocks)
    kw = dict(kernel=kernel, noise_floor=noise_floor)
    U = jax.vmap(lambda u: adam_screen(u, d2_sub, y_sub, steps=steps, learning_rate=learning_rate, **kw))(U0)
    # lax.map, not vmap: one N x N factor alive at a time keeps N = 5000 within memory.
    full = jax.lax.map(lambda u: nll_value(u, d2_full, y_full, **kw), U)
    return U, full


_OPT_STATIC = ("kernel", "noise_floor", "max_iter", "gtol", "ftol")
_screen = jax.jit(_screen, static_argnames=("blocks", "kernel", "noise_floor", "steps"))


def _full(*args, **kwargs):
    _TRACES["full"] += 1  # runs at trace time only
    return lbfgs_minimise(*args, **kwargs)


_full = jax.jit(_full, static_argnames=_OPT_STATIC)
_sq_dists = jax.jit(self_sq_dists, static_argnames=("blocks",))


# ---------------------------------------------------------------------------------------------
# Initialisation
# ---------------------------------------------------------------------------------------------


def host_sq_dists(x: np.ndarray, blocks: Blocks) -> np.ndarray:
    """Per-block squared distances (B, M, M) in NumPy, for the small screening subset."""
    return np.stack([((x[:, None, s] - x[None, :, s]) ** 2).sum(-1) for s in blocks.slices])


def initial_guess(d2_sub: np.ndarray, y_n: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Median heuristic per block and a 10:1 signal-to-noise split of E[y_n^2].

    Args:
      d2_sub: (B, M, M) per-block squared distances of a subset. y_n: normalised targets.
    Returns (lengthscales (B,), signal variance, noise variance), normalised units.
    """
    off = ~np.eye(d2_sub.shape[1], dtype=bool)
    ls = []
    for d2_b in d2_sub:
        pos = d2_b[off][d2_b[off] > 0]
        ls.append(math.sqrt(float(np.median(pos))) if pos.size else 1.0)
    power = float(np.mean(y_n**2)) or 1.0
    return np.asarray(ls), power, 0.1 * power


def restart_starts(u0: np.ndarray, restarts: int, seed: int, spread: float) -> np.ndarray:
    """(R, P) starts: u0 itself, then u0 + N(0, spread^2) in log units."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(scale=spread, size=(restarts - 1, u0.size))
    return np.concatenate([u0[None], u0[None] + noise])


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


@run_in_float64
def fit(
    x,
    y,
    blocks,
    *,
    kernel: str = "matern32",
    restarts: int = 8,
    seed: int = 0,
    normalise: str = "mean_std",
    screen_size: int = 128,
    screen_steps: int = 60,
    screen_lr: float = 0.03,
    restart_spread: float = 1.0,
    max_iter: int = 200,
    gtol: float = 1e-3,
    ftol: float = 2.2e-9,
    noise_floor: float = 1e-6,
) -> FittedGP:
    """Fit the GP hyperparameters by maximising the log marginal likelihood; float64 throughout.

    Args:
      x: (N, D) inputs. y: (N,) targets. blocks: block sizes summing to D (or a ``Blocks``).
      kernel: 'matern32' (thesis), 'matern52' or 'sqexp'.
      restarts: R starts screened in parallel (vmap) on a subset; R = 1 keeps only the
        data-driven start (still moved by the screen).
      seed: seeds the perturbed starts and the screening subset.
      normalise: target normalisation, 'mean_std' (y_n = (y - mean) / std, prior mean = mean(y)),
        'std' (zero prior mean, y_n = y / rms(y)) or 'none'. Fitted values are mapped back.
      screen_size: subset size M for the restart screen (all points if N <= M).
      screen_steps, screen_lr: Adam steps and learning rate per restart on the subset. The
        screen moves a start by at most ~steps * lr log units: a local polish and ranking, not a
        search (an aggressive screen, lr 0.1, led every start into a worse basin on one problem).
      restart_spread: std of the start perturbations, in log units.
      max_iter, gtol, ftol: stopping rules of the full-data L-BFGS (see ``lbfgs_minimise``).
      noise_floor: lower bound on the noise variance, in units of the normalised target variance.
    Returns:
      FittedGP with natural-unit params, the factorisation for ``predict`` and a ``FitInfo``.
    Raises:
      ValueError: fewer than 2 points, NaN/inf inputs or targets, or values whose squares
        overflow float64. FloatingPointError: the optimiser ended at non-finite parameters or
        likelihood. A fit that stops at ``max_iter`` warns (``ConvergenceWarning``) and reports
        ``info.converged = False``.
    """
    t0 = time.perf_counter()
    blocks, kernel = Blocks.coerce(blocks), check_kernel(kernel)
    x = check_inputs(x, blocks, min_points=2, why=" to fit hyperparameters (condition() takes "
                     "given ones)")
    y = check_targets(y, x.shape[0])
    for name, value, low in (("restarts", restarts, 1), ("screen_size", screen_size, 2),
                             ("screen_steps", screen_steps, 0), ("max_iter", max_iter, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    for name, value in (("screen_lr", screen_lr), ("gtol", gtol), ("noise_floor", noise_floor)):
        if not (isinstance(value, (int, float, np.floating)) and 0 < value < math.inf):
            raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    y_mean, y_std = normalise_targets(y, normalise)
    y_n = (y - y_mean) / y_std
    n = x.shape[0]

    rng = np.random.default_rng(seed)
    sub = np.sort(rng.choice(n, size=min(n, screen_size), replace=False))
    d2 = _sq_dists(x, blocks)
    ls0, sf2_0, sn2_0 = initial_guess(host_sq_dists(x[sub], blocks), y_n)
    u0 = unconstrain(ls0, sf2_0, max(sn2_0, 2 * noise_floor), noise_floor)
    opt_kw = dict(kernel=kernel, noise_floor=float(noise_floor), gtol=float(gtol), ftol=float(ftol))

    U0 = restart_starts(u0, restarts, seed, restart_spread)
    U, screen_nll = _screen(
        U0, x[sub], y_n[sub], d2, y_n, blocks, kernel, float(noise_floor), screen_steps, screen_lr
    )
    U, screen_nll = np.asarray(U), np.asarray(screen_nll)  # host side: no eager JAX ops to compile
    start = int(np.argmin(np.where(np.isfinite(screen_nll), screen_nll, np.inf)))
    if not np.isfinite(screen_nll[start]):
        start, U = 0, U0  # every screened start failed: fall back to the data-driven one

    u, nll, gmax, iters, evals, done = _full(U[start], d2, y_n, max_iter=max_iter, **opt_kw)
    del d2
    if not (np.all(np.isfinite(np.asarray(u))) and np.isfinite(float(nll))):
        raise FloatingPointError(
            f"gpenv.fit: the optimiser ended at non-finite hyperparameters or likelihood "
            f"(u = {np.asarray(u)}, NLL = {float(nll)}); check x and y for extreme scales")
    if not bool(done):
        warnings.warn(f"gpenv.fit: L-BFGS stopped at max_iter={max_iter} before converging (max "
                      f"|dNLL/du| = {float(gmax):.3g} > gtol = {gtol:g}); raise max_iter or check "
                      f"the data", ConvergenceWarning, stacklevel=3)
    ls, sf2, sn2 = constrain(np.asarray(u), noise_floor, xp=np)
    params_n = GPParams(ls, np.sqrt(sf2), np.sqrt(sn2))
    init = GPParams(ls0, np.float64(y_std * math.sqrt(sf2_0)), np.float64(y_std * math.sqrt(sn2_0)))
    fitted = _build_fitted(x, y, blocks, kernel, params_n, y_mean, y_std)
    info = FitInfo(
        iterations=int(iters), evaluations=int(evals), converged=bool(done), grad_norm=float(gmax),
        wall_time_s=time.perf_counter() - t0, screen_nll=screen_nll, start=start, init_params=init,
    )
    return dataclasses.replace(fitted, info=info)
