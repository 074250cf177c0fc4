"""Fixtures shared by the test modules, strict JAX and one compilation cache for the session.

Strict JAX: implicit rank promotion raises and dtype promotion is strict, here and in every
subprocess the tests start (the settings travel as environment variables), so a broadcast or a
promotion the code did not spell out fails a test instead of passing silently. The library
lets optax's updates run under standard promotion (optax mixes float decays with int32 step
counts); everything else is explicit.

Compilation cache: the suite is bound by XLA compilation, and the workers and the CLI
subprocesses compile many of the same programs (the smoke trackers, the simulators). Every
process of the session shares JAX's persistent compilation cache in
`PREDICTIVE_SENSING_TEST_CACHE` (default `~/.cache/predictive-sensing/jax-tests`, apart from
the CLIs' own cache). A cached program is the compiled program, so no value changes.

Compilation speed: the default suite compiles with LLVM at optimisation level 1
(`--xla_backend_optimization_level=1` in `XLA_FLAGS`, for the workers and their subprocesses),
which compiles about a third faster than the default level 2. Values then differ from level 2
by float rounding (up to about 1e-10 on the tests' gradients), inside every test's tolerance.
The experiment tier (`-m experiment`, `--slow`) compares smoke runs with committed reference
metrics, so it keeps the default level; so does an `XLA_FLAGS` that sets the level itself.

Scheduling: the test files run one per worker at a time (`--dist loadgroup`, one group per
file), except the files whose experiment smoke runs share trained trackers through
`smoke_ckpt_root`: they form one group, so they run on one worker and restore each other's
checkpoints instead of training them again.
"""
import os
import pathlib

os.environ["JAX_NUMPY_RANK_PROMOTION"] = "raise"
os.environ["JAX_NUMPY_DTYPE_PROMOTION"] = "strict"
_CACHE = pathlib.Path(os.environ.get("PREDICTIVE_SENSING_TEST_CACHE",
                                     "~/.cache/predictive-sensing/jax-tests")).expanduser()
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

import jax  # noqa: E402  (after the environment, which jax reads on import)
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def smoke_ckpt_root(tmp_path_factory):
    """One checkpoint root for every experiment smoke run of the session.

    The semantics smoke run reads the static_intersection and moving_sensor smoke trackers
    (GRU3DilConvBias_16, Dataset 2 GRU3_VO); with one root, whichever smoke run comes second
    restores them instead of training them again. Checkpoints are keyed by their run settings
    (dtrack.train refuses a mismatched one), so sharing changes no result."""
    return tmp_path_factory.mktemp("smoke_ckpt")


_FAST_COMPILE = "--xla_backend_optimization_level=1"


def pytest_configure(config):
    # Before any test creates JAX's backend, which reads XLA_FLAGS (importing jax does not).
    flags = os.environ.get("XLA_FLAGS", "")
    expression = config.getoption("-m") or ""
    if (config.getoption("--slow") or "experiment" in expression
            or "xla_backend_optimization_level" in flags):
        return
    os.environ["XLA_FLAGS"] = f"{flags} {_FAST_COMPILE}".strip()


# ----------------------------------------------------------------------------- slow tests, faults
def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true",
                     help="also run the tests marked slow or experiment (end-to-end kill, CLI "
                          "and experiment smoke runs)")
    parser.addoption("--fault-report", metavar="PATH",
                     help="write the fault ledger (every bad input or fault, by outcome) as JSON")


# Files whose smoke runs train or restore the same smoke trackers (see smoke_ckpt_root), in the
# order they run: the trainers of the junction and moving-sensor trackers before their readers.
SHARED_TRACKERS = ("test_static_intersection.py", "test_experiments.py", "test_reproduce.py",
                   "test_recorded.py", "test_semantics_experiment.py")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Groups for `--dist loadgroup` (one per file, one for SHARED_TRACKERS, in its order);
    tests marked slow or experiment are skipped unless --slow is given or -m names the mark."""
    rank = {name: i for i, name in enumerate(SHARED_TRACKERS)}
    shared = sorted((it for it in items if it.path.name in rank),
                    key=lambda it: rank[it.path.name])  # stable: file order kept within
    slots = iter(shared)
    items[:] = [next(slots) if it.path.name in rank else it for it in items]
    for item in items:
        name = item.path.name
        group = "shared_trackers" if name in SHARED_TRACKERS else name
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(group))
    if config.getoption("--slow"):
        return
    expression = config.getoption("-m") or ""
    for mark in ("slow", "experiment"):
        if mark in expression:
            continue
        skip = pytest.mark.skip(reason=f"{mark}: run with -m {mark} (or --slow)")
        for item in items:
            if mark in item.keywords:
                item.add_marker(skip)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    import collections
    import json

    import faultlib

    if not faultlib.LEDGER:
        return
    counts = collections.Counter(c["outcome"] for c in faultlib.LEDGER)
    failed = len(terminalreporter.stats.get("failed", [])) + len(
        terminalreporter.stats.get("error", []))
    terminalreporter.write_sep("-", "fault ledger")
    for outcome, meaning in faultlib.OUTCOMES.items():
        terminalreporter.write_line(f"{counts.get(outcome, 0):5d}  {meaning}")
    terminalreporter.write_line(f"{failed:5d}  failed tests (a silent-wrong result or a crash)")
    path = config.getoption("--fault-report")
    if path:
        by_area = collections.Counter((c["area"], c["outcome"]) for c in faultlib.LEDGER)
        report = {"counts": dict(counts), "failed_tests": failed,
                  "by_area": [{"area": a, "outcome": o, "n": n}
                              for (a, o), n in sorted(by_area.items())],
                  "cases": faultlib.LEDGER}
        with open(path, "w") as f:
            json.dump(report, f, indent=1)
