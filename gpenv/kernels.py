"""Stationary kernels with one length scale per input block, and the float64 scope of gpenv.

An input vector is a concatenation of blocks (e.g. a bag-of-words histogram, the cross-track
error d and the path curvature c). Every kernel is a function of the scaled squared distance
``r2 = sum_b ||x_b - x'_b||^2 / l_b^2`` times the signal variance ``sigma_f^2``. A kernel is
evaluated either on one pair of points (vmapped into Gram matrices) or, for the fit, from
per-block squared distance matrices that are computed once and reused at every evaluation.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

SQRT3 = 3.0**0.5
SQRT5 = 5.0**0.5


# ---------------------------------------------------------------------------------------------
# float64 scope
# ---------------------------------------------------------------------------------------------


def run_in_float64(fn: Callable) -> Callable:
    """Run ``fn`` with 64-bit JAX types enabled, for this call only.

    ``jax.enable_x64`` is a thread-local context manager that is part of the jit cache key, so the
    gpenv kernels compile once in float64 and never disturb callers (the tracking packages) that
    rely on float32 defaults: the global ``jax_enable_x64`` flag is left untouched.
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return wrapped


def as_f64(a, name: str) -> np.ndarray:
    """Host float64 copy of an input, raising a ValueError that names it when it is not finite."""
    out = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        bad = int(np.size(out) - np.count_nonzero(np.isfinite(out)))
        raise ValueError(f"{name} contains {bad} non-finite value(s) (NaN or inf)")
    return out


# ---------------------------------------------------------------------------------------------
# Blocks and hyperparameters
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Blocks:
    """Consecutive input blocks that share one length scale each.

    ``Blocks((98, 1, 1), names=("bow", "d", "c"))`` declares a 100-dim input whose first 98
    columns (the bag of words) share ``l_bow``, then ``l_d`` and ``l_c``. Hashable, so it can be a
    static argument of a jitted function.
    """

    sizes: tuple[int, ...]
    names: tuple[str, ...] | None = None

    def __post_init__(self):
        sizes = tuple(int(s) for s in self.sizes)
        if not sizes or any(s < 1 for s in sizes):
            raise ValueError(f"blocks: sizes must be a non-empty tuple of positive ints, got {self.sizes}")
        object.__setattr__(self, "sizes", sizes)
        if self.names is not None and len(self.names) != len(sizes):
            raise ValueError(f"blocks: {len(self.names)} names for {len(sizes)} blocks")

    @classmethod
    def coerce(cls, blocks: "Blocks | tuple[int, ...] | list[int]") -> "Blocks":
        """Accept a Blocks or a plain tuple/list of block sizes."""
        return blocks if isinstance(blocks, Blocks) else cls(tuple(blocks))

    @property
    def dim(self) -> int:
        """Total input dimension D."""
        return sum(self.sizes)

    @property
    def n_blocks(self) -> int:
        """Number of blocks B (= number of length scales)."""
        return len(self.sizes)

    @property
    def slices(self) -> tuple[slice, ...]:
        """Column slice of each block."""
        ends = np.cumsum(self.sizes)
        return tuple(slice(int(e - s), int(e)) for s, e in zip(self.sizes, ends))

    @property
    def labels(self) -> tuple[str, ...]:
        """Block names, ``b0, b1, ...`` when none were given."""
        return self.names if self.names is not None else tuple(f"b{i}" for i in range(self.n_blocks))

    def per_dim(self, values) -> np.ndarray:
        """Repeat one value per block into one value per input column, shape (D,)."""
        return np.repeat(np.asarray(values, dtype=np.float64), self.sizes)


class GPParams(NamedTuple):
    """GP hyperparameters in natural units (a pytree, so a batch of them can be vmapped).

    The covariance of noisy targets is ``signal_std^2 k(r2) + noise_std^2 [x == x']``.
    """

    lengthscales: jax.Array  # (B,) one per block, in the units of that block's inputs
    signal_std: jax.Array  # () sigma_f, in y units
    noise_std: jax.Array  # () sigma_n, in y units


