"""gpenv kernels, likelihood and prediction: golden values, NumPy / scikit-learn cross-checks,
analytic gradient, batching, errors and dtypes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import threadpoolctl
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

import gpenv
from gpenv import gp
from gpenv.kernels import gram_from_sq_dists, self_sq_dists

BLOCKS = gpenv.Blocks((6, 1, 1), names=("bow", "d", "c"))
PARAMS = gpenv.GPParams(np.array([0.4, 0.7, 1.3]), np.float64(2.0), np.float64(0.3))


@pytest.fixture(autouse=True, scope="module")
def _single_threaded_blas():
    # Multithreaded OpenBLAS slows small factorisations 10-100x on an oversubscribed machine.
    with threadpoolctl.threadpool_limits(1, "blas"):
        yield


def make_data(n=40, seed=0):
    rng = np.random.default_rng(seed)
    bow = rng.dirichlet(np.full(6, 0.5), size=n)
    d = rng.choice([-1.0, -0.5, 0.0, 0.5, 1.0], size=(n, 1))
    c = rng.normal(scale=0.5, size=(n, 1))
    x = np.concatenate([bow, d, c], axis=1)
    y = 3 * bow[:, 0] - np.abs(d[:, 0]) + np.sin(2 * c[:, 0]) + 0.1 * rng.normal(size=n)
    return x, y


def sklearn_gp(params, blocks, x, y):
    kernel = ConstantKernel(params.signal_std**2) * Matern(
        length_scale=blocks.per_dim(params.lengthscales), nu=1.5
    ) + WhiteKernel(params.noise_std**2)
    return GaussianProcessRegressor(kernel=kernel, optimizer=None, normalize_y=False).fit(x, y)


def numpy_lml(K, y):
    L = np.linalg.cholesky(K)
    alpha = np.linalg.solve(L.T, np.linalg.solve(L, y))
    return -0.5 * y @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * len(y) * math.log(2 * math.pi)


# --- kernels ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kernel, at_one",
    [
        ("matern32", (1 + math.sqrt(3)) * math.exp(-math.sqrt(3))),
        ("matern52", (1 + math.sqrt(5) + 5 / 3) * math.exp(-math.sqrt(5))),
        ("sqexp", math.exp(-0.5)),
    ],
)
def test_kernel_values_at_r0_and_r1(kernel, at_one):
    blocks = gpenv.Blocks((1,))
    params = gpenv.GPParams(np.array([2.0]), np.float64(1.5), np.float64(0.0))
    K = gpenv.gram(np.array([[0.0], [2.0]]), np.array([[0.0], [2.0]]), params, blocks, kernel)
    np.testing.assert_allclose(np.diag(K), 1.5**2, rtol=1e-14)  # r = 0: sigma_f^2
    np.testing.assert_allclose(K[0, 1], 1.5**2 * at_one, rtol=1e-13)  # r = |2 - 0| / 2 = 1


def test_block_length_scales_combine_squared_distances():
    blocks = gpenv.Blocks((2, 1))
    params = gpenv.GPParams(np.array([2.0, 0.5]), np.float64(1.0), np.float64(0.0))
    a, b = np.array([[1.0, 2.0, 0.0]]), np.array([[0.0, 0.0, 0.25]])
    r = math.sqrt((1 + 4) / 4 + 0.0625 / 0.25)
    expected = (1 + math.sqrt(3) * r) * math.exp(-math.sqrt(3) * r)
    np.testing.assert_allclose(gpenv.gram(a, b, params, blocks)[0, 0], expected, rtol=1e-13)


@pytest.mark.parametrize("kernel", sorted(gpenv.KERNELS))
def test_pair_path_equals_distance_path(kernel):
    x, _ = make_data()
    pairs = gpenv.gram(x, x, PARAMS, BLOCKS, kernel)
    with jax.enable_x64(True):
        fast = gram_from_sq_dists(self_sq_dists(jnp.asarray(x), BLOCKS), PARAMS, kernel)
    np.testing.assert_allclose(np.asarray(fast), pairs, rtol=1e-11, atol=1e-13)


# --- likelihood --------------------------------------------------------------------------------


def test_two_point_likelihood_by_hand():
    blocks = gpenv.Blocks((1,))
    params = gpenv.GPParams(np.array([1.0]), np.float64(1.0), np.float64(0.5))
    k01 = (1 + math.sqrt(3)) * math.exp(-math.sqrt(3))  # points 1 apart, l = 1
    a = 1.0 + 0.25  # sigma_f^2 + sigma_n^2
    det = a * a - k01 * k01
    quad = (2 * a + 2 * k01) / det  # y = (1, -1): y^T K^-1 y
    expected = -0.5 * quad - 0.5 * math.log(det) - math.log(2 * math.pi)
    got = gpenv.log_marginal_likelihood(params, np.array([[0.0], [1.0]]), np.array([1.0, -1.0]), blocks)
    np.testing.assert_allclose(got, expected, rtol=1e-14)


@pytest.mark.parametrize("kernel", sorted(gpenv.KERNELS))
def test_likelihood_matches_numpy_cholesky(kernel):
    x, y = make_data(seed=1)
    K = gpenv.gram(x, x, PARAMS, BLOCKS, kernel) + PARAMS.noise_std**2 * np.eye(40)
    got = gpenv.log_marginal_likelihood(PARAMS, x, y, BLOCKS, kernel)
    np.testing.assert_allclose(got, numpy_lml(K, y), rtol=1e-12)


def test_likelihood_and_prediction_match_sklearn():
    x, y = make_data(seed=2)
    xq, _ = make_data(25, seed=3)
    ref = sklearn_gp(PARAMS, BLOCKS, x, y)
    lml = gpenv.log_marginal_likelihood(PARAMS, x, y, BLOCKS)
    np.testing.assert_allclose(lml, ref.log_marginal_likelihood(ref.kernel_.theta), rtol=1e-8)

    pred = gpenv.predict(gpenv.condition(PARAMS, x, y, BLOCKS, normalise="none"), xq)
    mean, std = ref.predict(xq, return_std=True)
    np.testing.assert_allclose(pred.mean, mean, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(pred.var_noisy, std**2, rtol=1e-6)
    np.testing.assert_allclose(pred.var_noisy - pred.var_latent, PARAMS.noise_std**2, rtol=1e-12)


def test_normalised_conditioning_keeps_the_natural_unit_model():
    """'mean_std' only adds the constant mean: predictions = zero-mean GP on y - mean(y)."""
    x, y = make_data(seed=4)
    fitted = gpenv.condition(PARAMS, x, y, BLOCKS)  # mean_std
    shifted = gpenv.condition(PARAMS, x, y - y.mean(), BLOCKS, normalise="none")
    a, b = gpenv.predict(fitted, x[:7]), gpenv.predict(shifted, x[:7])
    np.testing.assert_allclose(a.mean, b.mean + y.mean(), rtol=1e-10)
    np.testing.assert_allclose(a.var_latent, b.var_latent, rtol=1e-8, atol=1e-12)
    lml = gpenv.log_marginal_likelihood(PARAMS, x, y - y.mean(), BLOCKS)
    np.testing.assert_allclose(fitted.nll, -lml, rtol=1e-12)
    np.testing.assert_allclose(fitted.params.signal_std, PARAMS.signal_std, rtol=1e-14)


# --- analytic gradient ----------------------------------------------------------------------


@pytest.mark.parametrize("kernel", sorted(gpenv.KERNELS))
def test_analytic_gradient_matches_autodiff_and_finite_differences(kernel):
    x, y = make_data(seed=5)
    with jax.enable_x64(True):
        u = jnp.array([-0.5, 0.3, -0.2, 0.1, -1.0])
        d2 = self_sq_dists(jnp.asarray(x), BLOCKS)
        y = jnp.asarray(y)
        jit = lambda f: jax.jit(f, static_argnums=(3, 4))  # noqa: E731
        value, grad = jit(gp.nll_and_grad)(u, d2, y, kernel, 1e-6)
        auto_value, auto = jit(jax.value_and_grad(gp.nll_value))(u, d2, y, kernel, 1e-6)
        custom = jit(jax.grad(gp.nll_objective))(u, d2, y, kernel, 1e-6)
        nll, eps = jit(gp.nll_value), 1e-6
        fd = [(nll(u.at[i].add(eps), d2, y, kernel, 1e-6) - nll(u.at[i].add(-eps), d2, y, kernel, 1e-6)) / (2 * eps) for i in range(5)]
    np.testing.assert_allclose(value, auto_value, rtol=1e-13)
    np.testing.assert_allclose(grad, auto, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(custom, grad, rtol=1e-14)
    np.testing.assert_allclose(grad, np.array(fd), rtol=1e-6, atol=1e-7)


# --- prediction ----------------------------------------------------------------------------


def test_batched_prediction_equals_unbatched():
    x, y = make_data(seed=6)
    xq, _ = make_data(103, seed=7)
    fitted = gpenv.condition(PARAMS, x, y, BLOCKS)
    whole = gpenv.predict(fitted, xq, batch_size=4096)
    chunked = gpenv.predict(fitted, xq, batch_size=16)  # 7 chunks, the last one padded
    for a, b in zip(whole, chunked):
        assert a.shape == (103,)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert gpenv.predict(fitted, xq[:0]).mean.shape == (0,)


def test_prediction_at_training_points_shrinks_to_the_noise():
    x, y = make_data(seed=8)
    small = gpenv.GPParams(PARAMS.lengthscales, np.float64(2.0), np.float64(1e-3))
    pred = gpenv.predict(gpenv.condition(small, x, y, BLOCKS), x)
    np.testing.assert_allclose(pred.mean, y, atol=1e-4)
    assert np.all(pred.var_latent < 1e-5)


# --- errors ----------------------------------------------------------------------------------


def test_singular_kernel_is_rescued_by_jitter_and_indefinite_raises():
    x = np.array([[0.0], [0.0], [1.0]])  # duplicated input, zero noise: K is singular
    params = gpenv.GPParams(np.array([1.0]), np.float64(1.0), np.float64(0.0))
    fitted = gpenv.condition(params, x, np.array([1.0, 1.0, 0.0]), gpenv.Blocks((1,)), normalise="none")
    assert 0 < fitted.jitter <= 1e-6 and np.all(np.isfinite(fitted.alpha))

    with jax.enable_x64(True):
        L, jitter, ok = gp.cholesky_with_jitter(jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    assert not bool(ok) and float(jitter) == pytest.approx(1e-6)

    huge = gpenv.GPParams(np.array([1.0]), np.float64(1e200), np.float64(0.0))  # sigma_f^2 = inf
    with pytest.raises(gpenv.NotPositiveDefiniteError, match="not positive definite.*1e-10, 1e-08, 1e-06"):
        gpenv.log_marginal_likelihood(huge, x, np.zeros(3), gpenv.Blocks((1,)))
    assert issubclass(gpenv.NotPositiveDefiniteError, (np.linalg.LinAlgError, ValueError))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda x, y: gpenv.log_marginal_likelihood(PARAMS, x[:, :5], y, BLOCKS), r"x: expected shape \(N, 8\).*got \(10, 5\)"),
        (lambda x, y: gpenv.log_marginal_likelihood(PARAMS, x, y[:9], BLOCKS), r"y: expected shape \(10,\).*got \(9,\)"),
        (lambda x, y: gpenv.log_marginal_likelihood(PARAMS._replace(lengthscales=np.ones(2)), x, y, BLOCKS), r"params.lengthscales: expected shape \(3,\).*got \(2,\)"),
        (lambda x, y: gpenv.log_marginal_likelihood(PARAMS, np.where(x > 0.9, np.nan, x), y, BLOCKS), r"x contains .* non-finite"),
        (lambda x, y: gpenv.fit(x, y * np.nan, BLOCKS), r"y contains 10 non-finite"),
        (lambda x, y: gpenv.predict(gpenv.condition(PARAMS, x, y, BLOCKS), x[:, :7]), r"xq: expected shape \(N, 8\)"),
        (lambda x, y: gpenv.log_marginal_likelihood(PARAMS, x, y, BLOCKS, kernel="matern12"), r"kernel: expected one of"),
        (lambda x, y: gpenv.condition(PARAMS, x, y, BLOCKS, normalise="z"), r"normalise: expected one of"),
    ],
)
def test_mistakes_raise_clear_value_errors(call, match):
    x, y = make_data(10, seed=9)
    x[0, 0] = 0.95  # guarantees one NaN for the NaN case
    with pytest.raises(ValueError, match=match):
        call(x, y)


# --- dtypes ----------------------------------------------------------------------------------


def test_float64_outputs_and_global_default_stays_float32():
    x, y = make_data(seed=10)
    fitted = gpenv.condition(PARAMS, x, y, BLOCKS)
    pred = gpenv.predict(fitted, x[:5])
    lml = gpenv.log_marginal_likelihood(PARAMS, x, y, BLOCKS)
    assert isinstance(lml, np.float64)
    assert fitted.chol.dtype == fitted.alpha.dtype == np.float64
    assert all(isinstance(a, np.ndarray) and a.dtype == np.float64 for a in pred)
    assert jnp.zeros(1).dtype == jnp.float32 and not jax.config.read("jax_enable_x64")
