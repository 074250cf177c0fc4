"""conv2d and conv2d_one_map: the scan-friendly custom VJPs equal plain `lax` convolution and its
autodiff."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from dtrack.conv import conv2d, conv2d_one_map, conv2d_reference


@pytest.mark.parametrize("k,d", [(1, 1), (3, 1), (3, 2), (5, 1), (3, 4), (7, 1)])
def test_value_and_vjp_match_reference(k, d):
    kx, kw, kg = jax.random.split(jax.random.key(k * 10 + d), 3)
    x = jax.random.normal(kx, (2, 11, 9, 3))
    w = jax.random.normal(kw, (k, k, 3, 4))
    g = jax.random.normal(kg, (2, 11, 9, 4))
    y, vjp = jax.vjp(lambda a, b: conv2d(a, b, d), x, w)
    y_ref, vjp_ref = jax.vjp(lambda a, b: conv2d_reference(a, b, d), x, w)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    for got, want in zip(vjp(g), vjp_ref(g)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_delta_kernel_is_identity_and_shift():
    x = jax.random.normal(jax.random.key(0), (7, 7, 2))
    w = jnp.zeros((3, 3, 2, 2)).at[1, 1].set(jnp.eye(2))
    np.testing.assert_array_equal(conv2d(x, w), x)
    # A tap one row up reads the cell above: y[i] = x[i - 1], zero-filled at the top.
    w_up = jnp.zeros((3, 3, 2, 2)).at[0, 1].set(jnp.eye(2))
    want = jnp.zeros_like(x).at[1:].set(x[:-1])
    np.testing.assert_allclose(conv2d(x, w_up), want, atol=1e-6)


def test_leading_dims_and_gradcheck_under_jit():
    x = jax.random.normal(jax.random.key(1), (2, 3, 6, 5, 2))
    w = jax.random.normal(jax.random.key(2), (3, 3, 2, 3)) * 0.3
    assert conv2d(x, w, 2).shape == (2, 3, 6, 5, 3)
    f = jax.jit(lambda a, b: jnp.sum(jnp.tanh(conv2d(a, b, 2))))
    check_grads(f, (x, w), order=1, modes=["rev"], atol=5e-2, rtol=5e-2)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="odd k"):
        conv2d(jnp.zeros((5, 5, 2)), jnp.zeros((2, 2, 2, 1)))
    with pytest.raises(ValueError, match=r"\(\.\.\., H, W, 3\)"):
        conv2d(jnp.zeros((5, 5, 2)), jnp.zeros((3, 3, 3, 1)))


def _parts_loss(conv, parts, w, d):
    return jnp.sum(jnp.sin(conv(parts, w, d)))


@pytest.mark.parametrize("d", [1, 2])
def test_stacked_parts_equal_their_concatenation(d):
    # A cell convolves (input, state): the input gradient is computed only for the parts that
    # are differentiated, and every gradient still equals plain autodiff of the concatenation.
    ka, kb, kw = jax.random.split(jax.random.key(7 + d), 3)
    a, b = jax.random.normal(ka, (2, 9, 8, 2)), jax.random.normal(kb, (2, 9, 8, 5))
    w = jax.random.normal(kw, (3, 3, 7, 20)) * 0.3
    ref = lambda parts, w, d: conv2d_reference(jnp.concatenate(parts, -1), w, d)
    np.testing.assert_allclose(conv2d((a, b), w, d), ref((a, b), w, d), rtol=1e-5, atol=1e-5)
    for argnums in [(1, 2), (0, 1, 2), (0, 2), (2,)]:
        f = lambda conv: jax.jit(jax.grad(lambda a, b, w: _parts_loss(conv, (a, b), w, d),
                                          argnums))(a, b, w)
        for got, want in zip(f(conv2d), f(ref)):
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_weight_gradient_split_over_output_features():
    # 40 output maps: the weight gradient is three convolutions of 13-14 maps (Eigen's path).
    x = jax.random.normal(jax.random.key(3), (3, 10, 7, 4))
    w = jax.random.normal(jax.random.key(4), (5, 5, 4, 40)) * 0.2
    g = jax.random.normal(jax.random.key(5), (3, 10, 7, 40))
    got = jax.vjp(lambda w: conv2d(x, w), w)[1](g)[0]
    want = jax.vjp(lambda w: conv2d_reference(x, w), w)[1](g)[0]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("k,d", [(7, 1), (3, 2), (1, 1)])
def test_one_map_equals_convolution_to_one_map(k, d):
    kx, kw, kg = jax.random.split(jax.random.key(k + d), 3)
    x = jax.random.normal(kx, (2, 3, 11, 9, 6))
    w = jax.random.normal(kw, (k, k, 6, 1))
    g = jax.random.normal(kg, (2, 3, 11, 9))
    y, vjp = jax.vjp(lambda a, b: conv2d_one_map(a, b, d), x, w)
    y_ref, vjp_ref = jax.vjp(lambda a, b: conv2d_reference(a, b, d)[..., 0], x, w)
    assert y.shape == (2, 3, 11, 9)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    for got, want in zip(vjp(g), vjp_ref(g)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_one_map_delta_kernel_shifts_and_gradcheck():
    x = jax.random.normal(jax.random.key(8), (7, 6, 2))
    w = jnp.zeros((3, 3, 2, 1)).at[0, 1, 1, 0].set(1.0)  # the cell above, channel 1
    want = jnp.zeros((7, 6)).at[1:].set(x[:-1, :, 1])
    np.testing.assert_allclose(conv2d_one_map(x, w), want, atol=1e-6)
    f = jax.jit(lambda a, b: jnp.sum(jnp.tanh(conv2d_one_map(a, b))))
    check_grads(f, (x, jax.random.normal(jax.random.key(9), (3, 3, 2, 1))), order=1,
                modes=["rev"], atol=5e-2, rtol=5e-2)
    with pytest.raises(ValueError, match="one output map"):
        conv2d_one_map(x, jnp.zeros((3, 3, 2, 2)))
