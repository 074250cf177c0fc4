"""Check that committed results reproduce: rerun an experiment's preset from scratch (a fresh
process, an empty checkpoint folder, a scratch results folder) and compare its metrics.json with
the committed one, metric by metric, within stated tolerances.

    python -m experiments.reproduce moving_sensor                 # quick, against results/
    python -m experiments.reproduce static_intersection road_layout --preset quick
    python -m experiments.reproduce moving_sensor --fresh /tmp/x/moving_sensor/quick/metrics.json

Tolerances (`TOLERANCES`): counts and flags must match exactly; F1, IoU and losses within an
absolute tolerance that covers XLA's float rounding on other CPUs (training amplifies it, so
trained-model metrics get more room than model-free ones); wall times, run costs, versions and
paths are not compared. Exits 1 and names every metric outside its tolerance.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import os
import pathlib
import re
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

MACHINE_WORDS = ("s", "ms", "mb", "wall", "seconds", "timing", "timings", "speedup", "speedups",
                 "ratio", "fraction", "compile", "compiled", "spread", "faults", "cpu",
                 "breakdown", "gflops", "peak")
"""Words of a metric's name that mark a measurement of the machine (times, speeds, memory, their
ratios), matched as whole words of the path split at `/` and `_` (`train_wall_s`, `step_ms`,
`speedup_vs_compiled`), so that `f1_std`, `RNN48_split` or `calibration` are not taken for one."""

# (pattern on the metric's path, absolute tolerance); the first match wins.
TOLERANCES: list[tuple[str, float]] = [
    (r"(^|/)(runtime_s|command|package_version|config|commands|runtimes_s)(/|$)", math.inf),
    (rf"(^|[/_])({'|'.join(MACHINE_WORDS)})([/_]|$)", math.inf),
    (r"(^|/)vo_minus(/|$)", 0.02),  # a trained model's F1 minus a baseline's: trained
    (r"(^|/)(last_observed|last_observed_warped|model_free_tracker)(/|$)", 1e-4),
    # per-run summaries: steps and losses of the trajectory
    (r"(^|/)(training|runs)/", math.inf),
    (r".", 0.02),
]
"""Absolute tolerance per metric path; F1 of a retrained model within 0.02 by default."""


def flatten(value, prefix: str = "") -> dict[str, object]:
    """Leaves of a JSON value by slash-separated path (list items by index)."""
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}{k}/"))
        return out
    if isinstance(value, list):
        out = {}
        for i, v in enumerate(value):
            out.update(flatten(v, f"{prefix}{i}/"))
        return out
    return {prefix.rstrip("/"): value}


def tolerance(path: str) -> float:
    for pattern, tol in TOLERANCES:
        if re.search(pattern, path):
            return tol
    return 0.0


def compare(committed: dict, fresh: dict) -> list[str]:
    """Differences beyond tolerance between two metrics records, one line each; [] if none.
    Integers and booleans compare exactly, floats within `tolerance(path)`, NaN (null) equals
    NaN, strings exactly unless their tolerance is infinite; a metric on one side only counts."""
    a, b = flatten(committed), flatten(fresh)
    problems = []
    for path in sorted(set(a) | set(b)):
        tol = tolerance(path)
        if math.isinf(tol):
            continue
        if path not in a or path not in b:
            problems.append(f"{path}: only in the {'fresh' if path in b else 'committed'} run")
            continue
        x, y = a[path], b[path]
        if isinstance(x, bool) or isinstance(y, bool) or isinstance(x, str) or x is None:
            if x != y:
                problems.append(f"{path}: committed {x!r}, fresh {y!r}")
        elif isinstance(x, int) and isinstance(y, int):
            if x != y:
                problems.append(f"{path}: committed {x}, fresh {y} (counts match exactly)")
        elif isinstance(x, (int, float)) and isinstance(y, (int, float)):
            if abs(float(x) - float(y)) > tol:
                problems.append(f"{path}: committed {x:.6g}, fresh {y:.6g} "
                                f"(|diff| {abs(float(x) - float(y)):.3g} > {tol:g})")
        elif x != y:
            problems.append(f"{path}: committed {x!r}, fresh {y!r}")
    return problems


def rerun(experiment: str, preset: str, scratch: pathlib.Path) -> pathlib.Path:
    """Run `python -m experiments.<experiment> <preset>` into `scratch`; its metrics.json.

    Results, checkpoints (where the experiment has `--ckpt-root`) and every cache the run
    reads (`PREDICTIVE_SENSING_CACHE`: renders, map extracts, traffic, compiled programs) live in
    `scratch`, so nothing from an earlier run on this machine is reused."""
    cmd = [sys.executable, "-m", f"experiments.{experiment}", preset, "--out",
           str(scratch / "results")]
    fields = {f.name for f in dataclasses.fields(
        importlib.import_module(f"experiments.{experiment}").Config)}
    if "ckpt_root" in fields:
        cmd += ["--ckpt-root", str(scratch / "checkpoints")]
    env = {**os.environ, "PREDICTIVE_SENSING_CACHE": str(scratch / "cache")}
    print("running:", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True, env=env)
    return scratch / "results" / experiment / preset / "metrics.json"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.reproduce",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("experiments", nargs="+", help="experiment modules, e.g. moving_sensor")
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--results", default=str(ROOT / "results"),
                        help="folder of the committed results")
    parser.add_argument("--fresh", default=None,
                        help="compare this metrics.json instead of rerunning (one experiment)")
    parser.add_argument("--scratch", default=None, help="scratch folder (default: a temp dir)")
    args = parser.parse_args(argv)
    if args.scratch and not args.fresh:  # a reproduction starts from empty folders
        for experiment in args.experiments:
            used = pathlib.Path(args.scratch) / experiment
            if used.exists() and any(used.iterdir()):
                parser.error(f"--scratch: {used} is not empty, so its checkpoints would be "
                             f"restored instead of trained; give a new folder or remove it")
    failed = False
    for experiment in args.experiments:
        committed_path = pathlib.Path(args.results) / experiment / args.preset / "metrics.json"
        if not committed_path.exists():
            parser.error(f"no committed results at {committed_path}")
        if args.fresh:
            fresh_path = pathlib.Path(args.fresh)
        else:
            scratch = pathlib.Path(args.scratch or tempfile.mkdtemp(prefix="reproduce_"))
            fresh_path = rerun(experiment, args.preset, scratch / experiment)
        problems = compare(json.loads(committed_path.read_text()),
                           json.loads(fresh_path.read_text()))
        print(f"{experiment}/{args.preset}: "
              + ("reproduced" if not problems else f"{len(problems)} metrics differ"))
        for line in problems:
            print("  " + line)
        failed |= bool(problems)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
