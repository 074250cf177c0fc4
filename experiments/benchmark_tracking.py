"""Speed of the tracker and its simulator, measured side by side in one run.

    python -m experiments.benchmark_tracking            # 'quick': ~3-6 min on 2 CPU cores
    python -m experiments.benchmark_tracking smoke      # seconds

Measures, for GRU3_VO at the `quick` (8 maps, 5x5) and `paper` (16 maps, 7x7) sizes of
experiments.moving_sensor on the 45 x 45 grid:
  * one training step (value and gradient of the 20-frame sequence loss) of the scanned filter
    as shipped (lax.scan + dtrack.conv custom VJP), against references measured in the same run:
    the time loop fully unrolled with JAX's own convolution gradients (the fastest layout XLA:CPU
    has for them), the same unrolled loop with our conv, and lax.scan with JAX's own gradients
    (the design this package avoids);
  * one filter step forward at batch 1 (what a robot pays per scan) and a 10-step prediction;
  * one training step of a frozen-tracker semantic head (experiments.semantics quick: a 7x7
    softmax head on GRU3DilConvBias_48's 144 stacked maps at 50 x 50, batch 2, 20 frames), with
    JAX's own convolution gradients as shipped against dtrack.conv.conv2d's custom VJP;
  * simulator throughput (sequences / s, batches of 32).
Ratios are against the reference from the same run, so they hold on other machines too.
Writes results/benchmark_tracking/<preset>/metrics.json.
"""
from __future__ import annotations

import contextlib
import pathlib
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from dtrack import cell, conv, semantic
from dtrack import filter as dt
from experiments import results, tracking
from experiments.moving_sensor import PRESETS as MS_PRESETS
from experiments.moving_sensor import tracker_config
from sims import moving_sensor as ms

EXPERIMENT = "benchmark_tracking"


@dataclass(frozen=True)
class Config:
    preset: str = "quick"
    """Results go to <out>/benchmark_tracking/<preset>/."""
    sizes: tuple[str, ...] = ("quick", "paper")
    """Model sizes (presets of experiments.moving_sensor) to measure."""
    batch_size: int = 4
    """Sequences per training step."""
    seq_len: int = 20
    """Frames per training sequence."""
    repeats: int = 3
    """Timed repetitions per measurement (median reported), after one warm-up."""
    scan_lax_sizes: tuple[str, ...] = ("smoke", "quick")
    """Sizes at which the slow lax.scan + JAX-gradient variant is also timed (it takes minutes
    per step at the paper size on 2 CPU cores)."""
    head_grid: int = 50
    """Grid side of the semantic-head measurement (experiments.semantics quick: 50)."""
    head_features: int = 144
    """Hidden maps the head reads (GRU3DilConvBias_48: 3 x 48)."""
    head_batch: int = 2
    """Sequences per head training step (experiments.semantics quick: 2)."""
    out: str = "results"
    """Root folder of the results."""


PRESETS = {
    "smoke": ("Seconds: tiny sizes.", Config(preset="smoke", sizes=("smoke",), batch_size=1,
                                             seq_len=4, repeats=1, head_grid=8,
                                             head_features=8, head_batch=1)),
    "quick": ("Default: both model sizes at batch 4.", Config()),
}

_VARIANTS = {  # name: (convolution used inside the cells, unroll)
    "scan_custom_conv": (conv.conv2d, 1),
    "unrolled_lax_conv": (conv.conv2d_reference, True),
    "unrolled_custom_conv": (conv.conv2d, True),
    "scan_lax_conv": (conv.conv2d_reference, 1),
}


@contextlib.contextmanager
def _convolution(module, name: str, conv_fn):
    """`module.<name>` (a convolution the module looks up at trace time) is `conv_fn` inside."""
    shipped = getattr(module, name)
    setattr(module, name, conv_fn)
    try:
        yield
    finally:
        setattr(module, name, shipped)


