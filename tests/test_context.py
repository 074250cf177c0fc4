"""Chapter 6 trackers (thesis Table 6.2): the layout-conditioned filters through the public API."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import filter as dt
from dtrack.configs import CONTEXT_NAMES, build
from dtrack.layout_net import head_channels

GRID = (10, 11)


@functools.cache
def _setup(name, trained=False):
    """Config and initial parameters; `trained` gives the Dynamic Biases heads (zero at
    initialisation) random weights, as training would, so the layout reaches the filter."""
    cfg = build(name, grid_shape=GRID, cell_size=1.0)
    params = jax.jit(dt.init_params, static_argnums=1)(jax.random.key(0), cfg)
    if trained and cfg.dynamic == "biases":
        heads = [dict(h, w=0.3 * jax.random.normal(jax.random.key(i + 7), h["w"].shape))
                 for i, h in enumerate(params["layout_net"]["heads"])]
        params = {**params, "layout_net": {**params["layout_net"], "heads": heads}}
    return cfg, params


def _obs(key, lead):
    vis = (jax.random.uniform(key, (*lead, *GRID)) > 0.3).astype(jnp.float32)
    occ = vis * (jax.random.uniform(jax.random.fold_in(key, 1), vis.shape) > 0.8).astype(vis.dtype)
    return jnp.stack([vis, occ], -1)


def _layout(seed, lead=()):
    return (jax.random.uniform(jax.random.key(seed), (*lead, *GRID, 2)) > 0.6).astype(jnp.float32)


def test_table_6_2_characteristics():
    cfgs = {n: build(n, grid_shape=GRID) for n in CONTEXT_NAMES}
    assert [(c.static_biases, c.dynamic) for c in cfgs.values()] == [
        (False, "none"), (True, "none"), (False, "biases"), (False, "kernels")]
    for c in cfgs.values():  # 2 layers x 9 GRU maps, 5x5, full state decoded 7x7
        assert c.hidden_features == (9, 9) and {s.kernel for s in c.layers} == {5}
        assert c.decode == "all" and c.decoder_kernel == 7
    _, p = _setup("DynamicKernels")
    assert "w_cand" not in p["layers"][0] and "b_cand" not in p["layers"][0]
    assert p["layers"][0]["w_mix"].shape == (1, 1, 2 + 9, 9)
    assert head_channels(cfgs["DynamicKernels"]) == (225, 225)
    assert head_channels(cfgs["DynamicBiases"]) == (27, 27)


@pytest.mark.parametrize("name", ["StaticBiases", "DynamicBiases"])  # others: tests below
def test_context_models_step_with_right_shapes(name):
    cfg, params = _setup(name, trained=True)
    state = dt.init_state(cfg, (2,))
    obs = _obs(jax.random.key(1), (2,))
    new, prob = dt.step(cfg, params, state, obs, layout=_layout(0))
    assert prob.shape == (2, *GRID) and [h.shape for h in new] == [(2, *GRID, 9)] * 2
    _, logits = dt.step_logits(cfg, params, state, obs, layout=_layout(0))
    np.testing.assert_allclose(prob, jax.nn.sigmoid(logits), atol=1e-6)
    # Static biases are learned per cell and ignore the layout; dynamic ones are generated from it.
    other = dt.step(cfg, params, state, obs, layout=_layout(3))[1]
    differs = float(jnp.abs(other - prob).max()) > 1e-6
    assert differs == (name == "DynamicBiases")


def test_dynamic_kernel_heads_are_scaled_by_one_fiftieth():
    """The heads' weights are Glorot like any other and the layout-dependent kernel part is
    those weights times 1/50, so gradients reach them 50x smaller too."""
    from dtrack.layout_net import layout_context
    cfg, p = _setup("DynamicKernels")
    # Glorot uniform for a 1x1 head with 16 inputs and 225 outputs: std sqrt(6 / 241) / sqrt(3).
    assert float(jnp.std(p["layout_net"]["heads"][0]["w"])) == pytest.approx(
        np.sqrt(6 / (16 + 225)) / np.sqrt(3), rel=0.1)
    layout = _layout(0)
    shared = p["layout_net"]["heads"][0]["b"].reshape(25, 9)
    varying = layout_context(p["layout_net"], layout, cfg)[0]["kernels"] - shared[None, None]
    unscaled = layout_context(p["layout_net"], layout, cfg.replace(dynamic_init_scale=1.0))
    assert np.allclose(50 * varying, unscaled[0]["kernels"] - shared[None, None], atol=1e-5)


def test_dynamic_kernels_start_from_a_shared_glorot_kernel():
    """The generated kernels start as one shared 5x5 kernel per map (the heads' biases, Glorot
    scale) plus a layout-dependent part ~1/50 as large, so the candidate state is not blind."""
    from dtrack.layout_net import layout_context
    cfg, p = _setup("DynamicKernels")
    kernels = layout_context(p["layout_net"], _layout(0), cfg)[0]["kernels"]  # (H, W, 25, 9)
    shared = p["layout_net"]["heads"][0]["b"].reshape(25, 9)
    assert float(jnp.std(shared)) == pytest.approx(np.sqrt(6 / 50) / np.sqrt(3), rel=0.15)
    varying = kernels - shared[None, None]
    assert 0 < float(jnp.std(varying)) < float(jnp.std(shared)) / 20


def test_scan_equals_step_loop_and_layout_matters():
    cfg, params = _setup("DynamicKernels")
    obs = jnp.stack([_obs(jax.random.fold_in(jax.random.key(3), t), ()) for t in range(4)])
    lay = _layout(1)
    probs, _ = dt.run(cfg, params, obs, layout=lay)
    state, loop = dt.init_state(cfg), []
    for t in range(4):
        state, p = dt.step(cfg, params, state, obs[t], layout=lay)
        loop.append(p)
    np.testing.assert_allclose(probs, jnp.stack(loop), atol=1e-5)
    for name in ("DynamicBiases", "DynamicKernels"):
        cfg, params = _setup(name, trained=True)
        a = dt.run_logits(cfg, params, obs, layout=_layout(1))[0]
        b = dt.run_logits(cfg, params, obs, layout=_layout(2))[0]
        assert float(jnp.abs(a - b).max()) > 1e-6, name
    cfg, params = _setup("Baseline")  # ignores the layout
    np.testing.assert_array_equal(dt.run(cfg, params, obs, layout=_layout(1))[0],
                                  dt.run(cfg, params, obs)[0])


def test_dynamic_biases_start_as_the_baseline():
    """Zero heads: at initialisation the layout changes nothing and the generated biases are 0,
    so the model is the Baseline with the same GRU weights; the heads still get a gradient."""
    from dtrack.layout_net import layout_context
    cfg, params = _setup("DynamicBiases")
    ctx = layout_context(params["layout_net"], _layout(1), cfg)
    assert all(float(jnp.abs(c[k]).max()) == 0.0 for c in ctx for k in ("b_gates", "b_cand"))
    obs = jnp.stack([_obs(jax.random.fold_in(jax.random.key(3), t), ()) for t in range(3)])
    np.testing.assert_array_equal(dt.run_logits(cfg, params, obs, layout=_layout(1))[0],
                                  dt.run_logits(cfg, params, obs, layout=_layout(2))[0])
    net = params["layout_net"]

    def total_bias(heads):
        return sum(jnp.sum(c["b_cand"]) + jnp.sum(c["b_gates"]) for c in
                   layout_context({**net, "heads": heads}, _layout(1), cfg))
    grad = jax.grad(total_bias)(net["heads"])[0]["w"]
    assert float(jnp.abs(grad).max()) > 0


def test_layout_errors():
    cfg, params = _setup("DynamicBiases")
    with pytest.raises(ValueError, match="conditioned on the road layout"):
        dt.run(cfg, params, jnp.zeros((3, *GRID, 2)))
    with pytest.raises(ValueError, match="layout must have shape"):
        dt.run(cfg, params, jnp.zeros((3, *GRID, 2)), layout=jnp.zeros((*GRID, 3)))
    with pytest.raises(ValueError, match="broadcastable"):
        dt.step(cfg, params, dt.init_state(cfg, (2,)), jnp.zeros((2, *GRID, 2)),
                layout=jnp.zeros((3, *GRID, 2)))
    with pytest.raises(ValueError, match="needs layout_channels"):
        build("Baseline", dynamic="kernels")


def test_sequence_loss_gradients_reach_the_filter_generating_network():
    cfg, params = _setup("DynamicKernels")
    obs = jnp.stack([_obs(jax.random.fold_in(jax.random.key(4), t), (2,)) for t in range(5)], 1)
    keep = jnp.zeros((5, *GRID), bool).at[:, 0].set(True)
    batch = {"visibility": obs[..., 0], "occupancy": obs[..., 1], "ego": jnp.zeros((2, 5, 3)),
             "shown": jnp.array([True, True, False, False, False]), "layout": _layout(5, (2,)),
             "keep": keep}
    (loss, aux), grads = jax.jit(jax.value_and_grad(
        lambda p: dt.sequence_loss(cfg, p, batch), has_aux=True))(params)
    assert np.isfinite(float(loss)) and aux["logits"].shape == (2, 5, *GRID)
    for leaf in jax.tree_util.tree_leaves(grads["layout_net"]):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    assert float(jnp.abs(grads["layout_net"]["heads"][1]["w"]).max()) > 0
