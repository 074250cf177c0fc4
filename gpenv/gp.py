"""Exact GP regression: log marginal likelihood by Cholesky (thesis Algorithm 1), its analytic
gradient, conditioning on data and batched prediction.

All public functions run their JAX work in float64 inside a scoped ``jax.enable_x64`` (see
``kernels.run_in_float64``) and return float64 NumPy values; the global JAX default is untouched.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve, solve_triangular

from gpenv.kernels import (
    KERNELS,
    Blocks,
    GPParams,
    block_sq_dists,
    check_inputs,
    check_kernel,
    check_params,
    check_targets,
    run_in_float64,
    scaled_from_sq_dists,
    self_sq_dists,
)

LOG_2PI = math.log(2.0 * math.pi)
JITTERS = (0.0, 1e-10, 1e-8, 1e-6)  # tried in turn, times the mean of diag(K)
NORMALISATIONS = ("mean_std", "std", "none")


def cholesky(K):
    """Lower Cholesky factor; NaNs when K is not PD. LAPACK reads only the lower triangle, so
    the (N^2, memory-bound) symmetrisation of ``jnp.linalg.cholesky`` is skipped."""
    return jax.lax.linalg.cholesky(K, symmetrize_input=False)


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """The kernel matrix stayed non positive definite after the bounded jitter escalation.

    Subclasses ``np.linalg.LinAlgError`` (itself a ``ValueError``).
    """


# ---------------------------------------------------------------------------------------------
# Traceable core (float64 arrays; call inside a float64 scope)
# ---------------------------------------------------------------------------------------------


def cholesky_with_jitter(K):
    """Lower Cholesky factor of K, adding ``JITTERS[i] * mean(diag K)`` until it is finite.

    Returns ``(L, jitter, ok)``: the factor, the absolute jitter added to the diagonal, and
    whether any attempt succeeded (LAPACK reports failure as NaNs in L).
    """
    eye = jnp.eye(K.shape[0], dtype=K.dtype)
    scale = jnp.mean(jnp.diag(K))
    jitters = jnp.asarray(JITTERS, K.dtype) * scale

    def attempt(i):
        L = cholesky(K + jitters[i] * eye)
        return L, jnp.all(jnp.isfinite(L))

    def body(carry):
        i, _, _ = carry
        L, ok = attempt(i + 1)
        return i + 1, L, ok

    L0, ok0 = attempt(0)
    i, L, ok = jax.lax.while_loop(lambda c: (~c[2]) & (c[0] < len(JITTERS) - 1), body, (0, L0, ok0))
    return L, jitters[i], ok


def nll_from_cholesky(L, y):
    """Negative log marginal likelihood and alpha from the factor of K + sigma_n^2 I (Alg. 1)."""
    alpha = cho_solve((L, True), y)
    nll = 0.5 * y @ alpha + jnp.sum(jnp.log(jnp.diag(L))) + 0.5 * y.shape[0] * LOG_2PI
    return nll, alpha


def lower_inverse_from_cholesky(L):
    """Lower triangle of K^-1 (zeros above) from the lower factor L of K, (N, N).

    Two triangular solves against the identity (`cho_solve(L, I)`), the dearest step of a
    gradient evaluation. Plain XLA on purpose: LAPACK ``potri`` would do a third of the flops,
    but only as a host callback, and a program with a host callback is never written to JAX's
    persistent compilation cache, so every fresh process would recompile the fit.
    """
    eye = jnp.eye(L.shape[-1], dtype=L.dtype)
    return jnp.tril(cho_solve((L, True), eye))


def constrain(u, noise_floor: float = 0.0, xp=jnp):
    """Unconstrained vector u (B + 2,) -> (lengthscales (B,), signal var, noise var).

    ``u = [log l_1..l_B, log sigma_f, log sqrt(sigma_n^2 - noise_floor)]``; ``xp=np`` on the host.
    """
    return xp.exp(u[:-2]), xp.exp(2.0 * u[-2]), noise_floor + xp.exp(2.0 * u[-1])


def unconstrain(lengthscales, signal_var, noise_var, noise_floor: float = 0.0):
    """Inverse of ``constrain``; noise variances at or below the floor map to ~1e-12 above it."""
    excess = np.maximum(np.asarray(noise_var, np.float64) - noise_floor, 1e-12)
    return np.concatenate([np.log(lengthscales), [0.5 * np.log(signal_var), 0.5 * np.log(excess)]])


def _kernel_terms(u, d2, kernel, noise_floor):
    ls, sf2, sn2 = constrain(u, noise_floor)
    r2 = scaled_from_sq_dists(d2, ls)
    Kf = sf2 * KERNELS[kernel][0](r2)
    return ls, sf2, sn2, r2, Kf, Kf + sn2 * jnp.eye(d2.shape[1], dtype=d2.dtype)


def nll_value(u, d2, y, kernel: str = "matern32", noise_floor: float = 0.0):
    """-log p(y | X, u) from per-block squared distances d2 (B, N, N); inf if not PD.

    Plain JAX (autodiff through the Cholesky works): the slow reference for the gradient tests.
    """
    *_, K = _kernel_terms(u, d2, kernel, noise_floor)
    nll, _ = nll_from_cholesky(cholesky(K), y)
    return jnp.where(jnp.isfinite(nll), nll, jnp.inf)


def nll_and_grad(u, d2, y, kernel: str = "matern32", noise_floor: float = 0.0):
    """-log p(y | X, u) and its analytic gradient w.r.t. u (B + 2,), one Cholesky + K^-1.

    dNLL/dtheta = -1/2 tr(W dK/dtheta), W = alpha alpha^T - K^-1, with
    dK/dlog l_b = sigma_f^2 k'(r2) (-2 d2_b / l_b^2), dK/dlog sigma_f = 2 K_f and
    dK/du_noise = 2 (sigma_n^2 - floor) I. Only N x N temporaries: no (N, N, n_params) tensor.
    Returns (inf, 0) where the Cholesky fails, so a line search backs off.
    """
    ls, sf2, sn2, r2, Kf, K = _kernel_terms(u, d2, kernel, noise_floor)
    L = cholesky(K)
    nll, alpha = nll_from_cholesky(L, y)
    # Every dK/dtheta is symmetric, so tr(W dK) needs only the lower triangle of W, weighted 2
    # below the diagonal and 1 on it: no transpose of K^-1 is ever formed.
    n = K.shape[0]
    weights = 2.0 * jnp.tri(n, dtype=K.dtype) - jnp.eye(n, dtype=K.dtype)
    W = weights * (jnp.outer(alpha, alpha) - lower_inverse_from_cholesky(L))
    G = sf2 * KERNELS[kernel][1](r2) * W
    g_ls = jnp.einsum("bij,ij->b", d2, G) / ls**2
    g_sf = -jnp.sum(W * Kf)
    g_sn = -(sn2 - noise_floor) * jnp.trace(W)
    grad = jnp.concatenate([g_ls, jnp.stack([g_sf, g_sn])])
    ok = jnp.isfinite(nll) & jnp.all(jnp.isfinite(grad))
    return jnp.where(ok, nll, jnp.inf), jnp.where(ok, grad, 0.0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def nll_objective(u, d2, y, kernel: str = "matern32", noise_floor: float = 0.0):
    """``nll_value`` whose reverse-mode derivative w.r.t. u is ``nll_and_grad`` (no autodiff
    through the Cholesky); the value alone costs only the Cholesky. Not differentiable in d2, y."""
    return nll_value(u, d2, y, kernel, noise_floor)


def _nll_objective_fwd(u, d2, y, kernel, noise_floor):
    value, grad = nll_and_grad(u, d2, y, kernel, noise_floor)
    return value, grad


def _nll_objective_bwd(kernel, noise_floor, grad, cotangent):
    return cotangent * grad, None, None


nll_objective.defvjp(_nll_objective_fwd, _nll_objective_bwd)


# ---------------------------------------------------------------------------------------------
# Public API: likelihood, conditioning, prediction
# ---------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("blocks", "kernel"))
def _lml_natural(params, x, y, blocks, kernel):
    d2 = self_sq_dists(x, blocks)
    K = (params.signal_std**2) * KERNELS[kernel][0](scaled_from_sq_dists(d2, params.lengthscales))
    K = K + params.noise_std**2 * jnp.eye(x.shape[0], dtype=K.dtype)
    L, jitter, ok = cholesky_with_jitter(K)
    nll, alpha = nll_from_cholesky(L, y)
    return -nll, L, alpha, jitter, ok


def _raise_not_pd(n: int, jitter_scale: float):
    tried = ", ".join(f"{j:g}" for j in JITTERS[1:])
    raise NotPositiveDefiniteError(
        f"kernel matrix K + noise_std^2 I ({n} x {n}) is not positive definite: Cholesky failed "
        f"even after adding jitter of {tried} x mean(diag K) (mean diag = {jitter_scale:.3g}); "
        "check for duplicated inputs with zero noise, or non-finite / extreme hyperparameters"
    )


@run_in_float64
def log_marginal_likelihood(params: GPParams, x, y, blocks, kernel: str = "matern32") -> np.float64:
    """log p(y | X, params) of the zero-mean GP (thesis eq. 3.3, Algorithm 1), float64.

    Args:
      params: hyperparameters in natural units (length scales (B,), signal_std, noise_std).
      x: (N, D) inputs. y: (N,) targets, used as is (no normalisation).
      blocks: block sizes summing to D. kernel: 'matern32', 'matern52' or 'sqexp'.
    Raises:
      NotPositiveDefiniteError: K + noise I not PD even after the jitter escalation.
    """
    blocks, kernel = Blocks.coerce(blocks), check_kernel(kernel)
    params = check_params(params, blocks)
    x = check_inputs(x, blocks, min_points=1)
    y = check_targets(y, x.shape[0])
    lml, _, _, _, ok = _lml_natural(params, x, y, blocks, kernel)
    if not bool(ok):
        with np.errstate(over="ignore"):
            _raise_not_pd(x.shape[0], params.signal_std**2 + params.noise_std**2)
    return np.float64(lml)


@dataclasses.dataclass(frozen=True)
class FitInfo:
    """What the optimiser did (see ``gpenv.fit``)."""

    iterations: int  # L-BFGS iterations of the final full-data run
    evaluations: int  # value-and-gradient evaluations of the final run (line search included)
    converged: bool  # stopped by gtol / ftol rather than max_iter
    grad_norm: float  # max |dNLL/du| at the optimum, nats per log-unit (normalised y)
    wall_time_s: float  # whole fit, screen included, compile included on first call
    screen_nll: np.ndarray  # (R,) full-data NLL (normalised y) of each screened restart
    start: int  # restart chosen by the screen
    init_params: GPParams  # data-driven initial guess, natural units


@dataclasses.dataclass(frozen=True, eq=False)
class FittedGP:
    """A GP conditioned on training data; everything needed to predict, in float64 NumPy.

    Internally the GP works on normalised targets ``y_n = (y - y_mean) / y_std``; ``params`` are
    the natural-unit equivalents: signal_std = y_std * sigma_f,n, noise_std = y_std * sigma_n,n,
    length scales unchanged. ``chol`` and ``alpha`` are in normalised units.
    """

    x: np.ndarray  # (N, D) float64 training inputs
    y: np.ndarray  # (N,) float64 training targets, y units
    blocks: Blocks
    kernel: str
    params: GPParams  # natural units (y units for signal_std and noise_std)
    y_mean: float  # constant prior mean in y units (0 unless normalise='mean_std')
    y_std: float  # target scale (1 if normalise='none')
    chol: np.ndarray  # (N, N) lower factor of K_n + (sigma_n,n^2 + jitter) I
    alpha: np.ndarray  # (N,) (K_n + sigma_n,n^2 I)^-1 y_n
    jitter: float  # absolute jitter added to the normalised diagonal (0 when none was needed)
    nll: float  # -log p(y | X, params) in y units, including the mean y_mean
    nll_normalised: float  # the same for y_n (= nll - N log y_std): the optimised objective
    info: FitInfo | None = None  # None when built by `condition`

    @property
    def n(self) -> int:
        return self.x.shape[0]

    def lengthscales_by_block(self) -> dict[str, float]:
        return dict(zip(self.blocks.labels, map(float, self.params.lengthscales)))


class Prediction(NamedTuple):
    """Predictive distribution at query points, y units, float64 (Q,) each."""

    mean: np.ndarray  # E[f(x*)] = E[y*]
    var_latent: np.ndarray  # Var[f(x*)]: uncertainty of the underlying function
    var_noisy: np.ndarray  # Var[y*] = var_latent + noise_std^2: a new noisy observation

    @property
    def std_latent(self) -> np.ndarray:
        return np.sqrt(self.var_latent)

    @property
    def std_noisy(self) -> np.ndarray:
        return np.sqrt(self.var_noisy)


def normalise_targets(y: np.ndarray, normalise: str) -> tuple[float, float]:
    """(mean, std) such that y_n = (y - mean) / std, for 'mean_std', 'std' or 'none'."""
    if normalise not in NORMALISATIONS:
        raise ValueError(f"normalise: expected one of {NORMALISATIONS}, got {normalise!r}")
    mean = float(np.mean(y)) if normalise == "mean_std" else 0.0
    if normalise == "none":
        return mean, 1.0
    std = float(np.std(y - mean)) if normalise == "mean_std" else float(np.sqrt(np.mean(y**2)))
    return mean, std if std > 0 else 1.0


def _build_fitted(x, y, blocks, kernel, params_n, y_mean, y_std, info=None) -> FittedGP:
    """Factorise at normalised params and wrap everything into a FittedGP (float64 scope)."""
    y_n = (y - y_mean) / y_std
    lml, L, alpha, jitter, ok = _lml_natural(params_n, x, y_n, blocks, kernel)
    if not bool(ok):
        with np.errstate(over="ignore"):
            _raise_not_pd(x.shape[0], float(params_n.signal_std**2 + params_n.noise_std**2))
    nll_n = -float(lml)
    natural = GPParams(
        np.asarray(params_n.lengthscales, np.float64),
        np.float64(y_std * params_n.signal_std),
        np.float64(y_std * params_n.noise_std),
    )
    return FittedGP(
        x=x, y=y, blocks=blocks, kernel=kernel, params=natural, y_mean=y_mean, y_std=y_std,
        chol=np.asarray(L), alpha=np.asarray(alpha), jitter=float(jitter),
        nll=nll_n + x.shape[0] * math.log(y_std), nll_normalised=nll_n, info=info,
    )


@run_in_float64
def condition(
    params: GPParams, x, y, blocks, *, kernel: str = "matern32", normalise: str = "mean_std"
) -> FittedGP:
    """Condition the GP on (x, y) at given natural-unit hyperparameters, without fitting.

    Args:
      params: natural-unit hyperparameters (e.g. from a previous ``fit``).
      x: (N, D) inputs. y: (N,) targets.
      normalise: 'mean_std' (constant prior mean = mean(y)), 'std' or 'none' (zero prior mean,
        as in the thesis; 'none' equals sklearn's ``normalize_y=False``).
    """
    blocks, kernel = Blocks.coerce(blocks), check_kernel(kernel)
    params = check_params(params, blocks)
    x = check_inputs(x, blocks, min_points=1)
    y = check_targets(y, x.shape[0])
    y_mean, y_std = normalise_targets(y, normalise)
    params_n = GPParams(params.lengthscales, params.signal_std / y_std, params.noise_std / y_std)
    return _build_fitted(x, y, blocks, kernel, params_n, y_mean, y_std)


@functools.partial(jax.jit, static_argnames=("blocks", "kernel"))
def _predict_chunk(xq, x, chol, alpha, lengthscales, signal_var, blocks, kernel):
    Ks = signal_var * KERNELS[kernel][0](scaled_from_sq_dists(block_sq_dists(xq, x, blocks), lengthscales))
    v = solve_triangular(chol, Ks.T, lower=True)  # (N, Q)
    return Ks @ alpha, jnp.maximum(signal_var - jnp.sum(v * v, axis=0), 0.0)


def _chunk_size(q: int, batch_size: int) -> int:
    # Power-of-two buckets bound the number of compiled shapes without padding a few queries
    # up to a full batch.
    return min(batch_size, max(8, 1 << max(q - 1, 0).bit_length()))


@run_in_float64
def predict(fitted: FittedGP, xq, *, batch_size: int = 4096) -> Prediction:
    """Predictive mean and variances at queries xq (Q, D), in y units, ``batch_size`` at a time.

    Memory is O(batch_size * N) whatever Q is. ``var_latent`` is the variance of f(x*);
    ``var_noisy`` adds noise_std^2 (compare it to scikit-learn's ``return_std`` squared).
    """
    if not isinstance(fitted, FittedGP):
        raise TypeError(f"fitted: expected a FittedGP (from fit or condition), got "
                        f"{type(fitted).__name__}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive int, got {batch_size}")
    xq = check_inputs(xq, fitted.blocks, "xq")
    q = xq.shape[0]
    size = _chunk_size(q, batch_size)
    ls = jnp.asarray(fitted.params.lengthscales)
    sf2 = jnp.asarray((fitted.params.signal_std / fitted.y_std) ** 2)
    x, chol, alpha = jnp.asarray(fitted.x), jnp.asarray(fitted.chol), jnp.asarray(fitted.alpha)
    means, variances = [], []
    for start in range(0, q, size):
        chunk = xq[start : start + size]
        pad = size - chunk.shape[0]
        chunk = np.pad(chunk, ((0, pad), (0, 0)), mode="edge") if pad else chunk
        m, v = _predict_chunk(chunk, x, chol, alpha, ls, sf2, fitted.blocks, fitted.kernel)
        means.append(np.asarray(m)[: size - pad])
        variances.append(np.asarray(v)[: size - pad])
    mean = fitted.y_mean + fitted.y_std * np.concatenate(means) if q else np.zeros(0)
    var_latent = fitted.y_std**2 * np.concatenate(variances) if q else np.zeros(0)
    return Prediction(mean, var_latent, var_latent + fitted.params.noise_std**2)
