"""Semantic heads on the tracker's hidden state: frozen-tracker gradients, the 5.5 loss mask, class
weights, IoU / confusion golden values, and a head that learns a separable toy problem."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import filter as dt
from dtrack import semantic as sem
from dtrack.configs import build, with_features
from dtrack.train import TrainConfig

GRID = (12, 12)
T = 3


def _key(seed):
    # 'rbg' keys: threefry's PRNG programs take seconds each to compile on a busy 2-core machine.
    return jax.random.key(seed, impl="rbg")


@pytest.fixture(scope="module")
def tiny():
    """A random GRU3DilConvBias_48 with 3 x 4 maps (12-map full state), made once."""
    cfg = with_features(build("GRU3DilConvBias_48", grid_shape=GRID, cell_size=0.5), 4)
    return cfg, jax.jit(dt.init_params, static_argnums=1)(_key(0), cfg)


def _toy_scenes(n, seed=0):
    """Static scenes of objects whose class is their shape (background: 1x3 bar, pedestrian: one
    cell, cyclist: 2x1 bar, vehicle: 2x2 block), one per 4x4 block of the grid, fully visible."""
    rng = np.random.default_rng(seed)
    shapes = {0: (1, 3), 1: (1, 1), 2: (2, 1), 3: (2, 2)}
    occ = np.zeros((n, *GRID), np.float32)
    labels = np.zeros((n, *GRID), np.int32)
    for i in range(n):
        for by in range(0, GRID[0], 4):
            for bx in range(0, GRID[1], 4):
                c = int(rng.integers(4))
                h, w = shapes[c]
                y, x = by + int(rng.integers(0, 4 - h)), bx + int(rng.integers(0, 4 - w))
                occ[i, y:y + h, x:x + w] = 1.0
                labels[i, y:y + h, x:x + w] = c
    rep = lambda a: np.repeat(a[:, None], T, axis=1)
    return {"visibility": np.ones((n, T, *GRID), np.float32), "occupancy": rep(occ),
            "labels": rep(labels), "shown": np.ones(T, bool)}


def _take(data, idx):
    return {k: (v if k == "shown" else v[idx]) for k, v in data.items()}


# ----------------------------------------------------------------------------- hidden states
def test_run_hidden_stacks_every_layer_and_matches_run(tiny):
    cfg, params = tiny
    obs = jnp.stack([jnp.ones((2, T, *GRID)), jnp.asarray(_toy_scenes(2)["occupancy"])], -1)
    logits, hidden, final = dt.run_hidden(cfg, params, obs)
    ref_logits, ref_final = dt.run_logits(cfg, params, obs)
    assert hidden.shape == (2, T, *GRID, 12) and logits.shape == (2, T, *GRID)
    np.testing.assert_allclose(logits, ref_logits, atol=1e-6)
    np.testing.assert_allclose(hidden[:, -1], jnp.concatenate(ref_final, -1), atol=1e-6)
    assert sem.in_features(cfg, sem.multiclass_head()) == 12
    last = dataclasses.replace(sem.multiclass_head(), features="last")
    assert sem.head_inputs(cfg, last, hidden).shape[-1] == 4


def test_frozen_outputs_equal_one_run_over_padded_chunks(tiny):
    cfg, params = tiny
    scenes = _toy_scenes(5)
    data = {"visibility": scenes["visibility"], "occupancy": scenes["occupancy"],
            "ego": np.zeros((5, T, 3), np.float32)}
    shown = np.array([True, True, False])
    logits, hidden = sem.frozen_outputs(cfg, params, data, shown, chunk=2)  # chunks 2, 2, 1+pad
    obs = dt.blank_inputs(jnp.stack([data["visibility"], data["occupancy"]], -1), shown)
    ref_logits, ref_hidden, _ = dt.run_hidden(cfg, params, obs)
    assert logits.dtype == np.float32 and hidden.dtype == np.float16
    np.testing.assert_allclose(logits, ref_logits, atol=1e-5)
    np.testing.assert_allclose(hidden, np.asarray(ref_hidden, np.float16), atol=1e-3)


def test_class_labels_follow_the_semantic_convention():
    classes = np.array([[[[0, 1, 2, 3, 4, 4]]]], np.int8)  # free, static, ped, cyc, veh, veh
    occupancy = np.array([[[[1, 1, 1, 1, 1, 0]]]], np.uint8)
    labels, labelled = sem.class_labels(classes, occupancy)
    assert labelled.tolist() == [[[[0, 1, 1, 1, 1, 0]]]]
    assert labels[labelled > 0].tolist() == [0, 1, 2, 3]  # background, ped., cyc., vehicle
    assert labels.dtype == np.int32 and labelled.dtype == np.uint8


@pytest.mark.parametrize("head, out", [(sem.multiclass_head(), (2, 5, 6, 4)),
                                       (sem.binary_head(), (2, 5, 6)),
                                       (sem.decoder_head(hidden_features=3), (2, 5, 6))])
def test_head_shapes_and_parameters(head, out):
    hp = sem.init_head(_key(0), head, 7)
    logits = sem.apply_head(hp, head, jnp.ones((2, 5, 6, 7)))
    assert logits.shape == out and logits.dtype == jnp.float32
    n = sum(x.size for x in jax.tree.leaves(hp))
    assert n == {"softmax": 7 * 7 * 7 * 4 + 4, "sigmoid": 7 * 7 * 7 + 1,
                 "mlp": 7 * 7 * 7 * 3 + 3 + 3 + 1}[head.kind]
    with pytest.raises(ValueError, match="kind"):
        sem.HeadConfig(kind="relu")


# ----------------------------------------------------------------------------- gradients
def _batch(n=2, seed=0):
    return {k: jnp.asarray(v) for k, v in _take(_toy_scenes(n, seed), slice(None)).items()}


@pytest.mark.parametrize("head", [sem.multiclass_head(), sem.decoder_head()])
def test_frozen_tracker_gets_no_gradient_head_does(tiny, head):
    cfg, tracker = tiny
    hp = sem.init_head(_key(1), head, sem.in_features(cfg, head))
    batch = _batch()
    if head.mask == "predicted":  # make the tracker predict occupancy everywhere
        tracker = {**tracker, "decoder": {**tracker["decoder"], "b": tracker["decoder"]["b"] + 9}}
    loss = lambda h, t: sem.semantic_loss(cfg, head, {"head": h}, {**batch, "tracker": t})[0]
    g_head, g_tracker = jax.jit(jax.grad(loss, argnums=(0, 1)))(hp, tracker)
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(g_tracker))
    assert all(float(jnp.max(jnp.abs(g))) > 0.0 for g in jax.tree.leaves(g_head))


def test_train_head_updates_only_the_head_unless_unfrozen(tiny):
    cfg, tracker = tiny
    data = _toy_scenes(4)
    tc = TrainConfig(steps=3, batch_size=2, eval_every=3, log_every=3)
    head = sem.binary_head()
    labels_dyn = {**data, "labels": (data["labels"] > 0).astype(np.int32)}
    make = lambda split, idx: _take(labels_dyn, idx)
    frozen, res = sem.train_head(_key(0), cfg, head, tracker, make, 4, 0, tc)
    assert set(frozen) == {"head", "tracker"} and res.steps_run == 3
    for a, b in zip(jax.tree.leaves(frozen["tracker"]), jax.tree.leaves(tracker)):
        assert np.array_equal(a, b)
    h0 = sem.init_head(_key(0), head, sem.in_features(cfg, head))
    assert not np.allclose(frozen["head"]["out"]["w"], h0["out"]["w"])
    joint, _ = sem.train_head(_key(0), cfg, head, tracker, make, 4, 0, tc,
                              freeze_tracker=False)
    # Unfrozen (the end-to-end variant), the same loss does reach and change the tracker.
    assert not np.allclose(joint["tracker"]["layers"][0]["w_gates"],
                           tracker["layers"][0]["w_gates"])
    with pytest.raises(ValueError, match="softmax"):
        sem.train_head(_key(0), cfg, head, tracker, make, 4, 2, tc, weights=[1, 1])


def test_head_learns_separable_shapes_on_frozen_random_tracker(tiny):
    cfg, tracker = tiny
    data, test = _toy_scenes(48, seed=0), _toy_scenes(8, seed=1)
    # Frozen tracker: its outputs are computed once and stored in the batch (the fast path).
    occ, hidden = jax.jit(sem.tracker_outputs, static_argnums=0)(cfg, tracker, data)
    data = {**data, "occupancy_logits": np.asarray(occ), "hidden": np.asarray(hidden)}
    weights = sem.class_weights(data["labels"], data["occupancy"])
    make = lambda split, idx: _take(data if split == "train" else test, idx)
    tc = TrainConfig(steps=300, batch_size=8, optimizer="adam", learning_rate=0.03,
                     eval_every=100, log_every=100, patience=None)
    params, res = sem.train_head(_key(0), cfg, sem.multiclass_head(), tracker, make,
                                 48, 8, tc, weights=weights)
    out = sem.predict(cfg, sem.multiclass_head(), params, {k: jnp.asarray(v) for k, v in
                                                           test.items()})
    conf = sem.confusion_matrix(out["labels"], test["labels"], out["mask"])
    assert int(conf.sum()) == int(test["occupancy"].sum())  # scored on occupied visible cells
    ious = sem.class_iou(conf)
    assert float(sem.global_iou(conf)) > 0.9 and float(jnp.min(ious)) > 0.7, conf
    assert res.history["train/loss"][-1] < 0.5 * res.history["train/loss"][0]


# ----------------------------------------------------------------------------- the 5.5 mask
def test_predicted_mask_ignores_invisible_and_predicted_free_cells():
    head = sem.decoder_head(hidden_features=3, kernel=3)
    rng = np.random.default_rng(0)
    hidden = jnp.asarray(rng.normal(size=(1, 2, 4, 4, 5)), jnp.float32)
    cfg = with_features(build("GRU3_16_ker3", grid_shape=(4, 4)), 5)  # last layer = 5 maps
    vis = np.ones((1, 2, 4, 4), np.float32)
    vis[0, :, 0, :] = 0  # row 0 unseen
    occ_logits = np.full((1, 2, 4, 4), 3.0, np.float32)
    occ_logits[0, :, :, 0] = -3.0  # column 0 predicted free
    labels = rng.integers(0, 2, size=(1, 2, 4, 4)).astype(np.int32)
    batch = {"visibility": vis, "occupancy": np.zeros_like(vis), "labels": labels,
             "shown": np.ones(2, bool), "hidden": hidden, "occupancy_logits": occ_logits}
    hp = sem.init_head(_key(0), head, 5)
    loss = lambda b: float(sem.semantic_loss(cfg, head, {"head": hp}, b)[0])
    mask = sem.loss_mask(head, batch, jnp.asarray(occ_logits))
    assert int(mask.sum()) == 2 * 3 * 3
    base = loss(batch)
    flipped = labels.copy()
    flipped[0, :, 0, :] ^= 1
    flipped[0, :, :, 0] ^= 1
    assert loss({**batch, "labels": flipped}) == base
    flipped[0, 1, 2, 2] ^= 1  # a visible, predicted-occupied cell does count
    assert loss({**batch, "labels": flipped}) != base


def test_labelled_mask_is_visible_occupied_or_label_mask():
    head = sem.multiclass_head()
    vis = np.array([[1, 1, 0]], np.float32)
    occ = np.array([[1, 0, 1]], np.float32)
    mask = sem.loss_mask(head, {"visibility": vis, "occupancy": occ}, None)
    assert mask.tolist() == [[True, False, False]]
    given = sem.loss_mask(head, {"visibility": vis, "occupancy": occ,
                                 "label_mask": np.ones_like(vis)}, None)
    assert given.tolist() == [[True, True, False]]


# ----------------------------------------------------------------------------- losses, weights
def test_class_weights_are_inverse_frequency():
    labels = np.array([[0, 0, 0, 1], [2, 1, 0, 3]])
    mask = np.array([[1, 1, 1, 1], [0, 1, 1, 0]])  # counted: 0,0,0,1,1,0 -> n = (4, 2, 0, 0)
    np.testing.assert_allclose(sem.class_weights(labels, mask), [6 / 4, 6 / 2, 0, 0])


def test_weighted_cross_entropy_golden():
    logits = jnp.log(jnp.array([[0.5, 0.25, 0.25], [0.1, 0.8, 0.1], [0.2, 0.2, 0.6]]))
    labels = jnp.array([0, 1, -7])  # the unmasked label may be anything
    mask = jnp.array([1, 1, 0])
    ce = -np.log([0.5, 0.8])
    np.testing.assert_allclose(sem.weighted_cross_entropy(logits, labels, mask), ce.mean(),
                               rtol=1e-6)
    w = jnp.array([1.0, 3.0, 5.0])
    np.testing.assert_allclose(sem.weighted_cross_entropy(logits, labels, mask, w),
                               (ce[0] + 3 * ce[1]) / 4, rtol=1e-6)


# ----------------------------------------------------------------------------- scores
# 3x3 hand example, classes 0..2; the centre-right cell is not counted.
TRUE = np.array([[0, 0, 1], [1, 2, 2], [2, 2, 0]])
PRED = np.array([[0, 1, 1], [1, 2, 0], [2, 0, 0]])
MASK = np.array([[1, 1, 1], [1, 1, 0], [1, 1, 1]])
# counted (true, pred): (0,0) (0,1) (1,1) (1,1) (2,2) (2,2) (2,0) (0,0)
CONF = [[2, 1, 0], [0, 2, 0], [1, 0, 2]]


def test_confusion_and_iou_golden():
    conf = sem.confusion_matrix(PRED, TRUE, MASK, 3)
    assert conf.tolist() == CONF
    # IoU: c0 2/(3+3-2)=0.5, c1 2/(2+3-2)=2/3, c2 2/(3+2-2)=2/3; global 6/(16-6) = 0.6.
    np.testing.assert_allclose(sem.class_iou(conf), [0.5, 2 / 3, 2 / 3], rtol=1e-6)
    np.testing.assert_allclose(sem.global_iou(conf), 0.6, rtol=1e-6)
    acc = 6 / 8
    np.testing.assert_allclose(sem.global_iou(conf), acc / (2 - acc), rtol=1e-6)
    # Classes 1+2 merged: tp = 4, row sum 5, column sum 5 -> 4 / 6.
    np.testing.assert_allclose(sem.merged_iou(conf, [1, 2]), 4 / 6, rtol=1e-6)
    table = sem.iou_table(np.pad(np.asarray(conf), ((0, 1), (0, 1))))
    assert table["background"] == pytest.approx(0.5) and np.isnan(table["vehicle"])
    assert table["global"] == pytest.approx(0.6)


def test_normalised_confusions_sum_to_one():
    conf = np.pad(np.array(CONF), ((0, 1), (0, 1)))  # a 4th class never seen
    rows, cols = sem.row_normalised(conf), sem.column_normalised(conf)
    np.testing.assert_allclose(rows.sum(1), [1, 1, 1, 0], rtol=1e-6)
    np.testing.assert_allclose(cols.sum(0), [1, 1, 1, 0], rtol=1e-6)
    np.testing.assert_allclose(rows[0], [2 / 3, 1 / 3, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(cols[:, 0], [2 / 3, 0, 1 / 3, 0], rtol=1e-6)


def test_dynamic_f1_golden():
    prob = np.array([[0.9, 0.8, 0.1], [0.6, 0.2, 0.3], [0.7, 0.1, 0.9]])
    labels = np.array([[1, 0, 1], [1, 0, 0], [0, 0, 1]])
    mask = np.array([[1, 1, 1], [1, 1, 1], [0, 1, 1]])  # (2, 0): a predicted cell not counted
    s = sem.dynamic_scores(prob, labels, mask)
    assert (int(s.tp), int(s.fp), int(s.fn)) == (3, 1, 1)
    assert float(s.f1) == pytest.approx(6 / 8)


@pytest.mark.parametrize("head", [sem.multiclass_head(), sem.decoder_head(hidden_features=3)])
def test_head_gradient_equals_the_scan_friendly_convolution(head, monkeypatch):
    """apply_head uses JAX's own convolution gradients (faster outside the scan); they must be
    the same sums as dtrack.conv.conv2d's custom VJP, to float rounding."""
    from dtrack import conv
    feats = jax.random.normal(_key(5), (2, T, *GRID, 6))
    params = sem.init_head(_key(6), head, 6)

    def grads():
        return jax.grad(lambda p: jnp.sum(jnp.sin(sem.apply_head(p, head, feats))))(params)

    shipped = grads()
    monkeypatch.setattr(sem, "conv2d_reference", conv.conv2d)
    custom = grads()
    for a, b in zip(jax.tree_util.tree_leaves(shipped), jax.tree_util.tree_leaves(custom)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert any(float(jnp.abs(a).max()) > 1e-3 for a in jax.tree_util.tree_leaves(shipped))
