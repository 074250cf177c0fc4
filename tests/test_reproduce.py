"""experiments.reproduce: the comparison of a fresh run's metrics with the committed ones."""
import copy
import json
import math
import pathlib

import pytest

from experiments import reproduce

RECORD = {"experiment": "x", "preset": "quick", "command": "python -m experiments.x",
          "runtime_s": 12.0, "seeds": [0, 1],
          "curves": {"d/GRU": {"f1_mean": [0.9, None], "f1_std": [0.1, 0.2],
                               "blanked": [False, True]},
                     "d/last_observed": {"f1_mean": [0.5, 0.4], "f1_std": [0.0, 0.1],
                                         "blanked": [False, True]}},
          "tables": {"steps_run": {"GRU": 700}, "timing_ms": {"GRU": {"step_ms": 3.0}},
                     "beats": {"GRU": True}}}


def test_identical_records_reproduce_and_costs_are_not_compared():
    fresh = copy.deepcopy(RECORD)
    fresh["runtime_s"], fresh["tables"]["timing_ms"]["GRU"]["step_ms"] = 99.0, 7.0
    fresh["command"] = "python -m experiments.x quick --out /tmp"
    assert reproduce.compare(RECORD, fresh) == []


@pytest.mark.parametrize("path,value,named", [
    (("curves", "d/GRU", "f1_mean", 0), 0.9 + 0.03, "curves/d/GRU/f1_mean/0"),
    (("curves", "d/last_observed", "f1_mean", 1), 0.4 + 1e-3, "curves/d/last_observed/f1_mean/1"),
    (("tables", "steps_run", "GRU"), 699, "tables/steps_run/GRU"),
    (("tables", "beats", "GRU"), False, "tables/beats/GRU"),
    (("curves", "d/GRU", "f1_mean", 1), 0.5, "curves/d/GRU/f1_mean/1"),
])
def test_a_difference_beyond_tolerance_is_named(path, value, named):
    fresh = copy.deepcopy(RECORD)
    node = fresh
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    problems = reproduce.compare(RECORD, fresh)
    assert len(problems) == 1 and problems[0].startswith(named + ":")


def test_within_tolerance_and_missing_metrics():
    fresh = copy.deepcopy(RECORD)
    fresh["curves"]["d/GRU"]["f1_mean"][0] = 0.9 + 0.019  # trained-model F1: 0.02
    assert reproduce.compare(RECORD, fresh) == []
    del fresh["curves"]["d/last_observed"]
    problems = reproduce.compare(RECORD, fresh)
    assert problems and all("only in the committed run" in p for p in problems)


@pytest.mark.experiment
def test_moving_sensor_smoke_reproduces_its_reference(tmp_path, smoke_ckpt_root):
    """The smoke preset, rerun here, matches the reference committed under tests/."""
    from experiments import moving_sensor

    _, cfg = moving_sensor.PRESETS["smoke"]
    cfg = cfg.__class__(**{**cfg.__dict__, "out": str(tmp_path / "r"),
                           "ckpt_root": str(smoke_ckpt_root)})
    fresh = moving_sensor.main(cfg)
    reference = pathlib.Path(__file__).parent / "smoke_reference" / "moving_sensor.json"
    assert reproduce.compare(json.loads(reference.read_text()), fresh) == []


def test_a_used_scratch_folder_is_refused(tmp_path, capsys):
    (tmp_path / "moving_sensor" / "checkpoints").mkdir(parents=True)
    with pytest.raises(SystemExit):
        reproduce.main(["moving_sensor", "--scratch", str(tmp_path)])
    err = capsys.readouterr().err
    assert f"--scratch: {tmp_path / 'moving_sensor'} is not empty" in err


@pytest.mark.parametrize("experiment, has_ckpt_root", [("localisation", False),
                                                        ("planning", True)])
def test_rerun_passes_only_the_experiments_flags_and_a_scratch_cache(
        tmp_path, monkeypatch, experiment, has_ckpt_root):
    seen = {}
    monkeypatch.setattr(reproduce.subprocess, "run",
                        lambda cmd, **kw: seen.update(cmd=cmd, env=kw["env"]))
    out = reproduce.rerun(experiment, "quick", tmp_path)
    assert out == tmp_path / "results" / experiment / "quick" / "metrics.json"
    assert seen["cmd"][1:5] == ["-m", f"experiments.{experiment}", "quick", "--out"]
    assert ("--ckpt-root" in seen["cmd"]) == has_ckpt_root
    assert seen["env"]["PREDICTIVE_SENSING_CACHE"] == str(tmp_path / "cache")


def test_machine_measurements_are_told_apart_by_whole_words_of_the_name():
    """Times, speeds and their ratios are not compared; a metric whose name only contains such
    letters (`f1_std`, `RNN48_split`, `calibration`, `current_scan`) is."""
    for path in ("runtime_s", "training/x/runs/0/train_wall_s", "tables/timing/a/step_ms",
                 "tables/vs_pytorch/gru3vo_45_b1/speedup_vs_compiled",
                 "tables/flop_floor/gru3vo_45_b1/fraction", "tables/paper_memory/x/peak_rss_mb",
                 "info/models/VO/runs/0/best_step"):
        assert reproduce.tolerance(path) == math.inf, path
    for path, tol in (("curves/intel/GRU3_VO/f1_std/3", 0.02),
                      ("curves/intersection/RNN48_split/f1_mean/0", 0.02),
                      ("tables/calibration/single/ece", 0.02),
                      ("episodes/current_scan/0/collided", 0.02),
                      ("curves/intel/last_observed/f1_std/3", 1e-4)):
        assert reproduce.tolerance(path) == tol, path


def test_a_trained_model_minus_a_baseline_gets_the_trained_tolerance():
    assert reproduce.tolerance("tables/vo_minus/intel/last_observed/h4_mean") == 0.02
    assert reproduce.tolerance("tables/blanked_mean_f1/intel/last_observed") == 1e-4
