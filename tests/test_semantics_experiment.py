"""Smoke run of the semantic-transfer CLI (experiments.semantics): Table 4.1 rows and columns,
the binary F1, the 5.5 curve in the docs/results_format.md format, and CLI validation."""
import dataclasses
import json
import pathlib
import re

import numpy as np
import pytest

from experiments import moving_sensor, reproduce, results, semantics

ROWS = ("GRU3DilConvBias_48", "GRU3DilConv_48", "GRU3DilConvBias_16",
        "GRU3DilConvBias_48_no_pretraining", "GRU3DilConvBias_48_no_pretraining_seed2",
        "GRU3DilConvBias_48_end_to_end")
COLUMNS = ("background", "pedestrian", "cyclist", "vehicle", "global")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, smoke_ckpt_root):
    root = tmp_path_factory.mktemp("sem")
    _, cfg = semantics.PRESETS["smoke"]
    cfg = dataclasses.replace(cfg, out=str(root / "r"), ckpt_root=str(smoke_ckpt_root))
    return cfg, semantics.main(cfg), root


@pytest.mark.experiment
def test_smoke_writes_spec_results(smoke):
    cfg, record, root = smoke
    out = root / "r/semantics/smoke"
    assert json.loads((out / "metrics.json").read_text()) == record
    for key in ("experiment", "preset", "command", "seeds", "runtime_s", "package_version",
                "curves", "tables"):
        assert key in record
    iou = record["tables"]["iou"]
    assert set(iou) == set(ROWS)
    for row in ROWS:
        assert set(iou[row]) == set(COLUMNS)
        assert iou[row]["global"] is not None and 0.0 <= iou[row]["global"] <= 1.0
    for model in semantics.BINARY:
        assert 0.0 <= record["tables"]["binary_dynamic_f1"][model]["f1_dynamic"] <= 1.0
    gain = record["tables"]["pretraining_gain_global_iou"]
    for other in ("no_pretraining", "end_to_end"):
        assert gain[f"GRU3DilConvBias_48_minus_{other}"] == pytest.approx(
            iou["GRU3DilConvBias_48"]["global"] - iou[f"GRU3DilConvBias_48_{other}"]["global"])
    assert gain["best_pretrained_minus_no_pretraining"] == pytest.approx(
        max(iou[m]["global"] for m in semantics.PRETRAINED)
        - iou["GRU3DilConvBias_48_no_pretraining"]["global"])
    # Smoke reads two untrained trackers (keys 1 and 2); the mean row pools their global IoU.
    untrained = record["tables"]["no_pretraining_seeds"]
    both = [iou["GRU3DilConvBias_48_no_pretraining"]["global"],
            iou["GRU3DilConvBias_48_no_pretraining_seed2"]["global"]]
    assert untrained["seeds"] == [1, 2] and untrained["global_iou"] == pytest.approx(both)
    assert untrained["mean"] == pytest.approx(np.mean(both))
    assert untrained["std"] == pytest.approx(np.std(both, ddof=1))
    assert gain["GRU3DilConvBias_48_minus_no_pretraining_seed_mean"] == pytest.approx(
        iou["GRU3DilConvBias_48"]["global"] - np.mean(both))
    assert record["seeds"] == [0, 0, 1, 2]
    reference = json.loads((pathlib.Path(__file__).parent / "smoke_reference"
                            / "semantics.json").read_text())
    assert reproduce.compare(reference, record) == []  # every value, within reproduce's tolerances
    curve = record["curves"]["dataset2/GRU3_VO_semantic"]
    ms = moving_sensor.PRESETS[cfg.ms_preset][1]
    assert len(curve["f1_mean"]) == len(curve["f1_std"]) == ms.seq_len
    assert curve["blanked"] == [t >= ms.shown for t in range(ms.seq_len)]
    assert all(v is not None and 0.0 <= v <= 1.0 for v in curve["f1_mean"])
    for row in ROWS:  # confusion matrices are 4 x 4 counts of the counted cells
        conf = np.asarray(record["tables"]["confusion"][row])
        assert conf.shape == (4, 4) and conf.sum() > 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["classes_sequence.png", "fig4_12_static_dynamic.png",
                    "fig4_14_confusion.png", "fig5_27_semantic_f1.png"]


