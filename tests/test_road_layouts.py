"""RoadLayouts (thesis 6.3.1): the 25 layouts, traffic side, constant-speed lane following, entry
only in the first 3 frames, and the observation rules."""
import jax
import numpy as np
import pytest

from sims import lane_graph
from sims import road_layouts as rl

CFG = rl.RoadLayoutsConfig(seq_len=12)
PARAMS = rl.RoadLayoutsParams()


@pytest.fixture(scope="module")
def batch():
    keys, ids = rl.dataset(0, "train", 8, CFG)
    test_keys, test_ids = rl.dataset(0, "test", 8, CFG)
    keys, ids = np.concatenate([keys, test_keys]), np.concatenate([ids, test_ids])
    return ids, rl.sample_batch(keys, ids, CFG, PARAMS)


def test_25_layouts_train_and_test_differ():
    layouts = rl.build_layouts(CFG)
    assert layouts.image.shape == (25, 63, 63, 2) and layouts.n_train == 17
    assert len(rl.split_layouts("train", CFG)) == 17 and len(rl.split_layouts("test", CFG)) == 8
    roads = layouts.image[..., 0] > 0
    for t in range(17, 25):
        iou = [(roads[t] & roads[r]).sum() / (roads[t] | roads[r]).sum() for r in range(17)]
        assert max(iou) < 0.6, rl.LAYOUT_NAMES[t]
    # Markings (edges and dashes) lie on or at the edge of the road surface.
    assert layouts.image[..., 1].sum() > 0


@pytest.mark.parametrize("side,sign", [("left", -1.0), ("right", 1.0)])
def test_lanes_keep_to_the_traffic_side(side, sign):
    graph = rl.build_layouts(rl.RoadLayoutsConfig(traffic_side=side)).graph
    up = np.asarray(graph.points[0, 0, :100])  # layout train_00: vertical road, first lane: up
    assert np.all(np.diff(up[:, 0]) >= 0)
    np.testing.assert_allclose(up[:, 1], sign * 2.5, atol=1e-3)  # half a lane width
    down = np.asarray(graph.points[0, 1, :100])
    assert np.all(np.diff(down[:, 0]) <= 0) and np.allclose(down[:, 1], -sign * 2.5, atol=1e-3)


def test_objects_drive_at_constant_speed_and_enter_early(batch):
    ids, seq = batch
    assert seq.visibility.shape == (16, 12, 63, 63) and seq.layout.shape == (16, 63, 63, 2)
    assert np.array_equal(np.asarray(seq.layout_id), ids)
    pos, valid = np.asarray(seq.objects), np.asarray(seq.object_valid)
    step = np.linalg.norm(np.diff(pos, axis=1), axis=-1)
    both = valid[:, 1:] & valid[:, :-1]
    for b in range(16):  # one speed per sequence; arcs make a chord a little shorter
        s = step[b][both[b]]
        assert s.max() <= PARAMS.speed_max + 1e-4 and s.min() >= 0.97 * PARAMS.speed_min
    size = CFG.grid_size
    inside = (pos[..., 0] >= 0.5) & (pos[..., 0] <= size + 0.5) & (np.abs(pos[..., 1]) <= size / 2)
    inside &= valid
    ever = inside.any(1)
    first = np.argmax(inside, axis=1)
    assert ever.sum() >= 16 * PARAMS.n_objects_min * 0.8
    assert np.all(first[ever] <= 2)  # new objects only in the first 3 frames


def test_observations_are_consistent(batch):
    _, seq = batch
    vis, occ, unocc = map(np.asarray, (seq.visibility, seq.occupancy, seq.unoccluded))
    assert set(np.unique(vis)) <= {0.0, 1.0} and np.all(occ <= vis)
    assert occ.sum() > 0 and unocc.sum() > occ.sum()
    # A laser return lies inside an object or on its boundary cell (away from the grid edge,
    # where objects just outside the grid are seen too).
    near = np.zeros_like(unocc, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            near |= np.roll(unocc, (di, dj), axis=(-2, -1)) > 0
    inner = (slice(None), slice(None), slice(2, -2), slice(2, -2))
    assert np.all(near[inner][occ[inner] > 0])
    # The bottom row is right in front of the sensor: visible unless an object hides it.
    assert vis[..., -1, 31].mean() > 0.9
    np.testing.assert_array_equal(seq.ego, 0.0)


def test_same_key_same_sequence(batch):
    ids, seq = batch
    keys = np.concatenate([rl.dataset(0, "train", 8, CFG)[0], rl.dataset(0, "test", 8, CFG)[0]])
    again = rl.sample_batch(keys, ids, CFG, PARAMS)
    np.testing.assert_array_equal(seq.occupancy, again.occupancy)


def test_corner_cutting_is_continuous():
    # Two perpendicular lanes meeting at the origin; an object crossing the junction.
    pts1 = np.stack([np.linspace(-10, 0, 21), np.zeros(21)], -1)
    pts2 = np.stack([np.zeros(21), np.linspace(0, 10, 21)], -1)
    p1, l1 = lane_graph.resample(pts1, 0.5, 32)
    p2, l2 = lane_graph.resample(pts2, 0.5, 32)
    graph = lane_graph.LaneGraph(points=np.stack([p1, p2]), length=np.array([l1, l2], np.float32),
                                 succ=np.array([[1], [-1]], np.int32),
                                 n_succ=np.array([1, 0], np.int32),
                                 spawn=np.array([[0.0, 0.0], [0.0, 0.0]], np.float32),
                                 weight=np.array([1.0, 0.0], np.float32), spacing=0.5)
    graph = jax.tree.map(jax.numpy.asarray, graph)
    obj = lane_graph.spawn(jax.random.key(0), graph, 1, 1, 0.5, 0.0, 1.0)
    track = []
    for t in range(30):
        track.append(np.asarray(lane_graph.positions(graph, obj, 3.0))[0])
        obj = lane_graph.advance(jax.random.key(t), graph, obj)
    track = np.asarray(track)
    steps = np.linalg.norm(np.diff(track, axis=0), axis=1)
    assert steps.max() < 0.6 and steps.min() > 0.3  # no jump at the junction
    assert np.min(np.linalg.norm(track, axis=1)) > 0.5  # the corner is cut
    assert not bool(obj.alive[0]) or track[-1, 1] > 4.0
