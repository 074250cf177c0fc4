"""Position-specific ("dynamic local filtering", De Brabandere et al. 2016) convolution: every
pixel applies its own k x k kernel, produced by a filter-generating network (thesis 6.2.2).

Exact form. For `x (..., H, W, C)` and `kernels (..., H, W, k*k, G)` with `G` dividing `C`,
channel `c` belongs to group `g(c) = c // (C // G)` and

    y[..., i, j, c] = sum_{a, b < k} kernels[..., i, j, a*k + b, g(c)]
                                     * x[..., i + d (a - k//2), j + d (b - k//2), c]

with zero padding outside the grid and dilation `d`. Channels of one group share the per-pixel
kernel; there is no channel mixing and no normalisation (no softmax: kernels may amplify, cancel
or change sign, as ordinary convolution weights can). `G = C` gives every map its own kernel,
`G = 1` moves all maps with one kernel. With a shared 1x1 channel mix in front, this is the
factorised per-pixel kernel `W_ij[a, b, c_in, c] = kernels_ij[a, b, g(c)] M[c_in, c]` that the
Dynamic Kernels candidate update uses (dtrack.cell).

Cost. Forward and backward are k*k shifted elementwise multiply-accumulates (static slices of a
zero-padded copy, no gathers or scatters), so XLA fuses each into one loop and the backward pass
is the same kind of op as the forward pass, inside `lax.scan` too (an ordinary convolution's
autodiff is not; see dtrack/conv.py). FLOPs: `2 H W k^2 C` per sample (an ordinary k x k
convolution C -> C costs `2 H W k^2 C^2`). Memory: the kernels `H W k^2 G` floats per sample (for
63 x 63, k = 5, G = C = 9: 3.6 MB), one padded copy of `x` `(H + 2p)(W + 2p) C` during either
pass, with `p = d (k//2)`; the custom VJP keeps only `x` and `kernels` as residuals (no k^2
shifted copies), so a scanned filter stores `H W C` per step, as an ordinary convolution does.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


def _check(x: jax.Array, kernels: jax.Array) -> tuple[int, int]:
    if x.ndim < 3 or kernels.ndim != x.ndim + 1 or kernels.shape[:-2] != x.shape[:-1]:
        raise ValueError(f"dynamic_conv: kernels must have shape (..., H, W, k*k, G) matching x "
                         f"(..., H, W, C); got x {x.shape}, kernels {kernels.shape}")
    taps, groups = kernels.shape[-2:]
    k = int(round(taps ** 0.5))
    if k * k != taps or k % 2 == 0:
        raise ValueError(f"dynamic_conv: kernels.shape[-2] must be k*k with k odd, got {taps}")
    if x.shape[-1] % groups:
        raise ValueError(f"dynamic_conv: {groups} kernel groups must divide C = {x.shape[-1]}")
    return k, groups


def _offsets(k: int, dilation: int) -> list[tuple[int, int]]:
    half = k // 2
    return [((a - half) * dilation, (b - half) * dilation) for a in range(k) for b in range(k)]


def _padded(x: jax.Array, p: int) -> jax.Array:
    pad = [(0, 0)] * (x.ndim - 3) + [(p, p), (p, p), (0, 0)]
    return jnp.pad(x, pad)


def _window(xp: jax.Array, di: int, dj: int, p: int, h: int, w: int) -> jax.Array:
    """`s[i, j] = x[i + di, j + dj]` (zero outside) from the padded copy `xp`."""
    return xp[..., p + di:p + di + h, p + dj:p + dj + w, :]


def _grouped(x: jax.Array, groups: int) -> jax.Array:
    return x.reshape(x.shape[:-1] + (groups, x.shape[-1] // groups))


def _forward(x, kernels, dilation):
    k, groups = _check(x, kernels)
    h, w = x.shape[-3:-1]
    p = dilation * (k // 2)
    xp = _padded(x, p)
    y = 0.0
    for t, (di, dj) in enumerate(_offsets(k, dilation)):
        y = y + _grouped(_window(xp, di, dj, p, h, w), groups) * kernels[..., t, :, None]
    return y.reshape(x.shape)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _dynamic_conv(x, kernels, dilation):
    return _forward(x, kernels, dilation)


def _fwd(x, kernels, dilation):
    return _forward(x, kernels, dilation), (x, kernels)


def _bwd(dilation, res, g):
    """dK[t, g] = sum_{c in g} g[c] x_t[c] and dx = sum_t shift_{-t}(g K_t): windows of padded
    copies again, so the backward pass is shifted multiply-accumulates like the forward pass
    (padding each product and windowing it measured ~2.5x faster than windowing padded copies
    of the cotangent and of all kernels)."""
    x, kernels = res
    k, groups = _check(x, kernels)
    h, w = x.shape[-3:-1]
    p = dilation * (k // 2)
    xp, gg = _padded(x, p), _grouped(g, groups)
    dk, dx = [], 0.0
    for t, (di, dj) in enumerate(_offsets(k, dilation)):
        dk.append(jnp.sum(gg * _grouped(_window(xp, di, dj, p, h, w), groups), -1))
        u = (gg * kernels[..., t, :, None]).reshape(x.shape)
        dx = dx + _window(_padded(u, p), -di, -dj, p, h, w)
    return dx.astype(x.dtype), jnp.stack(dk, -2).astype(kernels.dtype)


_dynamic_conv.defvjp(_fwd, _bwd)


@partial(jax.jit, static_argnames="dilation")
def dynamic_conv(x: jax.Array, kernels: jax.Array, dilation: int = 1) -> jax.Array:
    """Per-pixel convolution, jitted, with a fast custom VJP (form and cost: module docstring).

    Args:
      x: `(..., H, W, C)` feature maps; any leading batch dims.
      kernels: `(..., H, W, k*k, G)` per-pixel kernels, taps in row-major order over the k x k
        window (tap `a*k + b` reads row offset `a - k//2`, column offset `b - k//2`), `G | C`.
      dilation: spacing of the taps, cells.

    Returns:
      `(..., H, W, C)`, zero padding, output (i, j) centred on input (i, j).
    """
    _check(x, kernels)
    return _dynamic_conv(x, kernels, int(dilation))


def dynamic_conv_reference(x: jax.Array, kernels: jax.Array, dilation: int = 1) -> jax.Array:
    """The same sum with JAX's own autodiff (for tests and the benchmark)."""
    return _forward(x, kernels, int(dilation))


def broadcast_kernel(w: jax.Array, grid_shape: tuple[int, int]) -> jax.Array:
    """A `(k, k, G)` kernel repeated at every pixel: `(H, W, k*k, G)`; with it `dynamic_conv`
    equals a depthwise ordinary convolution (tests)."""
    k = w.shape[0]
    return jnp.broadcast_to(w.reshape(k * k, -1), (*grid_shape, k * k, w.shape[-1]))


__all__ = ["dynamic_conv", "dynamic_conv_reference", "broadcast_kernel"]
