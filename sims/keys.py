"""Simulator keys per dataset split: item k of split s of dataset `seed` is
`fold_in(fold_in(PRNGKey(seed), index of s), k)`, so splits never share a key and a split's first
n keys do not depend on how many are drawn."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def split_keys(seed: int, split: str, n: int, splits: dict[str, int]) -> jax.Array:
    """Keys `(n, 2)` of items 0..n-1 of `split`, one of `splits` (name -> fold-in index)."""
    if split not in splits:
        raise ValueError(f"split must be one of {sorted(splits)}, got {split!r}")
    base = jax.random.fold_in(jax.random.PRNGKey(seed), splits[split])
    return jax.vmap(lambda k: jax.random.fold_in(base, k))(jnp.arange(n))
