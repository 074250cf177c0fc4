"""Smoke run of experiments.road_layout: the docs/results_format.md record, curve names, tables and
figures of chapter 6."""
import dataclasses
import json
import pathlib

import numpy as np
import pytest

from experiments import reproduce, results, road_layout


@pytest.mark.experiment
def test_road_layout_smoke_writes_spec_results(tmp_path):
    _, cfg = road_layout.PRESETS["smoke"]
    cfg = dataclasses.replace(cfg, models=("DynamicKernels",),
                              out=str(tmp_path / "r"), ckpt_root=str(tmp_path / "c"))
    record = road_layout.main(cfg)
    out = tmp_path / "r/road_layout/smoke"
    assert json.loads((out / "metrics.json").read_text()) == record
    assert record["experiment"] == "road_layout" and record["preset"] == "smoke"
    names = {f"roadlayouts_{s}/{m}" for s in ("test", "train") for m in cfg.models}
    assert set(record["curves"]) == names
    shown = [t % (cfg.shown + cfg.blanked) < cfg.shown for t in range(cfg.seq_len)]
    reference = json.loads((pathlib.Path(__file__).parent / "smoke_reference"
                            / "road_layout.json").read_text())
    assert reproduce.compare(reference, record) == []  # every value, within reproduce's tolerances
    for name, c in record["curves"].items():
        assert c["blanked"] == [not s for s in shown]
        split, model = name.split("/")
        mean_blanked = np.mean([v for v, b in zip(c["f1_mean"], c["blanked"]) if b])
        assert record["tables"]["blanked_mean_f1"][split][model] == pytest.approx(mean_blanked,
                                                                                  abs=1e-6)
    for model in cfg.models:
        runs = record["training"][f"roadlayouts/{model}"]["runs"]
        assert len(runs) == cfg.runs and runs[0]["epochs_to_converge"] >= 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["f1_roadlayouts_test.png", "f1_roadlayouts_train.png",
                    "sequence_roadlayouts_test_0.png"]


@pytest.mark.parametrize("args,match", [
    (["smoke", "--models", "Baseline", "GRU3_VO"], "--models has unknown names"),
    (["smoke", "--examples", "train_00"], "--examples must name test layouts"),
    (["smoke", "--seq-len", "3"], "--seq-len must hold one period"),
])
def test_cli_rejects_bad_values(args, match, capsys):
    with pytest.raises(SystemExit):
        results.preset_cli(road_layout.PRESETS, "quick", "doc", args=args)
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert match in err, err
