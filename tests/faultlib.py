"""The fault ledger of tests/test_faults.py and tests/test_fuzz.py, and their tiny training problem.

Every bad input or injected fault is recorded once its check has passed, under one outcome:
'error' (a clear error naming the argument, flag or file), 'handled' (a fallback, a warning, or
a correct result) or 'survived' (a kill or corruption after which the run resumed bit-identical,
nothing lost). `tests/conftest.py` prints the counts and writes them with --fault-report;
`python -m experiments.faults` runs the suite and reports them.
"""
from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

OUTCOMES = {"error": "clear error naming the argument, flag or file",
            "handled": "handled: fallback, warning or correct result",
            "survived": "fault survived, resumed bit-identical (nothing lost)"}
LEDGER: list[dict] = []
# Errors a user can act on; anything else (KeyError, JSONDecodeError, a tensorstore or XLA
# error) counts as a crash inside a library even when its text happens to match.
CLEAR = (ValueError, TypeError, FloatingPointError, FileNotFoundError, NotADirectoryError,
         ImportError)


def record(outcome: str, area: str, case: str) -> None:
    assert outcome in OUTCOMES, outcome
    LEDGER.append({"outcome": outcome, "area": area, "case": case})


def expect_error(area: str, case: str, fn, *args, exc=CLEAR, names=(), match=None, **kwargs):
    """Calls `fn`, which must raise `exc` with a message holding every string of `names` (the
    argument, flag or file) and matching `match`; records the case; returns the exception."""
    with pytest.raises(exc) as info:
        fn(*args, **kwargs)
    message = str(info.value)
    for name in names:
        assert name in message, f"{case}: {name!r} not named in {message!r}"
    if match is not None:
        assert re.search(match, message), f"{case}: {match!r} not in {message!r}"
    assert type(info.value).__module__.split(".")[0] not in ("json", "jaxlib", "tensorstore",
                                                            "orbax"), message
    record("error", area, case)
    return info.value


# ----------------------------------------------------------------------------- tiny problem
W_TRUE = np.array([1.0, -2.0, 0.5], np.float32)


def make_data(n_train=64, n_val=16, seed=0):
    """`make_batch` of y = x . W_TRUE."""
    rng = np.random.default_rng(seed)
    data = {"train": rng.normal(size=(n_train, 3)).astype(np.float32),
            "val": rng.normal(size=(n_val, 3)).astype(np.float32)}

    def make_batch(split, indices):
        x = data[split][indices]
        return {"x": x, "y": (x @ W_TRUE).astype(np.float32)}

    return make_batch


def loss_fn(params, batch, key):
    """Squared error plus key-driven noise; `pad` (random, untrained) makes the checkpoint's
    arrays large enough to sit in a raw data file, where a flipped byte changes values."""
    pred = batch["x"] @ params["w"] + params["b"]
    err = pred + 1e-3 * jax.random.normal(key, pred.shape) - batch["y"]
    return jnp.mean(err ** 2) + 0.0 * jnp.sum(params["pad"]), {}


def init_params():
    pad = np.random.default_rng(1).normal(size=4096).astype(np.float32)
    return {"w": jnp.zeros(3, jnp.float32), "b": jnp.zeros((), jnp.float32),
            "pad": jnp.asarray(pad)}


def train_config(**changes):
    from dtrack import train
    base = dict(steps=60, batch_size=8, learning_rate=0.1, eval_every=10, patience=None,
                ckpt_every=20, log_every=5, seed=0)
    return train.TrainConfig(**{**base, **changes})


def fit(ckpt_dir=None, fingerprint=None, **changes):
    from dtrack import train
    return train.fit(init_params(), loss_fn, make_data(), 64, 16, train_config(**changes),
                     ckpt_dir=ckpt_dir, progress=False, fingerprint=fingerprint)


def trees_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb)
            and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))
