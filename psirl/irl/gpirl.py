"""GPIRL: Gaussian-process inverse reinforcement learning (Levine, Popovic and Koltun, NIPS 2011).

The reward is a Gaussian process over the state features. ``m`` inducing points, feature vectors
``X_u[j, d]``, carry values ``u[j]``; the reward of every state is the GP mean given them (design.md section 6,
"GPIRL"):

    r = K_{r,u} K_{u,u}^{-1} u,   k(x_i, x_j) = beta exp(-1/2 sum_d lambda_d [(x_id - x_jd)^2 + 1[i != j] sigma^2])

(an ARD RBF kernel whose noise term ``sigma^2`` shrinks every covariance between distinct points, so
``K_{u,u}``'s diagonal stands above its off-diagonal entries; ``K_{r,u}`` pairs states with inducing points,
which are distinct points, so the noise term applies to all of it). The fit maximises jointly over ``u``,
``lambda`` and ``beta``

    J = s log g(O | r) + log N(u | 0, K_{u,u}) - sum_d log(lambda_d + 1) - c/2 tr(K_{u,u}^{-2})

- ``log g`` is the trajectory likelihood of :mod:`psirl.likelihood` with the horizon and undiscounted soft
  backups MaxEnt uses, in the **causal** form by default (``sum_i sum_t log pi_t(a_t^i | s_t^i)``, the paper's
  likelihood of the demonstrated actions, at most 0) or the **maxent** form MaxEnt and SIRL fit
  (:func:`psirl.irl.first_stage.maxent_log_g`, its analytic reward gradient). Under stochastic dynamics the
  maxent form is not a normalised likelihood and a GP reward exploits it without bound (measured on levine
  objectworlds: ``beta`` and ``u`` grow until float32 overflows; design.md section 6), so it is an option;
- ``s`` is the gradient scale's factor: 1 (``gradient_scale="sum"``, the default: the paper's posterior) or
  ``1/n`` (``"mean"``, the scale MaxEnt ascends by default). Here the scale is part of the estimator, not
  only of a step: on the mean scale the GP prior weighs ``n`` times more against the demos;
- ``-sum_d log(lambda_d + 1)`` is the paper's sparsity hyperprior (``beta`` has a flat prior) and
  ``-c/2 tr(K_uu^{-2})`` the authors' penalty on partial correlations between inducing points (their
  implementation's hyperparameter prior term): without it ``u -> 0``, ``beta -> 0`` sends
  ``log N(u | 0, K_uu)`` to infinity, which L-BFGS finds from most starts.

The hyperparameters are optimised in log space (the same maximiser: ``J`` is a function of ``lambda`` and
``beta``, not a density over their logarithms). Optimiser: optax's L-BFGS with its zoom line search, from
``n_restarts`` starts, keeping the best objective. ``K_{u,u}`` is factored by Cholesky with ``jitter * beta``
added to its diagonal.

Conventions: states ``s = 0..S-1``, features ``features[s, d]``, inducing points ``j = 0..m-1`` (the states
``inducing[j]`` of the training world), parameters :class:`GPParams` ``(log_lambda[D], log_beta[], u[m])``,
flattened in that order for ``posterior/W`` (:func:`flatten_params`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from psirl.config import option
from psirl.irl.first_stage import maxent_log_g
from psirl.likelihood import (
    GRADIENT_SCALE_HELP,
    GRADIENT_SCALES,
    causal_log_likelihood,
    check_gradient_scale,
    demo_counts,
    demo_scale,
    weighted_counts,
)
from psirl.mdp import Demos, TabularMDP, check_demos, check_features
from psirl.rewards import RewardModel

__all__ = [
    "GPIRLConfig",
    "GPParams",
    "GPIRLData",
    "gpirl_data",
    "LIKELIHOODS",
    "ObjectiveTerms",
    "GPIRLResult",
    "STOP_REASONS",
    "RESTART_AGREEMENT_RTOL",
    "ard_kernel",
    "gp_reward",
    "gp_reward_model",
    "gpirl_objective",
    "objective_terms",
    "inducing_states",
    "initial_params",
    "flatten_params",
    "unflatten_params",
    "restarts_agreeing",
    "fit_gpirl",
]

#: Why a restart's L-BFGS stopped, by the code stored in the result (``optimization/stop_reason``): 1 the
#: gradient norm fell below ``grad_tol``, 2 the objective's relative change over an iteration fell below
#: ``rel_tol`` (the line search can improve it no more at this precision), 3 the objective or its gradient
#: became non-finite, 0 the iteration cap. 1 and 2 count as converged.
STOP_REASONS = {0: "max_iterations", 1: "grad_tol", 2: "rel_tol", 3: "nonfinite"}

#: The likelihood forms GPIRL can fit (design.md section 6): ``"causal"`` (default), ``"maxent"``.
LIKELIHOODS = ("causal", "maxent")

#: Restarts *agree* when their final objectives lie within this fraction of ``max(1, |best|)`` of the best
#: one (ours: L-BFGS stops on a relative change of ``rel_tol``, so restarts that reach one optimum end within a
#: few ``rel_tol`` of each other; 1e-3 allows for float32 round-off in the objective's sum over states).
RESTART_AGREEMENT_RTOL = 1e-3


@dataclasses.dataclass(frozen=True)
class GPIRLConfig:
    """Hyperparameters of a GPIRL fit (recorded in the result's attrs; design.md section 6, "GPIRL").

    The kernel's noise ``sigma^2`` is fixed (as in the paper's experiments); ``lambda`` and ``beta`` start at
    ``lambda_init`` and ``beta_init``, ``u`` at 0 in the first restart and at ``N(0, init_scale^2)`` draws in
    the others, whose log-hyperparameters are also drawn, ``N(log init, 1)``. Each restart's L-BFGS stops at
    the first iterate whose gradient norm is below ``grad_tol`` or whose objective changed by less than
    ``rel_tol`` of its magnitude (about float32's resolution), at most ``max_iterations`` iterations.
    """

    n_inducing: int = option(
        64, "inducing points: the demos' states (unique feature vectors), topped up with random states", minimum=1
    )
    noise: float = option(1e-2, "kernel noise term sigma^2 (fixed)")
    lambda_init: float = option(1.0, "initial ARD inverse squared length-scale lambda of every feature")
    beta_init: float = option(1.0, "initial kernel variance beta")
    init_scale: float = option(1.0, "scale of the random initial inducing values u (restarts after the first)")
    n_restarts: int = option(4, "L-BFGS starts, keeping the best objective", minimum=1)
    max_iterations: int = option(200, "the most L-BFGS iterations per start", minimum=1)
    grad_tol: float = option(1e-3, "gradient norm of the objective below which L-BFGS stops (converged)")
    rel_tol: float = option(1e-6, "relative change of the objective per iteration below which L-BFGS stops")
    memory_size: int = option(10, "L-BFGS memory (past updates kept)", minimum=1)
    jitter: float = option(1e-5, "added to K_uu's diagonal, times beta, before the Cholesky factorisation")
    correlation_penalty: float = option(
        1.0,
        "weight c of the hyperprior term -c/2 tr(K_uu^-2), which keeps the inducing points' kernel from degenerating",
    )
    likelihood: str = option(
        "causal",
        "log P(D | r): causal (the demonstrated actions' soft-policy likelihood, the paper's) or maxent (the form "
        "MaxEnt fits; unbounded for a GP reward under stochastic dynamics); see docs/design.md section 6",
        choices=LIKELIHOODS,
    )
    gradient_scale: str = option("sum", GRADIENT_SCALE_HELP, choices=GRADIENT_SCALES)

    def __post_init__(self):
        for name in ("n_inducing", "n_restarts", "max_iterations", "memory_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("noise", "grad_tol", "rel_tol", "jitter", "correlation_penalty"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        for name in ("lambda_init", "beta_init", "init_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        check_gradient_scale(self.gradient_scale)
        if self.likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {', '.join(LIKELIHOODS)}, got {self.likelihood!r}")


class GPParams(NamedTuple):
    """GPIRL's parameters: ``log_lambda[D]`` (ARD inverse squared length-scales), ``log_beta[]`` (kernel
    variance), ``u[m]`` (the reward's values at the inducing points)."""

    log_lambda: jax.Array
    log_beta: jax.Array
    u: jax.Array


class ObjectiveTerms(NamedTuple):
    """The terms of the objective: ``log_likelihood`` (``s log g``, on the gradient scale), ``gp_prior``
    (``log N(u | 0, K_uu)``), ``hyperprior`` (``-sum_d log(lambda_d + 1)``) and ``correlation_penalty``
    (``-c/2 tr(K_uu^{-2})``)."""

    log_likelihood: jax.Array
    gp_prior: jax.Array
    hyperprior: jax.Array
    correlation_penalty: jax.Array


class GPIRLResult(NamedTuple):
    """A GPIRL fit: the kept restart's parameters and reward, the inducing points, every restart's trace.

    Traces are ``[restart, iteration]``, NaN past each restart's ``n_iterations``; ``objective[r, t]`` is
    ``J`` at the ``t``-th iterate (``t = 0``: the start).
    """

    method: str
    params: GPParams  # the kept restart's
    reward: jax.Array  # r[S]
    inducing: np.ndarray  # state indices [m]
    inducing_features: np.ndarray  # X_u[m, D]
    objective: np.ndarray  # [R, max_iterations + 1]
    grad_norm: np.ndarray  # [R, max_iterations + 1]
    n_iterations: np.ndarray  # [R] iterates evaluated
    n_evaluations: np.ndarray  # [R] objective-and-gradient evaluations (line search included)
    final_objective: np.ndarray  # [R]
    stop_reason: np.ndarray  # [R] codes of STOP_REASONS
    best: int
    terms: ObjectiveTerms  # at the kept parameters
    converged: bool  # the kept restart stopped on grad_tol or rel_tol
    config: dict
    wall_time: float


# ------------------------------------------------------------------------------------------ the GP algebra


def _scaled_sq_dist(x: jax.Array, y: jax.Array, lam: jax.Array) -> jax.Array:
    """``d[i, j] = sum_d lam_d (x_id - y_jd)^2`` for ``x[n, D]``, ``y[m, D]`` (expanded, clipped at 0)."""
    xx = (x * x) @ lam
    yy = (y * y) @ lam
    return jnp.maximum(xx[:, None] + yy[None, :] - 2.0 * (x * lam) @ y.T, 0.0)


def ard_kernel(x, y, lam, beta, *, noise: float, same: bool = False) -> jax.Array:
    """The GPIRL kernel matrix ``K[i, j] = beta exp(-1/2 sum_d lam_d [(x_id - y_jd)^2 + 1[i != j] noise])``.

    ``x[n, D]`` and ``y[m, D]``; ``same=True`` when ``x`` and ``y`` are one set of points (``K_uu``: the
    diagonal has distance 0 and no noise term), else every pair is of distinct points (``K_ru``).
    """
    x, y, lam = jnp.asarray(x), jnp.asarray(y), jnp.asarray(lam)
    d2 = _scaled_sq_dist(x, y, lam)
    shrink = jnp.exp(-0.5 * noise * jnp.sum(lam))  # the noise term of every i != j pair
    if same:
        eye = jnp.eye(x.shape[0], dtype=d2.dtype)
        return beta * jnp.exp(-0.5 * d2 * (1.0 - eye)) * (shrink + (1.0 - shrink) * eye)
    return beta * shrink * jnp.exp(-0.5 * d2)


def _factor(params: GPParams, inducing_features, *, noise: float, jitter: float):
    """``(lambda, beta, cholesky(K_uu + jitter beta I), K_uu^{-1} u)``."""
    lam, beta = jnp.exp(params.log_lambda), jnp.exp(params.log_beta)
    k_uu = ard_kernel(inducing_features, inducing_features, lam, beta, noise=noise, same=True)
    chol = jnp.linalg.cholesky(k_uu + jitter * beta * jnp.eye(k_uu.shape[0], dtype=k_uu.dtype))
    alpha = jax.scipy.linalg.cho_solve((chol, True), params.u)
    return lam, beta, chol, alpha


def gp_reward(params: GPParams, features, inducing_features, *, noise: float, jitter: float) -> jax.Array:
    """The GPIRL reward ``r[s] = K_{r,u} (K_uu + jitter beta I)^{-1} u`` on ``features[S, D]`` (any world with
    the training world's features: the reward transfers through its kernel)."""
    features = jnp.asarray(features)
    lam, beta, _, alpha = _factor(params, jnp.asarray(inducing_features), noise=noise, jitter=jitter)
    return ard_kernel(features, inducing_features, lam, beta, noise=noise) @ alpha


def gp_reward_model(inducing_features, *, noise: float, jitter: float) -> RewardModel:
    """GPIRL's reward as a :class:`psirl.rewards.RewardModel` over :class:`GPParams` with the inducing
    features ``X_u[m, D]`` fixed: ``apply(params, features) -> r[S]`` (:func:`gp_reward`); ``init`` gives the
    parameters' shapes (all zeros), so the model's flat vectors are :func:`flatten_params`'."""
    x_u = np.asarray(inducing_features)
    m, d = x_u.shape

    def init(key):
        del key
        return GPParams(jnp.zeros(d), jnp.zeros(()), jnp.zeros(m))

    def apply(params, features):
        return gp_reward(params, features, jnp.asarray(x_u, jnp.asarray(features).dtype), noise=noise, jitter=jitter)

    return RewardModel(init, apply, "gp")


class GPIRLData(NamedTuple):
    """What the GPIRL objective reads besides the parameters (a pytree: passed to compiled code as arguments).

    Attributes
    ----------
    mdp : TabularMDP
        The training world's dynamics.
    features : float[S, D]
        ``features[s, d]``.
    inducing_features : float[m, D]
        ``X_u[j, d]``.
    demos : Demos
        The demonstrations (the causal form reads them).
    empirical, starts : float[S, 1], float[H, S, 1]
        Their weighted counts (:func:`psirl.likelihood.weighted_counts`; the maxent form reads them).
    scale : float
        The gradient scale's factor ``s`` (:func:`psirl.likelihood.demo_scale`: ``1/n`` or 1).
    """

    mdp: TabularMDP
    features: jax.Array
    inducing_features: jax.Array
    demos: Demos
    empirical: jax.Array
    starts: jax.Array
    scale: jax.Array


def gpirl_data(mdp: TabularMDP, features, inducing_features, demos: Demos, *, gradient_scale: str) -> GPIRLData:
    """The :class:`GPIRLData` of a world, its inducing features and demos, on ``gradient_scale``."""
    features = jnp.asarray(features)
    counts = demo_counts(demos, mdp.n_states, dtype=features.dtype)
    ones = jnp.ones((demos.n_demos, 1), features.dtype)
    empirical, starts = weighted_counts(counts, ones)
    scale = demo_scale(ones, gradient_scale)[0]
    return GPIRLData(mdp, features, jnp.asarray(inducing_features, features.dtype), demos, empirical, starts, scale)


def objective_terms(params: GPParams, data: GPIRLData, config: GPIRLConfig) -> ObjectiveTerms:
    """The terms of the GPIRL objective at ``params`` (module docstring), with the kernel settings and the
    likelihood form of ``config``: ``log g`` is the maxent form (:func:`psirl.irl.first_stage.maxent_log_g`,
    its analytic gradient) or the causal form (:func:`psirl.likelihood.causal_log_likelihood`)."""
    lam, beta, chol, alpha = _factor(params, data.inducing_features, noise=config.noise, jitter=config.jitter)
    reward = ard_kernel(data.features, data.inducing_features, lam, beta, noise=config.noise) @ alpha
    if config.likelihood == "maxent":
        log_g = maxent_log_g(data.mdp, reward[:, None], data.empirical, data.starts)[0]
    else:
        log_g = causal_log_likelihood(data.mdp, reward, data.demos)
    m = params.u.shape[0]
    gp_prior = -0.5 * params.u @ alpha - jnp.sum(jnp.log(jnp.diagonal(chol))) - 0.5 * m * math.log(2 * math.pi)
    l_inv = jax.scipy.linalg.solve_triangular(chol, jnp.eye(m, dtype=chol.dtype), lower=True)
    k_inv = l_inv.T @ l_inv  # one triangular solve: 1.7x faster with its gradient than cho_solve of I (m = 152)
    return ObjectiveTerms(
        data.scale * log_g,
        gp_prior,
        -jnp.sum(jnp.log1p(lam)),
        -config.correlation_penalty * 0.5 * jnp.sum(k_inv * k_inv),
    )


def gpirl_objective(params: GPParams, data: GPIRLData, config: GPIRLConfig) -> jax.Array:
    """``J = s log g(O | r) + log N(u | 0, K_uu) - sum_d log(lambda_d + 1) - c/2 tr(K_uu^-2)``, the GPIRL
    objective that the fit maximises (the sum of :func:`objective_terms`); differentiable by ``jax.grad``."""
    return sum(objective_terms(params, data, config))


# ------------------------------------------------------------------------------------------- the fit


def inducing_states(key: jax.Array, features, demos: Demos, *, n_inducing: int) -> np.ndarray:
    """The states whose feature vectors are the inducing points, sorted: every state the demos visit (one per
    distinct feature vector), then states in a random order (from ``key``) with feature vectors not yet
    chosen, until there are ``n_inducing`` (or every distinct feature vector is in). More visited feature
    vectors than ``n_inducing`` are all kept (the paper's "examples plus" choice)."""
    if int(n_inducing) < 1:
        raise ValueError(f"n_inducing must be >= 1, got {n_inducing}")
    f = np.asarray(features)
    visited = np.unique(np.asarray(demos.states)[np.asarray(demos.mask, bool)])
    seen: set[bytes] = set()
    chosen: list[int] = []

    def add(s: int) -> None:
        row = f[s].tobytes()
        if row not in seen:
            seen.add(row)
            chosen.append(s)

    for s in visited:
        add(int(s))
    for s in np.asarray(jax.random.permutation(key, f.shape[0])):
        if len(chosen) >= n_inducing:
            break
        add(int(s))
    return np.sort(np.asarray(chosen, dtype=np.int32))


def initial_params(key: jax.Array, restart: int, n_features: int, n_inducing: int, config: GPIRLConfig, dtype):
    """The start of restart ``restart``: the defaults (``u = 0``, ``lambda_init``, ``beta_init``) for restart
    0; for the others ``u ~ N(0, init_scale^2)`` and ``log lambda_d, log beta ~ N(log init, 1)``, drawn from
    ``fold_in(key, restart)``."""
    log_lambda = jnp.full((n_features,), math.log(config.lambda_init), dtype)
    log_beta = jnp.asarray(math.log(config.beta_init), dtype)
    if restart == 0:
        return GPParams(log_lambda, log_beta, jnp.zeros((n_inducing,), dtype))
    k_u, k_lambda, k_beta = jax.random.split(jax.random.fold_in(key, restart), 3)
    return GPParams(
        log_lambda + jax.random.normal(k_lambda, (n_features,), dtype),
        log_beta + jax.random.normal(k_beta, (), dtype),
        config.init_scale * jax.random.normal(k_u, (n_inducing,), dtype),
    )


def flatten_params(params: GPParams) -> jax.Array:
    """``[log_lambda (D), log_beta, u (m)]`` as one vector (``posterior/W``)."""
    return ravel_pytree(params)[0]


def unflatten_params(flat, n_features: int) -> GPParams:
    """The inverse of :func:`flatten_params` for ``D = n_features``."""
    flat = jnp.asarray(flat)
    return GPParams(flat[:n_features], flat[n_features], flat[n_features + 1 :])


def restarts_agreeing(final_objective, *, rtol: float = RESTART_AGREEMENT_RTOL) -> int:
    """How many restarts ended within ``rtol * max(1, |best|)`` of the best final objective (the best
    included; non-finite ends never agree)."""
    values = np.asarray(final_objective, dtype=float)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0
    best = finite.max()
    return int(np.sum(finite >= best - rtol * max(1.0, abs(best))))


@functools.partial(jax.jit, static_argnums=(0,))
def _minimise(config: GPIRLConfig, params0: GPParams, data: GPIRLData):
    """L-BFGS on ``-J`` from ``params0`` until a stopping rule holds (:data:`STOP_REASONS`): ``(params,
    objective[T + 1], grad_norm[T + 1], n_iterations, n_evaluations, stop_reason)``, traces NaN past
    ``n_iterations`` (compiled once per config and shapes)."""

    def loss(p):
        return -gpirl_objective(p, data, config)

    opt = optax.lbfgs(memory_size=config.memory_size)
    value_and_grad = optax.value_and_grad_from_state(loss)
    length = config.max_iterations + 1
    dtype = params0.u.dtype
    nan = jnp.full((length,), jnp.nan, dtype)

    def running(carry):
        t, stop = carry[2], carry[7]
        return (t < length) & (stop == 0)

    def iteration(carry):
        params, state, t, objective, grad_norm, evaluations, last, _ = carry
        value, grad = value_and_grad(params, state=state)
        norm = optax.tree.norm(grad)
        change = jnp.abs(last - value) / jnp.maximum(jnp.abs(value), 1.0)
        stop = jnp.where(
            ~(jnp.isfinite(value) & jnp.isfinite(norm)),
            3,
            jnp.where(norm < config.grad_tol, 1, jnp.where(change < config.rel_tol, 2, 0)),
        )
        objective, grad_norm = objective.at[t].set(-value), grad_norm.at[t].set(norm)

        def advance(_):
            updates, new_state = opt.update(grad, state, params, value=value, grad=grad, value_fn=loss)
            return optax.apply_updates(params, updates), new_state, new_state[-1].info.num_linesearch_steps

        def keep(_):
            return params, state, jnp.zeros((), jnp.int32)

        go_on = (stop == 0) & (t + 1 < length)
        params, state, steps = jax.lax.cond(go_on, advance, keep, None)
        return params, state, t + 1, objective, grad_norm, evaluations + steps.astype(jnp.int32), value, stop

    init = (
        params0,
        opt.init(params0),
        jnp.asarray(0),
        nan,
        nan,
        jnp.asarray(1, jnp.int32),
        jnp.asarray(jnp.inf, dtype),
        jnp.asarray(0),
    )
    params, _, t, objective, grad_norm, evaluations, _, stop = jax.lax.while_loop(running, iteration, init)
    return params, objective, grad_norm, t, evaluations, stop


def fit_gpirl(
    key: jax.Array, mdp: TabularMDP, features, demos: Demos, *, config: GPIRLConfig = GPIRLConfig()
) -> GPIRLResult:
    """GPIRL (Levine et al. 2011): the GP reward that maximises the objective of the module docstring.

    Parameters
    ----------
    key : jax.Array
        Chooses the random inducing states and the restarts' starts (``fold_in(key_restarts, r)``).
    mdp : TabularMDP
        The world's dynamics.
    features : float[S, D]
        ``features[s, d]``, finite.
    demos : Demos
        The demonstrations (maxent-form likelihood, horizon their padded length, undiscounted).
    config : GPIRLConfig
        Every setting (defaults: design.md section 6).

    Returns
    -------
    GPIRLResult
        The kept restart (the best final objective) and every restart's trace.

    Raises
    ------
    ValueError
        On invalid features (NaN, wrong shape) or demos, or when every restart ends non-finite.
    """
    if not isinstance(config, GPIRLConfig):
        raise TypeError(f"config must be a GPIRLConfig, got {type(config).__name__}")
    features = jnp.asarray(check_features(features, mdp.n_states))
    if not jnp.issubdtype(features.dtype, jnp.floating):
        features = features.astype(jnp.result_type(float))
    demos = check_demos(demos, mdp)
    k_inducing, k_restarts = jax.random.split(key)
    inducing = inducing_states(k_inducing, features, demos, n_inducing=config.n_inducing)
    data = gpirl_data(mdp, features, features[inducing], demos, gradient_scale=config.gradient_scale)
    n_features, m = features.shape[1], len(inducing)
    t0 = time.perf_counter()
    runs = []
    for restart in range(config.n_restarts):
        params0 = initial_params(k_restarts, restart, n_features, m, config, features.dtype)
        runs.append(jax.block_until_ready(_minimise(config, params0, data)))
    wall = time.perf_counter() - t0
    finals = np.array([float(np.asarray(r[1])[int(r[3]) - 1]) for r in runs])
    if not np.any(np.isfinite(finals)):
        raise ValueError(
            f"gpirl: every one of {config.n_restarts} restarts ended with a non-finite objective; try a larger "
            "jitter, a smaller beta_init or lambda_init, or --gradient-scale mean"
        )
    best = int(np.argmax(np.where(np.isfinite(finals), finals, -np.inf)))
    params = runs[best][0]
    terms = objective_terms(params, data, config)
    reward = gp_reward(params, features, data.inducing_features, noise=config.noise, jitter=config.jitter)
    stop = np.array([int(r[5]) for r in runs])
    return GPIRLResult(
        method="gpirl",
        params=params,
        reward=reward,
        inducing=inducing,
        inducing_features=np.asarray(data.inducing_features),
        objective=np.stack([np.asarray(r[1]) for r in runs]),
        grad_norm=np.stack([np.asarray(r[2]) for r in runs]),
        n_iterations=np.array([int(r[3]) for r in runs]),
        n_evaluations=np.array([int(r[4]) for r in runs]),
        final_objective=finals,
        stop_reason=stop,
        best=best,
        terms=ObjectiveTerms(*(float(v) for v in terms)),
        converged=bool(stop[best] in (1, 2)),
        config=dataclasses.asdict(config),
        wall_time=wall,
    )
