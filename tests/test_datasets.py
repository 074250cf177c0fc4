"""sims.datasets: materialised splits, continuous recordings and their JSON specs (what a
tracker bundle records so that a later study rebuilds the same sequences)."""
import json
import types

import numpy as np
import pytest

from sims import datasets
from sims import intersection as si
from sims import moving_sensor as ms

JUNCTION = si.IntersectionConfig(grid_size=16, cell_size=1.0, n_beams=181, seq_len=3,
                                 burn_in_steps=8, max_pedestrians=3, max_cyclists=1,
                                 max_cars=2, max_buses=1)
MOVING = ms.MovingSensorConfig(dataset=2, grid_size=15, seq_len=3, n_beams=181,
                               n_candidates=8)


def test_materialise_pads_chunks_to_one_shape_and_keeps_values():
    """The simulator always sees `chunk` keys (one compilation); padding changes no sequence."""
    seen = []

    def sample(keys):
        seen.append(keys.shape)
        grid = (keys[:, :, None, None] % 2).astype(np.float32) * np.ones((1, 3, 4, 4))
        return types.SimpleNamespace(visibility=grid, occupancy=1 - grid,
                                     classes=keys[:, :, None, None] % 5 * np.ones((1, 3, 4, 4)))

    keys = np.arange(7 * 3).reshape(7, 3)
    data = datasets.materialise(sample, keys, chunk=3)
    assert seen == [(3, 3)] * 3
    whole = sample(keys)
    assert data["visibility"].dtype == np.uint8 and data["classes"].dtype == np.int8
    assert np.array_equal(data["visibility"], whole.visibility)
    assert np.array_equal(data["classes"], whole.classes)


@pytest.fixture(scope="module")
def junction():
    sizes = {"train": 2, "val": 1, "test": 1}
    params = si.IntersectionParams()
    return sizes, params, datasets.junction_splits(JUNCTION, params, 5, sizes)


def test_junction_spec_is_json_and_rebuilds_the_same_sequences(junction):
    sizes, params, data = junction
    spec = json.loads(json.dumps(datasets.junction_spec(JUNCTION, params, 5, sizes)))
    cfg, back, seed, got_sizes, _ = datasets.parse_spec(spec)
    assert cfg == JUNCTION and seed == 5 and got_sizes == sizes
    assert back.length == params.length and isinstance(back.length, tuple)
    again = datasets.from_spec(spec)
    assert set(again) == set(sizes)
    for split in sizes:
        assert len(again[split]["ego"]) == sizes[split]
        for key, value in data[split].items():
            assert np.array_equal(again[split][key], value), (split, key)
    assert again["train"]["classes"].dtype == np.int8
    assert not np.array_equal(again["train"]["occupancy"][0], again["train"]["occupancy"][1])


def test_recording_is_one_unseen_scene_cut_into_consecutive_sequences(junction):
    sizes, params, data = junction
    spec = datasets.junction_spec(JUNCTION, params, 5, sizes)
    rec = datasets.recording_from_spec(spec, "train", 2)
    assert rec["occupancy"].shape == (2, JUNCTION.seq_len, 16, 16)
    same = datasets.junction_recording(JUNCTION, params, 5, "train", sizes["train"], 2)
    assert all(np.array_equal(rec[k], same[k]) for k in rec)
    # Its key is the first the splits do not use: none of the training sequences.
    assert not any(np.array_equal(rec["occupancy"][0], seq) for seq in data["train"]["occupancy"])
    with pytest.raises(ValueError, match="n_sequences must be >= 1"):
        datasets.junction_recording(JUNCTION, params, 5, "train", 0, 0)


def test_moving_sensor_validation_sequences_follow_the_training_keys():
    params = ms.MovingSensorParams()
    a = datasets.moving_sensor_splits(MOVING, params, 1, {"train": 2, "val": 1, "test": 1})
    b = datasets.moving_sensor_splits(MOVING, params, 1, {"train": 3})
    assert set(b) == {"train"}
    assert np.array_equal(a["val"]["occupancy"][0], b["train"]["occupancy"][2])
    assert np.array_equal(a["train"]["ego"], b["train"]["ego"][:2])
    spec = datasets.moving_sensor_spec(MOVING, params, 1, {"train": 2, "val": 1, "test": 1})
    again = datasets.from_spec(spec)
    assert all(np.array_equal(again[s][k], a[s][k]) for s in a for k in a[s])
    assert a["train"]["dynamic"].dtype == np.uint8 and a["train"]["ego"].shape == (2, 3, 3)


def test_specs_name_what_is_wrong():
    spec = datasets.junction_spec(JUNCTION, si.IntersectionParams(), 0, {"train": 1})
    with pytest.raises(ValueError, match="'simulator' must be one of"):
        datasets.parse_spec({**spec, "simulator": "sims.nowhere"})
    with pytest.raises(ValueError, match=r"missing keys \['seed'\]"):
        datasets.parse_spec({k: v for k, v in spec.items() if k != "seed"})
    with pytest.raises(ValueError, match=r"unknown IntersectionConfig fields \['lanes'\]"):
        datasets.parse_spec({**spec, "config": {**spec["config"], "lanes": 2}})
    with pytest.raises(ValueError, match="sizes must map splits"):
        datasets.junction_splits(JUNCTION, si.IntersectionParams(), 0, {"tran": 1})
    moving = datasets.moving_sensor_spec(MOVING, ms.MovingSensorParams(), 0, {"train": 1})
    with pytest.raises(ValueError, match="needs a sims.intersection spec"):
        datasets.recording_from_spec(moving, "train", 1)
