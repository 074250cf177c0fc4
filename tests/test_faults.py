"""Faults around training: damaged checkpoints, checkpoints of other runs, divergence, bad CLI
values, and SIGKILL at seeded points (a step, a checkpoint write) with bit-identical resume.

Every case is recorded in the fault ledger (tests/faultlib.py); `python -m experiments.faults`
counts them. The end-to-end runs of the experiment CLIs are marked slow (run with --slow).
"""
import dataclasses
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import warnings

import jax
import numpy as np
import pytest

import faultlib
from faultlib import expect_error, record, trees_equal
from dtrack import checkpoints, train
from dtrack import filter as dt
from dtrack.configs import LayerSpec, with_features
from experiments import localisation, moving_sensor, results, road_layout, semantics
from experiments import static_intersection, tracking

# orbax's restore of a damaged step leaves asyncio callbacks behind; they are harmless.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
ROOT = pathlib.Path(__file__).resolve().parents[1]
CHILD = ROOT / "tests" / "fault_child.py"


@pytest.fixture(scope="module")
def straight():
    """The uninterrupted 60-step run every resumed run must equal bit for bit."""
    return faultlib.fit()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A finished run's checkpoint folder (steps 40 and 60), copied by each test."""
    path = tmp_path_factory.mktemp("saved") / "run"
    faultlib.fit(ckpt_dir=path)
    return path


def copy_of(saved, tmp_path, name="run"):
    dest = tmp_path / name
    shutil.copytree(saved, dest)
    return dest


def assert_resumed_equal(result, straight, resumed_from):
    assert result.resumed_from == resumed_from
    assert trees_equal(result.state, straight.state)
    for key in straight.history:
        np.testing.assert_array_equal(result.history[key], straight.history[key])


# ----------------------------------------------------------------------------- corruption
def _data_file(step):
    """The largest array file of the step: where the parameters' raw bytes are."""
    return max((p for p in (step / "state").rglob("*") if p.is_file()),
               key=lambda p: p.stat().st_size)


def _flip(path, at=0.5):
    data = bytearray(path.read_bytes())
    i = int(len(data) * at)
    data[i:i + 8] = bytes(b ^ 0xFF for b in data[i:i + 8])
    path.write_bytes(bytes(data))


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _empty(step):
    for child in step.iterdir():
        shutil.rmtree(child) if child.is_dir() else child.unlink()


CORRUPTIONS = {
    "8 bytes flipped in the data file": lambda s: _flip(_data_file(s)),
    "data file truncated": lambda s: _truncate(_data_file(s)),
    "garbage record": lambda s: (s / "record" / "metadata").write_text("{garbage"),
    "garbage state/_METADATA": lambda s: (s / "state" / "_METADATA").write_text("{garbage"),
    "missing manifest.ocdbt": lambda s: (s / "state" / "manifest.ocdbt").unlink(),
    "state item deleted": lambda s: shutil.rmtree(s / "state"),
    "empty step folder": _empty,
}
MORE_CORRUPTIONS = {  # slow: the same paths as above
    "record not a run record": lambda s: (s / "record" / "metadata").write_text("[1, 2]"),
    "garbage state/_sharding": lambda s: (s / "state" / "_sharding").write_text("zz"),
    "garbage array metadata": lambda s: (s / "state" / "array_metadatas" / "process_0")
    .write_text("zz"),
}
CORRUPTIONS.update(MORE_CORRUPTIONS)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow)
                                  if n in MORE_CORRUPTIONS else n for n in CORRUPTIONS])
def test_damaged_latest_step_falls_back_to_the_previous_good_one(name, saved, straight,
                                                                  tmp_path):
    run = copy_of(saved, tmp_path)
    CORRUPTIONS[name](run / "60")
    with pytest.warns(checkpoints.CheckpointWarning, match=r"damaged checkpoint .*step 60: "):
        result = faultlib.fit(ckpt_dir=run)
    assert result.damaged_checkpoints and result.damaged_checkpoints[0].startswith("60: ")
    assert (run / checkpoints.DAMAGED / "60").is_dir()  # kept for inspection, out of the way
    assert_resumed_equal(result, straight, resumed_from=40)  # steps 41-60 redone, nothing lost
    record("survived", "checkpoints", name)


