"""Envelope features (bag-of-words, curvature, cross-track), the cost map and the experiment's smoke run."""

import dataclasses
import json
import pathlib

import numpy as np
import pytest

from experiments import localisation, reproduce
from gpenv import costmap, envelope, features


def _circle(radius, n=200, clockwise=False):
    t = np.linspace(0, 1.5 * np.pi, n) * (-1 if clockwise else 1)
    return radius * np.stack([np.cos(t), np.sin(t)], 1)


@pytest.mark.parametrize("radius", [3.0, 12.0])
def test_curvature_of_a_circle_is_one_over_radius(radius):
    k = features.path_curvature(_circle(radius))
    np.testing.assert_allclose(k[10:-10], 1 / radius, rtol=1e-3)  # counter-clockwise: left turn
    np.testing.assert_allclose(features.path_curvature(_circle(radius, clockwise=True))[10:-10],
                               -1 / radius, rtol=1e-3)
    path = features.PathSpline.fit(_circle(radius))
    np.testing.assert_allclose(path.length, 1.5 * np.pi * radius, rtol=1e-4)


def test_cross_track_is_positive_to_the_right_of_travel():
    east = np.stack([np.linspace(0, 10, 11), np.zeros(11)], 1)
    d = features.cross_track(east, np.array([[5.0, -0.7], [5.0, 0.4], [2.0, 0.0]]))
    np.testing.assert_allclose(d, [0.7, -0.4, 0.0], atol=1e-9)
    s, d = features.PathSpline.fit(_circle(5.0)).project(np.array([[6.0, 0.0]]))  # outside a left turn
    np.testing.assert_allclose([s[0], d[0]], [0.0, 1.0], atol=1e-3)


def test_vocabulary_recovers_binary_clusters_and_bow_is_normalised():
    rng = np.random.default_rng(0)
    centres = rng.integers(0, 256, (3, 32), dtype=np.uint8)
    bits = np.unpackbits(np.repeat(centres, 100, 0), axis=1)
    flips = rng.random(bits.shape) < 0.05
    desc = np.packbits(bits ^ flips, axis=1)
    vocab = features.build_vocabulary(desc, 3, seed=1)
    assert np.sort(features.hamming(centres, vocab.words).min(1)).max() <= 2
    labels = features.assign_words(vocab, desc).reshape(3, 100)
    assert all(len(np.unique(row)) == 1 for row in labels) and len(np.unique(labels[:, 0])) == 3
    b = features.bow_vector(vocab, desc[:150])
    assert b.shape == (3,) and abs(b.sum() - 1) < 1e-12
    np.testing.assert_allclose(np.sort(b), [0, 1 / 3, 2 / 3], atol=1e-12)
    np.testing.assert_array_equal(features.bow_vector(vocab, desc[:0]), 0.0)
    ref = np.array([[bin(x).count("1") for x in np.bitwise_xor(a, centres[0])] for a in desc[:5]]).sum(1)
    np.testing.assert_array_equal(features.hamming(desc[:5], centres[:1])[:, 0], ref)
    tfidf = features.bow_vector(features.with_idf(vocab, [desc[:100], desc[:200]]), desc[:150], use_idf=True)
    assert abs(tfidf.sum() - 1) < 1e-12 and tfidf[labels[0, 0]] < b[labels[0, 0]]  # the commoner word weighs less


def test_inputs_and_errors_name_the_argument():
    x, blocks = features.envelope_inputs("bow", d=np.zeros(4), c=np.ones(4), bow=np.full((4, 5), 0.2))
    assert x.shape == (4, 7) and blocks == (5, 1, 1)
    with pytest.raises(ValueError, match="bow"):
        features.envelope_inputs("bow", d=np.zeros(4), c=np.ones(4))
    with pytest.raises(ValueError, match="model"):
        features.envelope_inputs("sift", d=np.zeros(4), c=np.ones(4))
    with pytest.raises(ValueError, match="descriptors"):
        features.build_vocabulary(np.zeros((10, 32)), 2)
    with pytest.raises(ValueError, match="points"):
        features.PathSpline.fit(np.zeros((3, 2)))


