"""Named tracker architectures: every model of thesis Fig 4.8 and chapter 5, as frozen configs.

A config decides every array shape, so it is a hashable dataclass of Python ints/strings that can
be a static argument of `jax.jit`. `build(name, grid_shape=...)` returns one; `NAMES` lists them.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

from dtrack.grid import GridConfig


@dataclass(frozen=True)
class LayerSpec:
    """One recurrent layer.

    kind: 'gru' (thesis eqs 4.2-4.5) or 'rnn' (original Deep Tracking: h = sigmoid(W*[x, h] + b)).
    features: number of hidden feature maps.
    kernel: odd kernel size of every convolution in the layer.
    dilation: kernel dilation (1 = dense).
    """

    kind: str = "gru"
    features: int = 16
    kernel: int = 3
    dilation: int = 1


@dataclass(frozen=True)
class TrackerConfig:
    """Architecture of a deep-tracking filter.

    name: the thesis's name for the model (used in results and legends).
    layers: the stacked recurrent layers; layer l reads layer l-1 (layer 0 reads the input or the
      encoder) and its own previous state.
    grid_shape: (H, W) cells; needed because static biases are per pixel.
    encoder_features / encoder_kernel: optional sigmoid encoder of the input (original DT: 8, 7x7);
      0 features means no encoder.
    static_biases: learn b_f, b_r, b_h (or the RNN bias) per pixel (H, W, C) instead of per map.
    decode: 'last' decodes the last layer only, 'all' the full hidden state (the _48 models).
    decoder_kernel: kernel of the sigmoid decoder (7 in the thesis).
    ego_warp: warp the hidden state by the ego-motion before every update (GRU3_VO, chapter 5).
    cell_size: metres per cell, converts ego-motion translations to cells.
    sensor_cell: `(c_i, c_j)`, the (fractional) grid cell that holds the sensor origin, about
      which the warp rotates the state; None = the grid centre `((H - 1) / 2, (W - 1) / 2)`.
      A static sensor off the centre (the junction laser) or a car's grid that looks further
      ahead than behind sets it.
    input_channels: 2 = (visibility, occupancy).
    prior_occupancy: the decoder bias starts at logit(prior_occupancy), the fraction of visible
      cells that are occupied in typical scenes (~2% in the synthetic datasets), so that training
      starts from the base rate instead of first spending hundreds of steps learning it (the
      "prior" initialisation of Lin et al. 2017). The thesis does not say how it initialised.
    layout_channels: channels of the road-layout image `(H, W, C_layout)` read by the
      filter-generating network (chapter 6); 0 = the model does not see a layout.
    dynamic: what the filter-generating network produces at every pixel (thesis Table 6.2):
      'none', 'biases' (b_f, b_r, b_h of eqs 6.2-6.4, added to the per-map biases) or 'kernels'
      (per-pixel kernels of the candidate update, dtrack.dynconv; gates keep ordinary
      convolutions; no candidate bias).
    layout_features / layout_kernel / layout_depth: the filter-generating CNN (ReLU convolutions
      on the layout, then one 1x1 head per recurrent layer); default receptive field 9x9.
    dynamic_init_scale: scale of the layout-dependent part of the dynamic kernels relative to
      the Glorot scale of the other weights (thesis: 1/50 at initialisation; here a fixed
      multiplier on the kernel heads' weights, so it also slows their updates; see
      dtrack/layout_net.py).
    """

    name: str
    layers: tuple[LayerSpec, ...]
    grid_shape: tuple[int, int] = (100, 100)
    encoder_features: int = 0
    encoder_kernel: int = 7
    static_biases: bool = False
    decode: str = "last"
    decoder_kernel: int = 7
    ego_warp: bool = False
    cell_size: float = 0.2
    sensor_cell: tuple[float, float] | None = None
    input_channels: int = 2
    prior_occupancy: float = 0.02
    layout_channels: int = 0
    dynamic: str = "none"
    layout_features: int = 16
    layout_kernel: int = 5
    layout_depth: int = 2
    dynamic_init_scale: float = 1.0 / 50.0

    def __post_init__(self):
        if self.decode not in ("last", "all"):
            raise ValueError(f"TrackerConfig.decode must be 'last' or 'all', got {self.decode!r}")
        if not self.layers:
            raise ValueError("TrackerConfig.layers must hold at least one LayerSpec")
        for spec in self.layers:
            if spec.kind not in ("gru", "rnn"):
                raise ValueError(f"LayerSpec.kind must be 'gru' or 'rnn', got {spec.kind!r}")
            if spec.kernel % 2 == 0 or spec.kernel < 1:
                raise ValueError(f"LayerSpec.kernel must be odd and >= 1, got {spec.kernel}")
            for name in ("features", "dilation"):
                value = getattr(spec, name)
                if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                    raise ValueError(f"LayerSpec.{name} must be an integer >= 1, got {value!r}")
        if self.dynamic not in ("none", "biases", "kernels"):
            raise ValueError(f"TrackerConfig.dynamic must be 'none', 'biases' or 'kernels', got "
                             f"{self.dynamic!r}")
        if self.dynamic != "none" and (self.layout_channels < 1
                                       or any(s.kind != "gru" for s in self.layers)):
            raise ValueError(f"dynamic {self.dynamic!r} needs layout_channels >= 1 and GRU layers")
        if len(self.grid_shape) != 2 or min(self.grid_shape) < 1 or not all(
                isinstance(n, numbers.Integral) and not isinstance(n, bool) for n in self.grid_shape):
            raise ValueError(f"TrackerConfig.grid_shape must be (H, W) integers > 0, got "
                             f"{self.grid_shape}")
        if not (math.isfinite(self.cell_size) and self.cell_size > 0):
            raise ValueError(f"TrackerConfig.cell_size must be a positive number of metres, got "
                             f"{self.cell_size}")
        if self.sensor_cell is not None and (len(self.sensor_cell) != 2 or not all(
                math.isfinite(v) for v in self.sensor_cell)):
            raise ValueError(f"TrackerConfig.sensor_cell must be a finite (c_i, c_j) or None, got "
                             f"{self.sensor_cell}")

    @property
    def grid(self) -> GridConfig:
        """The metric grid of the filter: shape, cell size and sensor cell."""
        return GridConfig(*self.grid_shape, cell_size=self.cell_size, origin=self.sensor_cell)

    @property
    def hidden_features(self) -> tuple[int, ...]:
        return tuple(s.features for s in self.layers)

    @property
    def decoder_features(self) -> int:
        return sum(self.hidden_features) if self.decode == "all" else self.layers[-1].features

    @property
    def receptive_field(self) -> int:
        """Output receptive field (cells) of one update of the stack, excluding the decoder."""
        rf = 1 if self.encoder_features == 0 else self.encoder_kernel
        for s in self.layers:
            rf += (s.kernel - 1) * s.dilation
        return rf

    def replace(self, **changes) -> "TrackerConfig":
        return dataclasses.replace(self, **changes)


def _gru3(kernel: int, features: int = 16, dilated: bool = False) -> tuple[LayerSpec, ...]:
    return tuple(LayerSpec("gru", features, kernel, 2 ** l if dilated else 1) for l in range(3))


_ARCHS: dict[str, dict] = {
    # Fig 4.8(a): capacity and memory unit.
    "RNN16_encoder": dict(layers=(LayerSpec("rnn", 16, 5),), encoder_features=8),
    "RNN48_encoder": dict(layers=(LayerSpec("rnn", 48, 5),), encoder_features=8),
    "RNN48": dict(layers=(LayerSpec("rnn", 48, 5),)),
    "RNN48_split": dict(layers=tuple(LayerSpec("rnn", 16, 5) for _ in range(3))),
    # Fig 4.8(b): receptive field and dilation.
    "GRU3_16_ker3": dict(layers=_gru3(3)),
    "GRU3_16_ker5": dict(layers=_gru3(5)),
    "GRU3_16_ker7": dict(layers=_gru3(7)),
    "GRU3DilConv_16": dict(layers=_gru3(3, dilated=True)),
    "GRU3DilConv_16_A": dict(layers=(LayerSpec("gru", 16, 7, 1), LayerSpec("gru", 16, 3, 2),
                                     LayerSpec("gru", 16, 3, 4))),
    # Fig 4.8(c): static biases and full-state decoding.
    "GRU3DilConvBias_16": dict(layers=_gru3(3, dilated=True), static_biases=True),
    "GRU3DilConv_48": dict(layers=_gru3(3, dilated=True), decode="all"),
    "GRU3DilConvBias_48": dict(layers=_gru3(3, dilated=True), static_biases=True, decode="all"),
    # Chapter 5: GRU3 = 3 x 16 maps, 7x7 kernels, last layer decoded, with / without the warp.
    "GRU3_VO": dict(layers=_gru3(7), ego_warp=True),
    "GRU3_no_VO": dict(layers=_gru3(7)),
    # Chapter 5.3.2: best chapter-4 tracker (dilated, full state decoded) on a moving vehicle.
    "GRU3DilConv_48_VO": dict(layers=_gru3(3, dilated=True), decode="all", ego_warp=True),
    "GRU3DilConv_48_no_VO": dict(layers=_gru3(3, dilated=True), decode="all"),
}

NAMES: tuple[str, ...] = tuple(_ARCHS)

_CH6_LAYERS = tuple(LayerSpec("gru", 9, 5) for _ in range(2))  # thesis 6.4.1: 2 x 9 GRU, 5x5
_CONTEXT_ARCHS: dict[str, dict] = {
    # Chapter 6, Table 6.2; full hidden state decoded 7x7. The OSM experiment uses 3 layers
    # (`layers=` override). The layout-conditioned ones need a layout at every call, hence they
    # are listed apart from NAMES.
    "Baseline": dict(layers=_CH6_LAYERS, decode="all"),
    "StaticBiases": dict(layers=_CH6_LAYERS, decode="all", static_biases=True),
    "DynamicBiases": dict(layers=_CH6_LAYERS, decode="all", dynamic="biases", layout_channels=2),
    "DynamicKernels": dict(layers=_CH6_LAYERS, decode="all", dynamic="kernels",
                           layout_channels=2),
}
CONTEXT_NAMES: tuple[str, ...] = tuple(_CONTEXT_ARCHS)


def build(name: str, *, grid_shape: tuple[int, int] = (100, 100), cell_size: float = 0.2,
          sensor_cell: tuple[float, float] | None = None, **overrides) -> TrackerConfig:
    """The named architecture for a grid, with optional field overrides (e.g. `layers=...`).

    Names are those of `NAMES` (chapters 4-5) and `CONTEXT_NAMES` (chapter 6). Raises ValueError
    listing the known names when `name` is unknown.
    """
    archs = {**_ARCHS, **_CONTEXT_ARCHS}
    if name not in archs:
        raise ValueError(f"unknown tracker name {name!r}; known: {', '.join(archs)}")
    fields = dict(archs[name], grid_shape=tuple(grid_shape), cell_size=float(cell_size),
                  sensor_cell=None if sensor_cell is None else
                  (float(sensor_cell[0]), float(sensor_cell[1])))
    fields.update(overrides)
    return TrackerConfig(name=name, **fields)


def with_features(cfg: TrackerConfig, features: int, kernel: int | None = None) -> TrackerConfig:
    """The same architecture with every layer's width (and optionally kernel) changed; used by the
    smaller `quick` presets on 2 CPU cores."""
    layers = tuple(dataclasses.replace(s, features=features, kernel=kernel or s.kernel)
                   for s in cfg.layers)
    return cfg.replace(layers=layers)


__all__ = ["LayerSpec", "TrackerConfig", "NAMES", "CONTEXT_NAMES", "build", "with_features"]
