"""Data-parallel `fit`: two devices, and two processes of two devices each, train the tiny
regression of tests/distributed_child.py to the params and history of one device (to float
rounding: the gradient reductions differ), record their device count with the checkpoints, and
a one-device process resumes their checkpoints with a warning naming both counts.

The devices and processes are children: the CPU device count must be set before jax starts.
"""
import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

import distributed_child as child
from dtrack.checkpoints import CheckpointWarning

# orbax's restore leaves asyncio callbacks behind; they are harmless.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
ROOT = pathlib.Path(__file__).resolve().parents[1]
CHILD = ROOT / "tests" / "distributed_child.py"
RTOL = 1e-5
ENV_DROPPED = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "XLA_FLAGS",
               "JAX_NUM_CPU_DEVICES")


def child_env(devices: int | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ENV_DROPPED}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}")
    if devices:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def start(args, devices=None):
    return subprocess.Popen([sys.executable, str(CHILD), *map(str, args)], cwd=ROOT,
                            env=child_env(devices), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(proc, timeout=180):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    assert proc.returncode == 0, f"child failed ({proc.returncode}):\n{err[-4000:]}"


def load(path):
    arrays = dict(np.load(f"{path}.npz"))
    meta = json.loads(pathlib.Path(f"{path}.json").read_text())
    return arrays, meta


def record_of(ckpt: pathlib.Path, step: int) -> dict:
    """The JSON record `dtrack.checkpoints` stored with step `step`."""
    files = [p for p in (ckpt / str(step) / "record").rglob("*") if p.is_file()]
    records = [json.loads(p.read_text()) for p in files if p.read_text().lstrip().startswith("{")]
    assert len(records) == 1, files
    return records[0]


def assert_matches(arrays, result):
    """Params and history of a child's run agree with `result`'s to RTOL."""
    for name, value in result.params.items():
        np.testing.assert_allclose(arrays[f"params/{name}"], np.asarray(value), rtol=RTOL,
                                   atol=1e-7, err_msg=name)
    for key, value in result.history.items():
        if key.endswith("_step"):
            np.testing.assert_array_equal(arrays[f"history/{key}"], value, err_msg=key)
        else:
            np.testing.assert_allclose(arrays[f"history/{key}"], value, rtol=RTOL, err_msg=key)


@pytest.fixture(scope="module")
def reference():
    """The 12-step run on one device of this process."""
    result = child.run(devices=jax.devices()[:1])
    assert result.n_devices == 1 and result.steps_run == 12
    assert result.history["val/loss"][-1] < 0.5 * result.history["val/loss"][0]  # it learns
    return result


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_devices_match_one_device_and_resume_on_one(reference, tmp_path):
    out, ckpt = tmp_path / "two", tmp_path / "ckpt"
    finish(start(["single", out, ckpt], devices=2))
    arrays, meta = load(out)
    assert meta["devices"] == 2 and meta["n_devices"] == 2 and meta["steps_run"] == 12
    assert "batch_size" in meta["batch_error"] and "device count (2)" in meta["batch_error"]
    assert "batch_size=3" in meta["batch_error"]
    assert_matches(arrays, reference)
    record = record_of(ckpt, 6)
    assert record["n_devices"] == 2 and record["n_processes"] == 1
    assert "n_devices" not in record["run"]  # not part of the run's identity
    with pytest.warns(CheckpointWarning, match=r"step 6 .* on 2 device\(s\), this run has 1"):
        resumed = child.run(ckpt_dir=ckpt, devices=jax.devices()[:1])
    assert resumed.resumed_from == 6 and resumed.steps_run == 12 and resumed.n_devices == 1
    assert_matches({**{f"params/{k}": np.asarray(v) for k, v in resumed.params.items()},
                    **{f"history/{k}": v for k, v in resumed.history.items()}}, reference)


def test_two_processes_of_two_devices_train_in_step(reference, tmp_path):
    ckpt, port = tmp_path / "ckpt", free_port()
    procs = [start(["multi", tmp_path / f"p{k}", ckpt, "--coordinator", f"127.0.0.1:{port}",
                    "--num-processes", 2, "--process-id", k, "--devices", 2]) for k in (0, 1)]
    for proc in procs:
        finish(proc)
    (a, meta_a), (b, meta_b) = load(tmp_path / "p0"), load(tmp_path / "p1")
    assert [meta_a["process_index"], meta_b["process_index"]] == [0, 1]
    for meta in (meta_a, meta_b):
        assert meta["process_count"] == 2 and meta["local_devices"] == 2
        assert meta["n_devices"] == 4 and meta["steps_run"] == 12
    for key in a:  # in step: the same params and history in both processes, bit for bit
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert_matches(a, reference)
    assert sorted(int(p.name) for p in ckpt.iterdir() if p.name.isdigit()) == [6, 12]
    record = record_of(ckpt, 12)
    assert record["n_devices"] == 4 and record["n_processes"] == 2
    # One device restores the last step (nothing left to train) to the processes' params.
    with pytest.warns(CheckpointWarning, match=r"on 4 device\(s\), this run has 1"):
        again = child.run(ckpt_dir=ckpt, devices=jax.devices()[:1])
    assert again.resumed_from == 12 and again.traces["train_step"] == 0
    for name, value in again.params.items():
        np.testing.assert_array_equal(np.asarray(value), a[f"params/{name}"], err_msg=name)

