"""Jitted functions that count their traces: a trace is a compilation, so a caller (or a test)
can check that new values of the same shapes reuse the compiled program, through a public count
rather than JAX's private caches."""
from __future__ import annotations

import functools
from typing import Callable

import jax


class CountingJit:
    """`jax.jit(fn, **jit_kwargs)` that counts how often JAX traces `fn`, i.e. compiles it."""

    def __init__(self, fn: Callable, **jit_kwargs):
        self.traces = 0
        functools.update_wrapper(self, fn)

        def traced(*args, **kwargs):
            self.traces += 1
            return fn(*args, **kwargs)

        self._jitted = jax.jit(traced, **jit_kwargs)

    def __call__(self, *args, **kwargs):
        return self._jitted(*args, **kwargs)


__all__ = ["CountingJit"]
