"""EM-MLIRL: multiple-intention IRL by expectation-maximisation (Babeş-Vroman et al., ICML 2011, "Apprenticeship
learning about multiple intentions"; design.md section 9, "Several intents").

``K`` reward weight vectors ``W_k`` with weights ``alpha_k``; each demonstration ``zeta_i`` comes from one of them.

- **E-step**: ``z[i, k] = p(k | zeta_i) ∝ alpha_k g(zeta_i | W_k)`` (:func:`e_step`), with ``g`` the probability
  of the demo's actions under ``W_k``'s finite-horizon soft policy: the ``causal`` form of the one per-demo
  likelihood, :func:`psirl.likelihood.demo_log_likelihoods` (:mod:`psirl.responsibilities`, as for SIRL's
  responsibilities). The paper scores demos by a Boltzmann policy of ``Q``; the soft policy is the maxent family's
  own. The ``maxent`` form (``e_step_likelihood="maxent"``) equals it under deterministic dynamics; under
  stochastic ones it is unbounded above, and on two opposite linear experts in a windy 6x6 objectworld the
  component whose reward exploited it took most demos (ARI 0.24 against 0.72 with the causal form).
- **M-step**: ``alpha_k = mean_i z[i, k]``, and ``m_steps`` optimiser steps per component on the weighted
  objective ``sum_i z[i, k] log g(zeta_i | W_k)`` (:func:`m_step`), on the mean scale ``1 / sum_i z[i, k]`` by
  default: MaxEnt's update (:func:`psirl.irl.first_stage.reward_gradient` with the demo weights
  ``z[:, k]``, :func:`psirl.irl.ascent.ascent_step`), each component's optimiser state carried from one
  iteration to the next (a generalised EM: each M-step improves the objective without maximising it).

Start: every component starts at the weights MaxEnt starts at from the same key (``rewards.flat`` of the
linear model), and the first responsibilities are a hard k-means++ clustering of the demos' standardised
per-step feature counts (:func:`initial_responsibilities`, from ``fold_in(key, 1)``), which break the symmetry. With
``K = 1`` every ``z[i, 0] = 1``, so the fit is MaxEnt's ascent step for step (a test holds them equal).

Stopping: after an iteration whose responsibilities moved by less than ``tol`` and whose per-demo-step gradient
norms are all below ``grad_tol`` (``stop_at_tol``), or after ``max_iterations`` (then ``converged=False`` and a
:class:`~psirl.irl.maxent.ConvergenceWarning`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import logsumexp

from psirl import rewards
from psirl.config import option
from psirl.irl.ascent import OPTIMIZER_NAMES, ascent_step, check_ascent_options, make_optimizer
from psirl.irl.first_stage import StageData, maxent_functions
from psirl.irl.maxent import ConvergenceWarning
from psirl.likelihood import GRADIENT_SCALE_HELP, GRADIENT_SCALES, demo_counts, demo_scale
from psirl.mdp import Demos, TabularMDP, check_demos, check_features
from psirl.responsibilities import FORMS, demo_log_g, responsibilities

__all__ = ["EMIRLConfig", "EMIRLResult", "initial_responsibilities", "e_step", "m_step", "fit_emirl"]


@dataclasses.dataclass(frozen=True)
class EMIRLConfig:
    """Hyperparameters of EM-MLIRL (recorded in the result's attrs; ``psirl fit emirl`` options)."""

    n_components: int = option(2, "reward components K (at most the number of demos)", flag="--components", minimum=1)
    max_iterations: int = option(100, "the most EM iterations", minimum=1)
    m_steps: int = option(20, "optimiser steps per M-step", minimum=1)
    learning_rate: float = option(0.05, "learning rate", flag="--lr")
    optimizer: str = option("adam", "optimiser (sgd: plain gradient ascent)", choices=OPTIMIZER_NAMES)
    init_scale: float = option(1.0, "scale of the random initial weights")
    tol: float = option(1e-4, "largest change of a responsibility between iterations that counts as converged")
    grad_tol: float = option(1e-3, "per-demo-step gradient norm below which a component counts as converged")
    stop_at_tol: bool = option(True, "stop at the first iteration that meets tol and grad-tol")
    gradient_scale: str = option("mean", GRADIENT_SCALE_HELP, choices=GRADIENT_SCALES)
    e_step_likelihood: str = option(
        "causal", "per-demo likelihood of the E-step (psirl.responsibilities; docs/design.md section 9)", choices=FORMS
    )

    def __post_init__(self):
        if self.e_step_likelihood not in FORMS:
            raise ValueError(f"e_step_likelihood must be one of {', '.join(FORMS)}, got {self.e_step_likelihood!r}")
        if isinstance(self.n_components, bool) or int(self.n_components) != self.n_components or self.n_components < 1:
            raise ValueError(f"n_components K must be an integer >= 1, got {self.n_components!r}")
        for name in ("max_iterations", "m_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        check_ascent_options(self)


class EMIRLResult(NamedTuple):
    """K rewards, their weights, the training demos' responsibilities and the per-iteration history."""

    weights: np.ndarray  # alpha[K]
    params: np.ndarray  # W[K, P]
    rewards: np.ndarray  # r[K, S]
    responsibilities: np.ndarray  # z[n, K], from the final E-step
    history: dict  # name -> [iterations]
    converged: bool
    config: dict
    reward_model: str
    wall_time: float


def initial_responsibilities(key: jax.Array, features, demos: Demos, n_components: int) -> np.ndarray:
    """Hard first responsibilities ``z[n, K]`` (one-hot): k-means (SciPy's ``kmeans2``, k-means++ seeding from
    ``key``, 20 Lloyd iterations) of each demo's per-step feature counts ``(1/L_i) sum_t features[s_t^i]``,
    standardised per feature. ``K = 1``: all ones."""
    from scipy.cluster.vq import kmeans2

    n, k = demos.n_demos, int(n_components)
    if k == 1:
        return np.ones((n, 1))
    f = np.asarray(features, dtype=np.float64)
    states, mask = np.asarray(demos.states), np.asarray(demos.mask)
    x = (f[states] * mask[..., None]).sum(axis=1) / mask.sum(axis=1, keepdims=True)
    x = (x - x.mean(axis=0)) / np.where(x.std(axis=0) > 0, x.std(axis=0), 1.0)
    seed = int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max))
    _, label = kmeans2(x, k, iter=20, minit="++", seed=np.random.default_rng(seed))
    return np.eye(k)[label]


