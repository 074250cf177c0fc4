"""The fused GRU cell (`dtrack.conv.fused_cell`): its elementwise kernels against the
jax.numpy arithmetic they replace, and the fused update's values and gradients against the
autodiff update's (`fused_cell(False)`), for the cells the thesis uses (8, 9 and 16 maps;
per-map, per-pixel and layout-conditioned biases; an observation that is not differentiated).
Skipped where the native kernels are unavailable."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtrack import cell, conv, native
from dtrack import filter as dt
from dtrack.configs import LayerSpec, build, with_features
pytestmark = pytest.mark.skipif(not native.available(quiet=True),
                                reason="native kernels unavailable here")


def rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


def test_sigmoid_and_tanh_of_the_forward_stages_are_accurate_over_the_whole_range():
    """With bias 0 and h = 1 the gates kernel returns sigmoid(x) as g and as r h; with f = 0
    the candidate kernel returns h' = cand = tanh(x). Both within 2.5e-7 of the exact values,
    and tanh relatively accurate for tiny arguments (where 1 - 2 / (e^2x + 1) is not)."""
    x = jnp.concatenate([jnp.linspace(-100.0, 100.0, 4001), jnp.geomspace(1e-8, 1e-1, 256),
                         -jnp.geomspace(1e-8, 1e-1, 256), jnp.zeros(15)])
    x = x.reshape(1, 1, -1, 1).astype(jnp.float32)
    h = jnp.ones_like(x)
    g, rh = native.gru_forward_gates(jnp.concatenate([x, x], -1), jnp.zeros(2), h)
    exact_sig = 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))
    assert np.max(np.abs(np.asarray(g[..., :1]) - exact_sig)) < 2.5e-7
    np.testing.assert_array_equal(np.asarray(rh), np.asarray(g[..., 1:]))
    f_zero = jnp.concatenate([jnp.full_like(x, 0.0), jnp.ones_like(x)], -1)
    hn, cand = native.gru_forward_cand(x, jnp.zeros(1), f_zero, h)
    exact_tanh = np.tanh(np.asarray(x, np.float64))
    assert np.max(np.abs(np.asarray(cand) - exact_tanh)) < 2.5e-7
    tiny = (np.abs(exact_tanh) < 0.1) & (exact_tanh != 0)
    assert np.all(np.asarray(cand)[exact_tanh == 0] == 0)
    assert np.max(np.abs(np.asarray(cand)[tiny] / exact_tanh[tiny] - 1.0)) < 1e-6
    np.testing.assert_array_equal(np.asarray(hn), np.asarray(cand))


def test_the_forward_stages_keep_nan_and_saturate_at_infinity():
    """NaN in, NaN out (jax.numpy's sigmoid and tanh), so a NaN observation or parameter shows
    in the filter's output and loss; +-inf saturate to the limits."""
    x = jnp.array([jnp.nan, jnp.inf, -jnp.inf, 0.5], jnp.float32).reshape(1, 1, 4, 1)
    h = jnp.ones_like(x)
    g, _ = native.gru_forward_gates(jnp.concatenate([x, x], -1), jnp.zeros(2), h)
    f_zero = jnp.concatenate([jnp.zeros_like(x), jnp.ones_like(x)], -1)
    _, cand = native.gru_forward_cand(x, jnp.zeros(1), f_zero, h)
    np.testing.assert_array_equal(np.asarray(g[..., 0]).ravel()[:3], [np.nan, 1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(cand).ravel()[:3], [np.nan, 1.0, -1.0])


@pytest.mark.parametrize("c,cx,bias", [(8, 10, "map"), (16, 16, "pixel"), (9, 3, "full")])
def test_the_stage_kernels_compute_the_cells_arithmetic(c, cx, bias):
    """Each stage against its formula in jax.numpy, on random arrays of two images: the
    forward's bias + sigmoid, r h, bias + tanh and blend; the backward's three stages."""
    k = iter(jax.random.split(jax.random.key(0), 12))
    shape = (2, 5, 7)
    pre_g, dn, h, cand = (jax.random.normal(next(k), shape + (m,)) for m in (2 * c, c, c, c))
    b = {"map": (2 * c,), "pixel": shape[1:] + (2 * c,), "full": shape + (2 * c,)}[bias]
    bg = jax.random.normal(next(k), b)
    g, rh = native.gru_forward_gates(pre_g, bg, h)
    want_g = jax.nn.sigmoid(pre_g + jnp.broadcast_to(bg, pre_g.shape))
    assert rel(g, want_g) < 1e-6 and rel(rh, want_g[..., c:] * h) < 1e-6
    pre_c = jax.random.normal(next(k), shape + (c,))
    bc = bg[..., :c]
    hn, cd = native.gru_forward_cand(pre_c, bc, g, h)
    want_c = jnp.tanh(pre_c + jnp.broadcast_to(bc, pre_c.shape))
    f, r = g[..., :c], g[..., c:]
    assert rel(cd, want_c) < 1e-6 and rel(hn, f * h + (1 - f) * want_c) < 1e-6
    dxr = jax.random.normal(next(k), shape + (cx + c,))
    dxh = jax.random.normal(next(k), shape + (cx + c,))
    assert rel(native.gru_backward_a(dn, g, cand), dn * (1 - f) * (1 - cand * cand)) < 1e-6
    want_b = jnp.concatenate([dn * (h - cand), dxr[..., cx:] * h], -1) * g * (1 - g)
    assert rel(native.gru_backward_b(dn, g, h, cand, dxr), want_b) < 1e-6
    dh, dx = native.gru_backward_c(dn, g, dxr, dxh)
    assert rel(dh, dn * f + dxr[..., cx:] * r + dxh[..., cx:]) < 1e-6
    assert dx.shape == shape + (cx,) and rel(dx, dxr[..., :cx] + dxh[..., :cx]) < 1e-6


def test_the_stages_name_what_is_wrong_with_their_inputs():
    h = jnp.zeros((1, 4, 4, 8))
    with pytest.raises(ValueError, match="gru_backward_a: needs float32 arrays sharing"):
        native.gru_backward_a(h, jnp.zeros((1, 4, 5, 16)), h)
    with pytest.raises(ValueError, match="gru_forward_gates: .* and bias"):
        native.gru_forward_gates(jnp.zeros((1, 4, 4, 16)), jnp.zeros(16, jnp.int32), h)


@pytest.mark.parametrize("c,cx,pixel_bias,layout,dilation", [
    (8, 2, False, False, 1), (16, 16, True, False, 2), (9, 9, False, True, 1)])
def test_the_fused_update_has_the_autodiff_updates_values_and_gradients(
        c, cx, pixel_bias, layout, dilation):
    """One GRU step, two leading batch dims: h' and the gradients of a loss of it with respect
    to every parameter, the state, the input and the layout biases agree with the autodiff
    path's to float rounding, and the fused path is what was traced (its kernels in the HLO,
    the 16-map layer's 32-map gates on the native forward kernel)."""
    spec = LayerSpec("gru", c, 3, dilation)
    hw = (9, 11)
    params = cell.init_layer(jax.random.key(1), spec, cx, hw if pixel_bias else None)
    params = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.key(2), a.shape),
                          params)
    k = jax.random.split(jax.random.key(3), 4)
    h = jax.random.normal(k[0], (2, 3, *hw, c))
    x = jax.random.normal(k[1], (2, 3, *hw, cx))
    ctx = ({"b_gates": jax.random.normal(k[2], (2, 3, *hw, 2 * c)),
            "b_cand": jax.random.normal(k[3], (2, 3, *hw, c))} if layout else None)

    def loss(p, h, x, ctx):
        return jnp.sum(jnp.sin(3.0 * cell.gru_step(p, h, x, spec, ctx)))

    with conv.fused_cell(False):
        want = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))(params, h, x, ctx)
    with conv.fused_cell():
        fused = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))
        got = fused(params, h, x, ctx)
        hlo = fused.lower(params, h, x, ctx).as_text()
    for name in ("dtrack_gru_forward_gates", "dtrack_gru_forward_cand", "dtrack_gru_backward_a",
                 "dtrack_gru_backward_b", "dtrack_gru_backward_c"):
        assert name in hlo
    if c == 16:  # the 32-map gates come out of the native forward kernel (on YNNPACK without)
        assert any(f"@{native.TARGET}" in line and line.rstrip().endswith(
            "-> tensor<6x9x11x32xf32>") for line in hlo.splitlines())
    assert abs(float(got[0] - want[0])) < 1e-5 * abs(float(want[0]))
    for a, b in zip(jax.tree.leaves(got[1]), jax.tree.leaves(want[1])):
        assert a.shape == b.shape and rel(a, b) < 2e-5