def test_after_a_fallback_the_rewritten_step_is_good(saved, straight, tmp_path):
    run = copy_of(saved, tmp_path)
    _flip(_data_file(run / "60"))
    with pytest.warns(checkpoints.CheckpointWarning, match="fails its sha256 check"):
        faultlib.fit(ckpt_dir=run)  # tensorstore reads these bytes: only the checksum sees them
    with warnings.catch_warnings():
        warnings.simplefilter("error", checkpoints.CheckpointWarning)
        again = faultlib.fit(ckpt_dir=run)
    assert again.resumed_from == 60 and trees_equal(again.state, straight.state)


@pytest.mark.slow
def test_flipped_array_bytes_fail_the_checksum(saved, straight, tmp_path):
    """Flips that tensorstore reads without complaint (weights such as 3.9e19) are caught
    by the per-leaf sha256 of the record, wherever they land."""
    caught = 0
    for k, at in enumerate(np.linspace(0.05, 0.95, 7)):
        run = copy_of(saved, tmp_path, f"run{k}")
        _flip(_data_file(run / "60"), at)
        with pytest.warns(checkpoints.CheckpointWarning) as warned:
            result = faultlib.fit(ckpt_dir=run)
        assert result.resumed_from in (40, 60)  # 60: the bytes were not part of any array
        caught += any("fails its sha256 check" in str(w.message) for w in warned)
        assert trees_equal(result.state, straight.state)
        record("survived", "checkpoints", f"byte flip at {at:.2f} of the data file")
    assert caught >= 3


def test_no_good_step_stops_with_a_message_naming_each(saved, tmp_path):
    run = copy_of(saved, tmp_path)
    (run / "60" / "record" / "metadata").write_text("{garbage")
    _truncate(_data_file(run / "40"))
    err = expect_error("checkpoints", "every step damaged", faultlib.fit, ckpt_dir=run,
                       exc=checkpoints.CheckpointError,
                       names=(str(run), "step 60: its record", "step 40: its arrays"))
    assert "Move the folder aside" in str(err)
    assert not (run / checkpoints.DAMAGED).exists()  # nothing moved when nothing resumes


def test_other_model_is_named_not_blamed_on_damage(saved, tmp_path):
    run = copy_of(saved, tmp_path)
    params = {**faultlib.init_params(), "w": np.zeros(4, np.float32)}
    err = expect_error("checkpoints", "checkpoint of another model", train.fit, params,
                       lambda p, b, k: (faultlib.loss_fn({**p, "w": p["w"][:3]}, b, k)),
                       faultlib.make_data(), 64, 16, faultlib.train_config(), ckpt_dir=run,
                       progress=False, names=(".params['w']", "another model"))
    assert "damaged" not in str(err)


def test_checkpoint_folder_under_a_file_is_named(tmp_path):
    (tmp_path / "a_file").write_text("x")
    expect_error("checkpoints", "ckpt_dir under a file", faultlib.fit,
                 ckpt_dir=tmp_path / "a_file" / "run", names=("ckpt_dir", "a_file"))


# ----------------------------------------------------------------------------- run identity
def test_fingerprint_mismatch_names_the_field(tmp_path):
    fp = {"data_seed": 0, "shown": [True, True, False], "model": {"kernel": 3}}
    faultlib.fit(ckpt_dir=tmp_path / "run", fingerprint=fp, steps=20)
    for field, value in (("data_seed", 1), ("shown", [True, False, False]),
                         ("model", {"kernel": 5})):
        expect_error("checkpoints", f"resume under another {field}", faultlib.fit,
                     ckpt_dir=tmp_path / "run", fingerprint={**fp, field: value}, steps=20,
                     names=(f"fingerprint.{field}", "different run"))
    expect_error("checkpoints", "resume without the fingerprint", faultlib.fit,
                 ckpt_dir=tmp_path / "run", steps=20, names=("fingerprint.data_seed",))
    expect_error("train", "fingerprint not JSON", faultlib.fit, fingerprint={"x": object()},
                 names=("fingerprint['x']",))
    expect_error("train", "fingerprint not a mapping", faultlib.fit, fingerprint=[1, 2],
                 names=("fingerprint",))
    resumed = faultlib.fit(ckpt_dir=tmp_path / "run", fingerprint=dict(fp), steps=20)
    assert resumed.resumed_from == 20
    record("handled", "checkpoints", "same fingerprint resumes")


