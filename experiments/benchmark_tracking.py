"""Speed of the tracker and its simulator, measured side by side in one run.

    python -m experiments.benchmark_tracking            # 'quick': ~25-40 min on 2 CPU cores
    python -m experiments.benchmark_tracking smoke      # under a minute, no torch.compile

Measures, for GRU3_VO at the `quick` (8 maps, 5x5) and `paper` (16 maps, 7x7) sizes of
experiments.moving_sensor on the 45 x 45 grid:
  * one training step (value and gradient of the 20-frame sequence loss) of the scanned filter
    as shipped (lax.scan + dtrack.conv custom VJPs), against references measured in the same run:
    the time loop fully unrolled with JAX's own convolution gradients (the fastest layout XLA:CPU
    has for them), the same unrolled loop with our conv, and lax.scan with JAX's own gradients
    (the design this package avoids);
  * one filter step forward at batch 1 (what a robot pays per scan) and a 10-step prediction;
  * one training step of a frozen-tracker semantic head (experiments.semantics quick: a 7x7
    softmax head on GRU3DilConvBias_48's 144 stacked maps at 50 x 50, batch 2, 20 frames), with
    JAX's own convolution gradients as shipped against dtrack.conv.conv2d's custom VJP;
  * the weight gradient of a cell's convolution, split into convolutions of at most 16 output
    maps as shipped against one convolution (table `weight_gradient`);
  * simulator throughput (sequences / s, batches of 32);
  * table `vs_pytorch`: one training step (forward, backward, Adam) on one thread of dtrack
    against the same network in PyTorch eager and under torch.compile
    (experiments.torch_reference), GRU3_VO (8 maps, 5x5, 45 x 45, warp) and GRU3DilConvBias_16
    (100 x 100) at batch 1 and 4, 20 frames; each framework runs in its own subprocess pinned to
    the same core, and the two alternate step by step; times are medians of 11 steps, speedups
    the median of the per-step ratios (`paired_ratio`); skipped with a message without torch.
    Both run with glibc keeping freed memory (`experiments.keep_freed_memory`), as the CLIs
    do; a third worker times dtrack with glibc's default (column `keep_freed_memory_speedup`;
    `*_page_faults` are the minor page faults of a step). These `dtrack_*` columns, and the
    tables above, are dtrack on XLA's kernels (DTRACK_NATIVE_CONV=0); a fourth worker times
    dtrack with its native kernels and the fused cell off (`dtrack_native_*`, `native_*`), and
    a fifth dtrack as installed, native kernels and fused cell (`dtrack.conv.fused_cell`:
    `dtrack_fused_*`, `fused_*`);
  * table `flop_floor`: the convolution FLOPs of a training step (3 x the forward's) over the
    best rate of the network's own convolutions run alone on that core, as a fraction of the
    measured dtrack step;
  * table `time_breakdown`: where dtrack's step of each of those rows spends its time, from a
    jax.profiler trace: forward, input-gradient and weight-gradient convolutions, other work;
    row `<row>` on XLA's kernels, `<row>_native` on the native ones, `<row>_fused` with the
    fused cell.
Ratios are against the reference from the same run, so they hold on other machines too.
Writes results/benchmark_tracking/<preset>/metrics.json; docs/performance.md explains the numbers.
"""
from __future__ import annotations

import contextlib
import functools
import importlib.util
import json
import os
import pathlib
import pickle
import re
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dtrack import conv, native, semantic
from dtrack import filter as dt
from dtrack.cell import conv_flops, network_convolutions, training_flops
from dtrack.configs import with_features
from experiments import results, tracking
from sims import moving_sensor as ms

EXPERIMENT = "benchmark_tracking"


# size: (GRU maps per layer, kernel) of GRU3_VO in experiments.moving_sensor's preset of that name
SIZES = {"smoke": (4, 3), "quick": (8, 5), "paper": (16, 7)}
# The largest model each experiment trains at its paper preset.
PAPER_MODELS = {"moving_sensor": "GRU3_VO", "static_intersection": "GRU3DilConvBias_48",
                "drive": "GRU3DilConv_48_VO", "recorded": "GRU3_VO"}