def test_costmap_geometry_and_corridor():
    path = features.PathSpline.fit(np.stack([np.linspace(0, 20, 21), np.zeros(21)], 1))
    kf_s = np.arange(0, 21.0)
    # a predictor that returns the cross-track error it was given (column 1 of [s, d, c])
    grid = costmap.envelope_costmap(lambda x: (x[:, 1], np.ones(len(x))), path, kf_s, model="dap",
                                    cell_size=0.5, max_offset=1.1)
    centres = grid.cell_centres()
    inside = np.isfinite(grid.mean)
    np.testing.assert_allclose(grid.mean[inside], -centres[inside][:, 1], atol=1e-6)  # right of east = south
    assert np.all(np.abs(centres[inside][:, 1]) <= 1.0) and inside.sum() == 41 * 5
    np.testing.assert_array_equal(grid.to_cell(centres.reshape(-1, 2)).reshape(*grid.shape, 2)[3, 7], [3, 7])
    mean, _ = grid.lookup(np.array([[10.0, -0.5], [10.0, 30.0]]))
    np.testing.assert_allclose(mean[0], 0.5)
    assert np.isnan(mean[1])
    assert grid.extent[0] < 0 < 20 < grid.extent[1]
    p = grid.failure_probability(0.0)
    assert np.all(p[inside & (grid.mean > 0)] < 0.5)
    with pytest.raises(ValueError, match="keyframe_bow"):
        costmap.envelope_costmap(lambda x: (x[:, 0], x[:, 0]), path, kf_s, model="bow")


def test_f1_golden_values():
    s = localisation.f1_score(np.array([30, 30, 10, 10, 40]), np.array([26, 20, 30, 5, 50]), 25)
    assert s == {"precision": 2 / 3, "recall": 2 / 3, "f1": 2 / 3}
    with pytest.raises(ValueError, match="train_offsets"):
        localisation.Config(train_offsets=(0.3,))


@pytest.mark.experiment
def test_smoke_run_writes_metrics(tmp_path):
    cfg = dataclasses.replace(localisation.PRESETS["smoke"][1], out=str(tmp_path), cache_dir=tmp_path / "cache",
                              figures=False)
    metrics = localisation.main(cfg, command="pytest smoke")
    saved = json.loads((tmp_path / "localisation" / "smoke" / "metrics.json").read_text())
    assert saved == json.loads(json.dumps(metrics))
    for key in ("experiment", "preset", "command", "seeds", "runtime_s", "package_version", "tables"):
        assert key in saved
    assert saved["experiment"] == "localisation" and saved["package_version"] == "0.1.0"
    f1 = saved["tables"]["f1"]
    assert set(f1) == {"scenario_I", "scenario_II", "scenario_III"}
    assert set(f1["scenario_I"]) == {"bow", "dap", "no_appearance"} and set(f1["scenario_II"]) == {"bow", "no_appearance"}
    assert saved["tables"]["vocabulary"]["route_C"]["n_words"] == cfg.n_words
    # Every value against the committed smoke reference, within experiments.reproduce's tolerances.
    reference = json.loads((pathlib.Path(__file__).parent / "smoke_reference"
                            / "localisation.json").read_text())
    assert reproduce.compare(reference, saved) == []


def test_sqrt_target_round_trips_and_keeps_the_threshold():
    y = np.array([0.0, 4.0, 24.0, 25.0, 26.0, 300.0])
    z = envelope.target_transform(y, "sqrt")
    np.testing.assert_allclose(z, [0, 2, np.sqrt(24), 5, np.sqrt(26), np.sqrt(300)])
    mean, std = envelope.to_counts(z, np.zeros_like(z), "sqrt")
    np.testing.assert_allclose(mean, y)
    assert np.all(std == 0)
    assert list(mean >= 25) == list(z >= 5)
    # a negative predicted sqrt is no localisation; the std is that of the square of N(m, s^2)
    m, s = np.array([-1.0, 3.0]), np.array([0.5, 0.8])
    mean, std = envelope.to_counts(m, s, "sqrt")
    assert mean[0] == 0 and mean[1] == 9.0
    draws = np.random.default_rng(0).normal(m[1], s[1], 400_000) ** 2
    np.testing.assert_allclose(std[1], draws.std(), rtol=0.01)
    np.testing.assert_array_equal(envelope.target_transform(y, "count"), y)
    assert envelope.to_counts(m, s, "count") == (m, s)
    with pytest.raises(ValueError, match="target"):
        envelope.target_transform(y, "log")


def test_repeat_spread_bands_keyframes_by_their_mean_count():
    # keyframe 0: counts 4 and 6 (mean 5), keyframe 1: 100 and 144 (mean 122)
    data = dataclasses.replace(_tiny_route(), keyframe=np.array([0, 0, 1, 1]), y=np.array([4.0, 6.0, 100.0, 144.0]))
    spread = localisation.repeat_spread(data, edges=(0, 15, np.inf))
    assert spread["mean_0_15"] == {"keyframes": 1, "std_y": 1.0, "std_sqrt_y": pytest.approx((np.sqrt(6) - 2) / 2)}
    assert spread["mean_15_inf"] == {"keyframes": 1, "std_y": 22.0, "std_sqrt_y": 1.0}


def _tiny_route():
    path = features.PathSpline.fit(np.stack([np.arange(6.0), np.zeros(6)], 1))
    n = 4
    return envelope.RouteData("T", path, np.array([0.0, 2.0]), np.full((2, 3), 1 / 3), np.array([10, 10]),
                                  np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                                  np.zeros(n, int), np.zeros(n))
