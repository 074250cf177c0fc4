"""conv2d: the scan-friendly custom VJP equals plain `lax` convolution and its autodiff."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from dtrack.conv import conv2d, conv2d_reference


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
