"""The CLIs that train, evaluate and reproduce the thesis: `python -m experiments.<name>`.

Run that way, the package first has glibc keep freed memory mapped (`keep_freed_memory`), before
NumPy or JAX start a thread. An XLA:CPU program takes its temporaries as one buffer per call and
frees it after: hundreds of MB for a 100 x 100 training step. glibc serves a block that size by
a fresh `mmap` and unmaps it on free, so on every step the kernel maps and zeroes each 4 KiB page
again (the `*_page_faults` of table `vs_pytorch` in results/benchmark_tracking). With one arena,
no `mmap` and no trimming, the buffer comes from the heap and stays mapped between steps. Nothing
computed changes, only where the bytes live; the process keeps its peak memory (and a few freed
copies of its largest buffer) instead of returning it. `PREDICTIVE_SENSING_KEEP_FREED_MEMORY=0`
turns it off (docs/performance.md).
"""
import ctypes
import os
import sys

OFF_SWITCH = "PREDICTIVE_SENSING_KEEP_FREED_MEMORY"
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8  # glibc's mallopt parameters


def keep_freed_memory() -> bool:
    """glibc: one malloc arena, no `mmap`, no trimming, for this process; True where applied.

    Effective only before the process starts its second thread (NumPy's BLAS, JAX's runtime):
    a thread that already has its own arena keeps taking large blocks by `mmap`. A no-op
    returning False off Linux/glibc or with `PREDICTIVE_SENSING_KEEP_FREED_MEMORY=0`.
    """
    if os.environ.get(OFF_SWITCH, "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in
               ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1)))


KEPT = sys.argv[:1] == ["-m"] and keep_freed_memory()
"""True where `python -m experiments.<name>` (sys.argv[0] is "-m" while the module is being found)
had glibc keep freed memory."""
