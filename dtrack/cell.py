"""Recurrent cells of the tracker: the convolutional GRU (thesis eqs 4.2-4.5), the original Deep
Tracking sigmoid RNN, the optional input encoder and the occupancy decoder.

Parameters are plain dicts of arrays (a pytree), created by `init_*` from a `LayerSpec`; every
apply function takes `(params, h, x)` with any leading batch dims on `h`/`x` and the spatial and
channel dims last: `(..., H, W, C)`.
"""
from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from dtrack.configs import LayerSpec, TrackerConfig
from dtrack import conv as _conv
from dtrack import native
from dtrack.conv import add_bias, conv2d, conv2d_one_map
from dtrack.dynconv import dynamic_conv
from dtrack.layout_net import init_layout_net, layout_context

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
               bias_hw: tuple[int, int] | None = None, dynamic_kernels: bool = False) -> Params:
    """Parameters of one recurrent layer reading `in_features` input maps.

    bias_hw: (H, W) for per-pixel static biases (thesis 4.2.2), None for one bias per map.
    GRU: `w_gates` (k, k, in + C, 2C) for [forget f, reset r]; `w_cand` (k, k, in + C, C) for the
    candidate state; biases `b_gates` ((H, W,) 2C) and `b_cand` ((H, W,) C). The forget bias starts
    at +1 so that a fresh filter leans towards remembering.
    RNN: `w` (k, k, in + C, C), `b` ((H, W,) C).
    dynamic_kernels: the candidate update takes its spatial kernels from the layout (chapter 6)
    and keeps only a channel mix `w_mix` (1, 1, in + C, C), no `w_cand` and no `b_cand`.
    """
    c, k = spec.features, spec.kernel
    k1, k2 = jax.random.split(key)
    if spec.kind == "rnn":
        return {"w": _kernel(k1, k, in_features + c, c), "b": _bias(bias_hw, c)}
    b_gates = jnp.concatenate([_bias(bias_hw, c, 1.0), _bias(bias_hw, c, 0.0)], axis=-1)
    if dynamic_kernels:
        return {"w_gates": _kernel(k1, k, in_features + c, 2 * c), "b_gates": b_gates,
                "w_mix": _kernel(k2, 1, in_features + c, c)}
    return {"w_gates": _kernel(k1, k, in_features + c, 2 * c), "b_gates": b_gates,
            "w_cand": _kernel(k2, k, in_features + c, c), "b_cand": _bias(bias_hw, c)}


def gru_step(params: Params, h: jax.Array, x: jax.Array, spec: LayerSpec,
             ctx: dict | None = None) -> jax.Array:
    """One convolutional GRU update (thesis eqs 4.2-4.5, "x + h" = channel stacking):

        f  = sigmoid(W_f * [x, h] + b_f)
        r  = sigmoid(W_r * [x, h] + b_r)
        h~ = tanh(W * [x, r o h] + b)
        h' = f o h + (1 - f) o h~

    With a layout context (chapter 6, eqs 6.2-6.4): Dynamic Biases add per-pixel `b_gates`,
    `b_cand` to the biases; Dynamic Kernels replace the candidate convolution by per-pixel
    kernels K_ij applied after a 1x1 channel mix M, h~ = tanh(dynamic_conv(M [x, r o h], K)).

    Args:
      h: `(..., H, W, C)` previous state of this layer.
      x: `(..., H, W, C_in)` this layer's input (previous layer's new state, or the observation).
      ctx: this layer's entry of `dtrack.layout_net.layout_context`, or None.
    Returns:
      h': `(..., H, W, C)`.
    """
    c, ctx = spec.features, ctx or {}
    if "kernels" not in ctx and _conv.fused_cell_applies():
        return _fused_gru_step(params, h, x, spec, ctx)
    gates = conv2d((x, h), params["w_gates"], spec.dilation)
    gates = jax.nn.sigmoid(add_bias(gates, params["b_gates"], ctx.get("b_gates")))
    f, r = gates[..., :c], gates[..., c:]
    z = (x, r * h)
    if "kernels" in ctx:
        kernels = jnp.broadcast_to(ctx["kernels"], h.shape[:-1] + ctx["kernels"].shape[-2:])
        cand = jnp.tanh(dynamic_conv(conv2d(z, params["w_mix"]), kernels, spec.dilation))
    else:
        cand = conv2d(z, params["w_cand"], spec.dilation)
        cand = jnp.tanh(add_bias(cand, params["b_cand"], ctx.get("b_cand")))
    return f * h + (1.0 - f) * cand


