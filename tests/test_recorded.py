"""experiments.recorded and experiments.replay on the shipped real logs (smoke presets): the
results format, a time split without overlap, loadable bundles that reproduce the experiment's
predictions, and a replay that writes what it says."""
import dataclasses
import json
import pathlib

import numpy as np
import pytest

from dtrack import bundle, recording
from dtrack import filter as dt
from experiments import recorded, replay, reproduce, tracking

LOGS = ("intel", "freiburg_campus")
NAMES = ("GRU3_VO", "GRU3_no_VO", "last_observed", "last_observed_warped")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, smoke_ckpt_root):
    out = tmp_path_factory.mktemp("recorded")
    _, cfg = recorded.PRESETS["smoke"]
    cfg = dataclasses.replace(cfg, out=str(out), ckpt_root=str(smoke_ckpt_root))
    return cfg, recorded.main(cfg)


@pytest.mark.experiment
def test_smoke_writes_every_curve_and_the_interval_tables(smoke):
    cfg, record = smoke
    assert set(record["curves"]) == {f"{log}/{n}" for log in LOGS for n in NAMES}
    for c in record["curves"].values():
        assert c["blanked"] == [t >= cfg.shown for t in range(cfg.seq_len)]
    for log in LOGS:
        for n in NAMES:
            c = record["curves"][f"{log}/{n}"]
            blanked_mean = np.mean([v for v, b in zip(c["f1_mean"], c["blanked"]) if b])
            assert record["tables"]["blanked_mean_f1"][log][n] == pytest.approx(blanked_mean,
                                                                                abs=1e-6)
            row = record["tables"]["horizon_f1"][f"{log}/{n}"]
            assert row["h1_mean"] == pytest.approx(c["f1_mean"][cfg.shown], abs=1e-6)
    assert record["logs"]["freiburg_campus"]["timestamps"] == "scan_order"
    assert record["logs"]["intel"]["timestamps"] == "recorded"
    assert json.loads((cfg.out_dir / "metrics.json").read_text()) == record
    reference = json.loads((pathlib.Path(__file__).parent / "smoke_reference"
                            / "recorded.json").read_text())
    assert reproduce.compare(reference, record) == []  # every value, within reproduce's tolerances


def test_split_is_in_time_order_without_overlap():
    _, cfg = recorded.PRESETS["smoke"]
    rec = recorded.load_log(cfg, recorded.SHIPPED_LOGS[0])
    data = recorded.split(cfg, rec)
    ends = {k: v["start"].max() + cfg.seq_len for k, v in data.items()}
    assert ends["train"] <= data["val"]["start"].min()
    assert ends["val"] <= data["test"]["start"].min()
    assert np.all(np.diff(data["test"]["start"]) >= cfg.seq_len)  # test windows disjoint
    assert np.all(data["train"]["ego"][:, 0] == 0)
    ego = rec.ego()
    np.testing.assert_allclose(data["test"]["ego"][0, 1:],
                               ego[data["test"]["start"][0] + 1:][:cfg.seq_len - 1])


@pytest.mark.experiment
def test_bundle_reproduces_the_experiment_predictions(smoke):
    cfg, record = smoke
    trained = bundle.load(cfg.out_dir / "bundles" / "intel_GRU3_VO")
    assert trained.cfg == recorded.tracker_config(cfg, "GRU3_VO")
    assert trained.provenance["recording"] == "intel"
    rec = recorded.load_log(cfg, recorded.SHIPPED_LOGS[0])
    test = recorded.split(cfg, rec)["test"]
    probs = tracking.predict_probs(trained.cfg, trained.params, test, cfg.shown_mask)
    f1 = tracking.f1_per_frame(probs, test)
    np.testing.assert_allclose(f1.mean(0), record["curves"]["intel/GRU3_VO"]["f1_mean"],
                               atol=1e-6)


@pytest.mark.experiment
def test_replay_writes_predictions_and_a_gif(smoke, tmp_path):
    cfg, _ = smoke
    rcfg = replay.Config(bundle=str(cfg.out_dir / "bundles" / "intel_GRU3_VO"),
                         log=recorded.SHIPPED_LOGS[0], out=str(tmp_path), start=30, frames=12,
                         shown=3, blanked=2)
    replay.main(rcfg)
    with np.load(tmp_path / "predictions.npz") as z:
        assert z["probs"].shape == (12, cfg.height, cfg.width)
        assert z["shown"].tolist() == [True] * 3 + [False] * 2 + [True] * 3 + [False] * 2 + \
            [True] * 2
        assert z["scan_index"].tolist() == list(range(30, 42))
        assert np.all((z["probs"] >= 0) & (z["probs"] <= 1))
        trained = bundle.load(rcfg.bundle)
        rec = recording.read(rcfg.log).slice(30, 42)
        grids = np.asarray(rec.grids(trained.cfg.grid)) * z["shown"][:, None, None, None]
        ego = np.asarray(rec.ego(), np.float32)
        ego[0] = 0
        probs, _ = dt.run(trained.cfg, trained.params, grids, ego)
        np.testing.assert_allclose(z["probs"], np.asarray(probs), atol=1e-6)
    from PIL import Image
    with Image.open(tmp_path / "replay.gif") as gif:
        assert gif.n_frames == 12


@pytest.mark.parametrize("args,match", [
    (["smoke", "--shown", "10"], r"--shown must be in \[1, seq_len - 1\]"),
    (["smoke", "--sensor-row", "99"], r"--sensor-row must be in \[0, height - 1\]"),
    (["smoke", "--test-fraction", "0.9"], "--val-fraction and --test-fraction"),
])
def test_cli_rejects_bad_values(args, match, capsys):
    from experiments import results
    with pytest.raises(SystemExit):
        results.preset_cli(recorded.PRESETS, "quick", "doc", args=args)
    import re
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert re.search(match, err), err


def test_unknown_log_is_a_clear_error(tmp_path):
    _, cfg = recorded.PRESETS["smoke"]
    with pytest.raises((ValueError, FileNotFoundError), match="nope"):
        recorded.load_log(cfg, str(tmp_path / "nope.log"))