def check_params(params: GPParams, blocks: Blocks) -> GPParams:
    """Host float64 copy of ``params``; ValueError on wrong shapes or non-positive values."""
    ls = as_f64(params.lengthscales, "params.lengthscales")
    if ls.shape != (blocks.n_blocks,):
        raise ValueError(
            f"params.lengthscales: expected shape ({blocks.n_blocks},) (one per block of "
            f"{blocks.sizes}), got {ls.shape}"
        )
    sf, sn = as_f64(params.signal_std, "params.signal_std"), as_f64(params.noise_std, "params.noise_std")
    for name, v in (("signal_std", sf), ("noise_std", sn)):
        if v.shape != ():
            raise ValueError(f"params.{name}: expected a scalar, got shape {v.shape}")
    if np.any(ls <= 0) or sf <= 0 or sn < 0:
        raise ValueError(f"params: length scales and signal_std must be > 0, noise_std >= 0, got {params}")
    return GPParams(ls, sf, sn)


def _real(arr: np.ndarray, name: str) -> None:
    if not (np.issubdtype(arr.dtype, np.bool_) or np.issubdtype(arr.dtype, np.integer)
            or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"{name}: expected real numbers, got dtype {arr.dtype}")


def _squares_finite(arr: np.ndarray, name: str, why: str) -> None:
    """ValueError when squaring ``arr`` overflows float64 (|values| above ~1e154)."""
    with np.errstate(over="ignore"):
        ok = np.isfinite(np.sum(arr * arr))
    if not ok:
        raise ValueError(f"{name}: values up to {np.max(np.abs(arr)):.3g} overflow float64 when "
                         f"squared ({why}); rescale them")


def check_inputs(x, blocks: Blocks, name: str = "x", min_points: int = 0,
                 why: str = "") -> np.ndarray:
    """Host float64 copy of inputs ``x`` (N, D), N >= ``min_points``; ValueError on a wrong
    shape, too few points, NaN/inf, or values whose squared distances overflow."""
    arr = np.asarray(x)
    _real(arr, name)
    if arr.ndim != 2 or arr.shape[1] != blocks.dim:
        raise ValueError(
            f"{name}: expected shape (N, {blocks.dim}) for blocks {blocks.sizes}, got {arr.shape}"
        )
    if arr.shape[0] < min_points:
        raise ValueError(f"{name}: needs at least {min_points} point(s){why}, got {arr.shape[0]}")
    out = as_f64(arr, name)
    _squares_finite(out, name, "the kernels use squared distances")
    return out


def check_targets(y, n: int, name: str = "y") -> np.ndarray:
    """Host float64 copy of targets ``y`` (N,); ValueError on a wrong shape, NaN/inf, or
    values whose squares overflow."""
    arr = np.asarray(y)
    _real(arr, name)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) to match x, got {arr.shape}")
    out = as_f64(arr, name)
    _squares_finite(out, name, "the likelihood needs y^T K^-1 y")
    return out


# ---------------------------------------------------------------------------------------------
# Kernel profiles: unit-variance kernel k(r2) and its derivative dk/dr2
# ---------------------------------------------------------------------------------------------


def _safe_sqrt(r2):
    # sqrt has an infinite derivative at 0; the profiles below have finite ones, so route the
    # zero case through a dummy value to keep autodiff (used in tests) finite.
    pos = r2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)


def matern32(r2):
    """Matérn nu=3/2: (1 + sqrt3 r) exp(-sqrt3 r)."""
    r = _safe_sqrt(r2)
    return (1.0 + SQRT3 * r) * jnp.exp(-SQRT3 * r)


def matern32_dr2(r2):
    """d matern32 / d r2 = -3/2 exp(-sqrt3 r) (finite at r = 0)."""
    return -1.5 * jnp.exp(-SQRT3 * _safe_sqrt(r2))


def matern52(r2):
    """Matérn nu=5/2: (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r)."""
    r = _safe_sqrt(r2)
    return (1.0 + SQRT5 * r + (5.0 / 3.0) * r2) * jnp.exp(-SQRT5 * r)


def matern52_dr2(r2):
    """d matern52 / d r2 = -5/6 (1 + sqrt5 r) exp(-sqrt5 r)."""
    r = _safe_sqrt(r2)
    return -(5.0 / 6.0) * (1.0 + SQRT5 * r) * jnp.exp(-SQRT5 * r)


def sqexp(r2):
    """Squared exponential: exp(-r2 / 2)."""
    return jnp.exp(-0.5 * r2)