def test_budget_past_the_checkpoint_is_refused_larger_trains_on(saved, tmp_path):
    run = copy_of(saved, tmp_path)
    expect_error("checkpoints", "checkpoint past the step budget", faultlib.fit, ckpt_dir=run,
                 steps=30, names=("step 60", "steps=30", str(run)))
    longer = faultlib.fit(ckpt_dir=run, steps=80)
    assert longer.resumed_from == 60 and longer.steps_run == 80
    assert trees_equal(longer.state, faultlib.fit(steps=80).state)
    record("handled", "checkpoints", "larger budget trains on")


def test_legacy_record_resumes_with_a_warning(saved, straight, tmp_path):
    """Checkpoints written before checksums and fingerprints still resume, loudly."""
    run = copy_of(saved, tmp_path)
    for step in ("40", "60"):
        meta = run / step / "record" / "metadata"
        rec = json.loads(meta.read_text())
        rec["run"].pop("fingerprint")
        meta.write_text(json.dumps({k: rec[k] for k in ("run", "history")}))
    shutil.rmtree(run / "60")
    with pytest.warns(checkpoints.CheckpointWarning, match="predates checksums"):
        result = faultlib.fit(ckpt_dir=run)
    assert_resumed_equal(result, straight, resumed_from=40)
    record("handled", "checkpoints", "legacy checkpoint resumed with a warning")


# ----------------------------------------------------------------------------- divergence
def test_finite_divergence_stops_like_nan(tmp_path):
    # Clipped SGD at 1e8 moves the params 1e8 per step: loss and gradients grow but stay finite.
    err = expect_error("train", "loss 1e3 x the first step's", faultlib.fit,
                       ckpt_dir=tmp_path / "a", optimizer="sgd", learning_rate=1e8, grad_clip=1.0,
                       exc=FloatingPointError,
                       names=("diverged", "max_loss_ratio", "learning_rate", "grad_clip"))
    assert "steps 1-5" in str(err)
    assert not any(p.name.isdigit() for p in (tmp_path / "a").iterdir())  # nothing saved after
    expect_error("train", "gradient norm 1e6 x the first step's", faultlib.fit,
                 optimizer="sgd", learning_rate=1e8, grad_clip=1.0, max_loss_ratio=None,
                 exc=FloatingPointError, names=("gradient norm", "max_grad_ratio"))
    expect_error("train", "huge learning rate (NaN)", faultlib.fit, optimizer="sgd",
                 learning_rate=1e30, exc=FloatingPointError,
                 names=("learning_rate", "step"))


def test_guard_reference_survives_resume(tmp_path):
    faultlib.fit(ckpt_dir=tmp_path / "r", steps=20)
    rec = json.loads((tmp_path / "r" / "20" / "record" / "metadata").read_text())
    assert rec["guard"]["step"] == 1 and rec["guard"]["loss"] > 0
    assert rec["format"] == checkpoints.FORMAT and len(rec["sha256"]) == len(rec["tree"])


def test_guard_bounds_leave_margin_on_the_histories_at_hand():
    """No training history found (committed metrics, checkpoint records) comes within 100x of
    the guard's bounds; `python -m experiments.faults` prints the ratios."""
    from experiments import faults
    margins = faults.guard_margins(faults.Config().histories)
    for key, bound in margins["bounds"].items():
        worst = margins["largest"][key]
        assert worst is None or worst < bound / 100, (key, worst)


# ----------------------------------------------------------------------------- SIGKILL
def _env():
    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}


