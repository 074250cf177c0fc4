"""Tracker bundles: a fresh process restores bit-identical params and an equal config; every kind
of corruption gives its own clear error; an interrupted save leaves the old bundle."""
import hashlib
import json
import pathlib
import pickle
import subprocess
import sys
import types
import zipfile

import jax
import numpy as np
import pytest

from dtrack import bundle
from dtrack import filter as dt
from dtrack.configs import with_features
from dtrack.scan import ScanConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
ARCHS = {"GRU3_VO": None, "GRU3DilConvBias_16": None, "RNN16_encoder": (11.0, 7.5)}
LASER = ScanConfig.uniform(181, 270.0, range_max=20.0, mount=(0.3, 0.0, 0.0))


def _cfg(name, kernel=3, sensor_cell=None):
    return with_features(dt.build(name, grid_shape=(16, 16), cell_size=1.0,
                                  sensor_cell=sensor_cell), 4, kernel)


@pytest.fixture(scope="module")
def models():
    return {n: (cfg := _cfg(n, sensor_cell=c), dt.init_params(jax.random.key(i), cfg))
            for i, (n, c) in enumerate(ARCHS.items())}


def _inputs(cfg, t=4):
    rng = np.random.default_rng(0)
    vis = (rng.random((t, *cfg.grid_shape)) > 0.3).astype(np.float32)
    occ = vis * (rng.random(vis.shape) > 0.8)
    ego = np.tile(np.float32([0.4, 0.1, 0.05]), (t, 1))
    return np.stack([vis, occ], -1), ego if cfg.ego_warp else None


_CHILD = """
import pickle, sys
import jax, numpy as np
from dtrack import bundle, filter as dt
inputs = pickle.load(open(sys.argv[1], "rb"))
out = {}
for name, (path, obs, ego) in inputs.items():
    b = bundle.load(path)
    probs, _ = dt.run(b.cfg, b.params, obs, ego)
    out[name] = (b.cfg, jax.tree_util.tree_map(np.asarray, b.params), np.asarray(probs),
                 b.step_period, b.scan, b.provenance)
pickle.dump(out, open(sys.argv[2], "wb"))
"""


def test_fresh_process_restores_identical_params_config_and_outputs(models, tmp_path):
    inputs = {}
    for name, (cfg, params) in models.items():
        path = bundle.save(tmp_path / name, cfg, params, step_period=0.1, scan=LASER,
                           provenance={"data": "unit", "val_loss": float("nan")})
        inputs[name] = (str(path), *_inputs(cfg))
    (tmp_path / "in.pkl").write_bytes(pickle.dumps(inputs))
    subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path / "in.pkl"),
                    str(tmp_path / "out.pkl")], check=True, cwd=ROOT, timeout=300)
    out = pickle.loads((tmp_path / "out.pkl").read_bytes())
    for name, (cfg, params) in models.items():
        got_cfg, got_params, got_probs, period, scan, prov = out[name]
        assert got_cfg == cfg and hash(got_cfg) == hash(cfg)
        assert got_cfg.sensor_cell == ARCHS[name]
        assert jax.tree_util.tree_structure(got_params) == jax.tree_util.tree_structure(params)
        for a, b in zip(jax.tree_util.tree_leaves(got_params), jax.tree_util.tree_leaves(params)):
            assert a.dtype == b.dtype and a.tobytes() == np.asarray(b).tobytes()
        probs, _ = dt.run(cfg, params, *inputs[name][1:])
        np.testing.assert_array_equal(got_probs, np.asarray(probs))
        assert period == 0.1 and scan == LASER
        assert prov["data"] == "unit" and prov["val_loss"] is None  # NaN is stored as null
        assert prov["package_version"] == bundle._package_version() != "unknown"


