"""Ego-motion warp of the hidden state (thesis eq 5.2-5.3): bilinear resampling of every feature
map of an `(H, W, C)` grid from the sensor frame at t-1 into the frame at t, zero outside the grid.

Frames and the ego-motion convention are those of `docs/conventions.md`; composing and inverting
ego-motions is `dtrack.se2` (warping by `a` then `b` equals warping by `se2.compose(a, b)`, up to
interpolation). `warp` carries a custom
VJP built only from gathers: autodiff of a gather is a scatter-add, which is very slow on this
project's CPU jaxlib, and the warp is backpropagated through every step of the filter scan.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from dtrack import se2

Origin = tuple[float, float]


def default_origin(shape: tuple[int, ...]) -> Origin:
    """The sensor-centred origin `((H - 1) / 2, (W - 1) / 2)` of a grid of `shape[:2]`."""
    return ((shape[0] - 1) / 2, (shape[1] - 1) / 2)


def sample_coords(shape: tuple[int, ...], ego: jax.Array, cell_size: float = 1.0,
                  origin: Origin | None = None) -> jax.Array:
    """Fractional (row, col) in the old grid sampled by every cell of the new grid (eq 5.2).

    New cell `(i, j)` sits at `p = ((c_i - i) s, (j - c_j) s)` metres in frame t; it is sampled at
    `q = R(dth) p + (dx, dy)` in frame t-1, i.e. at row `c_i - q_x / s`, col `c_j + q_y / s`.
    The arithmetic runs in cell units (`q / s`) so that identity and whole-cell shifts are exact.

    Args:
      shape: `(H, W, ...)`; only the grid size is used.
      ego: `(3,)` = `(dx, dy, dth)`, pose of frame t in frame t-1, metres and radians.
      cell_size: `s`, metres per cell.
      origin: `(c_i, c_j)` grid cell of the sensor; default the grid centre.

    Returns:
      `(H, W, 2)` (row, col), in the dtype of `ego` (float32 if `ego` is not floating).
    """
    ego = jnp.asarray(ego)
    dtype = ego.dtype if jnp.issubdtype(ego.dtype, jnp.floating) else jnp.float32
    rows = jnp.arange(shape[0], dtype=dtype)[:, None]
    cols = jnp.arange(shape[1], dtype=dtype)[None, :]
    origin = default_origin(shape) if origin is None else origin
    return _coords_at(rows, cols, ego.astype(dtype), cell_size, origin)


def _coords_at(rows: jax.Array, cols: jax.Array, ego: jax.Array, cell_size: float,
               origin: Origin) -> jax.Array:
    """`sample_coords` at new cells `(rows, cols)` (broadcastable float arrays) -> `(..., 2)`."""
    c_i, c_j = origin
    u, v = c_i - rows, cols - c_j  # (x, y) / s
    c, s = jnp.cos(ego[2]), jnp.sin(ego[2])
    qx = c * u - s * v + ego[0] / cell_size
    qy = s * u + c * v + ego[1] / cell_size
    return jnp.stack(jnp.broadcast_arrays(c_i - qx, c_j + qy), axis=-1)


def _taps(coords: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Top-left tap (int32, `(..., 2)`) and fractional offset in [0, 1) (`(..., 2)`)."""
    floor = jnp.floor(coords)
    return floor.astype(jnp.int32), coords - floor


def _gather(flat: jax.Array, r: jax.Array, c: jax.Array, shape: tuple[int, int]):
    """Rows `flat[r * W + c]` of an `(H * W, C)` array; `valid` is False off the grid."""
    H, W = shape
    valid = (r >= 0) & (r < H) & (c >= 0) & (c < W)
    idx = jnp.clip(r, 0, H - 1) * W + jnp.clip(c, 0, W - 1)
    return valid, flat.at[idx].get(mode="promise_in_bounds")


def _corner_weight(frac: jax.Array, corner: int) -> jax.Array:
    """1-D tent weight of the tap `floor(q) + corner`, `corner` in {0, 1}."""
    return 1 - frac if corner == 0 else frac