# ----------------------------------------------------------------------------- fused cell
# `dtrack.conv.fused_cell`: the same update with its elementwise stages on dtrack.native and a
# backward pass written out. Autodiff of the update stores 144 maps a step for a 16-map layer and
# XLA:CPU runs its backward arithmetic as several fusions that read slices of the scan's stacked
# residuals and of the convolutions' outputs, unvectorised; here the forward stores the gates,
# r h and the candidate (64 maps), and each stage reads whole arrays once.
def _fused_gru_step(params: Params, h: jax.Array, x: jax.Array, spec: LayerSpec,
                    ctx: dict) -> jax.Array:
    lead = h.shape[:-3]

    def fold(a):
        return a.reshape((-1,) + a.shape[-3:])

    def full(b):  # a layout context's per-image bias, over all of h's leading dims
        return None if b is None else fold(jnp.broadcast_to(b, lead + b.shape[-3:]))

    out = _fused_gru(int(spec.dilation), params["w_gates"], params["w_cand"],
                     params["b_gates"], params["b_cand"], full(ctx.get("b_gates")),
                     full(ctx.get("b_cand")), fold(x), fold(h))
    return out.reshape(h.shape)


def _bias_sum(g: jax.Array, b: jax.Array | None) -> jax.Array | None:
    """The cotangent of a bias `b` broadcast to `g`'s shape: `g` summed over the broadcast (a
    per-pixel bias's over the batch as adds in turn, which XLA:CPU runs faster than its
    reduction)."""
    if b is None:
        return None
    extra = g.ndim - b.ndim
    if extra == 1 and g.shape[0] <= 16:
        out = g[0]
        for i in range(1, g.shape[0]):
            out = out + g[i]
        return out.astype(b.dtype)
    return g.sum(tuple(range(extra))).astype(b.dtype) if extra else g.astype(b.dtype)


def _fused_forward(dilation, wg, wc, bg, bc, dbg, dbc, x, h):
    g, rh = native.gru_forward_gates(_conv._forward((x, h), wg, dilation),
                                     bg if dbg is None else add_bias(dbg, bg), h)
    out, cand = native.gru_forward_cand(_conv._forward((x, rh), wc, dilation),
                                        bc if dbc is None else add_bias(dbc, bc), g, h)
    return out, (g, rh, cand)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _fused_gru(dilation, wg, wc, bg, bc, dbg, dbc, x, h):
    return _fused_forward(dilation, wg, wc, bg, bc, dbg, dbc, x, h)[0]


def _fused_gru_fwd(dilation, *args):
    values = tuple(None if a is None else a.value for a in args)
    out, (g, rh, cand) = _fused_forward(dilation, *values)
    x_wanted = jnp.zeros((int(args[-2].perturbed), 0))  # static: whether dx is wanted
    return out, (*values, g, rh, cand, x_wanted)


def _fused_gru_bwd(dilation, res, dn):
    wg, wc, bg, bc, dbg, dbc, x, h, g, rh, cand, x_wanted = res
    if isinstance(dn, SymbolicZero):
        dn = jnp.zeros(dn.shape, dn.dtype)
    cx, k = x.shape[-1], wg.shape[0]
    lo = 0 if x_wanted.shape[0] else cx  # the input maps whose cotangent is computed
    dpc = native.gru_backward_a(dn, g, cand)
    dxr = _conv._input_grad(dpc, wc[:, :, lo:], dilation)
    dpg = native.gru_backward_b(dn, g, h, cand, dxr)
    dxh = _conv._input_grad(dpg, wg[:, :, lo:], dilation)
    dh, dx = native.gru_backward_c(dn, g, dxr, dxh)
    dwg = _conv.weight_gradient((x, h), dpg, k, dilation).astype(wg.dtype)
    dwc = _conv.weight_gradient((x, rh), dpc, k, dilation).astype(wc.dtype)
    return (dwg, dwc, _bias_sum(dpg, bg), _bias_sum(dpc, bc), _bias_sum(dpg, dbg),
            _bias_sum(dpc, dbc), dx.astype(x.dtype) if lo == 0 else None, dh.astype(h.dtype))


_fused_gru.defvjp(_fused_gru_fwd, _fused_gru_bwd, symbolic_zeros=True)


def rnn_step(params: Params, h: jax.Array, x: jax.Array, spec: LayerSpec) -> jax.Array:
    """Original Deep Tracking recurrent layer: h' = sigmoid(W * [x, h] + b)."""
    return jax.nn.sigmoid(add_bias(conv2d((x, h), params["w"], spec.dilation), params["b"]))


