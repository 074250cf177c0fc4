"""Smoke run of the chapter 4 architecture study CLI (experiments.static_intersection): the
results format (docs/results_format.md), curve lengths and blanked flags, baselines, and CLI validation."""
import dataclasses
import json
import pathlib
import re

import jax
import numpy as np
import pytest

from dtrack import bundle
from dtrack import filter as dt
from experiments import results
from experiments import reproduce
from experiments import static_intersection as si_exp
from experiments import tracking
from sims import datasets


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, smoke_ckpt_root):
    root = tmp_path_factory.mktemp("si")
    _, cfg = si_exp.PRESETS["smoke"]
    cfg = dataclasses.replace(cfg, out=str(root / "r"), ckpt_root=str(smoke_ckpt_root))
    return cfg, si_exp.main(cfg), root


@pytest.mark.experiment
def test_smoke_writes_spec_results(smoke):
    cfg, record, root = smoke
    on_disk = json.loads((root / "r/static_intersection/smoke/metrics.json").read_text())
    assert on_disk == record
    for key in ("experiment", "preset", "command", "seeds", "runtime_s", "package_version",
                "curves", "tables"):
        assert key in record
    assert record["experiment"] == "static_intersection" and record["preset"] == "smoke"
    names = {f"intersection/{m}" for m in (*cfg.models, "model_free_tracker", "last_observed")}
    assert set(record["curves"]) == names
    blanked = [bool(b) for b in cfg.blanked_mask]
    assert blanked == [t >= cfg.shown for t in range(cfg.seq_len)]
    for c in record["curves"].values():
        assert len(c["f1_mean"]) == len(c["f1_std"]) == len(c["blanked"]) == cfg.seq_len
        assert c["blanked"] == blanked
    reference = json.loads((pathlib.Path(__file__).parent / "smoke_reference"
                            / "static_intersection.json").read_text())
    assert reproduce.compare(reference, record) == []  # every value, within reproduce's tolerances
    tables = record["tables"]
    for name, c in record["curves"].items():
        model = name.split("/")[1]
        mean_blanked = np.mean([v for v, b in zip(c["f1_mean"], c["blanked"]) if b])
        assert tables["blanked_mean_f1"][model] == pytest.approx(mean_blanked, abs=1e-6)
        assert len(tables["f1_by_horizon"][model]) == cfg.blanked
    for m in cfg.models:
        assert tables["params"][m] > 0 and np.isfinite(tables["epochs_to_converge"][m])
        assert tables["timing_ms"][m]["step_ms"] > 0
        assert tables["steps_run"][m] == record["training"][m][0]["steps_run"]
    assert set(tables["beats_model_free_beyond_step_1"]) == set(cfg.models)
    assert record["model_free_tuning"]["tuned_on"].endswith("training sequences")


@pytest.mark.experiment
def test_smoke_figures_and_restore(smoke):
    cfg, record, root = smoke
    pngs = sorted(p.name for p in (root / "r/static_intersection/smoke").glob("*.png"))
    assert pngs == ["fig4_8a.png", "fig4_8c.png", "fig4_9_static_map.png",
                    "sequence_test_0.png"]
    # Restoring the trained tracker from the checkpoints gives the same test predictions.
    tcfg, params, runs = si_exp.trained_tracker(cfg, "RNN16_encoder")
    # The sigmoid RNN trains to its own budget, the GRU to `steps`.
    assert cfg.rnn_steps != cfg.steps and runs[0]["steps_run"] == cfg.rnn_steps
    assert record["training"]["GRU3DilConvBias_16"][0]["steps_run"] == cfg.steps
    assert tcfg.grid_shape == (cfg.grid_size,) * 2
    assert dt.count_params(params) == record["tables"]["params"]["RNN16_encoder"]
    # Its bundle holds the same tracker and the data spec that rebuilds its sequences.
    found = bundle.load(tracking.bundle_dir(cfg.ckpt_root, "static_intersection", "smoke")
                        / "RNN16_encoder")
    assert found.cfg == tcfg and found.step_period == 0.125
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(found.params),
                                                    jax.tree_util.tree_leaves(params)))
    prov = found.provenance
    assert prov["shown"] == [bool(v) for v in cfg.shown_mask]
    assert prov["steps_run"] == runs[0]["steps_run"] and prov["preset"] == "smoke"
    rebuilt, data = datasets.from_spec(prov["data"]), si_exp.make_datasets(cfg)
    assert {s: len(d["ego"]) for s, d in rebuilt.items()} == cfg.split_sizes
    assert all(np.array_equal(rebuilt[s][k], data[s][k]) for s in data for k in data[s])


def test_horizon_and_schedule():
    _, cfg = si_exp.PRESETS["paper"]
    assert cfg.seq_len == 40 and cfg.shown_mask.sum() == 20
    assert list(cfg.horizon[:21]) == [0] * 10 + list(range(1, 11)) + [0]
    f1 = np.tile(np.arange(40, dtype=float), (3, 1))
    assert si_exp.horizon_means(cfg, f1)[0] == pytest.approx((10 + 30) / 2)


@pytest.mark.parametrize("args,match", [
    (["smoke", "--steps", "0"], "--steps must be >= 1, got 0"),
    (["smoke", "--shown", "30"], r"--shown must be in \[1, seq_len - 1\]"),
    (["smoke", "--cell-size", "0"], "--cell-size must be > 0"),
    (["smoke", "--models", "GRU3_VO"], "--models must be a non-empty subset"),
    (["smoke", "--rnn-steps", "0"], "--rnn-steps must be >= 1 or None, got 0"),
    (["smoke", "--model-steps", "RNN16=9"], "--model-steps entries must be NAME=STEPS .*'RNN16=9'"),
    (["smoke", "--model-steps", "RNN48=0"], "--model-steps entries must be NAME=STEPS .*'RNN48=0'"),
])
def test_cli_rejects_bad_values(args, match, capsys):
    with pytest.raises(SystemExit) as exit_info:
        results.preset_cli(si_exp.PRESETS, "quick", "doc", args=args)
    assert exit_info.value.code == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert re.search(match, err), err