def sqexp_dr2(r2):
    """d sqexp / d r2 = -exp(-r2 / 2) / 2."""
    return -0.5 * jnp.exp(-0.5 * r2)


KERNELS: dict[str, tuple[Callable, Callable]] = {
    "matern32": (matern32, matern32_dr2),
    "matern52": (matern52, matern52_dr2),
    "sqexp": (sqexp, sqexp_dr2),
}


def check_kernel(kernel: str) -> str:
    if kernel not in KERNELS:
        raise ValueError(f"kernel: expected one of {sorted(KERNELS)}, got {kernel!r}")
    return kernel


# ---------------------------------------------------------------------------------------------
# Pair evaluation (vmapped into Gram matrices)
# ---------------------------------------------------------------------------------------------


def scaled_sq_dist(x1, x2, lengthscales, blocks: Blocks):
    """r2 between two points (D,), (D,) with one length scale per block (B,)."""
    return sum(jnp.sum((x1[s] - x2[s]) ** 2) / lengthscales[b] ** 2 for b, s in enumerate(blocks.slices))


def kernel_pair(x1, x2, params: GPParams, blocks: Blocks, kernel: str = "matern32"):
    """Noise-free covariance of one pair of points: sigma_f^2 k(r2). Scalar."""
    return params.signal_std**2 * KERNELS[kernel][0](scaled_sq_dist(x1, x2, params.lengthscales, blocks))


@functools.partial(jax.jit, static_argnames=("blocks", "kernel"))
def _gram_pairs(x1, x2, params, blocks, kernel):
    pair = functools.partial(kernel_pair, params=params, blocks=blocks, kernel=kernel)
    return jax.vmap(jax.vmap(pair, (None, 0)), (0, None))(x1, x2)


@run_in_float64
def gram(x1, x2, params: GPParams, blocks, kernel: str = "matern32") -> np.ndarray:
    """Noise-free Gram matrix by vmapping ``kernel_pair``; float64 (N, M).

    Args:
      x1: (N, D) inputs. x2: (M, D) inputs. params: hyperparameters in natural units.
      blocks: block sizes summing to D. kernel: 'matern32', 'matern52' or 'sqexp'.
    """
    blocks = Blocks.coerce(blocks)
    params = check_params(params, blocks)
    x1, x2 = check_inputs(x1, blocks, "x1"), check_inputs(x2, blocks, "x2")
    return np.asarray(_gram_pairs(x1, x2, params, blocks, check_kernel(kernel)))


# ---------------------------------------------------------------------------------------------
# Efficient path: per-block squared distances, computed once
# ---------------------------------------------------------------------------------------------


def _block_sq_dist(a, b):
    """||a_i - b_j||^2 for (N, d), (M, d): exact differences for tiny blocks, a GEMM otherwise."""
    if a.shape[1] <= 3:
        return jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    d2 = jnp.sum(a**2, 1)[:, None] + jnp.sum(b**2, 1)[None, :] - 2.0 * a @ b.T
    return jnp.maximum(d2, 0.0)


def block_sq_dists(x1, x2, blocks: Blocks):
    """Per-block squared distances, (B, N, M). Traceable; call inside a float64 scope."""
    return jnp.stack([_block_sq_dist(x1[:, s], x2[:, s]) for s in blocks.slices])


def self_sq_dists(x, blocks: Blocks):
    """Per-block squared distances of a set with itself, (B, N, N): exactly symmetric (GEMM
    rounding is not), with an exact zero diagonal."""
    d2 = block_sq_dists(x, x, blocks)
    d2 = 0.5 * (d2 + jnp.swapaxes(d2, 1, 2))
    return d2 * (1.0 - jnp.eye(x.shape[0], dtype=d2.dtype))[None]


def scaled_from_sq_dists(d2, lengthscales):
    """r2 (N, M) from per-block squared distances (B, N, M) and length scales (B,)."""
    return jnp.tensordot(1.0 / lengthscales**2, d2, axes=1)


def gram_from_sq_dists(d2, params: GPParams, kernel: str = "matern32"):
    """Noise-free Gram matrix sigma_f^2 k(r2) from per-block squared distances (B, N, M)."""
    return params.signal_std**2 * KERNELS[kernel][0](scaled_from_sq_dists(d2, params.lengthscales))
