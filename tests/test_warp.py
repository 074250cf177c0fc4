"""Tests for dtrack.warp: golden shifts and turns, scipy cross-check, exact custom VJP."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.ndimage import map_coordinates

from dtrack.se2 import compose as compose_ego, inverse as invert_ego
from dtrack.warp import (_warp_reference, bilinear_sample,
                         sample_coords, warp)


def _map(seed, shape):
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


def _linear_map(shape):
    """Channels that are affine in (row, col): bilinear sampling reproduces them exactly."""
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    chans = [0.3 * i - 0.2 * j + 1.0, -0.1 * i + 0.4 * j, 0.05 * i + 0.07 * j - 2.0]
    return jnp.asarray(np.stack(chans[: shape[2]], axis=-1), jnp.float32)


def _shift(h, di, dj):
    """`out[i, j] = h[i - di, j - dj]`, zero where that falls off the grid."""
    out = np.zeros_like(h)
    H, W = h.shape[:2]
    out[max(di, 0):H + min(di, 0), max(dj, 0):W + min(dj, 0)] = \
        h[max(-di, 0):H + min(-di, 0), max(-dj, 0):W + min(-dj, 0)]
    return out


def _inside(coords, shape, margin=0.0):
    r, c = coords[..., 0], coords[..., 1]
    return ((r >= margin) & (r <= shape[0] - 1 - margin)
            & (c >= margin) & (c <= shape[1] - 1 - margin))


def _numpy_coords(shape, ego, cell_size, origin):
    """Independent float64 transcription of docs/conventions.md, in metres."""
    c_i, c_j = origin
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    x, y = (c_i - i) * cell_size, (j - c_j) * cell_size
    dx, dy, th = ego
    qx = np.cos(th) * x - np.sin(th) * y + dx
    qy = np.sin(th) * x + np.cos(th) * y + dy
    return np.stack([c_i - qx / cell_size, c_j + qy / cell_size], axis=-1)


# --- golden values -------------------------------------------------------------------------

def test_identity_is_exact():
    h = _map(0, (7, 9, 3))
    for cell_size in (1.0, 0.2):
        out = warp(h, jnp.zeros(3), cell_size=cell_size)
        np.testing.assert_array_equal(out, h)
        assert out.shape == h.shape and out.dtype == jnp.float32


@pytest.mark.parametrize("cell_size", [1.0, 0.2])
def test_integer_translation_is_zero_filled_shift(cell_size):
    # Moving forward (+X) by k cells brings the world k rows closer: new[i, j] = old[i - k, j].
    # Moving right (+Y) by k cells moves the world k columns left: new[i, j] = old[i, j + k].
    h = np.asarray(_map(1, (7, 9, 2)))
    ego = jnp.array([2.0 * cell_size, -1.0 * cell_size, 0.0])
    out = warp(jnp.asarray(h), ego, cell_size=cell_size)
    np.testing.assert_array_equal(out, _shift(h, 2, 1))  # new[i, j] = old[i - 2, j - 1]


def test_one_bright_cell_ahead_comes_closer():
    h = np.zeros((5, 5, 1), np.float32)
    h[0, 2] = 1.0  # two cells ahead of the sensor at (2, 2)
    out = np.asarray(warp(jnp.asarray(h), jnp.array([1.0, 0.0, 0.0])))
    assert out[1, 2, 0] == 1.0 and out.sum() == 1.0
    half = np.asarray(warp(jnp.asarray(h), jnp.array([0.5, 0.0, 0.0])))
    assert half[0, 2, 0] == 0.5 and half[1, 2, 0] == 0.5 and half.sum() == 1.0


@pytest.mark.parametrize("dtheta, k", [(np.pi / 2, 1), (-np.pi / 2, -1), (np.pi, 2)])
def test_quarter_turns_are_rot90(dtheta, k):
    # A right (clockwise) yaw of +pi/2 turns the world counter-clockwise on the image:
    # new[i, j] = old[j, N - 1 - i] = jnp.rot90(old, k=1), on an odd square grid about its centre.
    h = _map(2, (9, 9, 3))
    out = warp(h, jnp.array([0.0, 0.0, dtheta]))
    np.testing.assert_allclose(out, jnp.rot90(h, k=k, axes=(0, 1)), atol=1e-5)


def test_ego_inverse_and_composition():
    a, b = jnp.array([0.7, -1.3, 0.4]), jnp.array([-0.2, 2.1, -1.1])
    np.testing.assert_allclose(compose_ego(a, invert_ego(a)), 0.0, atol=1e-6)
    np.testing.assert_allclose(compose_ego(invert_ego(a), a), 0.0, atol=1e-6)
    # Associativity with a third pose pins the composition order.
    c = jnp.array([1.5, 0.3, 0.8])
    np.testing.assert_allclose(compose_ego(compose_ego(a, b), c),
                               compose_ego(a, compose_ego(b, c)), atol=1e-5)


def test_whole_cell_move_then_inverse_is_identity_inside():
    # Whole-cell shift plus a quarter turn: no interpolation, so the round trip is exact on the
    # cells that never left the grid (where an all-ones map survives) and zero elsewhere.
    h = _map(3, (9, 9, 2))
    ego = jnp.array([2.0, -1.0, np.pi / 2])
    round_trip = lambda x: warp(warp(x, ego), invert_ego(ego))  # noqa: E731
    back, kept = np.asarray(round_trip(h)), np.asarray(round_trip(jnp.ones_like(h)))
    mask = np.abs(kept - 1) < 1e-5
    assert 30 < mask[..., 0].sum() < 81
    np.testing.assert_allclose(back[mask], np.asarray(h)[mask], atol=1e-5)
    np.testing.assert_allclose(back[~mask], 0.0, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_warp_then_inverse_and_composition_on_affine_maps(seed):
    # Bilinear sampling reproduces affine maps exactly where all 4 taps are inside the grid, so a
    # round trip must give h back wherever both samples stay well inside.
    shape = (15, 17, 3)
    h = _linear_map(shape)
    rng = np.random.default_rng(seed)
    a = jnp.asarray([*rng.uniform(-0.6, 0.6, 2), rng.uniform(-0.5, 0.5)], jnp.float32)
    b = jnp.asarray([*rng.uniform(-0.6, 0.6, 2), rng.uniform(-0.5, 0.5)], jnp.float32)
    cell_size = 0.2
    kw = dict(cell_size=cell_size)
    back = warp(warp(h, a, **kw), invert_ego(a), **kw)
    mask = _inside(np.asarray(sample_coords(shape, jnp.zeros(3))), shape, 1.5)
    mask &= _inside(np.asarray(sample_coords(shape, invert_ego(a), cell_size)), shape)
    assert mask.sum() > 20
    np.testing.assert_allclose(np.asarray(back)[mask], np.asarray(h)[mask], atol=1e-4)
    twice, once = warp(warp(h, a, **kw), b, **kw), warp(h, compose_ego(a, b), **kw)
    mask = _inside(np.asarray(sample_coords(shape, compose_ego(a, b), cell_size)), shape, 1.5)
    mask &= _inside(np.asarray(sample_coords(shape, b, cell_size)), shape)
    assert mask.sum() > 20
    np.testing.assert_allclose(np.asarray(twice)[mask], np.asarray(once)[mask], atol=1e-4)


# --- cross-check against scipy -------------------------------------------------------------

@pytest.mark.parametrize("seed", range(4))
def test_matches_scipy_map_coordinates(seed):
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(8, 14)), int(rng.integers(8, 14)), 3)
    h = np.asarray(_map(seed, shape), np.float64)
    cell_size = float(rng.uniform(0.1, 1.0))
    origin = (float(rng.uniform(2, shape[0] - 3)), float(rng.uniform(2, shape[1] - 3)))
    ego = np.array([*rng.uniform(-3, 3, 2) * cell_size, rng.uniform(-np.pi, np.pi)])
    coords = _numpy_coords(shape, ego, cell_size, origin)
    np.testing.assert_allclose(sample_coords(shape, jnp.asarray(ego, jnp.float32), cell_size,
                                             origin), coords, atol=1e-4)
    out = np.asarray(warp(jnp.asarray(h, jnp.float32), jnp.asarray(ego, jnp.float32),
                          cell_size=cell_size, origin=origin))
    # Eq 5.3 zeroes each tap off the grid: scipy's 'grid-constant'. Its 'constant' mode instead
    # zeroes every sample outside [0, H-1] x [0, W-1], so it agrees with us only there.
    for mode, where in [("grid-constant", np.ones(shape[:2], bool)),
                        ("constant", _inside(coords, shape))]:
        ref = np.stack([map_coordinates(h[..., c], np.moveaxis(coords, -1, 0), order=1,
                                        mode=mode, cval=0.0) for c in range(shape[2])], -1)
        np.testing.assert_allclose(out[where], ref[where], atol=2e-4)


def test_bilinear_sample_arbitrary_leading_shape():
    h = _map(5, (6, 7, 2))
    coords = jnp.array([[[0.0, 0.0], [5.0, 6.0], [2.5, 3.25], [-1.0, 2.0], [5.5, 0.0]]])
    out = np.asarray(bilinear_sample(h, coords))
    hn = np.asarray(h)
    assert out.shape == (1, 5, 2)
    np.testing.assert_allclose(out[0, :2], [hn[0, 0], hn[5, 6]], rtol=1e-6)
    expect = 0.5 * (0.75 * hn[2, 3] + 0.25 * hn[2, 4]) + 0.5 * (0.75 * hn[3, 3] + 0.25 * hn[3, 4])
    np.testing.assert_allclose(out[0, 2], expect, rtol=1e-5)
    np.testing.assert_array_equal(out[0, 3], 0.0)
    np.testing.assert_allclose(out[0, 4], 0.5 * hn[5, 0], rtol=1e-6)


# --- gradients ------------------------------------------------------------------------------

EGOS = [
    (0.7, -1.3, 0.4),                # generic
    (2.0, -1.0, 0.0),                # whole-cell shift: weights exactly 0 and 1
    (0.0, 0.0, 0.0),                 # identity
    (0.5, 0.5, 0.0),                 # half-cell: taps at exact halves
    (0.3, 0.2, np.pi / 2),           # quarter turn: taps at near-integer offsets
    (0.37, -0.61, np.pi / 4),        # widest reach of the adjoint window (|cos| + |sin| = sqrt 2)
    (0.0, 0.0, -3 * np.pi / 4),
    (-4.2, 3.7, -2.5),               # most samples off the grid
    (40.0, 0.0, 0.3),                # every sample off the grid
]


@functools.partial(jax.jit, static_argnames=("cell_size", "origin"))
def _both_vjps(h, ego, g, cell_size=1.0, origin=None):
    kw = dict(cell_size=cell_size, origin=origin)
    custom = jax.vjp(lambda h, e: warp(h, e, **kw), h, ego)
    ref = jax.vjp(lambda h, e: _warp_reference(h, e, **kw), h, ego)
    return (custom[0], *custom[1](g)), (ref[0], *ref[1](g))


@pytest.mark.parametrize("ego", EGOS)
def test_custom_vjp_matches_autodiff_of_reference(ego):
    shape = (11, 13, 4)
    h, g = _map(6, shape), _map(7, shape)
    (out, gh, ge), (ref, gh_ref, ge_ref) = _both_vjps(h, jnp.asarray(ego, jnp.float32), g)
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_allclose(gh, gh_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ge, ge_ref, rtol=1e-4, atol=1e-4)
    if ego[0] == 40.0:
        np.testing.assert_array_equal(gh, 0.0)
        np.testing.assert_array_equal(ge, 0.0)


def test_custom_vjp_matches_reference_on_many_random_transforms():
    # Any yaw, translations up to a few cells, off-centre origin, metric cells: exercises every
    # placement of the adjoint window.
    shape, cell_size, origin = (9, 10, 2), 0.2, (6.0, 2.5)
    h, g = _map(18, shape), _map(19, shape)
    rng = np.random.default_rng(20)
    egos = jnp.asarray(np.c_[rng.uniform(-3, 3, (64, 2)) * cell_size,
                             rng.uniform(-np.pi, np.pi, 64)], jnp.float32)
    both = functools.partial(_both_vjps, cell_size=cell_size, origin=origin)
    (_, gh, ge), (_, gh_ref, ge_ref) = jax.vmap(both, in_axes=(None, 0, None))(h, egos, g)
    np.testing.assert_allclose(gh, gh_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ge, ge_ref, rtol=1e-4, atol=1e-4)


def test_backward_pass_has_no_scatter():
    h, g, ego = _map(10, (6, 7, 2)), _map(11, (6, 7, 2)), jnp.array([0.3, -0.2, 0.5])
    loss = lambda f: lambda h, e: jnp.sum(f(h, e) * g)  # noqa: E731
    custom = str(jax.make_jaxpr(jax.grad(loss(warp), argnums=(0, 1)))(h, ego))
    plain = str(jax.make_jaxpr(jax.grad(loss(_warp_reference), argnums=(0, 1)))(h, ego))
    assert "scatter" not in custom
    lowered = jax.jit(jax.grad(loss(warp), argnums=(0, 1))).lower(h, ego).as_text()
    assert "gather" in lowered and "scatter" not in lowered
    assert "scatter" in plain  # the reason the custom VJP exists


@pytest.mark.parametrize("jit", [False, True])
def test_check_grads(jit):
    # Float32 central differences: keep every sample >= 0.03 cells from a tap boundary so the
    # eps-step never crosses a kink of the piecewise-bilinear interpolant.
    shape = (5, 6, 2)
    h, ego = _map(12, shape), jnp.array([-0.39, -0.09, 0.2])
    frac = np.asarray(sample_coords(shape, ego)) % 1.0
    assert np.min(np.minimum(frac, 1 - frac)) > 0.03
    f = lambda h, e: warp(h, e)  # noqa: E731
    check_grads(jax.jit(f) if jit else f, (h, ego), order=1, modes=["rev"], eps=1e-3,
                atol=2e-2, rtol=2e-2)


def test_gradient_through_scan_and_vmap_matches_reference():
    shape, steps = (7, 8, 2), 3
    h0 = _map(13, shape)
    egos = jnp.asarray(np.random.default_rng(14).uniform(-0.4, 0.4, (steps, 3)), jnp.float32)

    def rollout(f, h0, egos):
        def step(h, e):
            h = jnp.tanh(f(h, e) + 0.1)
            return h, jnp.sum(h ** 2)
        return jnp.sum(jax.lax.scan(step, h0, egos)[1])

    batch = jnp.stack([h0, 0.5 * h0])
    loss = lambda f: lambda hs, es: jnp.sum(jax.vmap(lambda h: rollout(f, h, es))(hs))  # noqa
    g = jax.jit(jax.grad(loss(warp), argnums=(0, 1)))(batch, egos)
    g_ref = jax.jit(jax.grad(loss(_warp_reference), argnums=(0, 1)))(batch, egos)
    for a, b in zip(g, g_ref):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_jit_compiles_once_for_new_ego_values():
    traces = []

    @jax.jit
    def f(h, ego):
        traces.append(None)
        return warp(h, ego, cell_size=0.2)

    h = _map(15, (6, 6, 2))
    for ego in [(0.0, 0.0, 0.0), (0.2, 0.0, 0.0), (0.1, -0.3, 1.0)]:
        ego = jnp.asarray(ego, jnp.float32)
        np.testing.assert_allclose(f(h, ego), warp(h, ego, cell_size=0.2), atol=1e-6)
    assert len(traces) == 1


def test_vmap_over_batch_equals_loop():
    hs, egos = _map(16, (3, 6, 7, 2)), jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.3, -0.4, 0.9]])
    out = jax.vmap(warp)(hs, egos)
    for b in range(3):
        np.testing.assert_allclose(out[b], warp(hs[b], egos[b]), atol=1e-6)


# --- bad input ------------------------------------------------------------------------------

@pytest.mark.parametrize("h_shape, ego, match", [
    ((6, 7), (0.0, 0.0, 0.0), r"h must have shape \(H, W, C\), got shape \(6, 7\)"),
    ((2, 6, 7, 1), (0.0, 0.0, 0.0), r"h must have shape \(H, W, C\), got shape \(2, 6, 7, 1\)"),
    ((6, 7, 1), (0.0, 0.0), r"ego must have shape \(3,\).*got shape \(2,\)"),
    ((6, 7, 1), ((0.0, 0.0, 0.0),), r"ego must have shape \(3,\).*got shape \(1, 3\)"),
    ((6, 7, 1), (0.0, np.nan, 0.0), r"ego must be finite"),
    ((6, 7, 1), (np.inf, 0.0, 0.0), r"ego must be finite"),
])
def test_bad_input_raises(h_shape, ego, match):
    with pytest.raises(ValueError, match=match):
        warp(jnp.zeros(h_shape), jnp.asarray(ego))


def test_bad_static_arguments_raise():
    h, ego = jnp.zeros((4, 4, 1)), jnp.zeros(3)
    with pytest.raises(ValueError, match="cell_size"):
        warp(h, ego, cell_size=0.0)
    with pytest.raises(ValueError, match="origin"):
        warp(h, ego, origin=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="floating"):
        warp(jnp.zeros((4, 4, 1), jnp.int32), ego)


def test_non_finite_ego_is_not_checked_when_traced():
    out = jax.jit(warp)(jnp.ones((4, 4, 1)), jnp.array([jnp.nan, 0.0, 0.0]))
    assert out.shape == (4, 4, 1)  # no ValueError under jit: the values are tracers there


def test_integer_ego_is_accepted():
    h = _map(17, (5, 5, 1))
    np.testing.assert_array_equal(warp(h, jnp.array([1, 0, 0])), _shift(np.asarray(h), 1, 0))
