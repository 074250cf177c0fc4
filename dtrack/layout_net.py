"""The filter-generating network of chapter 6 (after De Brabandere et al. 2016): a small CNN on
the road-layout image that produces, at every pixel and for every recurrent layer, either the GRU
biases (Dynamic Biases) or the per-pixel kernels of the candidate update (Dynamic Kernels).

    features = relu(conv_k(... relu(conv_k(layout)) ...))       # layout_depth convolutions
    Dynamic Biases:  [b_f, b_r, b_h]_l = head_l(features)        # (..., H, W, 3 C_l)
    Dynamic Kernels: K_l = head_l(features)                      # (..., H, W, k_l^2, C_l)

Each head is a 1x1 convolution. The layout is constant over a sequence (static sensor), so the
context is computed once per sequence, outside the filter's `lax.scan`, and closed over.

Design note (Dynamic Kernels scale). The thesis starts the dynamic filter weights at 1/50 of the
other weights' scale because they grew an order of magnitude larger than the others in training.
Two measured problems with doing exactly that here:
- Started so, with zero head biases, every generated kernel is ~0. The candidate state is the
  model's only path from the input to the state, so the filter starts blind: it learned nothing
  in 250 Adam steps (F1 0.03 even on shown frames). The kernel heads' biases therefore hold one
  ordinary Glorot-scaled 5x5 kernel per map (the kernel every pixel shares, learned like any
  weight): K_ij = K_shared + dK(layout_ij).
- Adam's steps do not depend on a weight's scale, so a 1/50 initial value is gone after a few
  steps; the layout part then grew unchecked and training diverged after step 600 of 1000
  (validation loss 0.0079 -> 0.025). So the 1/50 is a fixed multiplier on the heads' 1x1
  weights, dK = (1/50) W f with W Glorot-initialised: the layout part starts at 1/50 and also
  moves 50x more slowly than the other weights, under Adam as under Adagrad.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from dtrack.configs import TrackerConfig
from dtrack.conv import add_bias, conv2d

Params = dict


def _glorot(key: jax.Array, k: int, cin: int, cout: int, scale: float = 1.0) -> jax.Array:
    lim = scale * math.sqrt(6.0 / (k * k * (cin + cout)))
    return jax.random.uniform(key, (k, k, cin, cout), jnp.float32, -lim, lim)


def head_channels(cfg: TrackerConfig) -> tuple[int, ...]:
    """Output channels of each layer's head: 3 C (biases) or k^2 C (one kernel per map)."""
    if cfg.dynamic == "biases":
        return tuple(3 * s.features for s in cfg.layers)
    return tuple(s.kernel ** 2 * s.features for s in cfg.layers)


def init_layout_net(key: jax.Array, cfg: TrackerConfig) -> Params:
    """Trunk convolutions `(k, k, F_in, F)` (Glorot, zero biases) and one 1x1 head per layer:
    zero for Dynamic Biases, Glorot for Dynamic Kernels, whose heads' biases start as one shared
    Glorot kernel per map and whose weights are scaled by `cfg.dynamic_init_scale` (1/50) when
    applied (see top)."""
    keys = jax.random.split(key, cfg.layout_depth + len(cfg.layers))
    f, k = cfg.layout_features, cfg.layout_kernel
    trunk, cin = [], cfg.layout_channels
    for d in range(cfg.layout_depth):
        trunk.append({"w": _glorot(keys[d], k, cin, f), "b": jnp.zeros((f,), jnp.float32)})
        cin = f
    heads = []
    for kh, c, spec in zip(keys[cfg.layout_depth:], head_channels(cfg), cfg.layers):
        kw, kb = jax.random.split(kh)
        if cfg.dynamic == "kernels":  # shared kernel in the bias (see top)
            heads.append({"w": _glorot(kw, 1, cin, c),
                          "b": _shared_kernels(kb, spec.kernel, spec.features)})
        else:  # Dynamic Biases start as the Baseline (see top)
            heads.append({"w": jnp.zeros((1, 1, cin, c), jnp.float32),
                          "b": jnp.zeros((c,), jnp.float32)})
    return {"trunk": trunk, "heads": heads}


def _shared_kernels(key: jax.Array, k: int, c: int) -> jax.Array:
    """`(k * k * c,)` one Glorot-uniform k x k kernel per map (fan in = fan out = k^2), laid out
    as the heads' output `(k^2, c)` flattened."""
    lim = math.sqrt(6.0 / (2 * k * k))
    return jax.random.uniform(key, (k * k * c,), jnp.float32, -lim, lim)


def layout_context(params: Params, layout: jax.Array, cfg: TrackerConfig) -> tuple[dict, ...]:
    """Per recurrent layer, what the cells add to their update (dtrack.cell.gru_step `ctx`).

    Args:
      params: from `init_layout_net`.
      layout: `(..., H, W, C_layout)` road layout image.
    Returns:
      per layer `{'b_gates': (..., H, W, 2C), 'b_cand': (..., H, W, C)}` (biases) or
      `{'kernels': (..., H, W, k^2, C)}` (kernels).
    """
    feats = layout
    for conv in params["trunk"]:
        feats = jax.nn.relu(add_bias(conv2d(feats, conv["w"]), conv["b"]))
    out = []
    scale = cfg.dynamic_init_scale if cfg.dynamic == "kernels" else 1.0
    for head, spec in zip(params["heads"], cfg.layers):
        y = add_bias(scale * conv2d(feats, head["w"]), head["b"])
        c = spec.features
        if cfg.dynamic == "biases":
            out.append({"b_gates": y[..., :2 * c], "b_cand": y[..., 2 * c:]})
        else:
            out.append({"kernels": y.reshape(y.shape[:-1] + (spec.kernel ** 2, c))})
    return tuple(out)


__all__ = ["init_layout_net", "layout_context", "head_channels"]