def test_json_lists_every_leaf_with_its_checksum(models, tmp_path):
    cfg, params = models["GRU3_VO"]
    path = bundle.save(tmp_path / "b", cfg, params, step_period=0.05)
    doc = json.loads((path / "bundle.json").read_text())
    assert (doc["format"], doc["format_version"], doc["step_period"]) == ("dtrack-bundle", 1, 0.05)
    assert doc["scan"] is None and doc["tracker"]["layers"][0] == dict(
        kind="gru", features=4, kernel=3, dilation=1)
    leaves = {e["path"]: e for e in doc["params"]["leaves"]}
    w = np.asarray(params["layers"][1]["w_gates"])
    assert leaves["layers/1/w_gates"]["shape"] == [3, 3, 8, 8]
    assert leaves["layers/1/w_gates"]["sha256"] == hashlib.sha256(w.tobytes()).hexdigest()
    assert doc["params"]["sha256"] == hashlib.sha256(
        (path / "params.npz").read_bytes()).hexdigest()
    with np.load(path / "params.npz") as z:
        assert sorted(z.files) == sorted(leaves)


def test_fit_provenance_takes_the_fit_summary():
    fit = types.SimpleNamespace(steps_run=120, best_step=100, best_val=0.25, stopped_early=False)
    assert bundle.fit_provenance(fit, data="ds2") == dict(
        steps=120, best_step=100, best_val_loss=0.25, stopped_early=False, data="ds2")


# ----------------------------------------------------------------------------- corruption
@pytest.fixture
def saved(models, tmp_path):
    cfg, params = models["GRU3_VO"]
    return bundle.save(tmp_path / "b", cfg, params, step_period=0.1), params


def _load_error(path) -> str:
    with pytest.raises(ValueError) as e:
        bundle.load(path)
    return str(e.value)


def test_flipped_bytes_in_a_leaf_name_the_leaf(saved):
    path, params = saved
    data = bytearray((path / "params.npz").read_bytes())
    at = data.find(np.asarray(params["layers"][2]["w_cand"]).tobytes())
    assert at > 0
    data[at + 10] ^= 0xFF
    (path / "params.npz").write_bytes(bytes(data))
    msg = _load_error(path)
    assert "checksum mismatch" in msg and "'layers/2/w_cand'" in msg and "params.npz" in msg


def test_rewritten_leaf_fails_its_sha256(saved):
    path, params = saved
    with np.load(path / "params.npz") as z:
        leaves = {k: z[k] for k in z.files}
    leaves["decoder/b"] = leaves["decoder/b"] + 1.0  # a valid archive, wrong values
    np.savez(path / "params.npz", **leaves)
    msg = _load_error(path)
    assert "checksum mismatch" in msg and "'decoder/b'" in msg


