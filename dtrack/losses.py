"""Training losses for occupancy filters: binary cross-entropy on logits, counted on visible cells.

The thesis (2.2.5) trains self-supervised: the target at every step is the
*observed* occupancy, which only says something about cells the sensor saw, so the loss is counted
only where the visibility mask is 1 and normalised by the number of such cells.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def bce_with_logits(logits: jax.Array, target: jax.Array) -> jax.Array:
    """Elementwise binary cross-entropy `-[t log p + (1 - t) log(1 - p)]`, `p = sigmoid(logits)`.

    Written as `softplus(z) - t z`, which equals the definition for every real `z` but never forms
    `log(sigmoid(z))` (that underflows to `log(0)` for `z` around -100 in float32). Value and
    gradient (`sigmoid(z) - t`) stay finite for logits of +-1e4 and beyond.

    Args:
      logits: `(...)` float, pre-sigmoid scores.
      target: `(...)` same shape, in [0, 1] (soft targets allowed).

    Returns:
      `(...)` float, the per-element loss (>= 0 for binary targets).
    """
    logits = jnp.asarray(logits)
    target = jnp.asarray(target, logits.dtype)
    return jax.nn.softplus(logits) - logits * target


def _check_shapes(logits, target, mask):
    shapes = {"logits": jnp.shape(logits), "target": jnp.shape(target), "mask": jnp.shape(mask)}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"logits, target and mask must have the same shape, got {shapes}")


def _masked_terms(logits, target, mask):
    """Per-element loss with invisible cells set to exactly 0, and the 0/1 mask as floats."""
    _check_shapes(logits, target, mask)
    visible = jnp.asarray(mask) > 0.5
    # `where`, not `* mask`: targets in invisible cells may hold anything (even NaN) and must not
    # reach the loss or its gradient.
    safe_target = jnp.where(visible, target, 0.0)
    terms = jnp.where(visible, bce_with_logits(logits, safe_target), 0.0)
    return terms, visible.astype(terms.dtype)


def masked_bce(logits: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean binary cross-entropy over the visible cells of all elements, pooled.

    Normalisation: `sum(bce * mask) / max(sum(mask), 1)` over *all* axes, i.e. every visible cell
    of the whole input (batch and time included) has the same weight, as the thesis counts the
    loss on visible cells only. An input with no visible cell gives 0 (not NaN) and no gradient.
    Use `masked_bce_per_example` to give every example the same weight instead.

    Args:
      logits: `(...)` float, pre-sigmoid scores, e.g. `(B, T, H, W)`.
      target: `(...)` same shape, observed occupancy in {0, 1}; ignored where `mask` is 0.
      mask: `(...)` same shape, visibility in {0, 1} (values > 0.5 count as visible).

    Returns:
      `()` float scalar.
    """
    terms, visible = _masked_terms(logits, target, mask)
    return jnp.sum(terms) / jnp.maximum(jnp.sum(visible), 1.0)


def masked_bce_per_example(
    logits: jax.Array, target: jax.Array, mask: jax.Array, *, n_batch_dims: int = 1
) -> jax.Array:
    """`masked_bce` computed separately for each example of the leading `n_batch_dims` axes.

    Args:
      logits, target, mask: `(*batch, ...)` as in `masked_bce`.
      n_batch_dims: number of leading axes kept (>= 0; 0 gives `masked_bce`).

    Returns:
      `(*batch,)` float, each example normalised by its own visible-cell count (0 if it has none).
    """
    if not 0 <= n_batch_dims <= jnp.ndim(logits):
        raise ValueError(f"n_batch_dims must be in [0, {jnp.ndim(logits)}], got {n_batch_dims}")
    terms, visible = _masked_terms(logits, target, mask)
    axes = tuple(range(n_batch_dims, terms.ndim))
    return jnp.sum(terms, axis=axes) / jnp.maximum(jnp.sum(visible, axis=axes), 1.0)
