"""'Same'-padded 2D convolutions whose backward passes stay fast inside `lax.scan`.

Why this exists: on XLA:CPU (jaxlib 0.10.2) the input- and weight-gradient convolutions that
JAX's autodiff emits for `lax.conv_general_dilated` run 10-40x slower when they sit inside a
`while` loop (the body of `lax.scan`) than the same convolutions outside it, while *forward*
convolutions in the loop run at full speed (measured in `experiments/benchmark_tracking.py`).
The transposed convolutions use dimension numbers (feature/batch swapped, lhs dilation) that the
CPU backend only lowers to its fast convolution kernel outside loops. We therefore give `conv2d`
a custom VJP that expresses both gradients as ordinary forward convolutions in canonical
NHWC/HWIO layout:

* input gradient: the forward convolution of the output cotangent with the spatially flipped,
  in/out-transposed kernel (same dilation, same symmetric padding), computed only for the inputs
  that are differentiated (a cell's observation is not);
* weight gradient: 'VALID' forward convolutions in which the input channels play the role of the
  batch, the batch plays the role of the input features, the cotangent is the (H x W) kernel and
  the window stride equals the dilation, so each output position is one kernel tap.

`conv2d_one_map` is the decoder's convolution to a single map, which XLA's convolution kernels
run at a tenth of their usual rate: on them it is a 1x1 convolution to one channel per tap
followed by a shifted sum of the taps, and its gradients are the same two steps in reverse.

On CPU the convolutions go to `dtrack.native`'s kernels where they take the shape and build
(`native_kernels`, `DTRACK_NATIVE_CONV`), and the custom VJPs stay the same.

All are exact (the same sums, reordered), so they agree with `conv2d_reference` to float
rounding; `tests/test_conv.py` checks values and gradients against it.
"""
from __future__ import annotations

import contextlib
import os
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_derivatives import SymbolicZero

from dtrack import native

_DN = ("NHWC", "HWIO", "NHWC")