def test_the_filters_sequence_loss_and_gradient_agree_with_the_autodiff_path():
    """The sequence loss of GRU3_VO (warp, 8 maps) and of the dilated per-pixel-bias model (16
    maps), 6 frames, 3 of them blanked, and their gradients: with the fused cell as without it,
    to float rounding. The observation's cotangent is never formed: no input-gradient
    convolution has the first layer's 2 + C input maps as its output."""
    for name, feats in (("GRU3_VO", 8), ("GRU3DilConvBias_16", 16)):
        tcfg = with_features(build(name, grid_shape=(12, 12)), feats, 3)
        params = dt.init_params(jax.random.key(0), tcfg)
        rng = np.random.default_rng(1)
        vis = (rng.random((2, 6, 12, 12)) > 0.3).astype(np.float32)
        batch = {"visibility": vis, "occupancy": vis * (rng.random(vis.shape) > 0.8),
                 "ego": (rng.normal(size=(2, 6, 3)) * [0.5, 0.5, 0.1]).astype(np.float32),
                 "shown": np.array([True] * 3 + [False] * 3)}
        batch = jax.tree.map(jnp.asarray, batch)
        fn = lambda p: dt.sequence_loss(tcfg, p, batch)[0]  # noqa: E731
        with conv.fused_cell(False):
            want = jax.jit(jax.value_and_grad(fn))(params)
        with conv.fused_cell():
            step = jax.jit(jax.value_and_grad(fn))
            got = step(params)
            hlo = step.lower(params).as_text()
        assert "dtrack_gru_backward_c" in hlo
        first = tcfg.input_channels + tcfg.layers[0].features
        assert f"x{first}xf32>" not in "".join(
            line.split("->")[-1] for line in hlo.splitlines() if native.TARGET in line)
        assert abs(float(got[0] - want[0])) < 1e-6 * abs(float(want[0]))
        for a, b in zip(jax.tree.leaves(got[1]), jax.tree.leaves(want[1])):
            assert rel(a, b) < 2e-5
