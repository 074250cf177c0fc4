"""gpenv.fit: reaches the optimum of a reference optimiser, vmapped restarts equal sequential
ones, fitted values map back to natural units, and nothing recompiles across fits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
import threadpoolctl

import gpenv
from experiments import benchmark_gp
from gpenv import gp
from gpenv.fit import (_screen, adam_screen, host_sq_dists, initial_guess, restart_starts,
                       trace_counts)
from gpenv.kernels import self_sq_dists

N, WORDS = 150, 20  # one size everywhere, so the fits share their compilations
BLOCKS = gpenv.Blocks((WORDS, 1, 1), names=("bow", "d", "c"))


def make_data(n, seed):
    """The benchmark's localisation-like data: word histograms, d, c -> match counts."""
    x, y, _ = benchmark_gp.make_data(n, seed, WORDS)
    return x, y


@pytest.fixture(autouse=True, scope="module")
def _single_threaded_blas():
    with threadpoolctl.threadpool_limits(1, "blas"):
        yield


def scipy_optimum(x, y_n, kernel, noise_floor, starts):
    """Best of scipy L-BFGS-B runs on the same objective (the slow reference)."""
    with jax.enable_x64(True):
        d2 = self_sq_dists(jnp.asarray(x), BLOCKS)
        vg = jax.jit(lambda u: gp.nll_and_grad(u, d2, jnp.asarray(y_n), kernel, noise_floor))

        def fun(u):
            v, g = vg(jnp.asarray(u))
            return float(v), np.asarray(g)

        results = [scipy.optimize.minimize(fun, u0, jac=True, method="L-BFGS-B", options={"maxiter": 1000}) for u0 in starts]
    return min(r.fun for r in results)


# Seed 0 is multimodal: an aggressive restart screen sent every start to a basin 1.6 nats worse.
@pytest.mark.parametrize("kernel, seed", [("matern32", 0), ("matern52", 1)])
def test_fit_reaches_the_scipy_optimum(kernel, seed):
    x, y = make_data(N, seed)
    fitted = gpenv.fit(x, y, BLOCKS, kernel=kernel, seed=seed)
    y_n = (y - fitted.y_mean) / fitted.y_std
    ls0, sf2, sn2 = initial_guess(host_sq_dists(x, BLOCKS), y_n)
    u0 = gp.unconstrain(ls0, sf2, sn2, 1e-6)
    ref = scipy_optimum(x, y_n, kernel, 1e-6, restart_starts(u0, 6, seed + 100, 1.0))
    assert fitted.nll_normalised <= ref + 0.1
    assert fitted.info.converged and fitted.info.iterations > 0
    np.testing.assert_allclose(fitted.nll, fitted.nll_normalised + N * np.log(fitted.y_std), rtol=1e-12)


def test_vmapped_restarts_equal_sequential():
    x, y = make_data(N, 2)
    sub = np.arange(128)  # the shapes of fit()'s own screen: re-uses its compilation
    with jax.enable_x64(True):
        y_n = jnp.asarray((y - y.mean()) / y.std())
        d2, d2_sub = self_sq_dists(jnp.asarray(x), BLOCKS), self_sq_dists(jnp.asarray(x[sub]), BLOCKS)
        U0 = jnp.asarray(restart_starts(np.zeros(5), 8, 0, 1.0))
        kw = dict(kernel="matern32", noise_floor=1e-6, steps=60, learning_rate=0.03)
        run = jax.jit(lambda u: adam_screen(u, d2_sub, y_n[sub], **kw))
        sequential = np.stack([run(u) for u in U0])
        vmapped, full = _screen(U0, x[sub], y_n[sub], d2, y_n, BLOCKS, "matern32", 1e-6, 60, 0.03)
        value = jax.jit(lambda u: gp.nll_value(u, d2, y_n, "matern32", 1e-6))
        values = [value(u) for u in sequential]
    np.testing.assert_allclose(vmapped, sequential, rtol=1e-6, atol=1e-8)  # ulp-level batching differences
    np.testing.assert_allclose(full, values, rtol=1e-8)


def test_fitted_values_map_back_to_natural_units_and_compile_once():
    x, y = make_data(N, 3)
    a = gpenv.fit(x, y, BLOCKS)
    traces = trace_counts()
    b = gpenv.fit(x, 10 * y + 5, BLOCKS)  # same normalised targets
    assert trace_counts() == traces  # no retrace, so no recompile
    np.testing.assert_allclose(b.params.lengthscales, a.params.lengthscales, rtol=1e-6)
    np.testing.assert_allclose(b.params.signal_std, 10 * a.params.signal_std, rtol=1e-6)
    np.testing.assert_allclose(b.params.noise_std, 10 * a.params.noise_std, rtol=1e-6)
    np.testing.assert_allclose(b.nll, a.nll + N * np.log(10.0), rtol=1e-6)
    pa, pb = gpenv.predict(a, x[:9]), gpenv.predict(b, x[:9])
    # atol: means reach ~1e3 matches, so 1e-5 is ~1e-8 of their scale (near-zero means wobble).
    np.testing.assert_allclose(pb.mean, 10 * pa.mean + 5, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(pb.var_noisy, 100 * pa.var_noisy, rtol=1e-5)
    assert set(a.lengthscales_by_block()) == {"bow", "d", "c"}
    assert a.params.lengthscales.dtype == np.float64 and a.info.wall_time_s > 0
    # Fitted noise is of the order of the simulated 5 matches (clipping at 0 removes some).
    assert 2.0 < a.params.noise_std < 8.0


def test_envelope_fit_subsets_validates_and_matches_a_direct_fit():
    """fit_envelope = gpenv.fit on the transformed targets of the model's input blocks; a seeded
    subset beyond max_train; bad model or prior names are refused."""
    from gpenv import envelope, features

    rng = np.random.default_rng(0)
    n = 40
    path = features.PathSpline.fit(np.column_stack([np.linspace(0, 20, 5), np.zeros(5)]))
    bow = rng.dirichlet(np.ones(3), size=5)
    s = np.linspace(0, 20, n)
    data = envelope.RouteData("T", path, np.linspace(0, 20, 5), bow, np.full(5, 50), np.zeros((n, 2)),
                              np.zeros(n), s, rng.normal(0, 1, n), np.zeros(n),
                              np.minimum((s // 5).astype(int), 4), rng.poisson(30, n).astype(float))
    got = envelope.fit_envelope("bow", data, optimise=False, max_train=25, seed=3)
    keep = np.sort(np.random.default_rng(3).choice(n, 25, replace=False))
    x, sizes = data.inputs("bow")
    y = np.sqrt(data.y)
    want = gpenv.condition(envelope.guess_params(x[keep], y[keep], sizes), x[keep], y[keep],
                           gpenv.Blocks(sizes, ("bow", "d", "c")), normalise="std")
    np.testing.assert_allclose(got.params.lengthscales, want.params.lengthscales)
    np.testing.assert_allclose(gpenv.predict(got, x).mean, gpenv.predict(want, x).mean)
    with pytest.raises(ValueError, match="model must be one of"):
        envelope.fit_envelope("sift", data)
    with pytest.raises(ValueError, match="prior_mean"):
        envelope.fit_envelope("bow", data, prior_mean="linear")