def test_no_pretraining_row_is_the_frozen_random_tracker():
    """Table 4.1d keeps the thesis's procedure (errors only reach the head, 4.3.4) on an untrained
    tracker; only the extra end-to-end row trains the tracker, and it can be left out."""
    _, cfg = semantics.PRESETS["quick"]
    rows = {row: spec for row, *spec in semantics.table_rows(cfg)}
    no_pre = "GRU3DilConvBias_48_no_pretraining"
    assert rows[no_pre] == ["GRU3DilConvBias_48", False, True, 1]
    assert rows[f"{no_pre}_seed2"] == ["GRU3DilConvBias_48", False, True, 2]
    assert rows[f"{no_pre}_seed3"] == ["GRU3DilConvBias_48", False, True, 3]
    assert rows["GRU3DilConvBias_48_end_to_end"] == ["GRU3DilConvBias_48", False, False, 1]
    assert all(rows[m] == [m, True, True, None] for m in semantics.PRETRAINED)
    short = [r[0] for r in semantics.table_rows(
        dataclasses.replace(cfg, end_to_end=False, untrained_seeds=(5,)))]
    assert short == [*semantics.PRETRAINED, no_pre]


@pytest.mark.parametrize("args,match", [
    (["smoke", "--steps", "0"], "--steps must be >= 1, got 0"),
    (["smoke", "--trackers", "a/b"], "--trackers must name a preset, got 'a/b'"),
    (["smoke", "--untrained-seeds", "1", "1"], "--untrained-seeds must be one or more distinct"),
])
def test_cli_rejects_bad_values(args, match, capsys):
    with pytest.raises(SystemExit) as exit_info:
        results.preset_cli(semantics.PRESETS, "quick", "doc", args=args)
    assert exit_info.value.code == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert re.search(match, err), err


def test_labelled_subsets_must_fit_the_trackers_splits():
    spec = {"sizes": {"train": 6, "val": 2, "test": 4}}
    semantics._check_limits(spec, (("--n-label-test", "test", 4),), "static_intersection smoke")
    with pytest.raises(ValueError, match=r"--n-label-test must be <= 4 \(the test split of "
                                         r"static_intersection smoke\), got 9"):
        semantics._check_limits(spec, (("--n-label-test", "test", 9),),
                                "static_intersection smoke")


def test_an_unknown_tracker_preset_names_the_flag(tmp_path):
    _, cfg = semantics.PRESETS["smoke"]
    cfg = dataclasses.replace(cfg, trackers="nope", out=str(tmp_path / "r"),
                              ckpt_root=str(tmp_path / "c"))
    with pytest.raises(RuntimeError, match="--trackers 'nope': python -m "
                                           "experiments.static_intersection nope --train-only"):
        semantics.junction_trackers(cfg)


def test_quick_reads_the_transfer_trackers_which_are_quicks_with_more_patience():
    """The semantics study reads static_intersection `transfer`: the Table 4.1 models on quick's
    junction data, schedule and GRU step budget, with converged's patience."""
    from experiments import static_intersection as si_exp

    _, cfg = semantics.PRESETS["quick"]
    quick, transfer = si_exp.PRESETS["quick"][1], si_exp.PRESETS[cfg.trackers][1]
    assert cfg.trackers == "transfer" and transfer.models == semantics.PRETRAINED
    assert si_exp.data_spec(transfer) == si_exp.data_spec(quick)
    assert list(transfer.shown_mask) == list(quick.shown_mask)
    conv = si_exp.PRESETS["converged"][1]
    assert (transfer.steps, transfer.patience) == (quick.steps, conv.patience)
    assert transfer.patience > quick.patience and transfer.step_budgets == {}
    assert dataclasses.replace(transfer, preset="quick", models=quick.models,
                               patience=quick.patience, model_steps=quick.model_steps) == quick
    assert semantics.MS_TRACKER == "dataset2_GRU3_VO" and cfg.ms_preset == "quick"
