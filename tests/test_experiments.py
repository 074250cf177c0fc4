"""End-to-end smoke runs of the experiment CLIs: the results format of docs/results_format.md."""
import dataclasses
import json

import numpy as np
import pytest

from dtrack import bundle
from experiments import moving_sensor, results, tracking


@pytest.mark.experiment
def test_moving_sensor_smoke_writes_spec_results(tmp_path, smoke_ckpt_root):
    _, cfg = moving_sensor.PRESETS["smoke"]
    cfg = cfg.__class__(**{**cfg.__dict__, "out": str(tmp_path / "r"),
                           "ckpt_root": str(smoke_ckpt_root)})
    record = moving_sensor.main(cfg)
    on_disk = json.loads((tmp_path / "r/moving_sensor/smoke/metrics.json").read_text())
    assert on_disk == record
    for key in ("experiment", "preset", "command", "seeds", "runtime_s", "package_version",
                "curves", "tables"):
        assert key in record
    assert record["experiment"] == "moving_sensor" and record["preset"] == "smoke"
    names = {f"dataset{d}/{m}" for d in (1, 2) for m in ("GRU3_VO", "GRU3_no_VO",
                                                         *moving_sensor.BASELINES)}
    assert set(record["curves"]) == names
    # Model-free and independent of training: in a static world (Dataset 1) the memory kept in
    # the current frame by the ego-motion beats the memory that stays put while the sensor moves.
    blanked = record["tables"]["blanked_mean_f1"]["dataset1"]
    assert blanked["last_observed_warped"] > blanked["last_observed"] + 0.2
    for c in record["curves"].values():
        assert len(c["f1_mean"]) == len(c["f1_std"]) == len(c["blanked"]) == cfg.seq_len
        assert c["blanked"] == [t >= cfg.shown for t in range(cfg.seq_len)]
        assert all(0.0 <= v <= 1.0 for v in c["f1_mean"])
    for name, c in record["curves"].items():
        dataset, model = name.split("/")
        mean_blanked = np.mean([v for v, b in zip(c["f1_mean"], c["blanked"]) if b])
        table = record["tables"]["blanked_mean_f1"][dataset][model]
        assert table == pytest.approx(mean_blanked, abs=1e-6)
    pngs = sorted(p.name for p in (tmp_path / "r/moving_sensor/smoke").glob("*.png"))
    assert pngs == ["f1_dataset1.png", "f1_dataset2.png", "sequence_dataset1_0.png",
                    "sequence_dataset2_0.png"]
    # One bundle per trained tracker, with the data spec and schedule it trained on.
    folder = tracking.bundle_dir(smoke_ckpt_root, "moving_sensor", "smoke")
    assert sorted(p.name for p in folder.iterdir()) == [
        f"dataset{d}_{m}" for d in (1, 2) for m in ("GRU3_VO", "GRU3_no_VO")]
    found = bundle.load(folder / "dataset2_GRU3_VO")
    assert found.cfg == moving_sensor.tracker_config(cfg, "GRU3_VO", 2)
    assert found.provenance["data"] == moving_sensor.data_spec(cfg, 2)
    assert found.provenance["shown"] == [t < cfg.shown for t in range(cfg.seq_len)]
    assert found.provenance["steps_run"] == record["training"]["dataset2/GRU3_VO"]["runs"][0][
        "steps_run"]


def test_non_finite_values_are_written_as_json_null(tmp_path):
    path = results.write_metrics(tmp_path, experiment="x", preset="p", seeds=[0], runtime_s=1.0,
                                 curves={"a/b": results.curve([0.5, np.nan], [0.1, 0.2],
                                                              [False, True])})
    rec = json.loads(path.read_text())
    assert rec["curves"]["a/b"]["f1_mean"] == [0.5, None]  # NaN is not valid JSON


def test_a_config_with_path_fields_is_written_as_strings(tmp_path):
    """Path fields (planning's --render-cache, as tyro parses it) go to JSON as their text."""
    from experiments import planning
    _, cfg = planning.PRESETS["quick"]
    cfg = dataclasses.replace(cfg, render_cache=tmp_path / "renders")
    path = results.write_metrics(tmp_path, experiment="x", preset="p", seeds=[0], runtime_s=1.0,
                                 config=cfg)
    assert json.loads(path.read_text())["config"]["render_cache"] == str(tmp_path / "renders")


@pytest.mark.parametrize("args,match", [
    (["smoke", "--steps", "0"], "--steps must be >= 1, got 0"),
    (["smoke", "--shown", "30"], r"--shown must be in \[1, seq_len - 1\]"),
    (["smoke", "--kernel", "4"], "--kernel must be odd, got 4"),
    (["smoke", "--models", "GRU3_VO", "NOPE"], "--models has unknown names"),
])
def test_cli_rejects_bad_values(args, match, capsys):
    with pytest.raises(SystemExit) as exit_info:
        results.preset_cli(moving_sensor.PRESETS, "quick", "doc", args=args)
    assert exit_info.value.code == 2
    import re
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert re.search(match, err), err


def test_cli_default_preset_is_quick():
    cfg = results.preset_cli(moving_sensor.PRESETS, "quick", "doc",
                             args=["--steps", "7", "--no-compile-cache"])
    assert cfg.preset == "quick" and cfg.steps == 7 and cfg.features == 8


def test_cli_enables_the_compilation_cache_and_importing_the_libraries_does_not(tmp_path):
    """The CLIs turn on JAX's persistent compilation cache in PREDICTIVE_SENSING_CACHE/jax
    (off with --no-compile-cache); importing dtrack, gpenv, sims or planner changes no setting."""
    import subprocess
    import sys
    code = ("import sys, jax, dtrack, gpenv, sims, planner\n"
            "from experiments import results, moving_sensor\n"
            "before = jax.config.jax_compilation_cache_dir\n"
            "results.preset_cli(moving_sensor.PRESETS, 'quick', 'doc', args=sys.argv[1:])\n"
            "print(before, jax.config.jax_compilation_cache_dir)")
    env = {k: v for k, v in __import__("os").environ.items()
           if k != "JAX_COMPILATION_CACHE_DIR"}  # the test session's own cache (conftest.py)
    env["PREDICTIVE_SENSING_CACHE"] = str(tmp_path)
    outs = [subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                           check=True, env=env).stdout.split()
            for args in ([], ["smoke", "--no-compile-cache"])]
    assert outs[0] == ["None", str(tmp_path / "jax")]
    assert outs[1] == ["None", "None"]


