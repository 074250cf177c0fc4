"""Deep ensembles: K identical members equal the single model (run, step, predict), members
differ by their keys, and joint training is one compile whose members match training alone (so
each member gets exactly its own gradient)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import ensemble, train
from dtrack import filter as dt
from dtrack.configs import with_features

GRID = (9, 9)


@pytest.fixture(scope="module")
def cfg():
    return with_features(dt.build("GRU3_VO", grid_shape=GRID, cell_size=1.0), 2, 3)


def _batch(seed=0, n=2, t=5):
    rng = np.random.default_rng(seed)
    vis = (rng.uniform(size=(n, t, *GRID)) < 0.8).astype(np.float32)
    occ = vis * (rng.uniform(size=vis.shape) < 0.2)
    ego = rng.normal(scale=0.3, size=(n, t, 3)).astype(np.float32)
    return {"visibility": vis, "occupancy": occ.astype(np.float32), "ego": ego,
            "shown": np.array([True, True, True, False, False])}


def test_identical_members_equal_single_model(cfg):
    single = dt.init_params(jax.random.key(3), cfg)
    params = ensemble.stack([single] * 3)
    b = _batch()
    obs = np.stack([b["visibility"][0], b["occupancy"][0]], -1)
    logits, state = ensemble.run_logits(cfg, params, obs, b["ego"][0])
    ref, ref_state = dt.run_logits(cfg, single, obs, b["ego"][0])
    assert logits.shape == (3, 5, *GRID)
    for m in range(3):
        np.testing.assert_allclose(logits[m], ref, atol=1e-5)
    future = ensemble.predict(cfg, params, state, 4)
    ref_future = dt.predict(cfg, single, ref_state, 4, ego=np.zeros((4, 3)))
    np.testing.assert_allclose(future[1], ref_future, atol=1e-5)
    mean, spread = ensemble.mean_and_spread(future)
    np.testing.assert_allclose(mean, ref_future, atol=1e-5)
    assert float(jnp.max(spread)) < 1e-5
    s1, p1 = ensemble.step(cfg, params, ensemble.init_state(cfg, 3), obs[0], b["ego"][0, 0])
    _, q1 = dt.step(cfg, single, dt.init_state(cfg), obs[0], b["ego"][0, 0])
    np.testing.assert_allclose(p1[2], q1, atol=1e-6)


def test_members_differ_by_their_keys(cfg):
    params = ensemble.init_params(jax.random.key(0), cfg, 2)
    assert ensemble.size(params) == 2
    w = params["layers"][0]["w_gates"]
    assert not np.allclose(w[0], w[1])
    np.testing.assert_array_equal(
        w[1], dt.init_params(jax.random.fold_in(jax.random.key(0), 1), cfg)["layers"][0]["w_gates"])


def test_joint_training_compiles_once_and_matches_member_trained_alone(cfg):
    data = _batch(2, n=4)
    make = lambda split, idx: {k: (v[idx] if k != "shown" else v) for k, v in data.items()}
    tcfg = train.TrainConfig(steps=3, batch_size=2, optimizer="adam", learning_rate=1e-2,
                             eval_every=3, log_every=1, ckpt_every=10)
    params = ensemble.init_params(jax.random.key(5), cfg, 2)
    fit = ensemble.fit(cfg, params, make, 4, 0, tcfg, progress=False)
    assert fit.traces["train_step"] == 1
    def loss_fn(p, batch, key):
        return dt.sequence_loss(cfg, p, batch)[0], {}
    alone = train.fit(ensemble.member(params, 1), loss_fn, make, 4, 0, tcfg, progress=False)
    for a, b in zip(jax.tree.leaves(ensemble.member(fit.params, 1)), jax.tree.leaves(alone.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_errors_name_the_argument(cfg):
    with pytest.raises(ValueError, match="k \\(ensemble members\\)"):
        ensemble.init_params(jax.random.key(0), cfg, 0)
    single = dt.init_params(jax.random.key(0), cfg)
    obs = np.zeros((2, *GRID, 2), np.float32)
    with pytest.raises(ValueError, match="params"):
        ensemble.run_logits(cfg, single, obs, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="n_steps"):
        ensemble.predict(cfg, ensemble.stack([single]), ensemble.init_state(cfg, 1), 0)


def test_vmap_and_map_strategies_agree():
    cfg = with_features(dt.build("GRU3_no_VO", grid_shape=(7, 7), cell_size=1.0), 2, 3)
    params = ensemble.init_params(jax.random.key(1), cfg, 2)
    obs = np.zeros((3, 7, 7, 2), np.float32)
    obs[..., 0] = 1.0
    obs[:, 3, 3, 1] = 1.0
    out = {}
    try:
        for name in ("map", "vmap"):
            ensemble.set_strategy(name)
            out[name] = np.asarray(ensemble.run_logits(cfg, params, obs)[0])
    finally:
        ensemble.set_strategy(None)
    np.testing.assert_allclose(out["map"], out["vmap"], atol=1e-5)
    with pytest.raises(ValueError, match="strategy"):
        ensemble.set_strategy("pmap")
