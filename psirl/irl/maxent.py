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
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from psirl import rewards
from psirl.config import option
from psirl.irl.ascent import OPTIMIZER_NAMES, OPTIMIZERS, ascent_step, make_optimizer
from psirl.irl.first_stage import reward_gradient
from psirl.likelihood import (
    GRADIENT_SCALE_HELP,
    GRADIENT_SCALES,
    check_gradient_scale,
    demo_counts,
    demo_scale,
    weighted_counts,
)
from psirl.mdp import Demos, TabularMDP, check_demos, check_features

__all__ = ["PointFitConfig", "PointFitResult", "fit_point", "fit_maxent", "fit_deep_maxent"]


@dataclasses.dataclass(frozen=True)
class PointFitConfig:
    """Hyperparameters of a MaxEnt-style fit (recorded in the result's attrs).

    The defaults are the paper's budget for its baselines (20 epochs, rate 0.01, plain gradient ascent);
    ``grad_tol`` is the per-demo-step gradient norm below which the fit counts as converged (the norm of the
    summed gradient over the number of demo steps, the same on either scale). ``gradient_scale``: ascend
    ``(1/n) log g`` (``"mean"``, default) or ``log g`` (``"sum"``).
    """

    epochs: int = option(20, "gradient steps", minimum=1)
    learning_rate: float = option(0.01, "learning rate", flag="--lr")
    optimizer: str = option("sgd", "optimiser (sgd: plain gradient ascent, as in the paper)", choices=OPTIMIZER_NAMES)
    init_scale: float = option(1.0, "scale of the random initial weights")
    grad_tol: float = option(1e-3, "per-demo-step gradient norm below which the fit counts as converged")
    gradient_scale: str = option("mean", GRADIENT_SCALE_HELP, choices=GRADIENT_SCALES)

    def __post_init__(self):
        if int(self.epochs) < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; expected one of {', '.join(OPTIMIZERS)}")
        if not self.init_scale > 0:
            raise ValueError(f"init_scale must be > 0, got {self.init_scale}")
        check_gradient_scale(self.gradient_scale)


class PointFitResult(NamedTuple):
    """A point estimate: flat parameters, the reward they give, and the optimisation trace."""

    method: str
    params: jax.Array  # flat parameter vector [P]
    reward: jax.Array  # r[S]
    log_likelihood: jax.Array  # [epochs], before each update, on config.gradient_scale
    grad_norm: jax.Array  # [epochs], per demo step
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
    params, ll, gn = jax.block_until_ready(
        _ascend(model, unravel, config, mdp, features, empirical, starts, params0, float(demos.mask.sum()), scale)
    )
    wall = time.perf_counter() - t0
    reward = model.apply(unravel(params), features)
    return PointFitResult(
        method=method,
        params=params,
        reward=reward,
        log_likelihood=ll,
        grad_norm=gn,
        converged=bool(gn[-1] < config.grad_tol),
        config=dataclasses.asdict(config),
        reward_model=model.name,
        wall_time=wall,
    )


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _ascend(model, unravel, config, mdp, features, empirical, starts, params0, n_steps, scale):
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


def fit_maxent(key, mdp, features, demos, *, config: PointFitConfig = PointFitConfig()) -> PointFitResult:
    """MaxEnt IRL with a linear reward ``r = features @ w``, ``w ~ N(0, init_scale^2)`` at the start."""
    n_features = jnp.shape(features)[1]
    model = rewards.linear(n_features, init_scale=config.init_scale)
    return fit_point(key, mdp, features, demos, model, config=config, method="maxent")


def fit_deep_maxent(
    key,
    mdp,
    features,
    demos,
    *,
    config: PointFitConfig = PointFitConfig(),
    hidden=rewards.DEFAULT_HIDDEN,
    activation: Any = None,
) -> PointFitResult:
    """Deep MaxEnt IRL: the reward is an MLP of the features (sigmoid hidden layers by default)."""
    n_features = jnp.shape(features)[1]
    model = rewards.mlp(
        n_features,
        hidden=tuple(hidden),
        activation=jax.nn.sigmoid if activation is None else activation,
        init_scale=config.init_scale,
    )
    return fit_point(key, mdp, features, demos, model, config=config, method="deepmaxent")
