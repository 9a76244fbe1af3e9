"""Tests for psirl.mixture and psirl.models.mixture: EM against scikit-learn, densities against SciPy."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import Predictive
from numpyro.infer.util import log_density
from scipy import stats
from scipy.special import logsumexp
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture as SkGaussianMixture

from psirl import mixture as mx
from psirl.models.mixture import reward_mixture

K = 3
# EM from the same start runs the same arithmetic in float64 (up to the order of floating-point sums and
# Cholesky vs precision-Cholesky evaluation), so the fits agree to ~1e-13; 1e-8 leaves a wide margin.
ATOL = 1e-8


def planted_data(n_features: int, seed: int = 0) -> np.ndarray:
    """Three well-separated Gaussian clusters of different sizes, spreads and correlations."""
    rng = np.random.default_rng(seed)
    means = 4.0 * rng.standard_normal((K, n_features))
    blocks = []
    for k, size in enumerate((120, 80, 200)):
        a = rng.standard_normal((n_features, n_features))
        cov = 0.3 * (k + 1) * (a @ a.T / n_features + np.eye(n_features))
        blocks.append(rng.multivariate_normal(means[k], cov, size=size))
    return np.concatenate(blocks)


def random_start(x: np.ndarray, seed: int = 1) -> mx.GaussianMixture:
    """A start that is not the answer: uneven weights, means at random data points, inflated spreads."""
    rng = np.random.default_rng(seed)
    n_features = x.shape[1]
    weights = np.array([0.5, 0.3, 0.2])
    means = x[rng.choice(len(x), K, replace=False)]
    covariances = np.stack([np.eye(n_features) * s for s in (1.0, 2.0, 3.0)])
    return mx.GaussianMixture(weights, means, covariances)


def sklearn_fit(x, init, *, covariance_type, max_iter=1000, tol=1e-6, reg_covar=1e-6):
    cov = np.asarray(init.covariances)
    if covariance_type == "full":
        precisions = np.linalg.inv(cov)
    else:
        precisions = 1.0 / np.diagonal(cov, axis1=1, axis2=2)
    sk = SkGaussianMixture(
        n_components=K,
        covariance_type=covariance_type,
        tol=tol,
        reg_covar=reg_covar,
        max_iter=max_iter,
        weights_init=np.asarray(init.weights),
        means_init=np.asarray(init.means),
        precisions_init=precisions,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk.fit(x)
    return sk


def sklearn_covariances(sk) -> np.ndarray:
    if sk.covariance_type == "full":
        return sk.covariances_
    return np.stack([np.diag(c) for c in sk.covariances_])


def mixture_logpdf_scipy(x, weights, means, covariances) -> np.ndarray:
    comps = [
        np.log(w) + stats.multivariate_normal(m, c).logpdf(x)
        for w, m, c in zip(weights, means, covariances, strict=True)
    ]
    return logsumexp(np.stack(comps, axis=-1), axis=-1)


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
@pytest.mark.parametrize("n_features", [2, 4])
@pytest.mark.parametrize("max_iter", [1000, 3])
def test_em_matches_sklearn_from_same_start(x64, covariance_type, n_features, max_iter):
    x = planted_data(n_features)
    init = random_start(x)
    sk = sklearn_fit(x, init, covariance_type=covariance_type, max_iter=max_iter)
    fit, info = mx.fit_em(jnp.asarray(x), init, covariance_type=covariance_type, max_iter=max_iter)

    assert fit.means.dtype == jnp.float64
    np.testing.assert_allclose(fit.weights, sk.weights_, rtol=0, atol=ATOL)
    np.testing.assert_allclose(fit.means, sk.means_, rtol=0, atol=ATOL)
    np.testing.assert_allclose(fit.covariances, sklearn_covariances(sk), rtol=0, atol=ATOL)
    np.testing.assert_allclose(info.log_likelihood, sk.lower_bound_, rtol=0, atol=ATOL)
    assert int(info.n_iter) == sk.n_iter_
    assert bool(info.converged) == sk.converged_
    assert int(info.n_empty) == 0 and int(info.n_nonfinite) == 0
    if max_iter == 3:
        assert sk.n_iter_ == 3 and not sk.converged_  # the truncated run really is truncated
    else:
        assert sk.converged_ and sk.n_iter_ > 3


def test_diag_fit_has_zero_off_diagonals(x64):
    x = planted_data(3)
    init = random_start(x)
    init = init._replace(covariances=init.covariances + 0.1)  # off-diagonals of the start are ignored
    fit, _ = mx.fit_em(jnp.asarray(x), init, covariance_type="diag")
    off = np.asarray(fit.covariances) * (1 - np.eye(3))
    assert np.all(off == 0.0)


def test_integer_sample_weights_equal_repeated_rows(x64):
    x = planted_data(2)
    counts = np.random.default_rng(3).integers(0, 4, size=len(x))
    init = random_start(x)
    sk = sklearn_fit(np.repeat(x, counts, axis=0), init, covariance_type="full")
    fit, info = mx.fit_em(jnp.asarray(x), init, sample_weight=jnp.asarray(counts, dtype=jnp.float64))
    np.testing.assert_allclose(fit.means, sk.means_, rtol=0, atol=ATOL)
    np.testing.assert_allclose(fit.covariances, sk.covariances_, rtol=0, atol=ATOL)
    np.testing.assert_allclose(info.log_likelihood, sk.lower_bound_, rtol=0, atol=ATOL)
    assert int(info.n_iter) == sk.n_iter_


def test_warm_start_from_fitted_solution_stops_at_once(x64):
    x = planted_data(3)
    sk = sklearn_fit(x, random_start(x), covariance_type="full", tol=1e-12)  # a tight fixed point
    solution = mx.GaussianMixture(sk.weights_, sk.means_, sk.covariances_)
    fit, info = mx.fit_em(jnp.asarray(x), solution)
    # sklearn's loop starts from lower_bound = -inf, so convergence takes two iterations at the earliest.
    assert bool(info.converged) and int(info.n_iter) == 2
    # Near the optimum the log-likelihood change is quadratic in the parameter change, so a 1e-12 change
    # still allows parameter steps of ~1e-6 per iteration; 1e-4 is far below the spread of the start.
    for new, old in zip(fit, solution, strict=True):
        np.testing.assert_allclose(new, old, rtol=0, atol=1e-4)
    np.testing.assert_allclose(info.log_likelihood, sk.score(x), rtol=0, atol=1e-10)


def test_e_step_responsibilities_and_log_likelihood(x64):
    x = jnp.asarray(planted_data(4))
    mixture = random_start(np.asarray(x))
    resp, mean_ll = mx.e_step(mixture, x)
    assert resp.shape == (x.shape[0], K)
    assert np.all(np.asarray(resp) >= 0)
    np.testing.assert_allclose(resp.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(mean_ll, np.mean(mx.log_prob(mixture, x)), atol=1e-12)


def test_log_prob_matches_scipy(x64):
    rng = np.random.default_rng(5)
    n_features = 3
    a = rng.standard_normal((K, n_features, n_features))
    covariances = a @ np.transpose(a, (0, 2, 1)) + 0.5 * np.eye(n_features)
    mixture = mx.GaussianMixture(np.array([0.2, 0.5, 0.3]), rng.standard_normal((K, n_features)), covariances)
    x = 2.0 * rng.standard_normal((50, n_features))
    expected = mixture_logpdf_scipy(x, *mixture)
    np.testing.assert_allclose(mx.log_prob(mixture, jnp.asarray(x)), expected, rtol=1e-12)
    np.testing.assert_allclose(mx.as_distribution(mixture).log_prob(jnp.asarray(x)), expected, rtol=1e-10)


def test_log_prob_is_stable_far_from_the_components(x64):
    mixture = mx.GaussianMixture(np.ones(2) / 2, np.zeros((2, 2)), np.stack([np.eye(2)] * 2))
    lp = mx.log_prob(mixture, jnp.full((1, 2), 1e3))  # exp underflows; the log must not
    np.testing.assert_allclose(lp, -1e6 - np.log(2 * np.pi), rtol=1e-12)


def test_reward_mixture_log_density_matches_scipy(x64):
    x = planted_data(2)
    mixture = random_start(x)
    w = x[:40]
    log_joint, _ = log_density(reward_mixture, tuple(mixture), {}, {"W": jnp.asarray(w)})
    np.testing.assert_allclose(log_joint, mixture_logpdf_scipy(w, *mixture).sum(), rtol=1e-10)
    # the same through the obs argument
    observed, _ = log_density(reward_mixture, tuple(mixture), {"W": jnp.asarray(w)}, {})
    np.testing.assert_allclose(observed, log_joint, rtol=1e-12)


def test_reward_mixture_predictive_shape():
    mixture = mx.init_mixture(jax.random.key(0), n_components=K, n_features=4)
    draws = Predictive(reward_mixture, num_samples=5)(jax.random.key(1), *mixture, n=7)["W"]
    assert draws.shape == (5, 7, 4)
    one = Predictive(reward_mixture, num_samples=1)(jax.random.key(1), *mixture, n=7)["W"][0]
    assert one.shape == (7, 4) and np.all(np.isfinite(one))


def test_empty_component_keeps_its_parameters(x64):
    x = planted_data(2)
    init = random_start(x)
    far = np.array([1e3, -1e3])
    init = init._replace(means=np.asarray(init.means).copy())
    init.means[2] = far  # no data point anywhere near: its responsibilities underflow to 0
    fit, info = mx.fit_em(jnp.asarray(x), init, max_iter=50)
    assert int(info.n_empty) >= 1 and int(info.n_nonfinite) == 0
    for leaf in fit:
        assert np.all(np.isfinite(leaf))
    np.testing.assert_array_equal(fit.means[2], far)
    np.testing.assert_array_equal(fit.covariances[2], init.covariances[2])
    assert float(fit.weights[2]) < 1e-12 and np.isclose(float(fit.weights.sum()), 1.0)
    # negative control: the healthy start reports no empty component
    _, healthy = mx.fit_em(jnp.asarray(x), random_start(x), max_iter=50)
    assert int(healthy.n_empty) == 0


def test_nonfinite_data_is_reported_not_raised(x64):
    x = planted_data(2)
    x[5, 0] = np.nan
    init = random_start(x)
    fit, info = mx.fit_em(jnp.asarray(x), init)
    assert not np.isfinite(float(info.log_likelihood))  # reported as data
    assert not bool(info.converged)
    assert int(info.n_iter) == 1  # the loop stops at the first non-finite log-likelihood
    # ... and the NaN does not leak into the parameters: the start is kept
    assert int(info.n_nonfinite) == 0
    for leaf, start in zip(fit, init, strict=True):
        np.testing.assert_array_equal(leaf, start)


def test_rank_deficient_components_in_float32_stay_positive_definite():
    """SIRL's first MCEM iteration at init scale 10: 10 finite draws, 3 full-covariance
    components in 4 dimensions. A component holding ~3 points has a rank-2 scatter; in float32 its round-off
    (~1e-7 x |Sigma| ~ 1e-5) exceeded reg_covar = 1e-6, the covariance was not positive definite, and EM
    returned NaN weights, means and covariances (at its 4th iteration, measured before the fix). The M step's
    round-off floor keeps every covariance positive definite, also in exact (float64) arithmetic."""
    x = np.array(
        [
            [1.579, -14.111, -5.276, 14.562],
            [-1.583, 0.666, -0.676, 1.317],
            [-17.665, 16.196, -11.294, 13.547],
            [0.115, -5.579, 5.371, 0.062],
            [-26.327, -18.605, -12.239, -5.786],
            [-7.803, -2.436, -7.809, 1.012],
            [-14.451, -9.839, -3.183, -7.313],
            [-24.533, -13.532, 5.032, 14.391],
            [-11.662, -14.870, 0.480, 0.033],
            [-6.459, 3.647, -5.133, 6.336],
        ],
        dtype=np.float32,
    )
    init = mx.init_mixture(jax.random.key(3), n_components=3, n_features=4, init_scale=10.0)
    fit, info = mx.fit_em(jnp.asarray(x), init, max_iter=1000)
    assert int(info.n_nonfinite) == 0 and np.isfinite(float(info.log_likelihood))
    for leaf in fit:
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(float(np.sum(fit.weights)), 1.0, rtol=1e-5)
    assert np.all(np.linalg.eigvalsh(np.asarray(fit.covariances, dtype=np.float64)) > 0)
    # each component holds 3-4 of the 10 points: rank-deficient scatters, so the floor is what keeps them PD
    resp, _ = mx.e_step(fit, jnp.asarray(x))
    assert np.all(np.asarray(resp).sum(axis=0) < 4.5)


def test_overflowing_component_keeps_its_parameters():
    """Finite float32 data whose scatter overflows (values ~1e20: a diverged first stage) used to give inf/NaN
    parameters; the degenerate component keeps its previous mean and covariance instead."""
    rng = np.random.default_rng(0)
    far = 1e19 * (1.0 + 2.0 * rng.standard_normal((10, 2)))  # squared deviations ~4e38 sum past float32's 3.4e38
    x = np.concatenate([rng.standard_normal((40, 2)), far]).astype(np.float32)
    init = mx.GaussianMixture(
        jnp.asarray([0.5, 0.5]),
        jnp.asarray([[0.0, 0.0], [1e19, 1e19]]),
        jnp.asarray([np.eye(2), 1e38 * np.eye(2)]),  # the far component's start covers its points: a finite E step
    )
    fit, info = mx.fit_em(jnp.asarray(x), init, max_iter=50)
    assert np.isfinite(float(info.log_likelihood))
    assert int(info.n_nonfinite) == 0 and int(info.n_degenerate) >= 1
    for leaf in fit:
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(float(np.sum(fit.weights)), 1.0, rtol=1e-5)
    # negative control: well-conditioned data never trips the guard
    _, healthy = mx.fit_em(jnp.asarray(planted_data(2), dtype=jnp.float32), random_start(planted_data(2)))
    assert int(healthy.n_degenerate) == 0


def test_float32_default_fits_close_to_float64():
    x = planted_data(2)
    init = random_start(x)
    fit32, info32 = mx.fit_em(jnp.asarray(x, dtype=jnp.float32), init)
    assert fit32.means.dtype == jnp.float32
    assert bool(info32.converged) and int(info32.n_nonfinite) == 0
    sk = sklearn_fit(x, init, covariance_type="full")
    np.testing.assert_allclose(fit32.means, sk.means_, atol=1e-3)


def test_fit_em_does_not_retrace_for_same_shapes(x64):
    x = planted_data(2)
    init = random_start(x)
    mx.fit_em(jnp.asarray(x), init, max_iter=7)
    before = mx._fit_em._cache_size()
    mx.fit_em(jnp.asarray(x + 1.0), init, max_iter=7, tol=1e-3, reg_covar=1e-4)
    mx.fit_em(jnp.asarray(x - 1.0), init._replace(means=init.means + 1.0), reg_covar=1e-3, max_iter=7)
    assert mx._fit_em._cache_size() == before
    mx.fit_em(jnp.asarray(x), init, max_iter=8)  # control: a new static max_iter does compile again
    assert mx._fit_em._cache_size() == before + 1


def test_invalid_covariance_type_raises():
    mixture = mx.init_mixture(jax.random.key(0), n_components=2, n_features=2)
    with pytest.raises(ValueError, match="covariance_type"):
        mx.fit_em(jnp.zeros((4, 2)), mixture, covariance_type="tied")


def test_init_mixture():
    mixture = mx.init_mixture(jax.random.key(0), n_components=K, n_features=5, init_scale=2.0)
    np.testing.assert_allclose(mixture.weights, np.full(K, 1 / K))
    assert mixture.means.shape == (K, 5) and mixture.means.dtype == jnp.float32
    np.testing.assert_allclose(mixture.covariances, np.broadcast_to(4.0 * np.eye(5), (K, 5, 5)))
    assert not np.allclose(mixture.means[0], mixture.means[1])


def test_sample_is_deterministic_and_has_the_mixture_mean():
    mixture = mx.GaussianMixture(
        jnp.array([0.2, 0.3, 0.5]),
        jnp.array([[0.0, 0.0], [5.0, 0.0], [0.0, -5.0]]),
        jnp.stack([jnp.eye(2)] * 3),
    )
    key = jax.random.key(42)
    a, b = mx.sample(key, mixture, 4000), mx.sample(key, mixture, 4000)
    assert a.shape == (4000, 2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, mx.sample(jax.random.key(43), mixture, 4000))
    # mixture mean (1.5, -2.5); per-coordinate sd <= 3, so 5 standard errors is 5 * 3 / sqrt(4000) < 0.25
    np.testing.assert_allclose(a.mean(axis=0), [1.5, -2.5], atol=0.25)


def test_flatten_params_lengths():
    n_features = 4
    mixture = mx.init_mixture(jax.random.key(0), n_components=K, n_features=n_features)
    full = mx.flatten_params(mixture)
    assert full.shape == (K + K * n_features + K * n_features**2,)
    assert mx.flatten_params(mixture, which="alpha_mu").shape == (K + K * n_features,)
    np.testing.assert_array_equal(full[:K], mixture.weights)
    np.testing.assert_array_equal(full[K : K + K * n_features], mixture.means.ravel())
    with pytest.raises(ValueError):
        mx.flatten_params(mixture, which="sigma")