@dataclass(frozen=True)
class Config:
    preset: str = "quick"
    """Results go to <out>/benchmark_tracking/<preset>/."""
    sizes: tuple[str, ...] = ("quick", "paper")
    """Model sizes to measure (`SIZES`: the networks of experiments.moving_sensor's presets)."""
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
    pytorch_rows: tuple[str, ...] = ("gru3vo_45_b1", "gru3vo_45_b4", "dilbias16_100_b1",
                                     "dilbias16_100_b4")
    """Rows of tables vs_pytorch and flop_floor (names of ROWS: model, grid side, batch)."""
    pytorch_repeats: int = 11
    """Timed one-thread steps per framework and row, after one warm-up step: medians reported,
    speedups as the median of the per-repeat ratios."""
    torch_compile: bool = True
    """Also time torch.compile (minutes of compilation per row on a loaded core)."""
    native: bool = True
    """Also time dtrack with its native kernels (`dtrack.native`, the default where they build;
    DTRACK_NATIVE_CONV=1) and the fused cell off (DTRACK_FUSED_CELL=0), columns
    `dtrack_native_s` and `native_*`. The `dtrack_*` columns and
    the in-process tables are dtrack on XLA's kernels (DTRACK_NATIVE_CONV=0)."""
    fused: bool = True
    """Also time dtrack with the fused cell (`dtrack.conv.fused_cell`, the default on the native
    kernels; DTRACK_FUSED_CELL=1), columns `dtrack_fused_s` and `fused_*`."""
    core: int = -1
    """CPU core the one-thread subprocesses are pinned to; -1: the last one this process may use."""
    paper_rows: tuple[str, ...] = ("moving_sensor", "static_intersection", "drive", "recorded")
    """Experiments whose paper-preset training step is built at full shape for table
    `paper_memory` (two steps each in a subprocess, without and with rematerialisation)."""
    out: str = "results"
    """Root folder of the results."""

    def __post_init__(self):
        bad = set(self.paper_rows) - set(PAPER_MODELS)
        if bad:
            raise ValueError(f"--paper-rows must name experiments in {sorted(PAPER_MODELS)}, "
                             f"got {sorted(bad)}")
        for name in ("sizes", "scan_lax_sizes"):
            bad = set(getattr(self, name)) - set(SIZES)
            if bad:
                raise ValueError(f"--{name.replace('_', '-')} must name sizes in {sorted(SIZES)}, "
                                 f"got {sorted(bad)}")


PRESETS = {
    "smoke": ("Seconds: tiny sizes.", Config(preset="smoke", sizes=("smoke",), batch_size=1,
                                             seq_len=4, repeats=1, head_grid=8,
                                             head_features=8, head_batch=1,
                                             pytorch_rows=("smoke_12_b1",), pytorch_repeats=2,
                                             torch_compile=False, paper_rows=())),
    "quick": ("Default: both model sizes at batch 4.", Config()),
}


def tracker_config(size: str) -> dt.TrackerConfig:
    """GRU3_VO of `size` on the moving-sensor simulator's grid (Dataset 2)."""
    grid = ms.MovingSensorConfig(dataset=2).grid
    features, kernel = SIZES[size]
    return with_features(dt.build("GRU3_VO", grid_shape=grid.shape, cell_size=grid.cell_size),
                         features, kernel)


_VARIANTS = {  # name: (JAX's own convolution gradients inside the cells, unroll)
    "scan_custom_conv": (False, 1),
    "unrolled_lax_conv": (True, True),
    "unrolled_custom_conv": (False, True),
    "scan_lax_conv": (True, 1),
}


def _cell_convolutions(lax_gradients: bool):
    """The cells' convolutions as shipped, or plain lax ones (`dtrack.conv.lax_gradients`)."""
    return conv.lax_gradients() if lax_gradients else contextlib.nullcontext()