def e_step(mdp: TabularMDP, weights, rewards_k, demos: Demos, *, form: str = "causal") -> tuple[np.ndarray, np.ndarray]:
    """``(z[n, K], log_g[K, n])``: ``z[i, k] ∝ alpha_k g(zeta_i | r_k)``
    (:func:`psirl.responsibilities.responsibilities`) for weights ``alpha[K]`` and rewards ``rewards_k[K, S]``,
    ``g`` in ``form`` (:func:`psirl.responsibilities.demo_log_g`)."""
    log_g = demo_log_g(mdp, np.asarray(rewards_k), demos, form=form)  # [K, n]
    with np.errstate(divide="ignore"):
        log_w = np.log(np.asarray(weights, dtype=np.float64))
    return responsibilities(log_w, log_g), log_g


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _m_step(gradient, prepare, optimizer, m_steps, data, params, opt_state, z, scale, n_steps):
    context = prepare(data, z)

    def body(_, carry):
        p, state, _ = carry
        g, _ = gradient(data, p, context)
        p, state = ascent_step(optimizer, g, state, p, scale=scale[:, None])
        return p, state, jnp.linalg.norm(g, axis=1) / n_steps

    norm0 = jnp.zeros(params.shape[:1], params.dtype)
    return jax.lax.fori_loop(0, m_steps, body, (params, opt_state, norm0))


