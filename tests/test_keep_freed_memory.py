"""experiments.keep_freed_memory: a large XLA buffer is not faulted in afresh on every call."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

import experiments

PAGES = 16 * 2**20 * 4 // 4096  # the 64 MiB output of each call, in 4 KiB pages

# sys.argv[0] is "-m" while `python -m experiments.<name>` imports the package.
CHILD = textwrap.dedent("""
    import json, resource, sys
    sys.argv[:1] = [sys.argv[1]]
    import experiments
    import jax, jax.numpy as jnp
    f = jax.jit(lambda x: x + 1.0)
    x = jnp.zeros((16 * 2**20,), jnp.float32)  # above glibc's largest mmap threshold (32 MiB)
    f(x).block_until_ready()
    faults = []
    for _ in range(5):
        r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        y = f(x); y.block_until_ready(); del y
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
    print(json.dumps({"kept": experiments.KEPT, "faults": min(faults)}))
""")


def _child(argv0: str, **env) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, argv0], check=True, capture_output=True,
                         text=True, env={**os.environ, **env})
    return json.loads(out.stdout.strip().splitlines()[-1])


pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")


@pytest.mark.parametrize("attempt", range(3))  # the arena a thread gets is not fixed: repeat
def test_a_cli_process_reuses_the_freed_block_and_a_plain_import_does_not(attempt):
    cli, plain = _child("-m"), _child("-c")
    assert cli["kept"] is True and plain["kept"] is False
    assert plain["faults"] >= PAGES // 2  # glibc maps a fresh block per call
    assert cli["faults"] <= PAGES // 50  # the freed block is reused, its pages still mapped


def test_off_switch_leaves_glibc_as_it_is():
    off = _child("-m", **{experiments.OFF_SWITCH: "0"})
    assert off["kept"] is False and off["faults"] >= PAGES // 2
