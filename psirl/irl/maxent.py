"""MaxEnt IRL (Ziebart et al. 2008) and Deep MaxEnt IRL (Wulfmeier et al. 2015).

Both maximise the maxent-form trajectory likelihood (psirl.likelihood) by gradient ascent; they differ only
in the reward model: linear in the features for MaxEnt, an MLP (two sigmoid hidden layers by default) for
Deep MaxEnt. The reward gradient is the analytic visitation difference, pulled back through the reward model
by a vector-Jacobian product (for a linear model this is the classic feature-count difference): the same
pipeline SIRL's first stage ascends (:func:`psirl.irl.first_stage.reward_gradient`), here for one reward
and every demo, with the same optax update (:mod:`psirl.irl.ascent`).

Both ascend ``(1/n) log g(O | W)``, the average per-demonstration log-likelihood, by default
(``gradient_scale="mean"``, as the widely used NumPy MaxEnt that the paper's baselines follow: it divides the
expert feature expectations and the expected visitation by the number of trajectories), or ``log g(O | W)``
(``"sum"``); the recorded ``log_likelihood`` trace is on that scale (design.md section 6).
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from psirl import rewards
from psirl.config import option
from psirl.irl.ascent import OPTIMIZER_NAMES, ascent_step, check_ascent_options, make_optimizer
from psirl.irl.first_stage import reward_gradient
from psirl.likelihood import (
    GRADIENT_SCALE_HELP,
    GRADIENT_SCALES,
    demo_counts,
    demo_scale,
    weighted_counts,
)
from psirl.mdp import Demos, TabularMDP, check_demos, check_features

__all__ = [
    "PointFitConfig",
    "DEEP_MAXENT_CONFIG",
    "BUDGETS",
    "ConvergenceWarning",
    "PointFitResult",
    "fit_point",
    "ascend_epochs",
    "ascend_until_converged",
    "maxent_model",
    "deep_maxent_model",
    "fit_maxent",
    "fit_deep_maxent",
]


@dataclasses.dataclass(frozen=True)
class PointFitConfig:
    """Hyperparameters of a MaxEnt-style fit (recorded in the result's attrs).

    The defaults train to convergence: Adam at rate 0.05, stopping at the first step whose per-demo-step
    gradient norm is below ``grad_tol`` (the norm of the summed gradient over the number of demo steps, the same
    on either scale), at most ``epochs`` steps. A fit that stops at the cap unconverged says so
    (:class:`ConvergenceWarning`, and ``converged=False`` in the result). :meth:`paper` is the paper's budget for
    its baselines: 20 plain gradient steps of rate 0.01, which on the paper's world barely leave the random
    start. ``gradient_scale``: ascend ``(1/n) log g`` (``"mean"``, default) or ``log g`` (``"sum"``).
    """

    epochs: int = option(2000, "the most gradient steps", minimum=1)
    learning_rate: float = option(0.05, "learning rate", flag="--lr")
    optimizer: str = option("adam", "optimiser (sgd: plain gradient ascent, as in the paper)", choices=OPTIMIZER_NAMES)
    init_scale: float = option(1.0, "scale of the random initial weights")
    grad_tol: float = option(1e-3, "per-demo-step gradient norm below which the fit counts as converged")
    stop_at_grad_tol: bool = option(True, "stop at the first step whose gradient norm is below grad-tol")
    gradient_scale: str = option("mean", GRADIENT_SCALE_HELP, choices=GRADIENT_SCALES)

    def __post_init__(self):
        if int(self.epochs) < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        check_ascent_options(self)

    @classmethod
    def paper(cls, **changes) -> PointFitConfig:
        """The paper's budget for MaxEnt and Deep MaxEnt: 20 plain gradient steps of rate 0.01, no early stop
        (``changes`` override fields, e.g. ``gradient_scale``)."""
        return cls(**{"epochs": 20, "learning_rate": 0.01, "optimizer": "sgd", "stop_at_grad_tol": False, **changes})


#: Deep MaxEnt's defaults: those of :class:`PointFitConfig` with Adam at rate 0.005 (0.05 is too large a step
#: for the network's weights).
DEEP_MAXENT_CONFIG = PointFitConfig(learning_rate=0.005)

#: The fit budgets by name (``psirl fit maxent --budget``).
BUDGETS = ("converge", "paper")


class ConvergenceWarning(UserWarning):
    """A MaxEnt-style fit stopped at its step cap with the gradient norm still above ``grad_tol``."""


class PointFitResult(NamedTuple):
    """A point estimate: flat parameters, the reward they give, and the optimisation trace."""

    method: str
    params: jax.Array  # flat parameter vector [P]
    reward: jax.Array  # r[S]
    log_likelihood: jax.Array  # [steps run], before each update, on config.gradient_scale
    grad_norm: jax.Array  # [steps run], per demo step
    converged: bool
    config: dict
    reward_model: str
    wall_time: float


def fit_point(
    key: jax.Array,
    mdp: TabularMDP,
    features,
    demos: Demos,
    model: rewards.RewardModel,
    *,
    config: PointFitConfig = PointFitConfig(),
    method: str = "maxent",
) -> PointFitResult:
    """Gradient ascent on the maxent-form likelihood of ``demos`` over the parameters of ``model``
    (``(1/n) log g`` or ``log g``, by ``config.gradient_scale``)."""
    features = jnp.asarray(check_features(features, mdp.n_states))
    demos = check_demos(demos, mdp)
    counts = demo_counts(demos, mdp.n_states, dtype=features.dtype)
    ones = jnp.ones((demos.n_demos, 1), features.dtype)  # one reward, every demo
    empirical, starts = weighted_counts(counts, ones)
    scale = demo_scale(ones, config.gradient_scale)[0]  # 1/n or 1
    params0, unravel = rewards.flat(model, key)
    t0 = time.perf_counter()
    args = (mdp, features, empirical, starts, params0, float(demos.mask.sum()), scale)
    if config.stop_at_grad_tol:
        params, ll, gn, steps = jax.block_until_ready(ascend_until_converged(model, unravel, config, *args))
        ll, gn = ll[: int(steps)], gn[: int(steps)]
    else:
        params, ll, gn = jax.block_until_ready(ascend_epochs(model, unravel, config, *args))
    wall = time.perf_counter() - t0
    reward = model.apply(unravel(params), features)
    converged = bool(gn[-1] < config.grad_tol)
    if not converged:
        warnings.warn(
            f"{method}: not converged after {len(gn)} steps (gradient norm per demo step {float(gn[-1]):.3g} > "
            f"grad_tol {config.grad_tol:g}); raise --epochs, or see psirl diagnose",
            ConvergenceWarning,
            stacklevel=3,
        )
    return PointFitResult(
        method=method,
        params=params,
        reward=reward,
        log_likelihood=ll,
        grad_norm=gn,
        converged=converged,
        config=dataclasses.asdict(config),
        reward_model=model.name,
        wall_time=wall,
    )


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def ascend_epochs(model, unravel, config, mdp, features, empirical, starts, params0, n_steps, scale):
    """``config.epochs`` optimiser steps on ``scale * log g`` (compiled once per model and config)."""
    opt = make_optimizer(config.optimizer, config.learning_rate)

    def reward_of(p):
        return model.apply(unravel(p), features)[:, None]

    def epoch(carry, _):
        p, opt_state = carry
        g, log_g = reward_gradient(reward_of, mdp, p, empirical, starts)
        p, opt_state = ascent_step(opt, g, opt_state, p, scale=scale)
        return (p, opt_state), (scale * log_g[0], jnp.linalg.norm(g) / n_steps)

    (p, _), (ll, gn) = jax.lax.scan(epoch, (params0, opt.init(params0)), None, length=config.epochs)
    return p, ll, gn


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def ascend_until_converged(model, unravel, config, mdp, features, empirical, starts, params0, n_steps, scale):
    """Optimiser steps on ``scale * log g`` until the gradient norm per demo step is below ``config.grad_tol``
    (that step included) or ``config.epochs`` steps: ``(params, log_likelihood[epochs], grad_norm[epochs],
    steps)``, the traces NaN past ``steps``."""
    opt = make_optimizer(config.optimizer, config.learning_rate)

    def reward_of(p):
        return model.apply(unravel(p), features)[:, None]

    def running(carry):
        _, _, t, _, _, last = carry
        return (t < config.epochs) & ~(last < config.grad_tol)

    def epoch(carry):
        p, opt_state, t, ll, gn, _ = carry
        g, log_g = reward_gradient(reward_of, mdp, p, empirical, starts)
        norm = jnp.linalg.norm(g) / n_steps
        p, opt_state = ascent_step(opt, g, opt_state, p, scale=scale)
        return p, opt_state, t + 1, ll.at[t].set(scale * log_g[0]), gn.at[t].set(norm), norm

    nan = jnp.full((config.epochs,), jnp.nan, params0.dtype)
    init = (params0, opt.init(params0), jnp.asarray(0), nan, nan, jnp.asarray(jnp.inf, params0.dtype))
    p, _, steps, ll, gn, _ = jax.lax.while_loop(running, epoch, init)
    return p, ll, gn, steps


def maxent_model(features, config: PointFitConfig) -> rewards.RewardModel:
    """MaxEnt's reward model: linear in the features, ``w ~ N(0, init_scale^2)`` at the start."""
    return rewards.linear(jnp.shape(features)[1], init_scale=config.init_scale)


def deep_maxent_model(
    features, config: PointFitConfig, hidden=rewards.DEFAULT_HIDDEN, activation: Any = None
) -> rewards.RewardModel:
    """Deep MaxEnt's reward model: an MLP of the features (sigmoid hidden layers by default)."""
    return rewards.mlp(
        jnp.shape(features)[1],
        hidden=tuple(hidden),
        activation=jax.nn.sigmoid if activation is None else activation,
        init_scale=config.init_scale,
    )


def fit_maxent(key, mdp, features, demos, *, config: PointFitConfig = PointFitConfig()) -> PointFitResult:
    """MaxEnt IRL with a linear reward ``r = features @ w``, ``w ~ N(0, init_scale^2)`` at the start; trained to
    convergence by default (:class:`PointFitConfig`; the paper's budget: ``PointFitConfig.paper()``)."""
    return fit_point(key, mdp, features, demos, maxent_model(features, config), config=config, method="maxent")


def fit_deep_maxent(
    key,
    mdp,
    features,
    demos,
    *,
    config: PointFitConfig = DEEP_MAXENT_CONFIG,
    hidden=rewards.DEFAULT_HIDDEN,
    activation: Any = None,
) -> PointFitResult:
    """Deep MaxEnt IRL: the reward is an MLP of the features (sigmoid hidden layers by default); Adam at rate
    0.005 towards convergence by default (:data:`DEEP_MAXENT_CONFIG`; the paper's budget:
    ``PointFitConfig.paper()``)."""
    model = deep_maxent_model(features, config, hidden, activation)
    return fit_point(key, mdp, features, demos, model, config=config, method="deepmaxent")
