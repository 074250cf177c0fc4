"""Smoke run of experiments.planning: the results record of its three studies, the invariants
between their numbers, the figures, and every value against the committed smoke reference."""
import dataclasses
import json
import pathlib

import numpy as np
import pytest

from experiments import planning, reproduce

pytestmark = pytest.mark.experiment

CROSSING = {"current_scan", "last_observed_warped", "model_free", "deep_tracker",
            "deep_tracker_risk", "oracle"}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("planning")
    _, cfg = planning.PRESETS["smoke"]
    cfg = dataclasses.replace(cfg, out=str(root / "results"), ckpt_root=str(root / "ckpt"),
                              render_cache=root / "renders")  # a Path, as the CLI parses it
    return cfg, planning.main(cfg)


def test_smoke_writes_the_three_studies_and_their_figures(smoke):
    cfg, record = smoke
    assert record["experiment"] == "planning" and record["preset"] == "smoke"
    assert json.loads((cfg.out_dir / "metrics.json").read_text()) == record
    tables = record["tables"]
    assert set(tables["crossing"]) == CROSSING
    assert set(tables["envelope"]) == {"shortest", "envelope_aware"}
    assert set(tables["calibration"]) == {"single", "ensemble"}
    assert sorted(p.name for p in cfg.out_dir.glob("*.png")) == [
        "cost_volume.png", "crossing.png", "envelope.png", "reliability.png"]
    reference = json.loads((pathlib.Path(__file__).parent / "smoke_reference"
                            / "planning.json").read_text())
    assert reproduce.compare(reference, record) == []  # every value, within reproduce's tolerances


def test_crossing_rates_follow_the_episodes(smoke):
    cfg, record = smoke
    episodes = record["episodes"]
    for name, row in record["tables"]["crossing"].items():
        assert row["episodes"] == cfg.episodes
        outcomes = episodes[name]
        assert len(outcomes) == cfg.episodes
        collided = np.mean([e["collided"] for e in outcomes])
        reached = np.mean([e["reached"] for e in outcomes])
        assert not any(e["reached"] and e["collided"] for e in outcomes)
        assert row["collision_rate"] == pytest.approx(collided)
        assert row["success_rate"] == pytest.approx(reached)
        lo, hi = row["collision_ci95"]
        assert 0.0 <= lo <= row["collision_rate"] <= hi <= 1.0


def test_envelope_and_calibration_values_are_in_range(smoke):
    _, record = smoke
    for row in record["tables"]["envelope"].values():
        for key in ("predicted_failure_frac", "actual_failure_frac", "predicted_failure_prob_mean"):
            assert 0.0 <= row[key] <= 1.0
        assert row["frames"] >= 1 and row["path_length"] > 0
    # The envelope-aware path is never shorter than the shortest one between the same points.
    env = record["tables"]["envelope"]
    assert env["envelope_aware"]["path_length"] >= env["shortest"]["path_length"] - 1e-9
    for row in record["tables"]["calibration"].values():
        assert 0.0 <= row["ece"] <= 1.0
