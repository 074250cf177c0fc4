"""`import dtrack` is the public API and stays a library: it loads no simulator, experiment,
localisation code or optional dependency."""
import subprocess
import sys


def test_import_dtrack_loads_no_simulator_experiment_or_rosbags():
    code = ("import sys, dtrack; print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'sims', 'experiments', 'gpenv', 'rosbags', 'planner'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_public_names_resolve():
    import dtrack
    for name in dtrack.__all__:
        assert getattr(dtrack, name) is not None, name
    assert dtrack.load_bundle is dtrack.bundle.load
    assert dtrack.ScanConfig is dtrack.scan.ScanConfig


def test_readme_robot_example_runs_on_the_shipped_bag_and_bundle():
    """The README's robot loop, executed as written from the repository root."""
    import pathlib
    import re

    import numpy as np

    root = pathlib.Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    code = re.search(r"<!-- robot-example -->\n```python\n(.*?)```", readme, re.S).group(1)
    import os
    cwd = os.getcwd()
    os.chdir(root)
    try:
        scope: dict = {}
        exec(compile(code, "README.md", "exec"), scope)
    finally:
        os.chdir(cwd)
    tracker, trained = scope["tracker"], scope["trained"]
    h, w = trained.cfg.grid_shape
    assert scope["now"].shape == (h, w)
    k = int(round(10.0 / trained.step_period))
    assert scope["ahead"].shape == (k, h, w)
    assert np.all((scope["ahead"] >= 0) & (scope["ahead"] <= 1))
    assert tracker.steps >= len(scope["log"]) // 2  # the 120 scans drove the filter