def bilinear_sample(h: jax.Array, coords: jax.Array) -> jax.Array:
    """Bilinear sample (eq 5.3) of `h` `(H, W, C)` at `coords` `(..., 2)` (row, col) -> `(..., C)`.

    Each of the 4 taps outside the grid contributes 0 (as `scipy.ndimage.map_coordinates` with
    `order=1, mode='grid-constant', cval=0`). Plain JAX: its autodiff gradient is a scatter-add.
    """
    flat = h.reshape(-1, h.shape[-1])
    base, frac = _taps(coords)
    out = jnp.zeros(coords.shape[:-1] + h.shape[-1:], h.dtype)
    for a, b in itertools.product((0, 1), (0, 1)):
        w = (_corner_weight(frac[..., 0], a) * _corner_weight(frac[..., 1], b)).astype(h.dtype)
        valid, val = _gather(flat, base[..., 0] + a, base[..., 1] + b, h.shape[:2])
        out = out + jnp.where(valid[..., None], w[..., None] * val, 0)
    return out


def _warp_reference(h: jax.Array, ego: jax.Array, cell_size: float = 1.0,
                    origin: Origin | None = None) -> jax.Array:
    """`warp` without the custom VJP: the slow, obviously-correct reference for tests."""
    return bilinear_sample(h, sample_coords(h.shape, ego, cell_size, origin))


def _tap_weight(base: jax.Array, frac: jax.Array, n: jax.Array) -> jax.Array:
    """1-D weight that a sample with taps `base, base + 1` gives to the cell `n` (0 if neither).

    Recomputed from `floor`/`frac` exactly as in `bilinear_sample`, so the adjoint is exact.
    """
    return jnp.where(n == base, 1 - frac, jnp.where(n == base + 1, frac, jnp.zeros_like(frac)))


# Half-width, in cells, of the window of new cells that can reach one old cell: above
# max |cos| + |sin| = sqrt(2) with room for rounding, and below 1.5 so 3 cells per axis suffice.
_REACH = 1.45


def _adjoint_h(g: jax.Array, ego: jax.Array, cell_size: float, origin: Origin | None) -> jax.Array:
    """`grad_h[n] = sum_p w(p, n) g[p]` by gathers only.

    In cell units `q_p - n = R' (p - s)` with `s = q^{-1}(n)` and `R'` a rotation, so `w(p, n) > 0`
    (`|q_p - n|_inf < 1`) gives `|p - s|` < `|cos| + |sin|` <= sqrt(2) per axis: the only
    candidates are the 3 x 3 cells from `floor(s - _REACH) + 1`. `q_p` is recomputed there with the
    forward's own arithmetic (not gathered), so the weights are the forward's weights.
    """
    g = jnp.asarray(g)
    H, W, C = g.shape
    origin = default_origin(g.shape) if origin is None else origin
    src = sample_coords(g.shape, se2.inverse(ego), cell_size, origin)  # (H, W, 2) in the new grid
    start = jnp.floor(src - _REACH).astype(jnp.int32) + 1
    n_r = jnp.arange(H)[:, None]
    n_c = jnp.arange(W)[None, :]
    g_flat = g.reshape(H * W, C)
    grad = jnp.zeros_like(g)
    for a, b in itertools.product(range(3), range(3)):
        p_r, p_c = start[..., 0] + a, start[..., 1] + b
        valid, g_p = _gather(g_flat, p_r, p_c, (H, W))
        q = _coords_at(p_r.astype(ego.dtype), p_c.astype(ego.dtype), ego, cell_size, origin)
        base, frac = _taps(q)
        w_r = _tap_weight(base[..., 0], frac[..., 0], n_r)
        w = w_r * _tap_weight(base[..., 1], frac[..., 1], n_c)
        grad = grad + jnp.where(valid[..., None], w.astype(g.dtype)[..., None] * g_p, 0)
    return grad


