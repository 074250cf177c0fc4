"""dynamic_conv: a naive loop, an ordinary (depthwise) convolution when every pixel gets the same
kernel, invariances, and its custom VJP against autodiff of the same sum."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.test_util import check_grads

from dtrack.dynconv import broadcast_kernel, dynamic_conv, dynamic_conv_reference


def _naive(x, kernels, dilation=1):
    """Loops over pixels, channels and taps exactly as the docstring's formula reads."""
    x, kernels = np.asarray(x, np.float64), np.asarray(kernels, np.float64)
    h, w, c = x.shape
    k = int(round(kernels.shape[-2] ** 0.5))
    per_group = c // kernels.shape[-1]
    y = np.zeros_like(x)
    for i in range(h):
        for j in range(w):
            for ch in range(c):
                for a in range(k):
                    for b in range(k):
                        ii, jj = i + dilation * (a - k // 2), j + dilation * (b - k // 2)
                        if 0 <= ii < h and 0 <= jj < w:
                            y[i, j, ch] += kernels[i, j, a * k + b, ch // per_group] * x[ii, jj, ch]
    return y


def _inputs(seed, lead, h, w, c, k, g):
    kx, kk = jax.random.split(jax.random.key(seed))
    return (jax.random.normal(kx, (*lead, h, w, c)),
            jax.random.normal(kk, (*lead, h, w, k * k, g)))


@pytest.mark.parametrize("k,d,c,g", [(3, 1, 4, 4), (5, 1, 6, 2), (3, 2, 3, 1), (1, 1, 2, 2)])
def test_matches_naive_loop(k, d, c, g):
    x, kern = _inputs(k + d + c, (), 7, 6, c, k, g)
    np.testing.assert_allclose(dynamic_conv(x, kern, d), _naive(x, kern, d), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("k,d", [(3, 1), (5, 1), (3, 2)])
def test_shared_kernel_equals_depthwise_conv(k, d):
    c = 5
    x = jax.random.normal(jax.random.key(0), (2, 9, 8, c))
    w = jax.random.normal(jax.random.key(1), (k, k, c))  # one kernel per channel (G = C)
    pad = d * (k // 2)
    want = lax.conv_general_dilated(x, w[:, :, None, :], (1, 1), ((pad, pad), (pad, pad)),
                                    rhs_dilation=(d, d), feature_group_count=c,
                                    dimension_numbers=("NHWC", "HWIO", "NHWC"))
    kern = jnp.broadcast_to(broadcast_kernel(w, (9, 8)), (2, 9, 8, k * k, c))
    np.testing.assert_allclose(dynamic_conv(x, kern, d), want, rtol=1e-5, atol=1e-5)


def test_delta_kernel_is_identity_and_shift():
    x, _ = _inputs(3, (), 6, 5, 4, 3, 1)
    delta = jnp.zeros((6, 5, 9, 1)).at[:, :, 4].set(1.0)
    np.testing.assert_array_equal(dynamic_conv(x, delta), x)
    up = jnp.zeros((6, 5, 9, 1)).at[:, :, 1].set(1.0)  # tap (0, 1): reads the row above
    np.testing.assert_array_equal(dynamic_conv(x, up), jnp.zeros_like(x).at[1:].set(x[:-1]))


def test_kernels_act_per_pixel():
    x = jnp.ones((4, 4, 2))
    kern = jnp.zeros((4, 4, 9, 2)).at[1, 2, 4, 1].set(3.0)
    y = dynamic_conv(x, kern)
    assert float(y[1, 2, 1]) == 3.0 and float(jnp.abs(y).sum()) == 3.0


@pytest.mark.parametrize("k,d,g", [(3, 1, 3), (5, 1, 1), (3, 2, 3)])
def test_custom_vjp_equals_autodiff(k, d, g):
    x, kern = _inputs(7, (2,), 8, 7, 3, k, g)
    cot = jax.random.normal(jax.random.key(8), x.shape)
    pullback = lambda conv: jax.jit(lambda a, b, c: jax.vjp(lambda u, v: conv(u, v, d), a, b)[1](c))
    for got, want in zip(pullback(dynamic_conv)(x, kern, cot),
                         pullback(dynamic_conv_reference)(x, kern, cot)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_gradcheck_and_inside_scan():
    x, kern = _inputs(9, (), 5, 6, 2, 3, 2)
    f = lambda a, b: jnp.sum(jnp.tanh(dynamic_conv(a, b)))
    check_grads(jax.jit(f), (x, kern * 0.3), order=1, modes=["rev"], atol=5e-2, rtol=5e-2)

    def scanned(conv, h0, kernels):
        body = lambda h, _: (jnp.tanh(conv(h, kernels)), None)
        return jnp.sum(lax.scan(body, h0, None, length=4)[0])

    grad = lambda conv: jax.jit(jax.grad(lambda a, b: scanned(conv, a, b), (0, 1)))
    g, g_ref = grad(dynamic_conv)(x, kern * 0.3), grad(dynamic_conv_reference)(x, kern * 0.3)
    for got, want in zip(g, g_ref):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_shapes_and_errors():
    x, kern = _inputs(0, (2, 3), 5, 4, 6, 3, 3)
    y = dynamic_conv(x, kern)
    assert y.shape == x.shape and y.dtype == jnp.float32
    with pytest.raises(ValueError, match="k\\*k with k odd"):
        dynamic_conv(jnp.zeros((5, 5, 2)), jnp.zeros((5, 5, 4, 2)))
    with pytest.raises(ValueError, match="groups must divide"):
        dynamic_conv(jnp.zeros((5, 5, 3)), jnp.zeros((5, 5, 9, 2)))
    with pytest.raises(ValueError, match="matching x"):
        dynamic_conv(jnp.zeros((5, 5, 2)), jnp.zeros((4, 5, 9, 2)))
