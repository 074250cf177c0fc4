"""experiments.keep_freed_memory: a large XLA temporary is not faulted in afresh on every call."""
import json
import os
import platform
import subprocess
import sys
import textwrap

import pytest

import experiments

PAGES = 4096 * 4096 * 4 // 4096  # the 64 MiB temporary of each call, in 4 KiB pages

# sys.argv[0] is "-m" while `python -m experiments.<name>` imports the package. Some calls still
# fault: an aligned request does not always fit a freed block (mostly the first few, until the
# heap holds a few of them), so the check reads the calls after the tenth, as a whole.
CHILD = textwrap.dedent("""
    import json, resource, sys
    sys.argv[:1] = [sys.argv[1]]
    import experiments
    import jax, jax.numpy as jnp
    # The outer product is a 64 MiB temporary feeding the matrix-vector product (above
    # glibc's largest mmap threshold, 32 MiB).
    f = jax.jit(lambda a, c: jnp.sin(jnp.outer(a, a)) @ c)
    a = jnp.linspace(0.0, 1.0, 4096, dtype=jnp.float32)
    faults = []
    for _ in range(30):
        r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        f(a, a).block_until_ready()
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
    print(json.dumps({"kept": experiments.KEPT, "faults": faults[10:]}))
""")


def _child(argv0: str, **env) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, argv0], check=True, capture_output=True,
                         text=True, env={**os.environ, **env})
    return json.loads(out.stdout.strip().splitlines()[-1])


pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")


def _faults_per_page_or_skip(record: dict) -> None:
    """glibc's default maps a fresh block per call; where the kernel backs it otherwise (for
    example transparent huge pages always on), there are no per-page faults to spare."""
    if min(record["faults"]) < PAGES // 2:
        pytest.skip(f"{min(record['faults'])} faults per call under glibc's default here")


def test_a_cli_process_reuses_the_freed_temporary_and_a_plain_import_does_not():
    cli, plain = _child("-m"), _child("-c")
    assert cli["kept"] is True and plain["kept"] is False
    _faults_per_page_or_skip(plain)
    # A freed block is reused, its pages still mapped: most calls fault nothing.
    assert sorted(cli["faults"])[len(cli["faults"]) // 2] <= PAGES // 50
    assert sum(cli["faults"]) <= 0.5 * sum(plain["faults"])


def test_off_switch_leaves_glibc_as_it_is():
    off, plain = _child("-m", **{experiments.OFF_SWITCH: "0"}), _child("-c")
    _faults_per_page_or_skip(plain)
    assert off["kept"] is False and min(off["faults"]) >= PAGES // 2