def _batch(key, b, t, grid):
    sim_cfg = ms.MovingSensorConfig(dataset=2, seq_len=t, grid_size=grid[0])
    seq = ms.sample_batch(ms.dataset_keys(0, "train", b), sim_cfg, ms.MovingSensorParams())
    return {"visibility": seq.visibility, "occupancy": seq.occupancy, "ego": seq.ego,
            "shown": jnp.asarray(tracking.schedule(t, t // 2, t - t // 2))}


def _train_step_times(cfg: Config, size: str, tcfg, params, batch) -> dict:
    out = {}
    for name, (convs, unroll) in _VARIANTS.items():
        if name == "scan_lax_conv" and size not in cfg.scan_lax_sizes:
            continue
        with _cell_convolutions(convs):
            grad = jax.jit(jax.value_and_grad(
                lambda p, u=unroll: dt.sequence_loss(tcfg, p, batch, u)[0]))
            out[name] = tracking.timed(grad, params, repeats=cfg.repeats)
    return out


def _forward_times(cfg: Config, tcfg, params) -> dict:
    obs = jnp.zeros((*tcfg.grid_shape, 2))
    state = dt.init_state(tcfg)
    ego = jnp.array([0.5, 0.0, 0.1])
    step = jax.jit(lambda p, s, o, e: dt.step(tcfg, p, s, o, e))
    pred = jax.jit(lambda p, s, e: dt.run(tcfg, p, jnp.zeros((10, *obs.shape)), e, s))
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

    def loss(p, h, y, m, conv):
        return semantic.weighted_cross_entropy(semantic.apply_head(p, head, h, conv), y, m)

    out = {}
    for name, conv_fn in (("lax_conv", conv.conv2d_reference), ("custom_conv", conv.conv2d)):
        grad = jax.jit(jax.value_and_grad(functools.partial(loss, conv=conv_fn)))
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


def _weight_grad_times(cfg: Config) -> dict:
    """Seconds of one cell weight gradient, split into <= 16-map convolutions as shipped, and as
    one convolution (YNNPACK's path for more than 16 maps)."""
    out = {}
    for name, (n, hw, k, d, c_in, c_out) in {"dilbias16_100_b1": (1, 100, 3, 2, 32, 32),
                                             "dilbias16_100_b4": (4, 100, 3, 2, 32, 32),
                                             "gru3vo16_45_b4": (4, 45, 7, 1, 32, 32)}.items():
        x = jax.random.normal(jax.random.key(4), (n, hw, hw, c_in))
        g = jax.random.normal(jax.random.key(5), (n, hw, hw, c_out))
        times = {}
        for label, features in (("split", 16), ("one_conv", 10 ** 9)):
            f = jax.jit(lambda x, g, m=features: conv.weight_gradient(x, g, k, d, m))
            times[label] = tracking.timed(f, x, g, repeats=5 * cfg.repeats)
        out[f"{name}/split_ms"] = 1e3 * times["split"]
        out[f"{name}/one_conv_ms"] = 1e3 * times["one_conv"]
        out[f"{name}/ratio_split_to_one_conv"] = times["split"] / times["one_conv"]
    return out


# ----------------------------------------------------------------------------- vs PyTorch
# name: (model, grid side, cell size [m], batch, maps per layer or None, kernel or None)
ROWS = {
    "gru3vo_45_b1": ("GRU3_VO", 45, 1.0, 1, 8, 5),
    "gru3vo_45_b4": ("GRU3_VO", 45, 1.0, 4, 8, 5),
    "dilbias16_100_b1": ("GRU3DilConvBias_16", 100, 0.2, 1, None, None),
    "dilbias16_100_b4": ("GRU3DilConvBias_16", 100, 0.2, 4, None, None),
    "smoke_12_b1": ("GRU3_VO", 12, 1.0, 1, 4, 3),
}


def row_config(name: str) -> tuple[dt.TrackerConfig, int]:
    """The tracker and batch size of a row of `vs_pytorch`."""
    model, side, cell_size, batch, features, kernel = ROWS[name]
    tcfg = dt.build(model, grid_shape=(side, side), cell_size=cell_size)
    return (tcfg if features is None else with_features(tcfg, features, kernel)), batch


def synthetic_batch(tcfg: dt.TrackerConfig, batch: int, seq_len: int, seed: int = 1) -> dict:
    """A training batch of random grids (NumPy): speed does not depend on the values."""
    rng = np.random.default_rng(seed)
    shape = (batch, seq_len, *tcfg.grid_shape)
    vis = (rng.random(shape) > 0.3).astype(np.float32)
    occ = vis * (rng.random(shape) > 0.9).astype(np.float32)
    ego = (rng.normal(size=(batch, seq_len, 3)) * [0.5, 0.5, 0.1]).astype(np.float32)
    return {"visibility": vis, "occupancy": occ, "ego": ego,
            "shown": np.asarray(tracking.schedule(seq_len, seq_len // 2, seq_len - seq_len // 2))}


def _reply(msg: dict) -> None:
    print("@@" + json.dumps(msg), flush=True)


def serve(info: dict, handlers: dict, peak) -> None:
    """A one-thread worker's loop: `info`, then for every command on stdin one timed call of
    `handlers[command]` (`{'wall': s, 'cpu': s, 'faults': minor page faults}`), the peak
    convolution rates for 'peak', or the time breakdown `handlers['profile']` returns for
    'profile'."""
    _reply(dict(info, threads=len(os.listdir("/proc/self/task")),
                affinity=sorted(os.sched_getaffinity(0))))
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "quit":
            return
        if cmd == "peak":
            _reply(peak())
            continue
        if cmd == "profile":
            _reply(handlers["profile"]())
            continue
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        w0, c0 = time.perf_counter(), time.process_time()
        handlers[cmd]()
        _reply({"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0,
                "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0})


def _best_rate(run, flops: float, repeats: int = 5) -> float:
    run()
    best = min(_timed_once(run) for _ in range(repeats))
    return flops / best / 1e9


def _timed_once(run) -> float:
    t0 = time.perf_counter()
    run()
    return time.perf_counter() - t0


def _adam_step(tcfg: dt.TrackerConfig, tx, remat: bool = False):
    """`(params, opt_state, batch) -> (params, opt_state, loss)`: the value and gradient of the
    sequence loss and one `tx` update, the work timed against PyTorch's training step."""
    def train_step(p, o, b):
        value, grads = jax.value_and_grad(
            lambda q: dt.sequence_loss(tcfg, q, b, remat=remat)[0])(p)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes float and int32 (its step)
            updates, o = tx.update(grads, o, p)
            return optax.apply_updates(p, updates), o, value
    return train_step


def _jax_session(spec: dict, params, batch) -> tuple[dict, dict, object]:
    tcfg, _ = row_config(spec["row"])
    loss = lambda p, b: dt.sequence_loss(tcfg, p, b)[0]
    tx = optax.adam(1e-3)
    train_step = _adam_step(tcfg, tx)

    batch = jax.tree.map(jnp.asarray, batch)
    state = [jax.tree.map(jnp.asarray, params), None]
    state[1] = tx.init(state[0])
    t0 = time.perf_counter()
    train = jax.jit(train_step).lower(state[0], state[1], batch).compile()
    t1 = time.perf_counter()
    forward = jax.jit(loss).lower(state[0], batch).compile()
    t2 = time.perf_counter()
    info = {"loss": float(forward(state[0], batch)), "params": dt.count_params(params),
            "compile_s": t1 - t0, "forward_compile_s": t2 - t1, "native": _native_on(),
            "fused": bool(conv._FUSED[0]) and _native_on()}

    def step():
        state[0], state[1], value = train(state[0], state[1], batch)
        jax.block_until_ready(value)

    handlers = {"train": step,
                "forward": lambda: jax.block_until_ready(forward(state[0], batch)),
                "profile": lambda: time_breakdown(step, train.as_text(), tcfg.grid_shape)}
    step()
    handlers["forward"]()

    def peak():
        rates = {}
        for name, (xs, ws, d) in network_convolutions(tcfg, int(batch["ego"].shape[0])).items():
            x = jax.random.normal(jax.random.key(0), xs)
            w = jax.random.normal(jax.random.key(1), ws)
            f = jax.jit(lambda x, w, d=d: conv.conv2d_reference(x, w, d))
            rates[name] = _best_rate(lambda: jax.block_until_ready(f(x, w)), conv_flops(xs, ws))
            # the native kernel too, where the cells use it (the decoder's one-map kernel, far
            # slower per FLOP than either, is no candidate for the peak)
            if (info["native"] and not name.startswith("decoder")
                    and native.supports(xs, ws, x.dtype, wide=info["fused"])):
                f = jax.jit(lambda x, w, d=d: native.conv_same(x, w, d))
                rates[f"{name} native"] = _best_rate(lambda: jax.block_until_ready(f(x, w)),
                                                     conv_flops(xs, ws))
        return rates

    return info, handlers, peak


def _native_on() -> bool:
    """Whether this process traces dtrack.conv onto the native kernels (not DTRACK_NATIVE_CONV=0,
    and the kernels build here)."""
    return bool(conv._NATIVE[0]) and native.available()


_HLO_OP = re.compile(r"^\s*(?:ROOT\s+)?%?([^\s=]+)\s*=\s*\w+\[([\d,]*)\]\S*\s+([\w\-]+)\(")
_NATIVE_TARGET = re.compile(r'custom_call_target="(dtrack_conv_\w+)"')
_NO_WORK = {"while", "call", "conditional", "tuple", "get-tuple-element", "parameter",
               "constant", "bitcast"}
BREAKDOWN = ("forward_conv", "input_grad_conv", "weight_grad_conv", "other")
"""Kinds of work in table `time_breakdown`: the convolutions of the forward pass, those of the
backward pass giving input gradients and weight gradients, and every other operation
(elementwise gates, copies and transposes, the warp, the decoder's taps, the loss)."""


def op_kinds(hlo_text: str, grid: tuple[int, int]) -> dict[str, str]:
    """HLO instruction name -> one of BREAKDOWN, for the instructions of a compiled program
    that do work (loops, calls and tuple plumbing are left out). A convolution, or a fusion
    XLA built around one, is told apart by the JAX operation it came from: under `transpose`
    it belongs to the backward pass, and there its output is a kernel (not a grid) when it is a
    weight gradient. A native kernel's custom call (dtrack.native) counts the same way, by its
    target and whether it sits under `transpose`."""
    kinds = {}
    for line in hlo_text.splitlines():
        m = _HLO_OP.match(line)
        if not m or m.group(3) in _NO_WORK:
            continue
        name, dims, op = m.group(1), [int(d) for d in m.group(2).split(",") if d], m.group(3)
        target = _NATIVE_TARGET.search(line) if op == "custom-call" else None
        if target:  # a dtrack.native kernel, the decoder's one-map kernels included
            kinds[name] = ("weight_grad_conv" if target.group(1).endswith("weight_gradient")
                           else "input_grad_conv" if "transpose(" in line else "forward_conv")
        elif op in ("convolution", "fusion") and 'conv_general_dilated"' in line:
            if "transpose(" not in line:
                kinds[name] = "forward_conv"
            else:
                on_grid = len(dims) == 4 and tuple(dims[1:3]) == tuple(grid)
                kinds[name] = "input_grad_conv" if on_grid else "weight_grad_conv"
        else:
            kinds[name] = "other"
    return kinds


def time_breakdown(step, hlo_text: str, grid: tuple[int, int], steps: int = 3) -> dict:
    """Milliseconds per call of `step` (a compiled training step) by kind of work: a
    jax.profiler trace of `steps` calls, its operations summed by `op_kinds`. `dispatch_ms` is
    the wall time no operation accounts for (the runtime between operations)."""
    kinds = op_kinds(hlo_text, grid)
    totals = dict.fromkeys(BREAKDOWN, 0.0)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        wall = time.perf_counter() - t0
        jax.profiler.stop_trace()
        for path in pathlib.Path(tmp).rglob("*.xplane.pb"):
            for plane in jax.profiler.ProfileData.from_file(str(path)).planes:
                for line in plane.lines:
                    for event in line.events:
                        kind = kinds.get(event.name)
                        if kind is not None:
                            totals[kind] += event.duration_ns / 1e6 / steps
    row = {f"{k}_ms": v for k, v in totals.items()}
    row["wall_ms"] = wall * 1e3 / steps
    row["dispatch_ms"] = row["wall_ms"] - sum(totals.values())
    row["conv_fraction"] = sum(totals[k] for k in BREAKDOWN[:3]) / row["wall_ms"]
    return row


def worker() -> None:
    """Entry of a one-thread subprocess (`_Worker`): `sys.argv[1]` is the JSON spec."""
    spec = json.loads(sys.argv[1])
    with open(spec["data"], "rb") as f:
        params, batch = pickle.load(f)
    if spec["framework"] == "torch":
        from experiments import torch_reference
        info, handlers, peak = torch_reference.session(
            row_config(spec["row"])[0], params, batch, spec["compile"])
    else:
        info, handlers, peak = _jax_session(spec, params, batch)
    serve(info, handlers, peak)


class _Worker:
    """A subprocess pinned to one core that times single steps on request."""

    def __init__(self, spec: dict, core: int, env: dict, log):
        # Pinned before anything starts a thread; every thread started later inherits it.
        # glibc keeps freed memory (as `python -m experiments.X` has it) unless the spec says not.
        keep = "experiments.keep_freed_memory(); " if spec.get("keep_freed_memory", True) else ""
        code = (f"import os; os.sched_setaffinity(0, {{{int(core)}}}); import experiments; {keep}"
                "import experiments.benchmark_tracking as b; b.worker()")
        self.log = log
        self.proc = subprocess.Popen([sys.executable, "-c", code, json.dumps(spec)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                                     text=True, env={**os.environ, **env})
        self.info = self._read()

    def _read(self) -> dict:
        for line in self.proc.stdout:
            if line.startswith("@@"):
                return json.loads(line[2:])
        self.log.flush()
        tail = pathlib.Path(self.log.name).read_text()[-2000:]
        raise RuntimeError(f"benchmark worker exited with {self.proc.wait()}:\n{tail}")

    def __call__(self, cmd: str) -> dict:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        self.proc.stdin.write("quit\n")
        self.proc.stdin.flush()
        self.proc.wait(timeout=60)


_ONE_THREAD = {
    # dtrack on XLA's kernels; the native and fused workers override DTRACK_NATIVE_CONV.
    "jax": {"XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen="
                          "false intra_op_parallelism_threads=1").strip(),
            "DTRACK_NATIVE_CONV": "0"},
    # Inductor's on-disk caches off: the compile times are those of a first run.
    "torch": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TORCHINDUCTOR_FX_GRAPH_CACHE": "0",
              "TORCHINDUCTOR_AUTOGRAD_CACHE": "0"},
}


def _median_times(workers: dict, commands: dict, repeats: int) -> dict:
    """Median wall and CPU seconds per (worker, command), and the raw wall seconds of each
    repeat (`steps`). The workers alternate call by call, so that all see the same load on the
    shared core; every other repeat runs the commands in reverse order, so that two commands
    next to each other in `commands` stay next to each other in time (see `paired_ratio`)."""
    times = {key: [] for key in commands}
    order = list(commands)
    for i in range(repeats):
        for key in (order if i % 2 == 0 else order[::-1]):
            name, cmd = commands[key]
            times[key].append(workers[name](cmd))
    return {key: {"wall": float(np.median([t["wall"] for t in ts])),
                  "cpu_per_wall": float(sum(t["cpu"] for t in ts) / sum(t["wall"] for t in ts)),
                  "page_faults": float(np.median([t["faults"] for t in ts])),
                  "steps": [float(t["wall"]) for t in ts]}
            for key, ts in times.items()}


def paired_ratio(slow: list[float], fast: list[float]) -> float:
    """Median over repeats of `slow[i] / fast[i]`: two steps timed one right after the other see
    the same speed of the core, which on a shared or power-managed host drifts between levels
    tens of percent apart within seconds; the median of the per-repeat ratios cancels that
    drift, where the ratio of the two medians can pick one step's fast level and the other's
    slow one."""
    if len(slow) != len(fast) or not slow:
        raise ValueError(f"paired_ratio: need two equally long, non-empty series, got "
                         f"{len(slow)} and {len(fast)}")
    return float(np.median(np.asarray(slow) / np.asarray(fast)))


def _row_vs_pytorch(cfg: Config, row: str, core: int, with_torch: bool,
                    with_native: bool, with_fused: bool = False) -> tuple[dict, dict, dict]:
    tcfg, b = row_config(row)
    params = jax.tree.map(np.asarray, dt.init_params(jax.random.key(0), tcfg))
    batch = synthetic_batch(tcfg, b, cfg.seq_len)
    with tempfile.TemporaryDirectory() as tmp, open(pathlib.Path(tmp) / "log", "w") as log:
        data = pathlib.Path(tmp) / "data.pkl"
        data.write_bytes(pickle.dumps((params, batch)))
        spec = {"row": row, "data": str(data), "compile": cfg.torch_compile}
        workers = {"jax": _Worker({**spec, "framework": "jax"}, core, _ONE_THREAD["jax"], log),
                   "jax_glibc": _Worker({**spec, "framework": "jax", "keep_freed_memory": False},
                                        core, _ONE_THREAD["jax"], log)}
        # Each compared pair sits side by side (see _median_times): training steps in the
        # order glibc's default, dtrack, dtrack with native kernels, torch eager,
        # torch.compile, then the forward passes in the same order.
        train = {"dtrack_glibc_default": ("jax_glibc", "train"), "dtrack": ("jax", "train")}
        forward = {"dtrack_forward": ("jax", "forward")}
        if with_native:  # dtrack with dtrack.native's kernels, between XLA's and torch
            workers["jax_native"] = _Worker({**spec, "framework": "jax"}, core,
                                            {**_ONE_THREAD["jax"], "DTRACK_NATIVE_CONV": "1",
                                             "DTRACK_FUSED_CELL": "0"}, log)
            train["dtrack_native"] = ("jax_native", "train")
            forward["dtrack_native_forward"] = ("jax_native", "forward")
        if with_fused:  # dtrack with the fused cell, next to the native worker
            workers["jax_fused"] = _Worker({**spec, "framework": "jax"}, core,
                                           {**_ONE_THREAD["jax"], "DTRACK_NATIVE_CONV": "1",
                                            "DTRACK_FUSED_CELL": "1"}, log)
            train["dtrack_fused"] = ("jax_fused", "train")
            forward["dtrack_fused_forward"] = ("jax_fused", "forward")
        if with_torch:
            workers["torch"] = _Worker({**spec, "framework": "torch"}, core,
                                       _ONE_THREAD["torch"], log)
            for mode in ("eager", "compiled") if cfg.torch_compile else ("eager",):
                name = "torch" if mode == "eager" else "compiled"
                train[name] = ("torch", f"train/{mode}")
                forward[f"{name}_forward"] = ("torch", f"forward/{mode}")
        commands = {**train, **forward}
        times = _median_times(workers, commands, cfg.pytorch_repeats)
        breakdown = {row: workers["jax"]("profile")}
        if with_native:
            breakdown[f"{row}_native"] = workers["jax_native"]("profile")
        if with_fused:
            breakdown[f"{row}_fused"] = workers["jax_fused"]("profile")
        rates = {f"dtrack {k}": v for k, v in workers["jax"]("peak").items()}
        for name in ("jax_native", "jax_fused"):  # the native kernels' rates, the fused
            if name in workers:                   # cell's wider shapes included
                for k, v in workers[name]("peak").items():
                    if k.endswith(" native"):
                        rates[f"dtrack {k}"] = max(v, rates.get(f"dtrack {k}", 0.0))
        if with_torch:
            rates.update({f"torch {k}": v for k, v in workers["torch"]("peak").items()})
        infos = {k: w.info for k, w in workers.items()}
        for w in workers.values():
            w.close()
    return _vs_row(times, infos), _floor_row(tcfg, b, cfg.seq_len, times, rates), breakdown


def _vs_row(times: dict, infos: dict) -> dict:
    """Table vs_pytorch's row: median seconds per command (`*_s`) and speedups as the median of
    per-repeat ratios (`paired_ratio`) of commands timed one right after the other."""
    row = {f"{k}_s": v["wall"] for k, v in times.items() if not k.endswith("_forward")}
    row.update({f"{k[:-8]}_forward_s": v["wall"] for k, v in times.items()
                if k.endswith("_forward")})
    row.update({f"{k}_cpu_per_wall": v["cpu_per_wall"] for k, v in times.items()})
    row.update({f"{k}_page_faults": v["page_faults"] for k, v in times.items()})
    steps = {k: v["steps"] for k, v in times.items()}
    jx = infos["jax"]
    row.update({"dtrack_compile_s": jx["compile_s"], "dtrack_forward_compile_s":
                jx["forward_compile_s"], "params": jx["params"], "dtrack_loss": jx["loss"],
                "threads_dtrack_process": jx["threads"], "core": jx["affinity"],
                "repeats": len(steps["dtrack"]),
                "dtrack_step_spread": max(steps["dtrack"]) / min(steps["dtrack"]),
                "keep_freed_memory_speedup": paired_ratio(steps["dtrack_glibc_default"],
                                                          steps["dtrack"])})
    # dtrack with the native kernels against dtrack on XLA's, the fused cell against those
    for variant, reference in (("native", "dtrack"), ("fused", "dtrack_native")):
        if f"jax_{variant}" in infos:
            row.update(_variant_columns(variant, reference, steps, infos))
    if "torch" in infos:
        tc = infos["torch"]
        row["speedup"] = paired_ratio(steps["torch"], steps["dtrack"])
        row["forward_speedup"] = paired_ratio(steps["torch_forward"], steps["dtrack_forward"])
        # The ratio of the medians, as a check on the pairing: far from `speedup` means the
        # core's speed drifted during the row.
        row["speedup_of_medians"] = row["torch_s"] / row["dtrack_s"]
        if "compiled_s" in row:
            row["speedup_vs_compiled"] = paired_ratio(steps["compiled"], steps["dtrack"])
            row["forward_speedup_vs_compiled"] = paired_ratio(steps["compiled_forward"],
                                                              steps["dtrack_forward"])
            row["speedup_vs_compiled_of_medians"] = row["compiled_s"] / row["dtrack_s"]
            row.update({"compiled_compile_s": tc["compile_s"],
                        "compiled_forward_compile_s": tc["forward_compile_s"]})
        row.update({"torch_params": tc["params"], "torch_loss": tc["loss"],
                    "loss_rel_diff": abs(tc["loss"] - jx["loss"]) / abs(jx["loss"])})
    return row


def _variant_columns(variant: str, reference: str, steps: dict, infos: dict) -> dict:
    """Columns `<variant>_*` of worker `jax_<variant>` (commands `dtrack_<variant>[_forward]`):
    its gain over `reference`, speedups over torch eager and compiled, compile time and loss."""
    info, jx, name = infos[f"jax_{variant}"], infos["jax"], f"dtrack_{variant}"
    out = {f"{variant}_gain": paired_ratio(steps[reference], steps[name]),
           f"{variant}_forward_gain": paired_ratio(steps[f"{reference}_forward"],
                                                   steps[f"{name}_forward"]),
           f"{variant}_compile_s": info["compile_s"], f"{variant}_loss": info["loss"],
           f"{variant}_loss_rel_diff": abs(info["loss"] - jx["loss"]) / abs(jx["loss"])}
    if "torch" in infos:
        out[f"{variant}_speedup"] = paired_ratio(steps["torch"], steps[name])
        out[f"{variant}_forward_speedup"] = paired_ratio(steps["torch_forward"],
                                                         steps[f"{name}_forward"])
    if "compiled" in steps:
        out[f"{variant}_speedup_vs_compiled"] = paired_ratio(steps["compiled"], steps[name])
    return out


def _floor_row(tcfg, batch: int, seq_len: int, times: dict, rates: dict) -> dict:
    flops = training_flops(tcfg, batch, seq_len)
    best = max(rates, key=rates.get)
    floor_s = float(flops) / (rates[best] * 1e9)
    row = {"gflop_per_step": float(flops) / 1e9, "peak_gflops": rates[best], "peak_conv": best,
           "floor_s": floor_s, "dtrack_s": times["dtrack"]["wall"],
           "fraction": floor_s / times["dtrack"]["wall"]}
    row.update({f"rate_gflops/{k}": v for k, v in rates.items()})
    if "dtrack_native" in times:
        row["native_fraction"] = floor_s / times["dtrack_native"]["wall"]
    if "dtrack_fused" in times:
        row["fused_fraction"] = floor_s / times["dtrack_fused"]["wall"]
    if "torch" in times:
        row["torch_fraction"] = floor_s / times["torch"]["wall"]
    if "compiled" in times:
        row["compiled_fraction"] = floor_s / times["compiled"]["wall"]
    return row


# ----------------------------------------------------------------------------- paper presets


def paper_shape(experiment: str) -> tuple[dt.TrackerConfig, int, int]:
    """`(tracker, batch size, frames)` of the training step of `PAPER_MODELS[experiment]` at
    that experiment's paper preset, read from its preset (the benchmark's subject)."""
    import importlib

    mod = importlib.import_module(f"experiments.{experiment}")
    cfg, name = mod.PRESETS["paper"][1], PAPER_MODELS[experiment]
    extra = (2,) if experiment == "moving_sensor" else ()  # its Dataset 2
    tcfg = mod.tracker_config(cfg, name, *extra)
    return tcfg, int(cfg.batch_size), int(cfg.seq_len)


def _peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM). Unlike getrusage's ru_maxrss, which a child
    inherits from its parent across fork and exec, it starts afresh with the new program."""
    for line in pathlib.Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_worker() -> None:
    """Entry of `paper_memory_row`'s subprocess: two Adam steps of one paper preset's training
    step; prints XLA's memory analysis, the step times and the peak RSS as JSON."""
    spec = json.loads(sys.argv[1])
    tcfg, b, t = paper_shape(spec["experiment"])
    batch = jax.tree.map(jnp.asarray, synthetic_batch(tcfg, b, t))
    params = dt.init_params(jax.random.key(0), tcfg)
    tx = optax.adam(1e-3)
    train_step = _adam_step(tcfg, tx, bool(spec["remat"]))
    opt = tx.init(params)
    rss0 = _peak_rss_mb()
    t0 = time.perf_counter()
    compiled = jax.jit(train_step).lower(params, opt, batch).compile()
    t1 = time.perf_counter()
    mem = compiled.memory_analysis()
    losses, times = [], []
    for _ in range(2):
        s0 = time.perf_counter()
        params, opt, value = compiled(params, opt, batch)
        losses.append(float(value))
        times.append(time.perf_counter() - s0)
    mb = lambda n: float(n) / 2 ** 20
    print("@@" + json.dumps({
        "params": dt.count_params(params), "batch_size": b, "seq_len": t,
        "grid": list(tcfg.grid_shape), "hidden_maps": sum(tcfg.hidden_features),
        "xla_temp_mb": mb(mem.temp_size_in_bytes), "xla_argument_mb": mb(mem.argument_size_in_bytes),
        "xla_output_mb": mb(mem.output_size_in_bytes),
        "peak_rss_mb": _peak_rss_mb(),
        "rss_before_compile_mb": rss0, "compile_s": t1 - t0, "step_s": times[1],
        "losses": losses}), flush=True)


def paper_memory_row(experiment: str, remat: bool, timeout: float = 1800) -> dict:
    """`memory_worker` in a fresh process (its own peak RSS) for one experiment."""
    code = "import experiments.benchmark_tracking as b; b.memory_worker()"
    spec = json.dumps({"experiment": experiment, "remat": remat})
    out = subprocess.run([sys.executable, "-c", code, spec], capture_output=True, text=True,
                         timeout=timeout)
    lines = [line for line in out.stdout.splitlines() if line.startswith("@@")]
    if out.returncode or not lines:
        raise RuntimeError(f"paper memory worker for {experiment} (remat={remat}) exited with "
                           f"{out.returncode}:\n{out.stderr[-2000:]}")
    return json.loads(lines[-1][2:])


def _paper_memory(cfg: Config) -> dict:
    rows = {}
    for experiment in cfg.paper_rows:
        plain, remat = paper_memory_row(experiment, False), paper_memory_row(experiment, True)
        row = {k: v for k, v in plain.items() if k != "losses"}
        row.update({f"remat_{k}": remat[k] for k in ("xla_temp_mb", "peak_rss_mb", "step_s",
                                                     "compile_s")})
        row["model"] = PAPER_MODELS[experiment]
        row["remat_temp_ratio"] = remat["xla_temp_mb"] / plain["xla_temp_mb"]
        row["remat_time_ratio"] = remat["step_s"] / plain["step_s"]
        rows[f"{experiment}_paper"] = row
        print("paper_memory", experiment, {k: (round(v, 3) if isinstance(v, float) else v)
                                          for k, v in row.items()}, flush=True)
    return rows


def _vs_pytorch(cfg: Config) -> tuple[dict, dict, dict]:
    with_torch = importlib.util.find_spec("torch") is not None
    if not with_torch:
        print("vs_pytorch: torch is not installed (pip install -e .[bench]); timing dtrack alone",
              flush=True)
    with_native = cfg.native and native.available()  # built once here, for the workers
    if cfg.native and not with_native:
        print("vs_pytorch: dtrack.native's kernel is unavailable here; timing XLA's alone",
              flush=True)
    core = cfg.core if cfg.core >= 0 else max(os.sched_getaffinity(0))
    vs, floor, breakdown = {}, {}, {}
    for row in cfg.pytorch_rows:
        vs[row], floor[row], profiles = _row_vs_pytorch(cfg, row, core, with_torch, with_native,
                                                        with_native and cfg.fused)
        breakdown.update(profiles)
        print(row, {k: (round(v, 4) if isinstance(v, float) else v) for k, v in vs[row].items()},
              flush=True)
    if not with_torch:
        vs = {"skipped": "torch is not installed: pip install -e .[bench]", **vs}
    return vs, floor, breakdown


def main(cfg: Config) -> dict:
    # The in-process tables compare XLA-level formulations, so they run on XLA's kernels.
    with conv.native_kernels(False):
        return _main(cfg)


def _main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    tables = {}
    for size in cfg.sizes:
        tcfg = tracker_config(size)
        params = dt.init_params(jax.random.key(0), tcfg)
        batch = _batch(jax.random.key(1), cfg.batch_size, cfg.seq_len, tcfg.grid_shape)
        steps = _train_step_times(cfg, size, tcfg, params, batch)
        ref = steps["unrolled_lax_conv"]
        row = {f"train_step_s/{k}": v for k, v in steps.items()}
        row.update({f"ratio_to_unrolled_lax/{k}": v / ref for k, v in steps.items()})
        row["train_s_per_sequence"] = steps["scan_custom_conv"] / cfg.batch_size
        row.update(_forward_times(cfg, tcfg, params))
        row.update({"features": SIZES[size][0], "kernel": SIZES[size][1],
                    "batch_size": cfg.batch_size, "seq_len": cfg.seq_len})
        tables[f"GRU3_VO_{size}"] = row
        print(size, {k: round(v, 4) for k, v in row.items()}, flush=True)
    tables["semantic_head"] = _head_step_times(cfg)
    print("semantic_head", {k: round(v, 4) for k, v in tables["semantic_head"].items()},
          flush=True)
    tables["weight_gradient"] = _weight_grad_times(cfg)
    print("weight_gradient", {k: round(v, 4) for k, v in tables["weight_gradient"].items()},
          flush=True)
    tables["simulator"] = {"sequences_per_s": _simulator_rate(cfg)}
    print("simulator", tables["simulator"], flush=True)
    if cfg.paper_rows:
        tables["paper_memory"] = _paper_memory(cfg)
    tables["vs_pytorch"], tables["flop_floor"], tables["time_breakdown"] = _vs_pytorch(cfg)
    print("flop_floor", {r: round(float(v["fraction"]), 3)
                         for r, v in tables["flop_floor"].items()})
    out = pathlib.Path(cfg.out) / EXPERIMENT / cfg.preset
    path = results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset, seeds=[0, 1, 2, 3],
                                 runtime_s=time.perf_counter() - t0, tables=tables, config=cfg,
                                 extra={"device": str(jax.devices()[0]),
                                        "cpu_count": __import__("os").cpu_count()})
    print(f"metrics: {path}")
    return tables


if __name__ == "__main__":
    main(results.preset_cli(PRESETS, "quick", __doc__, compile_cache=False))
