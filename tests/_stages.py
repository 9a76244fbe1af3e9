"""First stages and helpers shared by the tests of the first stage (test_first_stage.py), the MCEM kernels
(test_mcem.py), the SIRL driver (test_sirl.py) and compilation reuse (test_compile_reuse.py).

Analytic case
-------------
A stand-in Gaussian likelihood of the reward weights ``W`` in ``D`` dimensions, plugged in through the
model-definition API (:func:`psirl.irl.first_stage.numpyro_first_stage`)::

    log g(O | W) = -0.5 * a * ||W - c_O||^2,     c_O = mean of c_i over the demos i in the subset O.

Its gradient is ``-a (W - c_O)``, so one ascent step of rate ``lam`` maps ``W - c_O`` to
``(1 - lam a)(W - c_O)`` and ``m`` steps give exactly

    W_m = c_O + rho (W - c_O),      rho = (1 - lam a)^m.

MCEM moments. W is drawn from the mixture and O independently of W, so with ``E[W] = mu``, ``Cov W = Sigma``:

    E[W_m]   = rho mu + (1 - rho) E[c_O]
    Cov[W_m] = rho^2 Sigma + (1 - rho)^2 Cov(c_O)                 (the cross term vanishes by independence).

The second stage fits the mixture by EM. Every M step preserves the first two moments of the data whatever
the responsibilities are (``sum_k n_k mu_k = sum_i x_i`` and ``sum_k n_k (Sigma_k + mu_k mu_k^T) =
sum_i x_i x_i^T + N reg I`` because ``sum_k r_ik = 1``), so the moment-matched overall mean and covariance
of the fitted mixture are the sample mean and the sample covariance ``+ reg I`` of ``{W_m}`` for any K.
The overall moments thus follow (in expectation) ``mu <- rho mu + (1 - rho) c_bar`` and ``Sigma <- rho^2
Sigma + (1 - rho)^2 Cov(c_O) + reg I``, contractions with factors ``rho`` and ``rho^2``, whose fixed point is

    mu*    = E[c_O] = c_bar                    (a uniform subset: every demo has inclusion probability k/n)
    Sigma* = ((1 - rho)^2 Cov(c_O) + reg I) / (1 - rho^2).

Cov(c_O) for a uniform subset of size ``k = ceil(eps n)`` drawn WITHOUT replacement is the finite-population
variance of a sample mean: ``Cov(c_O) = S_pop / k * (n - k) / (n - 1)``, ``S_pop = (1/n) sum_i (c_i -
c_bar)(c_i - c_bar)^T``. (Indicators z_i of membership have Var z_i = p(1 - p), Cov(z_i, z_j) =
-p(1 - p)/(n - 1) with p = k/n; c_O = (1/k) sum_i z_i c_i; summing gives the formula.)

Monte Carlo tolerance. With ``N`` samples per iteration, the sample mean has covariance ``Cov[W_m] / N`` and
a sample covariance entry has variance ``(S_ii S_jj + S_ij^2) / N`` (Gaussian fourth moments: W is Gaussian
and c_O, a mean of 10 of 20 values, nearly so). The errors propagate through the contractions, so their
stationary variances are those per-iteration values divided by ``1 - rho^2`` (mean) and ``1 - rho^4``
(covariance). The start's own error decays as ``rho^t`` / ``rho^2t``: after 12 iterations ``rho^12 ~ 5e-6``,
negligible. We check every entry within 4 of those standard errors (a two-sided 4-sigma band; over 60
seeds, measured z-scores had standard deviation 0.8-0.95 and mean within 0.2 of 0).

Small worlds
------------
:func:`small_world` gives a 5x5 objectworld with 8 optimal demos of length 4 (the maxent first stage on real
dynamics); :func:`traces` counts the jit traces (compilations) inside a block.
"""

from __future__ import annotations

import contextlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from jax import monitoring

from psirl import mixture as gmm
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.irl import mcem
from psirl.irl.first_stage import numpyro_first_stage

# ------------------------------------------------------------------------------------ analytic case

N_DEMOS, D = 20, 2
CURVATURE = 1.0  # a
LAM, M_STEPS, EPS = 0.05, 20, 0.5
RHO = (1.0 - LAM * CURVATURE) ** M_STEPS  # ~0.358
K_SUB = math.ceil(EPS * N_DEMOS)  # 10
REG = 1e-6
N_MC = 2048  # samples per MCEM iteration in the fixed-point tests (whole ascent blocks: no padding)

# c_i: correlated, off-centre (so neither the means nor the off-diagonal covariance are near 0)
_rng = np.random.default_rng(0)
C_NP = _rng.standard_normal((N_DEMOS, D)) @ (2.0 * np.array([[1.0, 0.0], [0.8, 0.6]])).T + [3.0, -2.0]
C = jnp.asarray(C_NP, dtype=jnp.float32)

C_BAR = C_NP.mean(axis=0)
S_POP = np.cov(C_NP.T, bias=True)
COV_C_O = S_POP / K_SUB * (N_DEMOS - K_SUB) / (N_DEMOS - 1)
MU_STAR = C_BAR
SIGMA_STAR = ((1.0 - RHO) ** 2 * COV_C_O + REG * np.eye(D)) / (1.0 - RHO**2)


