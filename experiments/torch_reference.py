"""The dtrack tracker written again in PyTorch, the reference of the speed comparison in
`experiments.benchmark_tracking` (table `vs_pytorch`).

It computes what `dtrack.cell` and `dtrack.filter.sequence_loss` compute, as a PyTorch user would
write it (NCHW tensors, `F.conv2d`, `F.grid_sample`, a Python loop over time and layers):
ConvGRU (thesis eqs 4.2-4.5) or sigmoid RNN layers stacked, optional sigmoid encoder, per-map or
per-pixel static biases, dilations, the bilinear ego-motion warp of the stacked hidden state with
zero padding (the sampling points of `dtrack.warp.sample_coords`), the 7x7 decoder and the
self-supervised BCE counted on visible cells with blanked inputs. `from_dtrack` copies a dtrack
parameter pytree across, so both sides can be checked to give the same loss. Layout-conditioned
models (chapter 6) are not covered.

Needs the optional `bench` extra (`pip install -e .[bench]`, torch 2.13 CPU).
"""
from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn.functional as F

from dtrack.configs import TrackerConfig


def _conv_weight(w) -> torch.nn.Parameter:
    """dtrack HWIO `(k, k, C_in, C_out)` -> PyTorch OIHW `(C_out, C_in, k, k)`."""
    return torch.nn.Parameter(torch.tensor(np.asarray(w)).permute(3, 2, 0, 1).contiguous())


def _bias(b) -> torch.nn.Parameter:
    """dtrack `(C,)` or per-pixel `(H, W, C)` -> `(C, 1, 1)` or `(C, H, W)`, broadcast on NCHW."""
    b = torch.tensor(np.asarray(b))
    b = b.reshape(-1, 1, 1) if b.ndim == 1 else b.permute(2, 0, 1)
    return torch.nn.Parameter(b.contiguous())


