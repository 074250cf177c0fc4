"""Writing results in the one format every experiment shares (docs/results_format.md) and the preset CLI.

`results/<experiment>/<preset>/metrics.json` holds the command that produced it, the seeds, the
run time and package version, F1 `curves` and scalar `tables`; figures sit beside it.
"""
from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import os
import pathlib
import shlex
import sys
from typing import Any, Mapping, TypeVar

import numpy as np
import tyro

from sims.cache import cache_root

T = TypeVar("T")


def package_version() -> str:
    try:
        return importlib.metadata.version("predictive-sensing")
    except importlib.metadata.PackageNotFoundError:
        return "0.0.0+unknown"


def command_line() -> str:
    """The exact command that is running, as a user would retype it."""
    prog = sys.argv[0]
    module = pathlib.Path(prog).stem
    if module not in ("", "-c", "pytest") and pathlib.Path(prog).parent.name == "experiments":
        prog = f"python -m experiments.{module}"
    return " ".join([prog, *map(shlex.quote, sys.argv[1:])])


def json_safe(x: Any) -> Any:
    """JSON-safe values: numpy to Python, paths to strings, NaN/inf to None (JSON has no NaN)."""
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (np.generic,)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def curve(f1_mean, f1_std, blanked) -> dict:
    """One entry of `curves`: per-time-step F1 mean, std and blanked flags."""
    return {"f1_mean": [float(v) for v in np.asarray(f1_mean)],
            "f1_std": [float(v) for v in np.asarray(f1_std)],
            "blanked": [bool(v) for v in np.asarray(blanked)]}


def write_metrics(out_dir: pathlib.Path, *, experiment: str, preset: str, seeds, runtime_s: float,
                  curves: dict | None = None, tables: dict | None = None, config=None,
                  extra: dict | None = None, command: str | None = None) -> pathlib.Path:
    path = out_dir / "metrics.json"
    if not is_writer():  # process 0 of a multi-host run writes the results
        return path
    out_dir.mkdir(parents=True, exist_ok=True)
    record = {"experiment": experiment, "preset": preset,
              "command": command or command_line(), "seeds": list(seeds),
              "runtime_s": round(float(runtime_s), 1), "package_version": package_version(),
              "curves": curves or {}, "tables": tables or {}}
    if config is not None:
        record["config"] = dataclasses.asdict(config)
    if extra:
        record.update(extra)
    path.write_text(json.dumps(json_safe(record), indent=1) + "\n")
    return path


def preset_cli(presets: Mapping[str, tuple[str, T]], default: str, description: str,
               args: list[str] | None = None, compile_cache: bool = True) -> T:
    """`python -m experiments.x [PRESET] [--field value ...]`; PRESET defaults to `default`.

    Every field of the preset's config can be overridden on the command line; `--help` lists them
    with their docstrings and units. A training CLI (a config with `tracking.OptimiserFields`)
    joins its multi-host run here, right after parsing and before any JAX computation
    (`tracking.init_distributed`). With `compile_cache` (off for the benchmarks, which time
    compilation themselves) the persistent compilation cache is enabled unless the command line
    says `--no-compile-cache`.
    """
    argv = list(sys.argv[1:] if args is None else args)
    use_cache = compile_cache and NO_COMPILE_CACHE not in argv
    if compile_cache:
        argv = [a for a in argv if a != NO_COMPILE_CACHE]
    if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv = [default, *argv]
    cfg = tyro.extras.overridable_config_cli(dict(presets), prog=_prog(),
                                             description=description + (CACHE_HELP if compile_cache else ""),
                                             args=argv)
    if use_cache:
        enable_compilation_cache()
    from experiments import tracking  # lazily: results itself needs no JAX
    if isinstance(cfg, tracking.OptimiserFields):
        tracking.init_distributed(cfg)
    return cfg


NO_COMPILE_CACHE = "--no-compile-cache"
CACHE_HELP = ("\n\nCompiled XLA programs are kept in JAX's persistent compilation cache "
              "(PREDICTIVE_SENSING_CACHE/jax, default ~/.cache/predictive-sensing/jax), so a second "
              f"process skips compilation; {NO_COMPILE_CACHE} (before or after the preset) turns it off.")


def enable_compilation_cache(folder: str | os.PathLike | None = None) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache in `folder` (default `cache_root()/jax`).

    A CLI calls this once at start-up; the libraries never do (importing them changes no global
    JAX setting). Every compiled program is kept, however short its compilation, because the
    GP fit and the trackers compile many small ones whose sum is the cold-start cost.
    """
    import jax

    path = pathlib.Path(folder) if folder is not None else cache_root() / "jax"
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def is_writer() -> bool:
    """True in the process that writes results: process 0 of a multi-host run (every process
    computes the same results), the only process otherwise."""
    jax = sys.modules.get("jax")
    return jax is None or jax.process_index() == 0


def _prog() -> str:
    """`python -m experiments.x` for the running experiment module (not its file path)."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    name = spec.name if spec is not None and spec.name else pathlib.Path(sys.argv[0]).stem
    return f"python -m {name}"
