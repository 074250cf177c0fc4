"""Speed of the per-pixel convolution (dtrack.dynconv) against an ordinary convolution of the same
kernel size and channels, forward + backward, alone and inside a `lax.scan` like the filter's.

    python -m experiments.benchmark_dynconv            # 'quick': ~1-2 min on 2 CPU cores
    python -m experiments.benchmark_dynconv smoke      # seconds

Variants, each timed as value-and-gradient (w.r.t. input and weights) of `sum(tanh(op(x)))`, and
inside the scan as `h <- tanh(op(h))` for `scan_steps` steps:
  * `ordinary_conv`: dtrack.conv.conv2d, k x k, C -> C maps (the reference of the ratios);
  * `dynamic_conv`: dtrack.dynconv.dynamic_conv, one per-pixel k x k kernel per map (G = C);
  * `dynamic_conv_autodiff`: the same shifted sum differentiated by JAX (no custom VJP);
  * `patches_einsum`: the straightforward version, `conv_general_dilated_patches` then a
    per-pixel einsum with the filters.
Ratios are against `ordinary_conv` measured in the same run. Writes
results/benchmark_dynconv/<preset>/metrics.json.
"""
from __future__ import annotations

import os
import pathlib
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax import lax

from dtrack.conv import conv2d
from dtrack.dynconv import dynamic_conv, dynamic_conv_reference
from experiments import results, tracking

EXPERIMENT = "benchmark_dynconv"


@dataclass(frozen=True)
class Config:
    preset: str = "quick"
    """Results go to <out>/benchmark_dynconv/<preset>/."""
    grid: int = 63
    """Grid height = width, cells (RoadLayouts: 63)."""
    channels: tuple[int, ...] = (9, 16)
    """Feature maps C (chapter 6 models: 9)."""
    kernel: int = 5
    """Kernel size k (chapter 6 models: 5)."""
    batch_size: int = 4
    """Leading batch of every call."""
    scan_steps: int = 20
    """Steps of the scanned measurement."""
    repeats: int = 5
    """Timed repetitions (median reported) after one warm-up."""
    out: str = "results"
    """Root folder of the results."""


PRESETS = {
    "smoke": ("Seconds: tiny sizes.", Config(preset="smoke", grid=12, channels=(3,), kernel=3,
                                             batch_size=1, scan_steps=3, repeats=1)),
    "quick": ("Default: 63 x 63 grid, 5x5 kernels, 9 and 16 maps, batch 4.", Config()),
}


def _patches_einsum(x, kernels):
    k = int(round(kernels.shape[-2] ** 0.5))
    lead, (h, w, c) = x.shape[:-3], x.shape[-3:]
    x4 = x.reshape((-1, h, w, c))
    pad = k // 2
    patches = lax.conv_general_dilated_patches(x4, (k, k), (1, 1), ((pad, pad), (pad, pad)),
                                               dimension_numbers=("NHWC", "HWIO", "NHWC"))
    patches = patches.reshape(x4.shape[0], h, w, c, k * k)  # feature order: (c, taps)
    y = jnp.einsum("nhwct,nhwtc->nhwc", patches, kernels.reshape(x4.shape[0], h, w, k * k, c))
    return y.reshape(lead + (h, w, c))


def _ops(k: int, c: int) -> dict:
    return {"ordinary_conv": (conv2d, (k, k, c, c)),
            "dynamic_conv": (dynamic_conv, None),
            "dynamic_conv_autodiff": (dynamic_conv_reference, None),
            "patches_einsum": (_patches_einsum, None)}


def _weights(key, shape_or_none, x, k):
    shape = shape_or_none or (*x.shape[:-1], k * k, x.shape[-1])
    return 0.1 * jax.random.normal(key, shape)


def _timings(cfg: Config, c: int) -> dict:
    kx, kw = jax.random.split(jax.random.key(c))
    x = jax.random.normal(kx, (cfg.batch_size, cfg.grid, cfg.grid, c))
    row = {}
    for name, (op, wshape) in _ops(cfg.kernel, c).items():
        w = _weights(kw, wshape, x, cfg.kernel)
        once = jax.jit(jax.value_and_grad(lambda a, b: jnp.sum(jnp.tanh(op(a, b))), (0, 1)))

        def scanned(a, b):
            body = lambda h, _: (jnp.tanh(op(h, b)), None)
            return jnp.sum(lax.scan(body, a, None, length=cfg.scan_steps)[0])

        in_scan = jax.jit(jax.value_and_grad(scanned, (0, 1)))
        fwd = jax.jit(op)
        row[f"fwd_ms/{name}"] = 1e3 * tracking.timed(fwd, x, w, repeats=cfg.repeats)
        row[f"fwd_bwd_ms/{name}"] = 1e3 * tracking.timed(once, x, w, repeats=cfg.repeats)
        row[f"scan_fwd_bwd_ms/{name}"] = 1e3 * tracking.timed(in_scan, x, w, repeats=cfg.repeats)
        print(c, name, {k: round(v, 2) for k, v in row.items() if k.endswith(name)}, flush=True)
    for name in _ops(cfg.kernel, c):
        for kind in ("fwd_ms", "fwd_bwd_ms", "scan_fwd_bwd_ms"):
            row[f"ratio_to_ordinary/{kind}/{name}"] = (row[f"{kind}/{name}"]
                                                       / row[f"{kind}/ordinary_conv"])
    return row


def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    tables = {f"C{c}_k{cfg.kernel}_grid{cfg.grid}_batch{cfg.batch_size}": _timings(cfg, c)
              for c in cfg.channels}
    out = pathlib.Path(cfg.out) / EXPERIMENT / cfg.preset
    path = results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset, seeds=[0],
                                 runtime_s=time.perf_counter() - t0, tables=tables, config=cfg,
                                 extra={"device": str(jax.devices()[0]),
                                        "cpu_count": os.cpu_count()})
    for name, row in tables.items():
        print(name, {k: round(v, 2) for k, v in row.items() if k.startswith("ratio")})
    print(f"metrics: {path}")
    return tables


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__, compile_cache=False))
