"""Fixtures shared by the test modules, and strict JAX for the whole session.

Strict JAX: implicit rank promotion raises and dtype promotion is strict, here and in every
subprocess the tests start (the settings travel as environment variables), so a broadcast or a
promotion the code did not spell out fails a test instead of passing silently. The library
lets optax's updates run under standard promotion (optax mixes float decays with int32 step
counts); everything else is explicit.
"""
import os

os.environ["JAX_NUMPY_RANK_PROMOTION"] = "raise"
os.environ["JAX_NUMPY_DTYPE_PROMOTION"] = "strict"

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


# ----------------------------------------------------------------------------- slow tests, faults
def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true",
                     help="also run the tests marked slow (end-to-end kill and CLI runs)")
    parser.addoption("--fault-report", metavar="PATH",
                     help="write the fault ledger (every bad input or fault, by outcome) as JSON")


def pytest_collection_modifyitems(config, items):
    """Tests marked slow are skipped unless --slow is given or -m selects them."""
    if config.getoption("--slow") or "slow" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="slow: run with --slow (or -m slow)")
    for item in items:
        if "slow" in item.keywords:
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