def gaussian_model(params, demo_weights):
    """``log g(O | W) = -0.5 a ||W - c_O||^2`` as a NumPyro model of the reward parameters."""
    c_o = demo_weights @ C / demo_weights.sum()
    numpyro.factor("log_g", -0.5 * CURVATURE * jnp.sum((params - c_o) ** 2))


STAGE = numpyro_first_stage(gaussian_model, D, N_DEMOS)

#: The doubling schedule 10, 20, 40, 40, ... (N_0 = 10 as in the paper, capped early to stay fast).
SMALL_N = dict(n0=10, growth=2, n_max=40)


def analytic_config(**kwargs) -> mcem.SIRLConfig:
    base = dict(
        n_components=1,
        n0=N_MC,
        growth=1,
        n_max=N_MC,
        m_steps=M_STEPS,
        learning_rate=LAM,
        eps=EPS,
        reg_covar=REG,
        max_iterations=12,
        eps_mcem=1e-12,  # never stops early
        n_draws=64,
        gradient_scale="sum",  # the stand-in log g is not a sum over demos: ascend it as it is
    )
    base.update(kwargs)
    return mcem.SIRLConfig(**base)


def closed_form(w, subsets, m_steps=M_STEPS, lam=LAM):
    """``W_m = c_O + (1 - lam a)^m (W - c_O)`` in float64."""
    subsets = np.asarray(subsets, np.float64)
    c_o = subsets.T @ C_NP / subsets.sum(axis=0)[:, None]
    return c_o + (1.0 - lam * CURVATURE) ** m_steps * (np.asarray(w, np.float64) - c_o), c_o


def overall_moments(mixture: gmm.GaussianMixture) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched mean and covariance of a Gaussian mixture."""
    w = np.asarray(mixture.weights, dtype=np.float64)
    mu = np.asarray(mixture.means, dtype=np.float64)
    cov = np.asarray(mixture.covariances, dtype=np.float64)
    mean = w @ mu
    second = np.einsum("k,kij->ij", w, cov + np.einsum("ki,kj->kij", mu, mu))
    return mean, second - np.outer(mean, mean)


def fixed_point_se(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Stationary Monte Carlo standard errors of the mean and covariance estimates (module docstring)."""
    var = np.diag(SIGMA_STAR)
    se_mu = np.sqrt(var / n / (1.0 - RHO**2))
    se_sigma = np.sqrt((np.outer(var, var) + SIGMA_STAR**2) / n / (1.0 - RHO**4))
    return se_mu, se_sigma


def mcem_state(key, mixture: gmm.GaussianMixture, n: int, *, iteration=0, stable_count=0) -> mcem.MCEMState:
    """An unconverged MCEM state of ``mixture`` with ``N_t = n``, its counters JAX scalars as
    :func:`psirl.irl.mcem.init` makes them."""
    i32 = jnp.int32
    return mcem.MCEMState(
        key,
        mixture,
        jnp.asarray(n, i32),
        jnp.asarray(iteration, i32),
        jnp.asarray(stable_count, i32),
        jnp.zeros((), bool),
    )


def fixed_point_state(key, n: int = N_MC) -> mcem.MCEMState:
    """An MCEM state whose (one-component) mixture is the analytic fixed point."""
    mix = gmm.GaussianMixture(
        jnp.ones(1, jnp.float32),
        jnp.asarray(MU_STAR[None], jnp.float32),
        jnp.asarray(SIGMA_STAR[None], jnp.float32),
    )
    return mcem_state(key, mix, n)


def sample_schedule(config: mcem.SIRLConfig, n_iterations: int) -> list[int]:
    """``N_t`` for ``t = 0..n_iterations-1`` by iterating :func:`psirl.irl.mcem.next_sample_size` from ``N_0``."""
    sizes = [config.n0]
    while len(sizes) < n_iterations:
        sizes.append(mcem.next_sample_size(sizes[-1], config))
    return sizes[:n_iterations]


# ------------------------------------------------------------------------------------ small worlds


def small_world(seed: int, size: int = 5):
    """A ``size x size`` objectworld (6 objects) and 8 optimal demos of length 4."""
    world = objectworld(jax.random.key(seed), grid_size=size, n_objects=6)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(seed + 1), world.mdp, policy, n=8, length=4)
    return world, demos


def ascent_inputs(stage, n: int, seed: int = 0):
    """``(W[n, P], subsets[n_demos, n])``: draws from a random 2-component mixture, subsets of 6 demos."""
    mix = gmm.init_mixture(jax.random.key(seed), n_components=2, n_features=stage.n_params)
    subsets = mcem.draw_subsets(jax.random.key(seed + 2), stage.n_demos, n, 6)
    return gmm.sample(jax.random.key(seed + 1), mix, n), subsets


# ------------------------------------------------------------------------------------ compilations

_TRACES = [0]


def _listener(event, duration, **kwargs):
    if event == "/jax/core/compile/jaxpr_trace_duration":
        _TRACES[0] += 1


# JAX's own trace events: ``/jax/core/compile/jaxpr_trace_duration`` fires on every in-memory cache miss of a
# jitted function, whether or not a persistent cache then serves the executable (registered once: this module
# is imported once per test run)
monitoring.register_event_duration_secs_listener(_listener)


def trace_count() -> int:
    """Jit traces so far in this test run."""
    return _TRACES[0]


@contextlib.contextmanager
def traces():
    """Counts the jit traces inside the block: ``with traces() as n: ...; n[0]``."""
    start = _TRACES[0]
    box = [0]
    yield box
    box[0] = _TRACES[0] - start
