"""'Same'-padded 2D convolution whose backward pass stays fast inside `lax.scan`.

Why this exists: on XLA:CPU (jaxlib 0.10.2) the input- and weight-gradient convolutions that
JAX's autodiff emits for `lax.conv_general_dilated` run 10-40x slower when they sit inside a
`while` loop (the body of `lax.scan`) than the same convolutions outside it, while *forward*
convolutions in the loop run at full speed (measured in `experiments/benchmark_tracking.py`).
The transposed convolutions use dimension numbers (feature/batch swapped, lhs dilation) that the
CPU backend only lowers to its fast convolution kernel outside loops. We therefore give `conv2d`
a custom VJP that expresses both gradients as ordinary forward convolutions in canonical
NHWC/HWIO layout:

* input gradient: the forward convolution of the output cotangent with the spatially flipped,
  in/out-transposed kernel (same dilation, same symmetric padding);
* weight gradient: a 'VALID' forward convolution in which the input channels play the role of the
  batch, the batch plays the role of the input features, the cotangent is the (H x W) kernel and
  the window stride equals the dilation, so each output position is one kernel tap.

Both are exact (they are the same sums, reordered), so `conv2d` and `conv2d_reference` agree to
float rounding; `tests/test_conv.py` checks values and gradients against the reference.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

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
    `conv2d`.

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


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv4(x: jax.Array, w: jax.Array, dilation: int) -> jax.Array:
    pad = _padding(w.shape[0], dilation)
    return lax.conv_general_dilated(x, w, (1, 1), (pad, pad), rhs_dilation=(dilation, dilation),
                                    dimension_numbers=_DN)


def _conv4_fwd(x, w, dilation):
    return _conv4(x, w, dilation), (x, w)


def _conv4_bwd(dilation, res, g):
    x, w = res
    k = w.shape[0]
    pad = _padding(k, dilation)
    # Input gradient: correlate the cotangent with the flipped kernel, C_out -> C_in.
    w_t = jnp.flip(w, (0, 1)).transpose(0, 1, 3, 2)
    dx = lax.conv_general_dilated(g, w_t, (1, 1), (pad, pad), rhs_dilation=(dilation, dilation),
                                  dimension_numbers=_DN)
    # Weight gradient: dw[a, b, i, o] = sum_{n,y,x} xpad[n, y + a*d, x + b*d, i] * g[n, y, x, o].
    xp = jnp.pad(x, ((0, 0), pad, pad, (0, 0)))
    lhs = xp.transpose(3, 1, 2, 0)  # (C_in, H + 2p, W + 2p, N): channels as batch
    rhs = g.transpose(1, 2, 0, 3)  # (H, W, N, C_out): the cotangent as an HWIO kernel
    dw = lax.conv_general_dilated(lhs, rhs, (dilation, dilation), "VALID",
                                  dimension_numbers=_DN)  # (C_in, k, k, C_out)
    return dx.astype(x.dtype), dw.transpose(1, 2, 0, 3).astype(w.dtype)


_conv4.defvjp(_conv4_fwd, _conv4_bwd)


def conv2d(x: jax.Array, w: jax.Array, dilation: int = 1) -> jax.Array:
    """Stride-1 'same' convolution with a scan-friendly custom VJP.

    Args:
      x: `(..., H, W, C_in)` feature maps; any number of leading (batch) dims, which are folded
        into the convolution's batch so that no batched/grouped convolution is ever emitted.
      w: `(k, k, C_in, C_out)` kernel, k odd.
      dilation: kernel dilation (thesis 4.2.2: 2**(layer-1) for the dilated models).

    Returns:
      `(..., H, W, C_out)`; zero padding, output cell (i, j) centred on input cell (i, j).
    """
    _check(x, w)
    lead = x.shape[:-3]
    x4 = x.reshape((-1,) + x.shape[-3:])
    y = _conv4(x4, w, int(dilation))
    return y.reshape(lead + y.shape[1:])
