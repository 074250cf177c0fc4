"""Speed of the gpenv hyperparameter fit against scikit-learn on the same model and data.

    python -m experiments.benchmark_gp                       # 'quick': N = 1000, 2000 (+ 5000
                                                             # gpenv only), ~3-5 min on 2 cores
    python -m experiments.benchmark_gp smoke                 # seconds
    python -m experiments.benchmark_gp --sizes 1000 2000     # choose the sizes

Data resemble the localisation inputs of chapter 3: a 98-word bag-of-words histogram, the
cross-track error d and the path curvature c (blocks 98 + 1 + 1), targets like match counts in
0..150. Model: zero-mean GP, Matérn 3/2 with one length scale per block, signal and noise
(5 hyperparameters), targets normalised by mean and std on both sides.

The comparison (see docs/gpenv.md, "Benchmark"): scikit-learn cannot tie length scales within a
block, so it runs the *same 5-parameter model* through a small sklearn kernel, `BlockMatern32`,
written like sklearn's own `Matern(nu=1.5)` (distances by `pdist`, the gradient tensor
(N, N, n_params)); `GaussianProcessRegressor(normalize_y=True)` with its default single
L-BFGS-B run, started from the same data-driven initial guess as gpenv. Both optimise the same
objective, so their final NLLs are comparable. BLAS threads are set once for the whole run
(``--blas-threads``), identically for both sides. Writes
results/benchmark_gp/<preset>/metrics.json, table `fit_speed` with rows `N<size>`, and table
`cold_start` (rows `n<size>`): the fit in two fresh processes sharing JAX's persistent compilation
cache, the way the CLIs run it (`experiments.results.enable_compilation_cache`): empty for the first
(`cold_s`), filled for the second (`second_process_s`), and the second process's next fit (`warm_s`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext

import numpy as np
import scipy.optimize
import threadpoolctl
from scipy.spatial.distance import cdist, pdist, squareform
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import (
    ConstantKernel,
    Hyperparameter,
    Kernel,
    NormalizedKernelMixin,
    StationaryKernelMixin,
    WhiteKernel,
)

import gpenv
from experiments import results

EXPERIMENT = "benchmark_gp"


@dataclasses.dataclass(frozen=True)
class Config:
    preset: str = "quick"
    """Results go to <out>/benchmark_gp/<preset>/."""
    sizes: tuple[int, ...] = (1000, 2000)
    """Training-set sizes N fitted by both gpenv and scikit-learn."""
    large_sizes: tuple[int, ...] = (5000,)
    """Sizes fitted by gpenv only, once (cold: compilation included, so gpenv_s = gpenv_cold_s)."""
    cold_sizes: tuple[int, ...] = (1000,)
    """Sizes of table `cold_start`: the fit in fresh processes sharing one persistent compilation
    cache, empty for the first process (cold_s) and filled by it for the second
    (second_process_s); warm_s is the second process's second fit. Each must be in `sizes`."""
    bow_dim: int = 98
    """Words of the bag-of-words block."""
    restarts: int = 8
    """gpenv restarts (vmapped screen on a subset, then one full L-BFGS)."""
    seed: int = 0
    """Data and restart seed."""
    blas_threads: int = 1
    """BLAS threads for both sides (0: leave as is). 1 is robust on a shared 2-core machine."""
    out: str = "results"
    """Root folder of the results."""


    def __post_init__(self):
        if not set(self.cold_sizes) <= set(self.sizes):
            raise ValueError(f"--cold-sizes must be a subset of --sizes {list(self.sizes)} "
                             f"(their sklearn time is the reference), got {list(self.cold_sizes)}")


PRESETS = {
    "smoke": ("Seconds: N = 150.", Config(preset="smoke", sizes=(150,), large_sizes=(),
                                          cold_sizes=(150,), bow_dim=20, restarts=2)),
    "quick": ("Default: N = 1000, 2000 against sklearn, 5000 gpenv only.", Config()),
}


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------