class Tracker(torch.nn.Module):
    """The tracker `cfg` with the parameters of a dtrack pytree (`from_dtrack`)."""

    def __init__(self, cfg: TrackerConfig, params: dict):
        super().__init__()
        if cfg.dynamic != "none":
            raise ValueError(f"torch_reference does not cover layout-conditioned models "
                             f"({cfg.name!r})")
        self.cfg = cfg
        enc = params.get("encoder")
        self.encoder = None if enc is None else torch.nn.ParameterDict(
            {"w": _conv_weight(enc["w"]), "b": _bias(enc["b"])})
        self.layers = torch.nn.ModuleList()
        for p in params["layers"]:
            self.layers.append(torch.nn.ParameterDict(
                {k: (_conv_weight(v) if k.startswith("w") else _bias(v)) for k, v in p.items()}))
        dec = params["decoder"]
        self.decoder = torch.nn.ParameterDict({"w": _conv_weight(dec["w"]),
                                               "b": _bias(dec["b"])})
        self.register_buffer("_rows", torch.arange(cfg.grid_shape[0], dtype=torch.float32))
        self.register_buffer("_cols", torch.arange(cfg.grid_shape[1], dtype=torch.float32))

    def _conv(self, x, w, dilation=1):
        return F.conv2d(x, w, padding=dilation * (w.shape[-1] // 2), dilation=dilation)

    def _layer(self, p, spec, h, x):
        if spec.kind == "rnn":
            return torch.sigmoid(self._conv(torch.cat([x, h], 1), p["w"], spec.dilation) + p["b"])
        c = spec.features
        gates = torch.sigmoid(self._conv(torch.cat([x, h], 1), p["w_gates"], spec.dilation)
                              + p["b_gates"])
        f, r = gates[:, :c], gates[:, c:]
        cand = torch.tanh(self._conv(torch.cat([x, r * h], 1), p["w_cand"], spec.dilation)
                          + p["b_cand"])
        return f * h + (1.0 - f) * cand

    def _grid(self, ego):
        """`F.grid_sample` grid `(B, H, W, 2)` of the sampling points of dtrack.warp."""
        cfg = self.cfg
        H, W = cfg.grid_shape
        c_i, c_j = cfg.sensor_cell or ((H - 1) / 2, (W - 1) / 2)
        u, v = c_i - self._rows[:, None], self._cols[None, :] - c_j
        cos, sin = torch.cos(ego[:, 2])[:, None, None], torch.sin(ego[:, 2])[:, None, None]
        qx = cos * u - sin * v + ego[:, 0, None, None] / cfg.cell_size
        qy = sin * u + cos * v + ego[:, 1, None, None] / cfg.cell_size
        row, col = c_i - qx, c_j + qy
        # align_corners=True: -1 and +1 are the centres of the first and last cells.
        return torch.stack([2 * col / (W - 1) - 1, 2 * row / (H - 1) - 1], -1)

    def forward(self, obs, ego=None):
        """obs `(B, T, C, H, W)`, ego `(B, T, 3)` -> logits `(B, T, H, W)`."""
        cfg = self.cfg
        B, T = obs.shape[:2]
        hs = [obs.new_zeros((B, s.features, *cfg.grid_shape)) for s in cfg.layers]
        splits = [s.features for s in cfg.layers]
        logits = []
        for t in range(T):
            if cfg.ego_warp:
                stacked = F.grid_sample(torch.cat(hs, 1), self._grid(ego[:, t]), mode="bilinear",
                                        padding_mode="zeros", align_corners=True)
                hs = list(torch.split(stacked, splits, 1))
            inp = obs[:, t]
            if self.encoder is not None:
                inp = torch.sigmoid(self._conv(inp, self.encoder["w"]) + self.encoder["b"])
            for l, (p, spec) in enumerate(zip(self.layers, cfg.layers)):
                hs[l] = inp = self._layer(p, spec, hs[l], inp)
            feats = torch.cat(hs, 1) if cfg.decode == "all" else hs[-1]
            logits.append((self._conv(feats, self.decoder["w"]) + self.decoder["b"])[:, 0])
        return torch.stack(logits, 1)


def from_dtrack(cfg: TrackerConfig, params: dict) -> Tracker:
    return Tracker(cfg, params)


def count_params(model: torch.nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def to_torch_batch(batch: dict) -> dict:
    """A dtrack training batch (`visibility`, `occupancy` `(B, T, H, W)`, `shown` `(T,)`,
    `ego` `(B, T, 3)`) as float32 torch tensors."""
    return {k: torch.tensor(np.asarray(v)) for k, v in batch.items()
            if k in ("visibility", "occupancy", "shown", "ego")}


def sequence_loss(model: Tracker, batch: dict) -> torch.Tensor:
    """`dtrack.filter.sequence_loss`: inputs blanked where `shown` is False, BCE on logits at
    every step against the observed occupancy, pooled over the visible cells."""
    vis, occ = batch["visibility"], batch["occupancy"]
    obs = torch.stack([vis, occ], 2) * batch["shown"].to(vis.dtype)[None, :, None, None, None]
    logits = model(obs, batch.get("ego"))
    visible = vis > 0.5
    target = torch.where(visible, occ, torch.zeros_like(occ))
    terms = torch.where(visible, F.softplus(logits) - logits * target, torch.zeros_like(logits))
    return terms.sum() / torch.clamp(visible.to(terms.dtype).sum(), min=1.0)


def _train_step(model: Tracker, batch: dict, loss_fn):
    """One Adam step (the optimiser and learning rate of dtrack's benchmark step)."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step():
        opt.zero_grad(set_to_none=True)
        loss_fn(model, batch).backward()
        opt.step()

    return step


def _first_call_s(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def session(cfg: TrackerConfig, params: dict, batch: dict, compile: bool):
    """The one-thread worker of `experiments.benchmark_tracking` (table vs_pytorch):
    `(info, handlers, peak)`: parameter count, loss and torch.compile times; one timed call per
    `train/eager`, `forward/eager` (and `.../compiled`); the rates of the network's
    convolutions alone in GFLOP/s."""
    from dtrack.cell import conv_flops, network_convolutions

    torch.set_num_threads(1)
    tb = to_torch_batch(batch)
    eager = from_dtrack(cfg, params)
    with torch.no_grad():
        info = {"params": count_params(eager), "loss": float(sequence_loss(eager, tb))}
    handlers = {"train/eager": _train_step(eager, tb, sequence_loss)}
    handlers["forward/eager"] = torch.no_grad()(lambda: sequence_loss(eager, tb))
    if compile:
        compiled, loss_fn = from_dtrack(cfg, params), torch.compile(sequence_loss)
        handlers["train/compiled"] = _train_step(compiled, tb, loss_fn)
        handlers["forward/compiled"] = torch.no_grad()(lambda: loss_fn(compiled, tb))
        info["compile_s"] = _first_call_s(handlers["train/compiled"])
        info["forward_compile_s"] = _first_call_s(handlers["forward/compiled"])
    for fn in handlers.values():  # warm-up
        fn()

    def peak():
        rates = {}
        for name, (xs, ws, d) in network_convolutions(cfg, int(batch["ego"].shape[0])).items():
            x = torch.randn(xs[0], xs[3], xs[1], xs[2])
            w = torch.randn(ws[3], ws[2], ws[0], ws[1])
            run = torch.no_grad()(lambda x=x, w=w, d=d: F.conv2d(
                x, w, padding=d * (w.shape[-1] // 2), dilation=d))
            run()
            best = min(_first_call_s(run) for _ in range(5))
            rates[name] = conv_flops(xs, ws) / best / 1e9
        return rates

    return info, handlers, peak


__all__ = ["Tracker", "from_dtrack", "count_params", "to_torch_batch", "sequence_loss", "session"]
