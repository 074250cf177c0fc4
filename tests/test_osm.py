"""OSM layouts (thesis 6.3.3) from the Helsinki extract shipped in pyrosm: lane offsets and
directions, junction choices and U-turns, the local grid and objects that follow the lanes."""
import numpy as np
import pytest

pytest.importorskip("pyrosm")

from sims import osm  # noqa: E402

CFG = osm.OsmConfig(max_segments=120, variants=1, seq_len=10)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    import os
    os.environ["PREDICTIVE_SENSING_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    try:
        yield osm.build(CFG)
    finally:
        os.environ.pop("PREDICTIVE_SENSING_CACHE")


def test_lane_graph_offsets_and_successors():
    segs = osm._segments(CFG)
    lanes = osm._lanes(CFG, segs)
    succ = osm._successors(lanes)
    two_way = next(k for k, s in enumerate(segs) if s["two_way"])
    fwd = next(l for l in lanes if l["seg"] == two_way and l["dir"] == 0 and l["piece"] == 0)
    centre = segs[two_way]["poly"]
    d = centre[1] - centre[0]
    right = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    assert (fwd["poly"][0] - centre[0]) @ right == pytest.approx(1.0, abs=0.05)  # Finland: right
    for i, lane in enumerate(lanes):
        reverse = [j for j in succ[i] if lanes[j]["seg"] == lane["seg"]
                   and lanes[j]["dir"] != lane["dir"]]
        assert not reverse or len(succ[i]) == 1  # a U-turn only at a dead end
    assert any(len(s) >= 2 for s in succ)  # real junction choices


def test_cache_is_versioned_by_parameters(data):
    assert osm.OsmConfig(traffic_side="left").cache_key != osm.OsmConfig().cache_key
    assert osm.OsmConfig(seq_len=20).cache_key == osm.OsmConfig().cache_key
    assert data.stats["junctions_3plus_roads"] >= 1 and data.stats["roundabout_segments"] == 0
    assert data.layout.shape[1:] == (80, 40, 6) and set(np.unique(data.split)) <= {0, 1}


def test_objects_follow_the_local_lanes(data):
    keys, idx = osm.dataset(0, "train", 4, CFG)
    seq = osm.sample_batch(keys, idx, CFG, osm.OsmParams())
    assert seq.visibility.shape == (4, 10, 80, 40) and seq.layout.shape == (4, 80, 40, 6)
    assert float(np.asarray(seq.layout)[..., 0].sum()) > 0
    grid = CFG.grid
    for b in range(4):  # every object inside the grid is on (or cutting the corner of) a lane
        lane_ij = np.argwhere(np.asarray(seq.layout[b])[..., 0] > 0)
        pos = np.asarray(seq.objects[b])[np.asarray(seq.object_valid[b])]
        ij = np.stack([grid.centre[0] - pos[:, 0] / grid.cell_size,
                       grid.centre[1] + pos[:, 1] / grid.cell_size], -1)
        inside = (ij[:, 0] > 2) & (ij[:, 0] < 77) & (ij[:, 1] > 2) & (ij[:, 1] < 37)
        dist = np.min(np.linalg.norm(ij[inside][:, None] - lane_ij[None], axis=-1), 1)
        assert dist.max() * grid.cell_size < 2.0
    occ, vis = np.asarray(seq.occupancy), np.asarray(seq.visibility)
    assert np.all(occ <= vis) and occ.sum() > 0