def make_data(n: int, seed: int, bow_dim: int = 98) -> tuple[np.ndarray, np.ndarray, gpenv.Blocks]:
    """Localisation-like inputs [bow (bow_dim), d, c] and match counts y in 0..150."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, 100.0, n)  # metres along a 100 m route
    d = rng.choice([-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0], size=n)  # repeat offsets, metres
    c = 0.3 * np.sin(2 * np.pi * s / 40.0) + 0.1 * np.sin(2 * np.pi * s / 13.0)  # 1/m
    n_topics = 8
    words = rng.dirichlet(np.full(bow_dim, 0.1), size=n_topics)  # (T, W) place "topics"
    phase = rng.uniform(0, 2 * np.pi, (n_topics, 3))
    freq = np.array([1 / 50.0, 1 / 17.0, 1 / 7.0])
    logits = sum(np.sin(2 * np.pi * freq[k] * (s[:, None] + 3 * d[:, None]) + phase[:, k]) for k in range(3))
    mix = np.exp(1.5 * logits) / np.exp(1.5 * logits).sum(1, keepdims=True)  # (N, T)
    counts = np.stack([rng.multinomial(150, p) for p in mix @ words])
    bow = counts / counts.sum(1, keepdims=True)  # L1-normalised word histogram
    quality = mix[:, :4].sum(1)  # textured topics localise well, sky-like ones do not
    y = 150 * quality * np.exp(-np.abs(d) / 0.8) * (1 - np.abs(c)) + 5 * rng.normal(size=n)
    x = np.concatenate([bow, d[:, None], c[:, None]], axis=1)
    return x, np.clip(np.round(y), 0, 150), gpenv.Blocks((bow_dim, 1, 1), names=("bow", "d", "c"))


# ---------------------------------------------------------------------------------------------
# scikit-learn side: the same 3-block Matérn 3/2, written like sklearn's Matern(nu=1.5)
# ---------------------------------------------------------------------------------------------


class BlockMatern32(StationaryKernelMixin, NormalizedKernelMixin, Kernel):
    """Matérn 3/2 with one length scale per block of consecutive columns (sklearn kernel)."""

    def __init__(self, sizes=(98, 1, 1), length_scale=(1.0, 1.0, 1.0), length_scale_bounds=(1e-5, 1e5)):
        self.sizes = sizes
        self.length_scale = length_scale
        self.length_scale_bounds = length_scale_bounds

    @property
    def hyperparameter_length_scale(self):
        return Hyperparameter("length_scale", "numeric", self.length_scale_bounds, len(self.sizes))

    def _scaled_blocks(self, X):
        ends = np.cumsum(self.sizes)
        ls = np.asarray(self.length_scale, dtype=float)
        return [X[:, e - s : e] / l for s, e, l in zip(self.sizes, ends, ls)]

    def __call__(self, X, Y=None, eval_gradient=False):
        X = np.atleast_2d(X)
        if Y is None:
            D = np.stack([squareform(pdist(b, metric="sqeuclidean")) for b in self._scaled_blocks(X)], -1)
        else:
            if eval_gradient:
                raise ValueError("Gradient can only be evaluated when Y is None.")
            D = np.stack([cdist(a, b, metric="sqeuclidean") for a, b in zip(self._scaled_blocks(X), self._scaled_blocks(np.atleast_2d(Y)))], -1)
        r3 = np.sqrt(3.0 * D.sum(-1))
        K = (1.0 + r3) * np.exp(-r3)
        if not eval_gradient:
            return K
        return K, 3.0 * D * np.exp(-r3)[..., None]  # d/dlog l_b, as sklearn's Matern(nu=1.5)


def sklearn_fit(x, y, blocks, init):
    """sklearn GPR of the same model from gpenv's data-driven initial guess (normalised units).

    The optimizer is sklearn's default (scipy L-BFGS-B, jac=True, within the kernel bounds),
    spelled out only to record its iteration and evaluation counts.
    """
    ls0, sf2, sn2 = init
    kernel = ConstantKernel(sf2, (1e-5, 1e5)) * BlockMatern32(blocks.sizes, tuple(ls0)) + WhiteKernel(sn2, (1e-6, 1e5))
    stats = {}

    def lbfgsb(obj_func, initial_theta, bounds):
        res = scipy.optimize.minimize(obj_func, initial_theta, method="L-BFGS-B", jac=True, bounds=bounds)
        stats.update(iterations=int(res.nit), evaluations=int(res.nfev))
        return res.x, res.fun

    gpr = GaussianProcessRegressor(kernel=kernel, optimizer=lbfgsb, normalize_y=True, random_state=0)
    t0 = time.perf_counter()
    gpr.fit(x, y)
    return gpr, time.perf_counter() - t0, stats


def sklearn_params(gpr, y) -> gpenv.GPParams:
    """Natural-unit GPParams of a fitted sklearn GPR (its kernel_ lives in normalised units)."""
    k = gpr.kernel_
    std = float(np.std(y))
    return gpenv.GPParams(
        np.asarray(k.k1.k2.length_scale, float), np.float64(std * np.sqrt(k.k1.k1.constant_value)),
        np.float64(std * np.sqrt(k.k2.noise_level)),
    )


# ---------------------------------------------------------------------------------------------
# Runs
# ---------------------------------------------------------------------------------------------


def gpenv_row(x, y, blocks, cfg: Config, twice: bool = True) -> tuple[dict, gpenv.FittedGP]:
    """Fit twice: the first call includes jit compilation (cold), the second does not (warm).
    With ``twice=False`` only the cold fit runs and both times are the same."""
    t0 = time.perf_counter()
    fitted = gpenv.fit(x, y, blocks, restarts=cfg.restarts, seed=cfg.seed)
    cold = warm = time.perf_counter() - t0
    if twice:
        t0 = time.perf_counter()
        fitted = gpenv.fit(x, y, blocks, restarts=cfg.restarts, seed=cfg.seed)
        warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    gpenv.predict(fitted, x)
    info = fitted.info
    return {
        "gpenv_s": warm, "gpenv_cold_s": cold, "gpenv_nll": fitted.nll_normalised,
        "gpenv_iterations": info.iterations, "gpenv_evaluations": info.evaluations,
        "gpenv_converged": info.converged, "gpenv_grad_max": info.grad_norm,
        "gpenv_predict_s": time.perf_counter() - t0,
        "gpenv_params": _params_dict(fitted.params, blocks),
    }, fitted


def _params_dict(params: gpenv.GPParams, blocks: gpenv.Blocks) -> dict:
    out = {f"l_{k}": float(v) for k, v in zip(blocks.labels, params.lengthscales)}
    return out | {"signal_std": float(params.signal_std), "noise_std": float(params.noise_std)}


def benchmark_size(n: int, cfg: Config, with_sklearn: bool) -> dict:
    x, y, blocks = make_data(n, cfg.seed, cfg.bow_dim)
    row, fitted = gpenv_row(x, y, blocks, cfg, twice=with_sklearn)  # large N: one (cold) fit
    if with_sklearn:
        gpr, seconds, stats = sklearn_fit(x, y, blocks, _init(fitted))
        params = sklearn_params(gpr, y)
        y_n = (y - fitted.y_mean) / fitted.y_std
        row |= {
            "sklearn_s": seconds, "sklearn_nll": -float(gpr.log_marginal_likelihood_value_),
            # The same objective evaluated by gpenv at sklearn's optimum: the two sides agree.
            "sklearn_nll_by_gpenv": -float(gpenv.log_marginal_likelihood(
                gpenv.GPParams(params.lengthscales, params.signal_std / fitted.y_std, params.noise_std / fitted.y_std),
                x, y_n, blocks)),
            "sklearn_params": _params_dict(params, blocks),
            "sklearn_iterations": stats["iterations"], "sklearn_evaluations": stats["evaluations"],
        }
        row["speedup"] = row["sklearn_s"] / row["gpenv_s"]
        row["speedup_cold"] = row["sklearn_s"] / row["gpenv_cold_s"]
        row["nll_gap"] = row["gpenv_nll"] - row["sklearn_nll"]  # < 0: gpenv found a better optimum
    return row


def fresh_process_fit(n: int, cfg: Config, cache_dir: pathlib.Path) -> dict:
    """Fit N = n twice in a new Python process whose persistent compilation cache is `cache_dir`;
    the first fit's time (`first_s`) includes whatever compilation the cache does not hold."""
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    if cfg.blas_threads:
        env |= {v: str(cfg.blas_threads) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                    "MKL_NUM_THREADS")}
    args = json.dumps({"n": n, "seed": cfg.seed, "bow_dim": cfg.bow_dim,
                       "restarts": cfg.restarts, "cache": str(cache_dir)})
    out = subprocess.run([sys.executable, "-m", "experiments.benchmark_gp", "--child", args],
                         env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"fresh-process GP fit (N = {n}) failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _child(args: str) -> None:
    """The fresh process of `fresh_process_fit`: prints {"first_s", "second_s"} as JSON."""
    a = json.loads(args)
    results.enable_compilation_cache(a["cache"])
    x, y, blocks = make_data(a["n"], a["seed"], a["bow_dim"])
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        gpenv.fit(x, y, blocks, restarts=a["restarts"], seed=a["seed"])
        times.append(time.perf_counter() - t0)
    print(json.dumps({"first_s": times[0], "second_s": times[1]}))


def cold_start(n: int, cfg: Config, sklearn_s: float) -> dict:
    """Table `cold_start`: two fresh processes on one cache, first empty."""
    with tempfile.TemporaryDirectory(prefix="gp_cache_") as cache:
        first = fresh_process_fit(n, cfg, pathlib.Path(cache))
        second = fresh_process_fit(n, cfg, pathlib.Path(cache))
    return {"cold_s": first["first_s"], "second_process_s": second["first_s"],
            "warm_s": second["second_s"], "sklearn_s": sklearn_s,
            "speedup_second_process": sklearn_s / second["first_s"],
            "speedup_cold": sklearn_s / first["first_s"]}


def _init(fitted):
    """gpenv's data-driven initial guess (normalised units), given to sklearn as its start."""
    init = fitted.info.init_params
    return init.lengthscales, float((init.signal_std / fitted.y_std) ** 2), float((init.noise_std / fitted.y_std) ** 2)


def main(cfg: Config) -> dict:
    t0 = time.perf_counter()
    limits = threadpoolctl.threadpool_limits(cfg.blas_threads, "blas") if cfg.blas_threads else nullcontext()
    table, cold = {}, {}
    with limits:
        for n in cfg.sizes:
            table[f"N{n}"] = benchmark_size(n, cfg, with_sklearn=True)
            print(f"N={n}: {_summary(table[f'N{n}'])}", flush=True)
        for n in cfg.large_sizes:
            table[f"N{n}"] = benchmark_size(n, cfg, with_sklearn=False)
            print(f"N={n}: {_summary(table[f'N{n}'])}", flush=True)
        for n in cfg.cold_sizes:
            cold[f"n{n}"] = cold_start(n, cfg, table[f"N{n}"]["sklearn_s"])
            print(f"N={n} fresh processes: " + ", ".join(
                f"{k}={v:.4g}" for k, v in cold[f"n{n}"].items()), flush=True)
    out = pathlib.Path(cfg.out) / EXPERIMENT / cfg.preset
    results.write_metrics(out, experiment=EXPERIMENT, preset=cfg.preset, seeds=[cfg.seed],
                          runtime_s=time.perf_counter() - t0, tables={"fit_speed": table,
                                                                    "cold_start": cold},
                          config=cfg)
    return table


def _summary(row: dict) -> str:
    keys = ("gpenv_s", "gpenv_cold_s", "gpenv_nll", "sklearn_s", "sklearn_nll", "speedup")
    return ", ".join(f"{k}={row[k]:.4g}" for k in keys if k in row)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        _child(sys.argv[2])
        sys.exit(0)
    main(results.preset_cli(PRESETS, "quick", __doc__, compile_cache=False))
