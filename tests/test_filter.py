"""The public filter API: shapes, scan == Python loop, blanking, ego handling, input errors, and
the training loss against the same filter on plain convolutions."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import conv
from dtrack import filter as dt
from dtrack.configs import NAMES, LayerSpec, build

GRID = (12, 12)


def _obs(key, lead, t=None):
    shape = (*lead, *(() if t is None else (t,)), *GRID)
    vis = (jax.random.uniform(key, shape) > 0.3).astype(jnp.float32)
    occ = vis * (jax.random.uniform(jax.random.fold_in(key, 1), shape) > 0.8).astype(vis.dtype)
    return jnp.stack([vis, occ], -1)


def _setup(name, **kw):
    cfg = build(name, grid_shape=GRID, cell_size=0.5, **kw)
    return cfg, dt.init_params(jax.random.key(0), cfg)


@pytest.mark.parametrize("name", NAMES)
def test_every_named_config_steps_with_right_shapes(name):
    cfg, params = _setup(name)
    state = dt.init_state(cfg, (2,))
    ego = jnp.zeros((2, 3)) if cfg.ego_warp else None
    new, prob = dt.step(cfg, params, state, _obs(jax.random.key(1), (2,)), ego)
    assert prob.shape == (2, *GRID) and prob.dtype == jnp.float32
    assert [h.shape for h in new] == [(2, *GRID, c) for c in cfg.hidden_features]
    assert bool(jnp.all((prob > 0) & (prob < 1)))


def test_receptive_fields_match_thesis():
    # Thesis 4.3: 7x7 (ker3), 13x13 (ker5), 19x19 (ker7), 15x15 (dilated 3x3), 19x19 (_A).
    rf = {n: build(n).receptive_field for n in
          ["GRU3_16_ker3", "GRU3_16_ker5", "GRU3_16_ker7", "GRU3DilConv_16", "GRU3DilConv_16_A"]}
    assert rf == {"GRU3_16_ker3": 7, "GRU3_16_ker5": 13, "GRU3_16_ker7": 19,
                  "GRU3DilConv_16": 15, "GRU3DilConv_16_A": 19}


def test_dilation_cuts_parameters_about_threefold():
    p = lambda n: dt.count_params(dt.init_params(jax.random.key(0), build(n, grid_shape=GRID)))
    ratio = p("GRU3_16_ker5") / p("GRU3DilConv_16")
    assert 2.3 < ratio < 3.2  # "a parameter factor reduction of nearly 3"


def test_static_biases_are_per_pixel():
    cfg, params = _setup("GRU3DilConvBias_48")
    assert params["layers"][0]["b_gates"].shape == (*GRID, 32)
    assert params["layers"][2]["b_cand"].shape == (*GRID, 16)
    assert params["decoder"]["w"].shape[2] == 48  # full hidden state decoded


@pytest.mark.parametrize("name", ["GRU3_VO", "GRU3_no_VO", "RNN16_encoder"])
def test_step_loop_equals_scanned_run(name):
    cfg, params = _setup(name)
    obs = _obs(jax.random.key(2), (2,), t=5)
    ego = jax.random.normal(jax.random.key(3), (2, 5, 3)) * jnp.array([[[0.5, 0.5, 0.3]]])
    probs, final = dt.run(cfg, params, obs, ego)
    state = dt.init_state(cfg, (2,))
    for t in range(5):
        state, p = dt.step(cfg, params, state, obs[:, t], ego[:, t])
        np.testing.assert_allclose(p, probs[:, t], atol=1e-5)
    for a, b in zip(state, final):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_blanked_inputs_do_not_reach_the_filter_and_predict_rolls_forward():
    cfg, params = _setup("GRU3_VO")
    obs = _obs(jax.random.key(4), (), t=8)
    ego = jax.random.normal(jax.random.key(5), (8, 3)) * 0.3
    shown = jnp.arange(8) < 4
    other = obs.at[4:].set(1.0 - obs[4:])  # different observations in the blanked span
    a, _ = dt.run(cfg, params, dt.blank_inputs(obs, shown), ego)
    b, _ = dt.run(cfg, params, dt.blank_inputs(other, shown), ego)
    np.testing.assert_array_equal(a, b)
    _, state = dt.run(cfg, params, obs[:4], ego[:4])
    np.testing.assert_allclose(dt.predict(cfg, params, state, 4, ego[4:]), a[4:], atol=1e-5)


def test_ego_is_ignored_without_warp_and_identity_ego_is_no_warp():
    cfg_no, params = _setup("GRU3_no_VO")
    cfg_vo = build("GRU3_VO", grid_shape=GRID, cell_size=0.5)
    obs = _obs(jax.random.key(6), (), t=4)
    ego = jax.random.normal(jax.random.key(7), (4, 3))
    a, _ = dt.run(cfg_no, params, obs, ego)
    b, _ = dt.run(cfg_no, params, obs, None)
    c, _ = dt.run(cfg_vo, params, obs, jnp.zeros((4, 3)))
    d, _ = dt.run_logits(cfg_vo, params, obs, ego)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a, c, atol=1e-6)
    a_logits, _ = dt.run_logits(cfg_no, params, obs, ego)
    assert float(jnp.abs(a_logits - d).max()) > 1e-2  # the warp really acts on the state


def test_sequence_loss_is_finite_and_differentiable():
    cfg, params = _setup("GRU3_VO")
    obs = _obs(jax.random.key(8), (2,), t=6)
    batch = {"visibility": obs[..., 0], "occupancy": obs[..., 1], "shown": jnp.arange(6) < 3,
             "ego": jnp.zeros((2, 6, 3))}
    loss, grads = jax.jit(jax.value_and_grad(lambda p: dt.sequence_loss(cfg, p, batch)[0]))(params)
    # The loss is the BCE of the filter run on the blanked inputs, over the visible cells of
    # every frame (blanked ones included), computed here by hand in float64.
    blanked = dt.blank_inputs(obs, batch["shown"])
    logits = np.asarray(dt.run_logits(cfg, params, blanked, batch["ego"])[0], np.float64)
    y, vis = np.asarray(obs[..., 1], np.float64), np.asarray(obs[..., 0]) > 0.5
    bce = np.logaddexp(0.0, logits) - y * logits
    assert float(loss) == pytest.approx(bce[vis].mean(), rel=1e-5)
    norms = [float(jnp.abs(g).sum()) for g in jax.tree_util.tree_leaves(grads)]
    assert all(np.isfinite(norms)) and sum(n > 0 for n in norms) == len(norms)


def test_blank_inputs_keeps_shown_steps_and_the_kept_cells():
    obs = _obs(jax.random.key(9), (2,), t=4)  # (2, 4, H, W, 2)
    shown = jnp.array([True, False, True, False])
    keep = jnp.zeros((4, *obs.shape[2:4]), bool).at[:, 0].set(True)  # first row always kept
    out = np.asarray(dt.blank_inputs(obs, shown, keep))
    np.testing.assert_array_equal(out[:, [0, 2]], np.asarray(obs)[:, [0, 2]])
    np.testing.assert_array_equal(out[:, [1, 3], 0], np.asarray(obs)[:, [1, 3], 0])
    assert not out[:, [1, 3], 1:].any()
    np.testing.assert_array_equal(np.asarray(dt.blank_inputs(obs, shown)[:, [1, 3]]), 0.0)
    batch = {"visibility": obs[..., 0], "occupancy": obs[..., 1], "shown": shown, "keep": keep}
    np.testing.assert_array_equal(np.asarray(dt.batch_inputs(batch)), out)


def test_step_compiles_once_for_new_values():
    cfg, params = _setup("GRU3_VO")
    state = dt.init_state(cfg)
    before = dt.trace_counts()["step"]
    for t in range(4):
        state, _ = dt.step(cfg, params, state, _obs(jax.random.key(t), ()), jnp.array([0.1 * t, 0., 0.]))
    assert dt.trace_counts()["step"] - before <= 1


def test_bad_inputs_raise_clear_errors():
    cfg, params = _setup("GRU3_VO")
    state = dt.init_state(cfg)
    good = _obs(jax.random.key(9), ())
    with pytest.raises(ValueError, match=r"obs must have shape .*12, 12, 2.*got \(10, 12, 2\)"):
        dt.step(cfg, params, state, jnp.zeros((10, 12, 2)), jnp.zeros(3))
    with pytest.raises(ValueError, match="obs contains NaN"):
        dt.step(cfg, params, state, good.at[0, 0, 0].set(jnp.nan), jnp.zeros(3))
    with pytest.raises(ValueError, match="ego contains NaN or infinite"):
        dt.step(cfg, params, state, good, jnp.array([0.0, jnp.inf, 0.0]))
    with pytest.raises(ValueError, match=r"ego must have shape \(3,\)"):
        dt.step(cfg, params, state, good, jnp.zeros(2))
    with pytest.raises(ValueError, match="warps its state by the ego-motion"):
        dt.step(cfg, params, state, good)
    with pytest.raises(ValueError, match="state must be per-layer arrays"):
        dt.step(cfg, params, dt.init_state(cfg, (2,)), good, jnp.zeros(3))
    with pytest.raises(ValueError, match="unknown tracker name 'GRU9'"):
        build("GRU9")
    with pytest.raises(ValueError, match="n_steps must be >= 1"):
        dt.predict(cfg, params, state, 0, jnp.zeros((0, 3)))


@pytest.mark.parametrize("name,overrides", [
    ("GRU3_VO", {"layers": tuple(LayerSpec("gru", 8, 5) for _ in range(3))}),
    ("GRU3DilConvBias_16", {}), ("RNN16_encoder", {}), ("DynamicKernels", {})])
def test_training_loss_and_gradients_equal_plain_convolutions(name, overrides):
    # The shipped formulation (stacked-part convolutions, split weight gradients, the decoder by
    # taps, the per-pixel kernels' convolution) against the same filter on plain lax
    # convolutions and JAX's own autodiff. DynamicBiases adds no custom gradient beyond these
    # (its biases are plain additions); test_context checks its gradients reach the layout net.
    cfg, params = _setup(name, **overrides)
    obs = _obs(jax.random.key(10), (2,), t=6)
    batch = {"visibility": obs[..., 0], "occupancy": obs[..., 1], "shown": jnp.arange(6) < 3,
             "ego": jax.random.normal(jax.random.key(11), (2, 6, 3)) * jnp.array([[[0.5, 0.5, 0.2]]])}
    if cfg.layout_channels:
        batch["layout"] = jax.random.uniform(jax.random.key(12), (2, *GRID, cfg.layout_channels))
    loss = lambda p: dt.sequence_loss(cfg, p, batch)[0]
    got_loss, got = jax.jit(jax.value_and_grad(loss))(params)
    with conv.lax_gradients():
        want_loss, want = jax.jit(jax.value_and_grad(loss))(params)
    assert abs(float(got_loss - want_loss)) <= 1e-5 * abs(float(want_loss))
    for path, a, b in zip(*zip(*jax.tree_util.tree_flatten_with_path(got)[0]),
                          jax.tree.leaves(want)):
        rel = float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))
        assert rel < 1e-5, (jax.tree_util.keystr(path), rel)


def test_rematerialised_training_has_the_same_loss_and_gradients_and_saves_memory():
    cfg, params = _setup("GRU3_VO")
    obs = _obs(jax.random.key(17), (2,), t=8)
    batch = {"visibility": obs[..., 0], "occupancy": obs[..., 1], "shown": jnp.arange(8) < 4,
             "ego": jax.random.normal(jax.random.key(18), (2, 8, 3)) * 0.3}
    compiled = [jax.jit(jax.value_and_grad(lambda p, r=remat: dt.sequence_loss(
        cfg, p, batch, remat=r)[0])).lower(params).compile() for remat in (False, True)]
    (want_loss, want), (got_loss, got) = (c(params) for c in compiled)
    assert float(got_loss) == pytest.approx(float(want_loss), rel=1e-6)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    plain, remat = (c.memory_analysis().temp_size_in_bytes for c in compiled)
    assert remat < plain  # the per-step activations are no longer stored


@pytest.mark.parametrize("name", ["GRU3_VO", "GRU3DilConvBias_16", "RNN16_encoder"])
def test_pytorch_reference_has_the_same_parameters_loss_and_gradients(name):
    # experiments.torch_reference (the speed comparison's PyTorch twin) computes this filter.
    pytest.importorskip("torch")
    from experiments import torch_reference as tr

    cfg, params = _setup(name)
    params = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.key(13), x.shape),
                          params)
    obs = _obs(jax.random.key(14), (2,), t=5)
    batch = {"visibility": obs[..., 0], "occupancy": obs[..., 1], "shown": jnp.arange(5) < 3,
             "ego": jax.random.normal(jax.random.key(15), (2, 5, 3)) * jnp.array([[[0.5, 0.5, 0.2]]])}
    loss, grads = jax.jit(jax.value_and_grad(lambda p: dt.sequence_loss(cfg, p, batch)[0]))(params)
    model = tr.from_dtrack(cfg, params)
    torch_loss = tr.sequence_loss(model, tr.to_torch_batch(batch))
    torch_loss.backward()
    assert tr.count_params(model) == dt.count_params(params)
    assert abs(torch_loss.item() - float(loss)) <= 1e-4 * abs(float(loss))
    want = tr.from_dtrack(cfg, grads).state_dict()  # dtrack's gradients in PyTorch's layout
    for key, p in model.named_parameters():
        np.testing.assert_allclose(p.grad.numpy(), want[key].numpy(), rtol=1e-3, atol=1e-5,
                                   err_msg=key)