def test_truncated_npz(saved):
    path, _ = saved
    data = (path / "params.npz").read_bytes()
    (path / "params.npz").write_bytes(data[: len(data) // 2])
    assert "truncated" in _load_error(path)


@pytest.mark.parametrize("edit, expect", [
    (lambda text: text[: len(text) // 2], "not valid JSON"),
    (lambda text: text.replace('"format_version": 1', '"format_version": 99'),
     "format_version 99 is not supported; this dtrack (0.1.0) reads format versions 1"),
    (lambda text: text.replace('"dtrack-bundle"', '"orbax"'), "not a dtrack bundle"),
    (lambda text: text.replace('"step_period": 0.1', '"step_period": -1'), "step_period"),
    (lambda text: text.replace('"decode": "last"', '"decode": "first"'), "invalid config"),
])
def test_bad_json_gives_its_error(saved, edit, expect):
    path, _ = saved
    (path / "bundle.json").write_text(edit((path / "bundle.json").read_text()))
    msg = _load_error(path)
    assert expect in msg and "bundle.json" in msg


def test_missing_folder_and_files(saved, tmp_path):
    path, _ = saved
    assert "no bundle folder" in _load_error(tmp_path / "nowhere")
    (path / "params.npz").unlink()
    assert "params.npz: missing" in _load_error(path)


def test_params_of_another_kernel_size_name_the_leaf_and_shapes(models, tmp_path):
    cfg3, params3 = models["GRU3_VO"]
    cfg5 = _cfg("GRU3_VO", kernel=5)
    params5 = dt.init_params(jax.random.key(1), cfg5)
    with pytest.raises(ValueError, match=r"'layers/0/w_cand' has shape \(5, 5, 6, 4\) float32 "
                                         r"but model 'GRU3_VO' needs \(3, 3, 6, 4\)"):
        bundle.save(tmp_path / "refused", cfg3, params5, step_period=0.1)
    assert not (tmp_path / "refused").exists()
    path = bundle.save(tmp_path / "b", cfg5, params5, step_period=0.1)
    doc = json.loads((path / "bundle.json").read_text())
    doc["tracker"] = bundle.config_to_json(cfg3)  # the 5x5 params now claim a 3x3 config
    (path / "bundle.json").write_text(json.dumps(doc))
    msg = _load_error(path)
    assert "'layers/0/w_cand' has shape (5, 5, 6, 4)" in msg and "(3, 3, 6, 4)" in msg


def test_save_checks_its_arguments(models, tmp_path):
    cfg, params = models["GRU3_VO"]
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="step_period"):
            bundle.save(tmp_path / "b", cfg, params, step_period=bad)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("keep me")
    with pytest.raises(ValueError, match="not a bundle folder; refusing"):
        bundle.save(tmp_path / "notes", cfg, params, step_period=0.1)
    assert (tmp_path / "notes" / "thesis.tex").read_text() == "keep me"
    with pytest.raises(ValueError, match="provenance must be plain JSON"):
        bundle.save(tmp_path / "b", cfg, params, step_period=0.1, provenance={"f": print})


# ----------------------------------------------------------------------------- atomic save
def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in
               zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.mark.parametrize("exchange", [True, False])
def test_save_replaces_an_existing_bundle_and_leaves_nothing_behind(models, tmp_path,
                                                                     monkeypatch, exchange):
    cfg, old = models["GRU3_VO"]
    new = jax.tree_util.tree_map(lambda a: a + 1.0, old)
    bundle.save(tmp_path / "b", cfg, old, step_period=0.1)
    if not exchange:  # a filesystem without renameat2: the two-rename fallback
        monkeypatch.setattr(bundle, "_exchange", lambda a, b: False)
    bundle.save(tmp_path / "b", cfg, new, step_period=0.2)
    loaded = bundle.load(tmp_path / "b")
    assert _leaves_equal(loaded.params, new) and loaded.step_period == 0.2
    assert [p.name for p in tmp_path.iterdir()] == ["b"]


@pytest.mark.parametrize("fail_on", ["params.npz", "bundle.json", "replace"])
def test_interrupted_save_keeps_the_old_bundle(models, tmp_path, monkeypatch, fail_on):
    cfg, old = models["GRU3_VO"]
    bundle.save(tmp_path / "b", cfg, old, step_period=0.1)
    write = bundle._write

    def failing_write(path, data):
        if path.name == fail_on:
            path.write_bytes(data[: len(data) // 3])  # half a file, then the crash
            raise KeyboardInterrupt("killed mid-write")
        write(path, data)

    def failing_replace(tmp, path):
        raise KeyboardInterrupt("killed before the rename")

    monkeypatch.setattr(bundle, "_write", failing_write)
    if fail_on == "replace":
        monkeypatch.setattr(bundle, "_replace", failing_replace)
    new = jax.tree_util.tree_map(lambda a: a + 1.0, old)
    with pytest.raises(KeyboardInterrupt):
        bundle.save(tmp_path / "b", cfg, new, step_period=0.2)
    loaded = bundle.load(tmp_path / "b")
    assert _leaves_equal(loaded.params, old) and loaded.step_period == 0.1
    assert [p.name for p in tmp_path.iterdir()] == ["b"]  # no temporary folder left


def test_npz_is_a_plain_numpy_archive(saved):
    path, params = saved  # readable without dtrack: keys are the '/'-joined tree paths
    with zipfile.ZipFile(path / "params.npz") as z:
        assert "layers/0/w_gates.npy" in z.namelist()
    with np.load(path / "params.npz") as z:
        np.testing.assert_array_equal(z["layers/0/w_gates"], params["layers"][0]["w_gates"])