def _batch(key, b, t, grid):
    sim_cfg = ms.MovingSensorConfig(dataset=2, seq_len=t, grid_size=grid[0])
    seq = ms.sample_batch(ms.dataset_keys(0, "train", b), sim_cfg, ms.MovingSensorParams())
    return {"visibility": seq.visibility, "occupancy": seq.occupancy, "ego": seq.ego,
            "shown": jnp.asarray(tracking.schedule(t, t // 2, t - t // 2))}


def _train_step_times(cfg: Config, size: str, tcfg, params, batch) -> dict:
    out = {}
    for name, (conv_fn, unroll) in _VARIANTS.items():
        if name == "scan_lax_conv" and size not in cfg.scan_lax_sizes:
            continue
        with _convolution(cell, "conv2d", conv_fn):
            grad = jax.jit(jax.value_and_grad(
                lambda p, u=unroll: dt.sequence_loss(tcfg, p, batch, u)[0]))
            out[name] = tracking.timed(grad, params, repeats=cfg.repeats)
    return out


def _forward_times(cfg: Config, tcfg, params) -> dict:
    obs = jnp.zeros((*tcfg.grid_shape, 2))
    state = dt.init_state(tcfg)
    ego = jnp.array([0.5, 0.0, 0.1])
    step = jax.jit(lambda p, s, o, e: dt._step(tcfg, p, s, o, e))
    pred = jax.jit(lambda p, s, e: dt._run(tcfg, p, s, jnp.zeros((10, *obs.shape)), e))
    return {"filter_step_ms": 1e3 * tracking.timed(step, params, state, obs, ego,
                                                   repeats=10 * cfg.repeats),
            "predict_10_steps_ms": 1e3 * tracking.timed(pred, params, state,
                                                        jnp.tile(ego, (10, 1)),
                                                        repeats=cfg.repeats)}


def _head_step_times(cfg: Config) -> dict:
    """Seconds per value-and-gradient of a 7x7 softmax head on stacked hidden states, with the
    head's convolution as shipped (JAX's gradients) and with dtrack.conv.conv2d."""
    shape = (cfg.head_batch, cfg.seq_len, cfg.head_grid, cfg.head_grid)
    k1, k2, k3 = jax.random.split(jax.random.key(2), 3)
    hidden = jax.random.uniform(k1, (*shape, cfg.head_features))
    labels = jax.random.randint(k2, shape, 0, 4)
    mask = (jax.random.uniform(k3, shape) < 0.05).astype(jnp.float32)
    head = semantic.multiclass_head()
    params = semantic.init_head(jax.random.key(3), head, cfg.head_features)

    def loss(p, h, y, m):
        return semantic.weighted_cross_entropy(semantic.apply_head(p, head, h), y, m)

    out = {}
    for name, conv_fn in (("lax_conv", conv.conv2d_reference), ("custom_conv", conv.conv2d)):
        with _convolution(semantic, "conv2d_reference", conv_fn):
            grad = jax.jit(jax.value_and_grad(loss))
            out[f"train_step_s/{name}"] = tracking.timed(grad, params, hidden, labels, mask,
                                                         repeats=cfg.repeats)
    out["ratio_to_lax_conv/custom_conv"] = (out["train_step_s/custom_conv"]
                                            / out["train_step_s/lax_conv"])
    out.update({"batch_size": cfg.head_batch, "seq_len": cfg.seq_len, "grid": cfg.head_grid,
                "features": cfg.head_features, "kernel": head.kernel})
    return out


def _simulator_rate(cfg: Config) -> float:
    sim_cfg = ms.MovingSensorConfig(dataset=2, seq_len=cfg.seq_len)
    keys = ms.dataset_keys(1, "train", 32)
    dt_s = tracking.timed(lambda k: ms.sample_batch(k, sim_cfg, ms.MovingSensorParams()).occupancy,
                          keys, repeats=cfg.repeats)
    return 32 / dt_s


def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    tables = {}
    for size in cfg.sizes:
        ms_cfg = MS_PRESETS[size][1]
        tcfg = tracker_config(ms_cfg, "GRU3_VO")
        params = dt.init_params(jax.random.key(0), tcfg)
        batch = _batch(jax.random.key(1), cfg.batch_size, cfg.seq_len, tcfg.grid_shape)
        steps = _train_step_times(cfg, size, tcfg, params, batch)
        ref = steps["unrolled_lax_conv"]
        row = {f"train_step_s/{k}": v for k, v in steps.items()}
        row.update({f"ratio_to_unrolled_lax/{k}": v / ref for k, v in steps.items()})
        row["train_s_per_sequence"] = steps["scan_custom_conv"] / cfg.batch_size
        row.update(_forward_times(cfg, tcfg, params))
        row.update({"features": ms_cfg.features, "kernel": ms_cfg.kernel,
                    "batch_size": cfg.batch_size, "seq_len": cfg.seq_len})
        tables[f"GRU3_VO_{size}"] = row
        print(size, {k: round(v, 4) for k, v in row.items()}, flush=True)
    tables["semantic_head"] = _head_step_times(cfg)
    print("semantic_head", {k: round(v, 4) for k, v in tables["semantic_head"].items()},
          flush=True)
    tables["simulator"] = {"sequences_per_s": _simulator_rate(cfg)}
    print("simulator", tables["simulator"])
    out = pathlib.Path(cfg.out) / EXPERIMENT / cfg.preset
    path = results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset, seeds=[0, 1, 2, 3],
                                 runtime_s=time.perf_counter() - t0, tables=tables, config=cfg,
                                 extra={"device": str(jax.devices()[0]),
                                        "cpu_count": __import__("os").cpu_count()})
    print(f"metrics: {path}")
    return tables


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__))