def _padding(kernel_size: int, dilation: int) -> tuple[int, int]:
    half = dilation * (kernel_size // 2)
    return (half, half)


def _check(x: jax.Array, w: jax.Array) -> None:
    if w.ndim != 4 or w.shape[0] != w.shape[1] or w.shape[0] % 2 == 0:
        raise ValueError(f"conv2d: w must have shape (k, k, C_in, C_out) with odd k, got {w.shape}")
    if x.ndim < 3 or x.shape[-1] != w.shape[2]:
        raise ValueError(
            f"conv2d: x must have shape (..., H, W, {w.shape[2]}) to match w, got {x.shape}")


def conv2d_reference(x: jax.Array, w: jax.Array, dilation: int = 1) -> jax.Array:
    """Plain `lax.conv_general_dilated` with 'same' padding; autodiff by JAX. Same contract as
    `conv2d` for one input array.

    Use it for convolutions applied outside a loop to a whole stacked sequence (the semantic
    heads): there XLA:CPU runs JAX's own gradient convolutions several times faster than
    `conv2d`'s, whose weight gradient then is one 'VALID' convolution with an H x W kernel
    (`python -m experiments.benchmark_tracking`, table `semantic_head`)."""
    _check(x, w)
    lead = x.shape[:-3]
    x4 = x.reshape((-1,) + x.shape[-3:])
    pad = _padding(w.shape[0], dilation)
    y = lax.conv_general_dilated(x4, w, (1, 1), (pad, pad), rhs_dilation=(dilation, dilation),
                                 dimension_numbers=_DN)
    return y.reshape(lead + y.shape[1:])


def _use_native(shape_ok: bool) -> bool:
    """Trace onto dtrack.native: switched on, a shape it takes, a CPU backend, the kernel built
    (where it cannot be, silently unless it was asked for explicitly; a failed build warns)."""
    return (_NATIVE[0] and shape_ok and jax.default_backend() == "cpu"
            and native.available(quiet=not _NATIVE[1]))


def _parts(x) -> tuple[tuple[jax.Array, ...], tuple[int, ...], jnp.dtype | None]:
    """`x` (an array, or a tuple read as the concatenation of its arrays along the maps) as
    `(parts, shape of the concatenation, the parts' dtype or None where they differ)`."""
    parts = tuple(x) if isinstance(x, tuple) else (x,)
    dtype = parts[0].dtype if all(p.dtype == parts[0].dtype for p in parts) else None
    return parts, parts[0].shape[:-1] + (sum(p.shape[-1] for p in parts),), dtype


def _forward(x, w: jax.Array, dilation: int) -> jax.Array:
    """The convolution of `x`, an array or a tuple of arrays read as their concatenation along
    the maps (which the native kernels never write out)."""
    parts, shape, dtype = _parts(x)
    if _use_native(dtype is not None and native.supports(shape, w.shape, dtype,
                                                         wide=_FUSED[0])):
        return native.conv_same(parts, w, dilation)
    x = parts[0] if len(parts) == 1 else jnp.concatenate(parts, -1)
    pad = _padding(w.shape[0], dilation)
    return lax.conv_general_dilated(x, w, (1, 1), (pad, pad), rhs_dilation=(dilation, dilation),
                                    dimension_numbers=_DN)


def _input_grad(g: jax.Array, w: jax.Array, dilation: int) -> jax.Array:
    """Correlate the cotangent `(N, H, W, C_out)` with the flipped kernel, C_out -> C_in."""
    return _forward(g, jnp.flip(w, (0, 1)).transpose(0, 1, 3, 2), dilation)


# XLA:CPU hands a convolution to YNNPACK when it has more than 16 input or output features, and
# to Eigen otherwise. The weight gradient's shape (an H x W kernel, the batch as features) is
# split into convolutions of at most this many output features, for Eigen: which of the two is
# faster depends on the CPU and the shape (`python -m experiments.benchmark_tracking`, table
# `weight_gradient`, times both). The split stays as the committed results were produced with
# it; the native kernels (`native_kernels`, the default where they build) replace both.
_EIGEN_FEATURES = 16


def weight_gradient(x, g: jax.Array, k: int, dilation: int,
                    max_features: int = _EIGEN_FEATURES) -> jax.Array:
    """dw[a, b, i, o] = sum_{n,y,x} xpad[n, y + a*d, x + b*d, i] * g[n, y, x, o], `(k, k, C_in,
    C_out)`: 'VALID' convolutions in which the input channels play the batch, the batch the
    input features and the cotangent the (H x W) kernel, so each output position is one tap.
    `x` may be a tuple of arrays, read as their concatenation along the maps."""
    parts, shape, dtype = _parts(x)
    if _use_native(dtype is not None and native.supports_gradient(shape, g.shape, dtype)):
        return native.weight_gradient(parts, g, k, dilation)
    x = parts[0] if len(parts) == 1 else jnp.concatenate(parts, -1)
    pad = _padding(k, dilation)
    xp = jnp.pad(x, ((0, 0), pad, pad, (0, 0)))
    lhs = xp.transpose(3, 1, 2, 0)  # (C_in, H + 2p, W + 2p, N): channels as batch
    rhs = g.transpose(1, 2, 0, 3)  # (H, W, N, C_out): the cotangent as an HWIO kernel
    c_out = g.shape[-1]
    n = -(-c_out // max_features)
    bounds = [c_out * i // n for i in range(n + 1)]
    dw = jnp.concatenate([lax.conv_general_dilated(lhs, rhs[..., lo:hi], (dilation, dilation),
                                                   "VALID", dimension_numbers=_DN)
                          for lo, hi in zip(bounds[:-1], bounds[1:])], -1)  # (C_in, k, k, C_out)
    return dw.transpose(1, 2, 0, 3)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _conv_parts(dilation: int, w: jax.Array, *parts: jax.Array) -> jax.Array:
    return _forward(parts, w, dilation)


def _conv_parts_fwd(dilation, w, *parts):
    values = tuple(p.value for p in parts)
    # Which inputs are differentiated travels to the backward pass as static shapes. The parts,
    # not their concatenation, are kept: a cell's input and state are residuals of the scan
    # anyway, so they are stored once.
    tags = (jnp.zeros((int(w.perturbed), 0)),) + tuple(
        jnp.zeros((int(p.perturbed), p.value.shape[-1])) for p in parts)
    return _forward(values, w.value, dilation), (values, w.value, tags)


def _conv_parts_bwd(dilation, res, g):
    values, w, tags = res
    if isinstance(g, SymbolicZero):
        g = jnp.zeros(g.shape, g.dtype)
    wanted = [t.shape[0] == 1 for t in tags[1:]]
    starts = [0]
    for t in tags[1:]:
        starts.append(starts[-1] + t.shape[1])
    grads = [None] * len(wanted)
    if any(wanted):  # one convolution for the span of the differentiated parts
        lo = starts[wanted.index(True)]
        hi = starts[len(wanted) - wanted[::-1].index(True)]
        dx = _input_grad(g, w[:, :, lo:hi], dilation).astype(values[0].dtype)
        for i, want in enumerate(wanted):
            if want:
                grads[i] = dx[..., starts[i] - lo:starts[i + 1] - lo]
    dw = (weight_gradient(values, g, w.shape[0], dilation).astype(w.dtype) if tags[0].shape[0]
          else None)
    return (dw, *grads)


_conv_parts.defvjp(_conv_parts_fwd, _conv_parts_bwd, symbolic_zeros=True)


def conv2d(x: jax.Array | tuple[jax.Array, ...], w: jax.Array, dilation: int = 1) -> jax.Array:
    """Stride-1 'same' convolution with a scan-friendly custom VJP.

    Args:
      x: `(..., H, W, C_in)` feature maps; any number of leading (batch) dims, which are folded
        into the convolution's batch so that no batched/grouped convolution is ever emitted. Or
        a tuple of such maps, convolved as their concatenation along channels: the input
        gradient is then computed only for the parts being differentiated (for a cell's
        `(observation, state)`, the state's share).
      w: `(k, k, C_in, C_out)` kernel, k odd.
      dilation: kernel dilation (thesis 4.2.2: 2**(layer-1) for the dilated models).

    Returns:
      `(..., H, W, C_out)`; zero padding, output cell (i, j) centred on input cell (i, j).
    """
    parts = tuple(x) if isinstance(x, (tuple, list)) else (x,)
    lead = parts[0].shape[:-3]
    if any(p.shape[:-1] != parts[0].shape[:-1] for p in parts):
        raise ValueError(f"conv2d: the parts of x must share (..., H, W), got "
                         f"{[p.shape for p in parts]}")
    _check(jax.ShapeDtypeStruct(lead + parts[0].shape[-3:-1] + (sum(p.shape[-1] for p in parts),),
                                parts[0].dtype), w)
    if not _CUSTOM[0]:
        return conv2d_reference(jnp.concatenate(parts, -1), w, dilation)
    y = _conv_parts(int(dilation), w, *(p.reshape((-1,) + p.shape[-3:]) for p in parts))
    return y.reshape(lead + y.shape[1:])


_CUSTOM = [True]  # read at trace time by conv2d and conv2d_one_map


def _switch_from_env(variable: str, value: str | None, default: bool) -> bool:
    """An on/off environment switch: "1" on, "0" off, unset or empty `default`; anything else
    is an error naming `variable`."""
    if value in (None, ""):
        return default
    if value in ("0", "1"):
        return value == "1"
    raise ValueError(f"{variable} must be 0 or 1 (or unset), got {value!r}")


def native_from_env(value: str | None) -> bool:
    """`DTRACK_NATIVE_CONV`: unset, empty or "1" is on (where the kernel builds), "0" off;
    anything else is an error."""
    return _switch_from_env("DTRACK_NATIVE_CONV", value, True)


# read at trace time by _forward, weight_gradient and _one_map: [on, asked for explicitly]
_NATIVE = [native_from_env(os.environ.get("DTRACK_NATIVE_CONV")),
           os.environ.get("DTRACK_NATIVE_CONV") == "1"]


def fused_from_env(value: str | None) -> bool:
    """`DTRACK_FUSED_CELL`: unset, empty or "1" on (where the native kernels run), "0" off;
    anything else is an error."""
    return _switch_from_env("DTRACK_FUSED_CELL", value, True)


_FUSED = [fused_from_env(os.environ.get("DTRACK_FUSED_CELL"))]  # read at trace time


def fused_cell_applies() -> bool:
    """Whether a GRU update traced now takes the fused path (`fused_cell`): switched on, the
    custom VJPs in use, the native kernels available, one device."""
    return _FUSED[0] and _CUSTOM[0] and _use_native(jax.device_count() == 1)


@contextlib.contextmanager
def fused_cell(enabled: bool = True):
    """Inside this context, GRU updates (but Dynamic Kernels' candidate) trace onto the fused
    cell: the elementwise stages on `dtrack.native`'s kernels and a hand-written backward pass
    (on one device with the native kernels; elsewhere the update stays as it is), and every
    convolution takes the native forward kernel for up to 32 maps out and 32 in (the 16-map
    layers' gates) wherever the native kernels run. On by default; `fused_cell(False)` (or
    `DTRACK_FUSED_CELL=0` for a process) traces the update as plain jax.numpy under autodiff,
    the reference the fused path is tested against: the two sum and round differently, so
    they agree to float rounding, not bit for bit. Affects what is traced inside it only."""
    previous = _FUSED[0]
    _FUSED[0] = bool(enabled)
    try:
        yield
    finally:
        _FUSED[0] = previous


def add_bias(x: jax.Array, *biases: jax.Array | None) -> jax.Array:
    """x plus each bias, broadcast explicitly to x's shape: a per-map `(C,)`, per-pixel
    `(H, W, C)` or full bias (None skipped). Explicit, so the code runs under
    `jax_numpy_rank_promotion='raise'`."""
    for b in biases:
        if b is not None:
            x = x + jnp.broadcast_to(b, x.shape)
    return x


@contextlib.contextmanager
def lax_gradients():
    """Inside this context, `conv2d` and `conv2d_one_map` trace as plain `conv2d_reference`
    (JAX's own autodiff): the reference their custom VJPs are tested and timed against. It
    affects what is traced inside it only; functions jitted before keep their compiled form."""
    previous = _CUSTOM[0]
    _CUSTOM[0] = False
    try:
        yield
    finally:
        _CUSTOM[0] = previous


@contextlib.contextmanager
def native_kernels(enabled: bool = True):
    """Inside this context, `conv2d`'s and `conv2d_one_map`'s convolutions trace onto
    `dtrack.native`'s kernels where they take the shape (`native.supports`,
    `supports_gradient`, `supports_one_map`) and the kernel is available, or (`enabled=False`)
    onto XLA's. The kernels are the default (`DTRACK_NATIVE_CONV=0` turns them off for a
    process); they sum in another order, so values agree with XLA's to float rounding, not bit
    for bit. Like `lax_gradients`, it affects what is traced inside it only."""
    previous = list(_NATIVE)
    _NATIVE[:] = [bool(enabled), bool(enabled)]
    try:
        yield
    finally:
        _NATIVE[:] = previous


# ----------------------------------------------------------------------------- one output map
def _tap_sum(p: jax.Array, k: int, dilation: int) -> jax.Array:
    """`y[i, j] = sum_{a,b} p[i + d (a - k//2), j + d (b - k//2), a k + b]`, zero outside:
    `(N, H, W, k*k)` -> `(N, H, W)`."""
    h, w = p.shape[1:3]
    pad = _padding(k, dilation)
    pp = jnp.pad(p, ((0, 0), pad, pad, (0, 0)))
    d = dilation
    return sum(pp[:, a * d:a * d + h, b * d:b * d + w, a * k + b]
               for a in range(k) for b in range(k))


def _tap_spread(g: jax.Array, k: int, dilation: int) -> jax.Array:
    """The adjoint of `_tap_sum`: `(N, H, W)` -> `(N, H, W, k*k)`."""
    h, w = g.shape[1:3]
    half = _padding(k, dilation)[0]
    gp = jnp.pad(g, ((0, 0), (half, half), (half, half)))
    d = dilation
    return jnp.stack([gp[:, 2 * half - a * d:2 * half - a * d + h, 2 * half - b * d:
                         2 * half - b * d + w] for a in range(k) for b in range(k)], -1)


def _tap_matrix(w: jax.Array) -> jax.Array:
    """`(k, k, C, 1)` -> `(C, k*k)`, taps in row-major order."""
    k, c = w.shape[0], w.shape[2]
    return w[..., 0].reshape(k * k, c).T


def _native_one_map(x: jax.Array, w: jax.Array) -> bool:
    return _use_native(native.supports_one_map(x.shape, w.shape, x.dtype))


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _one_map(x: jax.Array, w: jax.Array, dilation: int) -> jax.Array:
    if _native_one_map(x, w):
        return native.conv_one_map(x, w, dilation)
    return _tap_sum(x @ _tap_matrix(w), w.shape[0], dilation)


def _one_map_fwd(x, w, dilation):
    return _one_map(x, w, dilation), (x, w)


def _one_map_bwd(dilation, res, g):
    x, w = res
    k, c = w.shape[0], w.shape[2]
    if _native_one_map(x, w):
        dx = _input_grad(g[..., None], w, dilation)
        return dx.astype(x.dtype), native.one_map_weight_gradient(x, g, k, dilation).astype(w.dtype)
    spread = _tap_spread(g, k, dilation)  # (N, H, W, k*k): the cotangent of every tap's map
    dx = spread @ _tap_matrix(w).T
    dm = jnp.einsum("nhwc,nhwt->tc", x, spread)
    return dx.astype(x.dtype), dm.reshape(k, k, c, 1).astype(w.dtype)


_one_map.defvjp(_one_map_fwd, _one_map_bwd)


def conv2d_one_map(x: jax.Array, w: jax.Array, dilation: int = 1) -> jax.Array:
    """`conv2d(x, w, dilation)[..., 0]` for a kernel with one output map, `w` `(k, k, C_in, 1)`
    (the occupancy decoder): `(..., H, W, C_in)` -> `(..., H, W)`. On dtrack.native's one-map
    kernel where it applies; else the 1x1 convolution to one map per tap, then the sum of the
    taps' maps each shifted by its offset. Custom VJP, scan-friendly."""
    _check(x, w)
    if w.shape[3] != 1:
        raise ValueError(f"conv2d_one_map: w must have one output map, got shape {w.shape}")
    if not _CUSTOM[0]:
        return conv2d_reference(x, w, dilation)[..., 0]
    lead = x.shape[:-3]
    y = _one_map(x.reshape((-1,) + x.shape[-3:]), w, int(dilation))
    return y.reshape(lead + y.shape[1:])