def _cotangent_ego(h: jax.Array, g: jax.Array, ego: jax.Array, cell_size: float,
                   origin: Origin | None) -> jax.Array:
    """Chain `g` through the spatial gradient of the interpolant at `q` and `q(ego)`. `(3,)`."""
    g = jnp.asarray(g)
    coords, coords_vjp = jax.vjp(lambda e: sample_coords(h.shape, e, cell_size, origin), ego)
    flat = h.reshape(-1, h.shape[-1])
    base, frac = _taps(coords)
    d_row = d_col = jnp.zeros(coords.shape[:-1], h.dtype)
    for a, b in itertools.product((0, 1), (0, 1)):
        valid, val = _gather(flat, base[..., 0] + a, base[..., 1] + b, h.shape[:2])
        g_dot_val = jnp.sum(jnp.where(valid[..., None], g * val, 0), axis=-1)  # (H, W)
        w_r, w_c = _corner_weight(frac[..., 0], a), _corner_weight(frac[..., 1], b)
        d_row = d_row + ((2 * a - 1) * w_c).astype(h.dtype) * g_dot_val
        d_col = d_col + (w_r * (2 * b - 1)).astype(h.dtype) * g_dot_val
    (grad_ego,) = coords_vjp(jnp.stack([d_row, d_col], axis=-1).astype(coords.dtype))
    return grad_ego


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _warp(h: jax.Array, ego: jax.Array, cell_size: float, origin: Origin | None) -> jax.Array:
    return _warp_reference(h, ego, cell_size, origin)


def _warp_fwd(h, ego, cell_size, origin):
    return _warp_reference(h, ego, cell_size, origin), (h, ego)


def _warp_bwd(cell_size, origin, residuals, g):
    h, ego = residuals  # coordinates are cheaper to recompute than to store per scan step
    return (_adjoint_h(g, ego, cell_size, origin),
            _cotangent_ego(h, g, ego, cell_size, origin))


_warp.defvjp(_warp_fwd, _warp_bwd)
_warp_jit = jax.jit(_warp, static_argnums=(2, 3))  # one compile per shape, also when called eagerly


def _check_inputs(h: jax.Array, ego: jax.Array, cell_size: float, origin) -> None:
    if h.ndim != 3:
        raise ValueError(f"warp: h must have shape (H, W, C), got shape {h.shape}")
    if not jnp.issubdtype(h.dtype, jnp.floating):
        raise ValueError(f"warp: h must be floating point, got dtype {h.dtype}")
    if ego.shape != (3,):
        raise ValueError(
            f"warp: ego must have shape (3,) = (dx, dy, dtheta), got shape {ego.shape}")
    if not isinstance(ego, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(ego))):
        raise ValueError(f"warp: ego must be finite, got {np.asarray(ego)}")
    if not (np.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"warp: cell_size must be a positive finite float, got {cell_size}")
    if origin is not None and len(origin) != 2:
        raise ValueError(f"warp: origin must be (c_i, c_j), got {origin}")


def warp(h: jax.Array, ego: jax.Array, *, cell_size: float = 1.0,
         origin: Origin | None = None) -> jax.Array:
    """Warp a hidden state from frame t-1 into frame t: `h'(p) = h(R(dth) p + (dx, dy))`.

    Bilinear (eq 5.3), zero outside the grid, same sampling grid for all channels. Unbatched:
    `jax.vmap` at the call site. Reverse-mode only (custom VJP, gathers only): `jax.grad` and
    `jax.vjp` work for `h` and `ego`, forward mode (`jax.jvp`) does not.

    Args:
      h: `(H, W, C)` float hidden state in the sensor frame at t-1 (row 0 = furthest ahead).
      ego: `(3,)` = `(dx, dy, dtheta)`, pose of frame t in frame t-1 (metres, radians, X forward,
        Y right, yaw clockwise from above). Checked for finiteness only when not traced.
      cell_size: metres per cell (static Python float; not differentiated).
      origin: static `(c_i, c_j)` grid cell of the sensor; default `((H - 1) / 2, (W - 1) / 2)`.

    Returns:
      `(H, W, C)` hidden state in the sensor frame at t, dtype of `h`.
    """
    h, ego = jnp.asarray(h), jnp.asarray(ego)
    _check_inputs(h, ego, cell_size, origin)
    if not jnp.issubdtype(ego.dtype, jnp.floating):
        ego = ego.astype(h.dtype)
    origin = None if origin is None else (float(origin[0]), float(origin[1]))
    return _warp_jit(h, ego, float(cell_size), origin)