def test_cli_default_preset_is_quick():
    cfg = results.preset_cli(si_exp.PRESETS, "quick", "doc", args=["--steps", "7"])
    assert cfg.preset == "quick" and cfg.steps == 7 and cfg.grid_size == 50


def test_long_preset_continues_quick_trajectory():
    """`long` may resume the checkpoints of `quick --ideal-junction` (it is that run trained on):
    it must differ from quick only in name, steps, junction and the RNN budget (long gives the
    RNNs its own steps and patience), and the training config it builds must agree on every field
    a checkpoint is keyed by."""
    import dataclasses

    from dtrack import train
    quick, long = si_exp.PRESETS["quick"][1], si_exp.PRESETS["long"][1]
    diff = {f.name for f in dataclasses.fields(quick)
            if getattr(quick, f.name) != getattr(long, f.name)}
    assert diff == {"preset", "steps", "ideal_junction", "rnn_steps", "rnn_patience",
                    "model_steps"}
    assert long.steps > quick.steps and long.rnn_steps is long.rnn_patience is None
    assert long.ideal_junction and not quick.ideal_junction
    tq, tl = quick.train_config(0), long.train_config(0)
    assert all(getattr(tq, f) == getattr(tl, f) for f in train._TRAJECTORY_FIELDS)
    # `converged` resumes quick's own checkpoints: the same junction, more steps and patience.
    conv = si_exp.PRESETS["converged"][1]
    diff = {f.name for f in dataclasses.fields(quick)
            if getattr(quick, f.name) != getattr(conv, f.name)}
    assert diff == {"preset", "steps", "patience", "rnn_steps", "rnn_patience", "model_steps"}
    assert conv.steps > quick.steps and conv.patience > quick.patience
    tc = conv.train_config(0)
    assert all(getattr(tq, f) == getattr(tc, f) for f in train._TRAJECTORY_FIELDS)
    # quick's sigmoid RNNs train exactly as converged's (budget and patience too), its GRUs not;
    # quick's RNN16_encoder continues converged's 1500 steps to 3000.
    for name in si_exp.ARCHITECTURES:
        same = quick.model_config(name).train_config(0) == conv.model_config(name).train_config(0)
        assert same == (name in si_exp.RNNS[1:])
    tq16, tc16 = (c.model_config("RNN16_encoder").train_config(0) for c in (quick, conv))
    assert dataclasses.replace(tq16, steps=tc16.steps) == tc16 and tq16.steps > tc16.steps
    assert si_exp.RNNS == ("RNN16_encoder", "RNN48_encoder", "RNN48", "RNN48_split")


def test_model_steps_set_one_models_budget():
    """quick: 600 steps per GRU, 1500 per sigmoid RNN with its own patience and 3000 for
    RNN16_encoder; a `--model-steps` entry replaces one model's budget, whichever it is, and the
    flag replaces quick's entries."""
    quick = si_exp.PRESETS["quick"][1]
    budget = {n: (quick.model_config(n).steps, quick.model_config(n).patience)
              for n in si_exp.ARCHITECTURES}
    assert budget.pop("RNN16_encoder") == (3000, 6)
    assert {budget[n] for n in si_exp.RNNS[1:]} == {(1500, 6)}
    assert {budget[n] for n in si_exp.ARCHITECTURES if n not in si_exp.RNNS} == {(600, 3)}
    for preset in ("converged", "long", "transfer"):  # quick's entry does not leak into these
        assert si_exp.PRESETS[preset][1].step_budgets == {}
    cfg = results.preset_cli(si_exp.PRESETS, "quick", "doc",
                             args=["--model-steps", "GRU3_16_ker3=7", "RNN48=9"])
    assert cfg.model_config("GRU3_16_ker3").steps == 7 and cfg.model_config("RNN48").steps == 9
    assert cfg.model_config("GRU3_16_ker3").patience == 3  # patience stays the model's own
    assert cfg.model_config("RNN16_encoder").steps == 1500
    assert cfg.model_config("GRU3_16_ker5") is cfg


@pytest.mark.experiment  # builds the smoke preset's datasets, as its smoke run does
def test_recording_is_one_continuous_scene_cut_into_sequences():
    """Consecutive sequences of a recording join like consecutive frames (the same agents one
    step on), unlike independent sequences; the recording is none of the tracker's sequences."""
    _, cfg = si_exp.PRESETS["smoke"]
    rec = datasets.recording_from_spec(si_exp.data_spec(cfg), "train", 3)
    assert rec["occupancy"].shape == (3, cfg.seq_len, cfg.grid_size, cfg.grid_size)
    assert rec["ego"].shape == (3, cfg.seq_len, 3)
    truth = rec["unoccluded"].astype(bool)

    def change(a, b):  # cells whose unoccluded occupancy differs between two frames
        return int(np.sum(a != b))

    within = [change(s[t], s[t + 1]) for s in truth for t in range(cfg.seq_len - 1)]
    joins = [change(truth[i, -1], truth[i + 1, 0]) for i in range(2)]
    assert max(joins) <= max(within)
    data = si_exp.make_datasets(cfg)["train"]["unoccluded"].astype(bool)
    apart = [change(data[i, -1], data[i + 1, 0]) for i in range(len(data) - 1)]
    assert min(apart) > max(joins)
    assert not any(np.array_equal(truth[0], d) for d in data)
