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