def layer_step(params: Params, h: jax.Array, x: jax.Array, spec: LayerSpec,
               ctx: dict | None = None) -> jax.Array:
    if spec.kind == "gru":
        return gru_step(params, h, x, spec, ctx)
    return rnn_step(params, h, x, spec)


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
        layers.append(init_layer(keys[l + 1], spec, in_features, bias_hw,
                                 dynamic_kernels=cfg.dynamic == "kernels"))
        in_features = spec.features
    params["layers"] = layers
    if cfg.dynamic != "none":  # its own key, so the other parameters are as without it
        params["layout_net"] = init_layout_net(jax.random.fold_in(key, 6), cfg)
    params["decoder"] = {"w": _kernel(keys[-1], cfg.decoder_kernel, cfg.decoder_features, 1),
                         "b": _bias(None, 1, math.log(cfg.prior_occupancy
                                                      / (1.0 - cfg.prior_occupancy)))}
    return params


def context(params: Params, layout: jax.Array | None, cfg: TrackerConfig) -> tuple | None:
    """The layout-conditioned biases or kernels of every layer (None for models without)."""
    if cfg.dynamic == "none":
        return None
    return layout_context(params["layout_net"], layout, cfg)


def cell_update(params: Params, hs: tuple[jax.Array, ...], x: jax.Array,
                cfg: TrackerConfig, ctx: tuple | None = None) -> tuple[jax.Array, ...]:
    """F1 of the thesis: new hidden state of every layer from the old ones and the input.

    Args:
      hs: per layer `(..., H, W, C_l)`.
      x: `(..., H, W, input_channels)` observation (zeros when blanked).
      ctx: per-layer layout context from `context` (layout-conditioned models only).
    """
    inp = x
    if cfg.encoder_features:
        enc = params["encoder"]
        inp = jax.nn.sigmoid(add_bias(conv2d(inp, enc["w"]), enc["b"]))
    new = []
    ctx = ctx or (None,) * len(cfg.layers)
    for p, h, spec, c in zip(params["layers"], hs, cfg.layers, ctx):
        inp = layer_step(p, h, inp, spec, c)
        new.append(inp)
    return tuple(new)


def decode(params: Params, hs: tuple[jax.Array, ...], cfg: TrackerConfig) -> jax.Array:
    """F2 of the thesis: occupancy logits `(..., H, W)` from the hidden state (7x7 sigmoid
    decoder; the sigmoid is left to the caller so that the loss can use stable log-sigmoids)."""
    feats = jnp.concatenate(hs, -1) if cfg.decode == "all" else hs[-1]
    dec = params["decoder"]
    return conv2d_one_map(feats, dec["w"]) + dec["b"][0]


def count_params(params: Params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))


# ----------------------------------------------------------------------------- cost model
def network_convolutions(tcfg: TrackerConfig, batch: int) -> dict:
    """The convolutions of one filter step (Dynamic Kernels' per-pixel kernels aside): name ->
    (input shape, kernel shape, dilation). The cost model of the benchmarks' FLOP floor."""
    hw, out, c_in = tcfg.grid_shape, {}, tcfg.input_channels
    if tcfg.encoder_features:
        k = tcfg.encoder_kernel
        out["encoder"] = ((batch, *hw, c_in), (k, k, c_in, tcfg.encoder_features), 1)
        c_in = tcfg.encoder_features
    for l, s in enumerate(tcfg.layers):
        shape = (batch, *hw, c_in + s.features)
        for part, c_out in (("gates", 2 * s.features), ("cand", s.features)):
            if s.kind == "rnn" and part == "cand":
                continue
            c = s.features if s.kind == "rnn" else c_out
            out[f"L{l} {part} {c_in + s.features}->{c} {s.kernel}x{s.kernel} d{s.dilation}"] = (
                shape, (s.kernel, s.kernel, c_in + s.features, c), s.dilation)
        c_in = s.features
    k = tcfg.decoder_kernel
    out[f"decoder {tcfg.decoder_features}->1 {k}x{k}"] = (
        (batch, *hw, tcfg.decoder_features), (k, k, tcfg.decoder_features, 1), 1)
    return out


def conv_flops(x_shape, w_shape) -> float:
    """Multiply-adds x 2 of a 'same' convolution."""
    return 2.0 * math.prod(x_shape[:-1]) * math.prod(w_shape)


def training_flops(tcfg: TrackerConfig, batch: int, seq_len: int) -> float:
    """Convolution FLOPs of one training step: 3 x the forward's (the backward pass has an
    input- and a weight-gradient convolution per convolution)."""
    per_step = sum(conv_flops(x, w) for x, w, _ in network_convolutions(tcfg, batch).values())
    return 3.0 * seq_len * per_step