def m_step(gradient, prepare, optimizer, config: EMIRLConfig, data: StageData, params, opt_state, z, lengths):
    """``config.m_steps`` steps of ``optimizer`` up each component's weighted objective
    ``scale_k sum_i z[i, k] log g(zeta_i | W_k)`` (``scale_k = 1 / sum_i z[i, k]`` on the mean scale): returns
    ``(params[K, P], opt_state, grad_norm[K])``, the gradient norm per demo step of the last step's start."""
    z = jnp.asarray(z, dtype=params.dtype)
    scale = demo_scale(z, config.gradient_scale)
    n_steps = jnp.maximum(jnp.asarray(lengths, params.dtype) @ z, 1e-30)  # the components' demo steps
    return _m_step(gradient, prepare, optimizer, int(config.m_steps), data, params, opt_state, z, scale, n_steps)


def fit_emirl(
    key: jax.Array, mdp: TabularMDP, features, demos: Demos, *, config: EMIRLConfig = EMIRLConfig()
) -> EMIRLResult:
    """EM-MLIRL with ``config.n_components`` linear rewards ``r_k = features @ W_k`` (see the module docstring).

    Raises
    ------
    ValueError
        With more components than demos (a component would explain no demo), or on invalid inputs.
    """
    features = jnp.asarray(check_features(features, mdp.n_states))
    demos = check_demos(demos, mdp)
    k = int(config.n_components)
    if k > demos.n_demos:
        raise ValueError(
            f"EM-MLIRL with K = {k} components needs at least {k} demos, got {demos.n_demos}: use fewer components"
        )
    model = rewards.linear(int(features.shape[1]), init_scale=config.init_scale)
    params0, _ = rewards.flat(model, key)  # MaxEnt's start from the same key
    params = jnp.tile(params0[None], (k, 1))
    gradient, prepare, reward_fn = maxent_functions(model, 1.0)
    data = StageData(mdp=mdp, features=features, counts=demo_counts(demos, mdp.n_states, dtype=features.dtype))
    optimizer = make_optimizer(config.optimizer, config.learning_rate)
    opt_state = optimizer.init(params)
    z = initial_responsibilities(jax.random.fold_in(key, 1), features, demos, k)
    lengths = demos.lengths
    rows, converged = [], False
    t0 = time.perf_counter()
    for _ in range(int(config.max_iterations)):
        params, opt_state, grad_norm = m_step(gradient, prepare, optimizer, config, data, params, opt_state, z, lengths)
        weights = z.mean(axis=0)
        r = np.asarray(reward_fn(data, params)).T  # [K, S]
        z_new, log_g = e_step(mdp, weights, r, demos, form=config.e_step_likelihood)
        with np.errstate(divide="ignore"):
            total = float(np.sum(logsumexp(np.log(weights)[:, None] + log_g, axis=0)))
        change = float(np.max(np.abs(z_new - z)))
        grad_norm = np.asarray(grad_norm, dtype=np.float64)
        rows.append(
            {
                # the mixture's log-likelihood of the demos, in the E-step's form
                "log_likelihood": total / demos.n_demos if config.gradient_scale == "mean" else total,
                "max_change": change,
                "grad_norm": float(np.max(grad_norm[weights > 0], initial=0.0)),
                "n_empty": int(np.sum(z_new.sum(axis=0) < 0.5)),
            }
        )
        z = z_new
        if not np.all(np.isfinite(r)):
            raise ValueError(
                f"EM-MLIRL diverged at iteration {len(rows)} (non-finite rewards): use a smaller --lr or --init-scale"
            )
        if config.stop_at_tol and change < config.tol and rows[-1]["grad_norm"] < config.grad_tol:
            converged = True
            break
    params = jax.block_until_ready(params)
    wall = time.perf_counter() - t0
    if not converged and config.stop_at_tol:
        warnings.warn(
            f"emirl: not converged after {len(rows)} EM iterations (responsibility change "
            f"{rows[-1]['max_change']:.3g}, gradient norm per demo step {rows[-1]['grad_norm']:.3g}); raise "
            "--max-iterations",
            ConvergenceWarning,
            stacklevel=2,
        )
    history = {name: np.asarray([row[name] for row in rows]) for name in rows[0]}
    return EMIRLResult(
        weights=np.asarray(z.mean(axis=0)),
        params=np.asarray(params),
        rewards=np.asarray(reward_fn(data, params)).T,
        responsibilities=z,
        history=history,
        converged=converged,
        config=dataclasses.asdict(config),
        reward_model=model.name,
        wall_time=wall,
    )