def _child(*args, timeout=300):
    return subprocess.run([sys.executable, str(CHILD), *args], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def test_sigkill_at_a_seeded_step_and_mid_write_resumes_bit_identical(straight, tmp_path):
    """Two children, run side by side: one killed before the batch of a seeded step, one inside
    a seeded rename of its second checkpoint write (record, state, then the step folder)."""
    step = int(np.random.default_rng(17).integers(2, 61))  # the k-th batch request is step k's
    rename = 3 + int(np.random.default_rng(18).integers(1, 4))
    kills = {"step": ("--kill-batch", step), "write": ("--kill-write", rename)}
    procs = {name: subprocess.Popen([sys.executable, str(CHILD), flag, str(k), "tiny",
                                     str(tmp_path / name)], cwd=ROOT, env=_env(),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, (flag, k) in kills.items()}
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == -signal.SIGKILL, err[-2000:]
    assert any("tmp" in p.name for p in (tmp_path / "write").iterdir())  # the half-written step
    killed_at = 20 * ((step - 1) // 20)
    for name, first_good in (("step", killed_at), ("write", 20)):
        resumed = faultlib.fit(ckpt_dir=tmp_path / name)
        # The newest save may still have been in flight when the kill came (orbax is async).
        assert resumed.resumed_from in (first_good, first_good - 20)
        assert trees_equal(resumed.state, straight.state)
        for key in straight.history:
            np.testing.assert_array_equal(resumed.history[key], straight.history[key])
    record("survived", "kill", f"SIGKILL before step {step}")
    record("survived", "kill", f"SIGKILL inside a checkpoint write (rename {rename})")


# ----------------------------------------------------------------------------- experiments
def _tiny_data(seed, n):
    rng = np.random.default_rng(seed)
    vis = (rng.random((n, 4, 8, 8)) > 0.3).astype(np.uint8)
    occ = (vis & (rng.random(vis.shape) > 0.8)).astype(np.uint8)
    return {"visibility": vis, "occupancy": occ, "ego": np.zeros((n, 4, 3), np.float32)}


TINY = dt.build("GRU3_VO", grid_shape=(8, 8), cell_size=1.0).replace(
    layers=(LayerSpec(features=2, kernel=3),), decoder_kernel=3)
TINY_DATA = {"train": _tiny_data(0, 4), "val": _tiny_data(1, 2)}
TINY_SHOWN = tracking.schedule(4, 2, 2)


def _tiny_cfg(tmp_path, **changes):
    cfg = moving_sensor.PRESETS["smoke"][1]
    fields = dict(steps=2, batch_size=2, eval_every=2, ckpt_every=2, n_train=4, n_val=2,
                  ckpt_root=str(tmp_path))
    return dataclasses.replace(cfg, **{**fields, **changes})


def test_copied_checkpoint_folder_refuses_another_run(tmp_path):
    """The issue's copied folder: other data seed, schedule, data or model, or a smaller
    budget, never reports `resumed_from_step` as if it were the requested run."""
    base = tmp_path / "m"
    _, runs = tracking.train_and_select(_tiny_cfg(tmp_path), TINY, TINY_DATA, TINY_SHOWN, base)
    assert runs[0]["resumed_from_step"] == 0
    other_data = {**TINY_DATA, "train": _tiny_data(5, 4)}
    cases = [("--data-seed 1", _tiny_cfg(tmp_path, data_seed=1), TINY, TINY_DATA, TINY_SHOWN,
              "fingerprint.data_seed"),
             ("--shown 1", _tiny_cfg(tmp_path), TINY, TINY_DATA, tracking.schedule(4, 1, 3),
              "fingerprint.shown"),
             ("other sequences", _tiny_cfg(tmp_path), TINY, other_data, TINY_SHOWN,
              "fingerprint.data"),
             ("--features 3", _tiny_cfg(tmp_path), with_features(TINY, 3, 3), TINY_DATA,
              TINY_SHOWN, "fingerprint.model"),
             ("--steps 1", _tiny_cfg(tmp_path, steps=1), TINY, TINY_DATA, TINY_SHOWN,
              "steps=1")]
    for case, cfg, tcfg, data, shown, name in cases:
        expect_error("experiments", f"copied checkpoint, {case}", tracking.train_and_select,
                     cfg, tcfg, data, shown, base, names=(name,))
    _, runs = tracking.train_and_select(_tiny_cfg(tmp_path), TINY, TINY_DATA, TINY_SHOWN, base)
    assert runs[0]["resumed_from_step"] == 2 and runs[0]["steps_run"] == 2
    record("handled", "experiments", "same run resumes (resumed_from_step kept)")


def test_no_validation_sequences_reach_fit_as_n_val_0(monkeypatch):
    """`--n-val 0`: materialise() of no keys is {}, and training runs without validation
    sequences instead of failing on a missing 'ego' field."""
    seen = {}
    monkeypatch.setattr(train, "fit", lambda *a, **kw: seen.update(n_val=a[4], **kw))
    tracking.train_tracker(TINY, jax.random.key(0), TINY_DATA["train"], {}, TINY_SHOWN,
                           _tiny_cfg(pathlib.Path("/nonexistent")).train_config(0), None)
    assert seen["n_val"] == 0 and seen["fingerprint"]["shown"] == list(TINY_SHOWN)
    record("handled", "experiments", "--n-val 0 reaches fit as n_val=0")


@pytest.mark.slow
def test_no_validation_sequences_train_without_validation():
    fit = tracking.train_tracker(TINY, jax.random.key(0), TINY_DATA["train"], {}, TINY_SHOWN,
                                 _tiny_cfg(pathlib.Path("/nonexistent")).train_config(0), None,
                                 progress=False)
    assert fit.steps_run == 2 and np.isnan(fit.best_val) and fit.history["val_step"].size == 0
    record("handled", "experiments", "--n-val 0 trains without validation")


def _cli(module, args, presets=None):
    presets = presets or module.PRESETS
    if module is localisation:
        import tyro
        return tyro.extras.overridable_config_cli(presets, args=args)
    return results.preset_cli(presets, "quick", "doc", args=args)


def _bad_path(tmp_path):
    (tmp_path / "a_file").write_text("x")
    return str(tmp_path / "a_file" / "sub")


CLI_CASES = [
    (moving_sensor, ["--learning-rate", "-1"], "--learning-rate"),
    (moving_sensor, ["--learning-rate", "nan"], "--learning-rate"),
    (moving_sensor, ["--learning-rate", "inf"], "--learning-rate"),
    (moving_sensor, ["--optimizer", "rmsprop"], "--optimizer"),
    (moving_sensor, ["--patience", "0"], "--patience"),
    (moving_sensor, ["--n-train", "1"], "--n-train"),
    (moving_sensor, ["--n-val", "-1"], "--n-val"),
    (moving_sensor, ["--grad-clip", "0"], "--grad-clip"),
    (moving_sensor, ["--grad-clip", "-1"], "--grad-clip"),
    (moving_sensor, ["--batch-size", "0"], "--batch-size"),
    (moving_sensor, ["--eval-every", "0"], "--eval-every"),
    (moving_sensor, ["--ckpt-every", "0"], "--ckpt-every"),
    (moving_sensor, ["--steps", "0"], "--steps"),
    (moving_sensor, ["--runs", "0"], "--runs"),
    (moving_sensor, ["--data-seed", "-1"], "--data-seed"),
    (moving_sensor, ["--init-seed", "-1"], "--init-seed"),
    (moving_sensor, ["--ckpt-root", "BAD_PATH"], "--ckpt-root"),
    (moving_sensor, ["--out", "BAD_PATH"], "--out"),
    (moving_sensor, ["--shown", "30"], "--shown"),
    (moving_sensor, ["--kernel", "4"], "--kernel"),
    (moving_sensor, ["--models", "NOPE"], "--models"),
    (moving_sensor, ["--datasets", "3"], "--datasets"),
    (moving_sensor, ["--seq-len", "0"], "--seq-len"),
    (moving_sensor, ["--num-processes", "2", "--jobs", "1"], "--coordinator"),
    (moving_sensor, ["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0",
                     "--jobs", "1"], "--coordinator"),
    (moving_sensor, ["--coordinator", "a:1", "--num-processes", "2", "--process-id", "2",
                     "--jobs", "1"], "--process-id"),
    (moving_sensor, ["--coordinator", "a:1", "--num-processes", "2", "--process-id", "1",
                     "--jobs", "2"], "--jobs"),
    (static_intersection, ["--rnn-steps", "0"], "--rnn-steps"),
    (static_intersection, ["--cell-size", "0"], "--cell-size"),
    (static_intersection, ["--n-train", "1"], "--n-train"),
    (static_intersection, ["--models", "GRU3_VO"], "--models"),
    (static_intersection, ["--learning-rate", "-1"], "--learning-rate"),
    (road_layout, ["--layouts", "nowhere"], "--layouts"),
    (road_layout, ["--examples", "train_0"], "--examples"),
    (road_layout, ["--optimizer", "rmsprop"], "--optimizer"),
    (semantics, ["--trackers", "a/b"], "--trackers"),
    (semantics, ["--n-label-train", "1"], "--n-label-train"),
    (semantics, ["--ms-n-train", "1"], "--ms-n-train"),
    (semantics, ["--untrained-seeds", "1", "1"], "--untrained-seeds"),
    (semantics, ["--patience", "0"], "--patience"),
    (localisation, ["--restarts", "0"], "--restarts"),
    (localisation, ["--n-words", "1"], "--n-words"),
    (localisation, ["--threshold", "0"], "--threshold"),
    (localisation, ["--image-width", "10"], "--image-width"),
]


@pytest.mark.parametrize("module, args, flag", CLI_CASES,
                         ids=[f"{m.__name__.split('.')[-1]} {' '.join(a)}"
                              for m, a, _ in CLI_CASES])
def test_cli_values_are_checked_when_parsed_naming_the_flag(module, args, flag, tmp_path,
                                                             capsys):
    args = ["smoke", *[_bad_path(tmp_path) if a == "BAD_PATH" else a for a in args]]
    with pytest.raises(SystemExit) as info:
        _cli(module, args)
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert info.value.code == 2 and flag in err and "Traceback" not in err, err
    assert "TrainConfig." not in err, err
    record("error", "cli", f"{module.__name__.split('.')[-1]} {' '.join(args[1:])}")


# ----------------------------------------------------------------------------- slow: CLIs
def _smoke(tmp_path, *args, kill=None, timeout=600):
    argv = ["module", "experiments.moving_sensor", "smoke", "--out", str(tmp_path / "out"),
            "--ckpt-root", str(tmp_path / "ckpt"), *args]
    return _child(*(kill or ()), *argv, timeout=timeout)


def _final_digests(ckpt_root):
    """sha256 of every state leaf at the last step of every run: params bit for bit."""
    out = {}
    for run in sorted(pathlib.Path(ckpt_root).rglob("*_run0")):
        last = max(int(p.name) for p in run.iterdir() if p.name.isdigit())
        out[run.name] = json.loads((run / str(last) / "record" / "metadata").read_text())["sha256"]
    return out


def _metrics(tmp_path):
    rec = json.loads((tmp_path / "out" / "moving_sensor" / "smoke" / "metrics.json").read_text())
    for runs in rec["training"].values():
        for r in runs["runs"]:
            for k in ("train_wall_s", "resumed_from_step"):
                r.pop(k)
    return {k: rec[k] for k in ("curves", "tables", "training")}


@pytest.mark.slow
def test_smoke_run_killed_at_seeded_points_resumes_bit_identical(tmp_path):
    straight = tmp_path / "straight"
    assert _smoke(straight).returncode == 0
    rng = np.random.default_rng(2024)
    # 4 models x 6 steps: batch requests 1-28 and 8 checkpoint writes x 3 renames.
    points = [("--kill-batch", int(rng.integers(3, 28))),
              ("--kill-write", int(rng.integers(4, 24)))]
    for flag, k in points:
        run = tmp_path / f"{flag[2:]}_{k}"
        proc = _smoke(run, kill=(flag, str(k)))
        assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
        proc = _smoke(run)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert _final_digests(run / "ckpt") == _final_digests(straight / "ckpt")
        assert _metrics(run) == _metrics(straight)
        record("survived", "kill", f"moving_sensor smoke, {flag} {k}")


@pytest.mark.slow
def test_smoke_cli_faults_end_to_end(tmp_path):
    proc = _smoke(tmp_path / "div", "--optimizer", "sgd", "--learning-rate", "1e30")
    assert proc.returncode != 0 and ("training diverged" in proc.stderr
                                     or "non-finite training loss" in proc.stderr), proc.stderr[-3000:]
    assert "learning_rate" in proc.stderr
    record("error", "cli", "--optimizer sgd --learning-rate 1e30 (divergence guard)")
    proc = _smoke(tmp_path / "noval", "--n-val", "0")
    assert proc.returncode == 0, proc.stderr[-3000:]
    record("handled", "cli", "--n-val 0 trains without validation")
    assert _smoke(tmp_path / "a").returncode == 0
    shutil.copytree(tmp_path / "a" / "ckpt", tmp_path / "b" / "ckpt")
    for args, name in ((["--data-seed", "1"], "fingerprint.data_seed"),
                       (["--shown", "2"], "fingerprint.shown"), (["--steps", "3"], "steps=3")):
        proc = _smoke(tmp_path / "b", *args)
        assert proc.returncode != 0 and name in proc.stderr, proc.stderr[-3000:]
        record("error", "cli", f"copied checkpoint folder, {' '.join(args)}")
