"""Recurrent cells of the tracker: the convolutional GRU (thesis eqs 4.2-4.5), the original Deep
Tracking sigmoid RNN, the optional input encoder and the occupancy decoder.

Parameters are plain dicts of arrays (a pytree), created by `init_*` from a `LayerSpec`; every
apply function takes `(params, h, x)` with any leading batch dims on `h`/`x` and the spatial and
channel dims last: `(..., H, W, C)`.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from dtrack.configs import LayerSpec, TrackerConfig
from dtrack.conv import conv2d

Params = dict


def _kernel(key: jax.Array, k: int, cin: int, cout: int, scale: float = 1.0) -> jax.Array:
    # Glorot-uniform over the receptive field, as the Torch reference code used.
    fan_in, fan_out = k * k * cin, k * k * cout
    lim = scale * math.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, (k, k, cin, cout), jnp.float32, -lim, lim)


def _bias(shape_hw: tuple[int, int] | None, c: int, value: float = 0.0) -> jax.Array:
    shape = (c,) if shape_hw is None else (*shape_hw, c)
    return jnp.full(shape, value, jnp.float32)


def init_layer(key: jax.Array, spec: LayerSpec, in_features: int,
               bias_hw: tuple[int, int] | None = None) -> Params:
    """Parameters of one recurrent layer reading `in_features` input maps.

    bias_hw: (H, W) for per-pixel static biases (thesis 4.2.2), None for one bias per map.
    GRU: `w_gates` (k, k, in + C, 2C) for [forget f, reset r]; `w_cand` (k, k, in + C, C) for the
    candidate state; biases `b_gates` ((H, W,) 2C) and `b_cand` ((H, W,) C). The forget bias starts
    at +1 so that a fresh filter leans towards remembering.
    RNN: `w` (k, k, in + C, C), `b` ((H, W,) C).
    """
    c, k = spec.features, spec.kernel
    k1, k2 = jax.random.split(key)
    if spec.kind == "rnn":
        return {"w": _kernel(k1, k, in_features + c, c), "b": _bias(bias_hw, c)}
    b_gates = jnp.concatenate([_bias(bias_hw, c, 1.0), _bias(bias_hw, c, 0.0)], axis=-1)
    return {"w_gates": _kernel(k1, k, in_features + c, 2 * c), "b_gates": b_gates,
            "w_cand": _kernel(k2, k, in_features + c, c), "b_cand": _bias(bias_hw, c)}


def gru_step(params: Params, h: jax.Array, x: jax.Array, spec: LayerSpec) -> jax.Array:
    """One convolutional GRU update (thesis eqs 4.2-4.5, "x + h" = channel stacking):

        f  = sigmoid(W_f * [x, h] + b_f)
        r  = sigmoid(W_r * [x, h] + b_r)
        h~ = tanh(W * [x, r o h] + b)
        h' = f o h + (1 - f) o h~

    Args:
      h: `(..., H, W, C)` previous state of this layer.
      x: `(..., H, W, C_in)` this layer's input (previous layer's new state, or the observation).
    Returns:
      h': `(..., H, W, C)`.
    """
    c = spec.features
    gates = conv2d(jnp.concatenate([x, h], -1), params["w_gates"], spec.dilation)
    gates = jax.nn.sigmoid(gates + params["b_gates"])
    f, r = gates[..., :c], gates[..., c:]
    cand = conv2d(jnp.concatenate([x, r * h], -1), params["w_cand"], spec.dilation)
    cand = jnp.tanh(cand + params["b_cand"])
    return f * h + (1.0 - f) * cand


def rnn_step(params: Params, h: jax.Array, x: jax.Array, spec: LayerSpec) -> jax.Array:
    """Original Deep Tracking recurrent layer: h' = sigmoid(W * [x, h] + b)."""
    return jax.nn.sigmoid(conv2d(jnp.concatenate([x, h], -1), params["w"], spec.dilation)
                          + params["b"])


def layer_step(params: Params, h: jax.Array, x: jax.Array, spec: LayerSpec) -> jax.Array:
    return (gru_step if spec.kind == "gru" else rnn_step)(params, h, x, spec)


def init_cell(key: jax.Array, cfg: TrackerConfig) -> Params:
    """All parameters of the tracker: optional encoder, the layers, the decoder."""
    keys = jax.random.split(key, len(cfg.layers) + 2)
    bias_hw = cfg.grid_shape if cfg.static_biases else None
    params: Params = {}
    in_features = cfg.input_channels
    if cfg.encoder_features:
        params["encoder"] = {"w": _kernel(keys[0], cfg.encoder_kernel, in_features,
                                          cfg.encoder_features),
                             "b": _bias(None, cfg.encoder_features)}
        in_features = cfg.encoder_features
    layers = []
    for l, spec in enumerate(cfg.layers):
        layers.append(init_layer(keys[l + 1], spec, in_features, bias_hw))
        in_features = spec.features
    params["layers"] = layers
    params["decoder"] = {"w": _kernel(keys[-1], cfg.decoder_kernel, cfg.decoder_features, 1),
                         "b": _bias(None, 1, math.log(cfg.prior_occupancy
                                                      / (1.0 - cfg.prior_occupancy)))}
    return params


def cell_update(params: Params, hs: tuple[jax.Array, ...], x: jax.Array,
                cfg: TrackerConfig) -> tuple[jax.Array, ...]:
    """F1 of the thesis: new hidden state of every layer from the old ones and the input.

    Args:
      hs: per layer `(..., H, W, C_l)`.
      x: `(..., H, W, input_channels)` observation (zeros when blanked).
    """
    inp = x
    if cfg.encoder_features:
        enc = params["encoder"]
        inp = jax.nn.sigmoid(conv2d(inp, enc["w"]) + enc["b"])
    new = []
    for p, h, spec in zip(params["layers"], hs, cfg.layers):
        inp = layer_step(p, h, inp, spec)
        new.append(inp)
    return tuple(new)


def decode(params: Params, hs: tuple[jax.Array, ...], cfg: TrackerConfig) -> jax.Array:
    """F2 of the thesis: occupancy logits `(..., H, W)` from the hidden state (7x7 sigmoid
    decoder; the sigmoid is left to the caller so that the loss can use stable log-sigmoids)."""
    feats = jnp.concatenate(hs, -1) if cfg.decode == "all" else hs[-1]
    dec = params["decoder"]
    return (conv2d(feats, dec["w"]) + dec["b"])[..., 0]


def count_params(params: Params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
