"""High-confidence bounds on a policy's loss under a reward distribution (docs/design.md section 9, "Bounds").

Brown & Niekum (AAAI 2018): each reward draw ``r_d`` gives the policy's loss, its expected value difference
under that draw; the alpha-quantile of the losses over the draws (value at risk) is bounded above, with
confidence ``1 - delta``, by an order statistic of the losses.

- ``r_d <- r_d / (max_s r_d - min_s r_d)``: EVD ignores a shift and is linear in scale, so the loss is in
  "reward ranges" and draws of any scale are comparable. A draw of zero range has loss 0 (and is counted).
- ``loss_d = mean_s [V*_{r_d}(s) - V^pi_{r_d}(s)]``: psirl's EVD mean (:mod:`psirl.metrics`) of the policy
  ``pi[s, a]`` under ``r_d``, with ``V*`` the exact value of the greedy policy of value iteration (as EVD's).
- ``var``: the ``k``-th smallest loss, ``k = ceil(alpha D)``.
- ``upper``: the ``k'``-th smallest loss, ``k'`` the smallest integer with ``binom.cdf(k' - 1, D, alpha) >=
  1 - delta``: if the draws are i.i.d. from the distribution, ``P(alpha-quantile <= upper) >= 1 - delta``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl.mdp import TabularMDP
from psirl.planning import greedy_policy, policy_evaluation, value_iteration

__all__ = [
    "BOUND_KEYS",
    "BOUND_BLOCK",
    "bound_of_result",
    "bound_from_losses",
    "result_losses",
    "ResultLosses",
    "headline_policy",
    "optimal_policy_matrix",
    "point_masses",
    "reward_draw_matrix",
    "PolicyLosses",
    "Bound",
    "normalise_ranges",
    "check_reward_draws",
    "map_reward_blocks",
    "policy_losses",
    "order_statistic_index",
    "var_bound",
    "weighted_quantile",
    "check_policy",
    "check_level",
]

#: The keys of a bound's figures (``psirl bound --json``), in order.
BOUND_KEYS = ("n_draws", "loss_mean", "var", "upper", "true_loss", "within_bound", "alpha", "delta", "zero_range_draws")

#: Draws per compiled loss evaluation (value iteration and two policy evaluations per draw); larger sets run
#: in blocks of this size, so memory stays bounded and one compilation serves every block.
BOUND_BLOCK = 256


class PolicyLosses(NamedTuple):
    """``loss[D]`` of a policy under each reward draw (in reward ranges) and how many draws had zero range."""

    loss: np.ndarray
    zero_range_draws: int


class Bound(NamedTuple):
    """``var`` (the alpha-quantile of the losses), ``upper`` (its ``1 - delta`` upper bound), the order
    statistics' ranks ``k`` and ``k_upper`` (1-based) and the number of draws."""

    var: float
    upper: float
    k: int
    k_upper: int
    n_draws: int


def check_level(value, name: str) -> float:
    """``value`` as a float in the open interval (0, 1), else a ``ValueError`` naming ``name`` and the value."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in (0, 1), got {value!r}") from None
    if not (math.isfinite(x) and 0.0 < x < 1.0):
        raise ValueError(f"{name} must be in (0, 1), got {value!r}")
    return x


def check_policy(policy, n_states: int, n_actions: int, *, atol: float = 1e-5) -> np.ndarray:
    """``policy[s, a]`` as float64 if it has shape ``[S, A]``, finite non-negative entries and rows summing to 1
    (within ``atol``), else a ``ValueError`` naming what is wrong."""
    pi = np.asarray(policy, dtype=np.float64)
    if pi.shape != (int(n_states), int(n_actions)):
        raise ValueError(f"policy must have shape [{n_states}, {n_actions}] (states x actions), got {pi.shape}")
    if not np.all(np.isfinite(pi)):
        raise ValueError("policy has NaN or inf entries")
    if pi.min() < 0:
        s = int(np.argwhere(pi < 0)[0][0])
        raise ValueError(f"policy has negative entries (first in state {s})")
    sums = pi.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1.0) > atol)
    if bad.size:
        raise ValueError(f"policy rows must sum to 1: row {int(bad[0])} sums to {sums[bad[0]]:.6g}")
    return pi


def normalise_ranges(rewards) -> tuple[np.ndarray, np.ndarray]:
    """``(r / (max r - min r), zero)`` per draw ``rewards[D, S]``; a draw of zero range (``zero[d]``) stays 0."""
    r = np.asarray(rewards, dtype=np.float64)
    span = r.max(axis=1) - r.min(axis=1)
    zero = ~(span > 0)
    scaled = np.where(zero[:, None], 0.0, (r - r.min(axis=1, keepdims=True)) / np.where(zero, 1.0, span)[:, None])
    return scaled, zero


@jax.jit
def _losses_block(mdp: TabularMDP, rewards, policy):
    """``mean_s [V*_r - V^pi_r]`` per column of ``rewards[S, B]``: V* is the value of VI's greedy policy."""
    _, q = value_iteration(mdp, rewards)
    v_star = policy_evaluation(mdp, rewards, greedy_policy(q))
    v_pi = policy_evaluation(mdp, rewards, policy[:, :, None])
    return (v_star - v_pi).mean(axis=0)


def policy_losses(mdp: TabularMDP, rewards, policy) -> PolicyLosses:
    """The loss of ``policy[s, a]`` under each reward draw ``rewards[D, S]`` (module docstring).

    Parameters
    ----------
    mdp : TabularMDP
        The world's dynamics (``successors[s, a, k]``, ``probs[s, a, k]``, ``discount``).
    rewards : float[D, S]
        Reward draws ``r_d[s]``; each is scaled to unit range first.
    policy : float[S, A]
        Action probabilities ``pi(a | s)``, rows summing to 1.

    Returns
    -------
    PolicyLosses
        ``loss[D]`` (float64 NumPy; 0 for a draw of zero range) and the number of such draws.
    """
    r = check_reward_draws(rewards, mdp.n_states)
    pi = jnp.asarray(check_policy(policy, mdp.n_states, mdp.n_actions), mdp.probs.dtype)
    scaled, zero = normalise_ranges(r)
    loss = map_reward_blocks(lambda block: _losses_block(mdp, block, pi), mdp, scaled, BOUND_BLOCK)
    return PolicyLosses(np.where(zero, 0.0, loss.astype(np.float64)), int(zero.sum()))


def check_reward_draws(rewards, n_states: int) -> np.ndarray:
    """``rewards[D, S]`` as an array if it has that shape (``D >= 1``) and finite entries, else a ``ValueError``."""
    r = np.asarray(rewards)
    if r.ndim != 2 or r.shape[1] != n_states or r.shape[0] == 0:
        raise ValueError(f"rewards must have shape [n_draws >= 1, {n_states}], got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reward draws contain NaN or inf")
    return r


def map_reward_blocks(fn, mdp: TabularMDP, rewards: np.ndarray, block: int) -> np.ndarray:
    """``fn`` over reward draws ``rewards[D, S]`` in blocks of ``min(block, D)``: ``fn(r[S, b])`` returns an array
    whose last axis is the block's draws; the results come back concatenated, draws first (``[D, ...]``). The last
    block is padded by repeating its last draw, so one compiled ``fn`` serves every block."""
    n = rewards.shape[0]
    size = min(block, n)
    padded = np.concatenate([rewards, np.repeat(rewards[-1:], (-n) % size, axis=0)])
    parts = [
        np.moveaxis(np.asarray(fn(jnp.asarray(padded[i : i + size].T, mdp.probs.dtype))), -1, 0)
        for i in range(0, len(padded), size)
    ]
    return np.concatenate(parts)[:n]


def order_statistic_index(n_draws: int, alpha: float, delta: float) -> int:
    """The 1-based rank ``k'`` of the bound: the smallest ``k'`` in ``1..D`` with ``binom.cdf(k' - 1, D, alpha) >=
    1 - delta``; a ``ValueError`` naming the number of draws needed when ``D`` draws are too few."""
    from scipy import stats

    alpha, delta = check_level(alpha, "alpha"), check_level(delta, "delta")
    n = int(n_draws)
    cdf = stats.binom.cdf(np.arange(n), n, alpha)  # cdf[j] = P(Binomial(D, alpha) <= j), j = k' - 1
    ok = np.flatnonzero(cdf >= 1.0 - delta)
    if ok.size == 0:
        # the bound needs alpha^D <= delta (k' = D): D >= log(delta) / log(alpha)
        needed = math.ceil(math.log(delta) / math.log(alpha))
        while stats.binom.cdf(needed - 1, needed, alpha) < 1.0 - delta:
            needed += 1
        raise ValueError(
            f"{n} reward draws are too few for an alpha={alpha:g}, delta={delta:g} bound: it needs at least "
            f"{needed} draws"
        )
    return int(ok[0]) + 1


def var_bound(losses, alpha: float = 0.95, delta: float = 0.05) -> Bound:
    """``(var, upper)`` of ``losses[D]`` (module docstring): ``var`` is the ``ceil(alpha D)``-th smallest loss,
    ``upper`` the ``k'``-th (:func:`order_statistic_index`)."""
    x = np.sort(np.asarray(losses, dtype=np.float64))
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"losses must be a non-empty vector, got shape {x.shape}")
    alpha, delta = check_level(alpha, "alpha"), check_level(delta, "delta")
    n = x.size
    k = max(1, math.ceil(alpha * n - 1e-9))  # 0.95 * 100 is 95.00000000000001 in floating point
    k_upper = order_statistic_index(n, alpha, delta)
    return Bound(float(x[k - 1]), float(x[k_upper - 1]), k, k_upper, n)


def weighted_quantile(losses, weights, alpha: float) -> float:
    """The alpha-quantile of a discrete distribution: the smallest loss whose cumulative weight reaches
    ``alpha`` (weights normalised). For a mixture of point masses (EM-MLIRL's components) it is the exact VaR:
    there is no sampling error to bound."""
    x = np.asarray(losses, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if x.shape != w.shape or x.ndim != 1 or x.size == 0:
        raise ValueError(f"losses and weights must be vectors of one length, got {x.shape} and {w.shape}")
    if not np.all(np.isfinite(w)) or w.min() < 0 or not w.sum() > 0:
        raise ValueError("weights must be finite, non-negative and not all zero")
    alpha = check_level(alpha, "alpha")
    order = np.argsort(x, kind="stable")
    cum = np.cumsum(w[order]) / w.sum()
    return float(x[order][int(np.searchsorted(cum, alpha - 1e-12))])


# ------------------------------------------------------------------------------------- a result's bound


def optimal_policy_matrix(mdp: TabularMDP, reward) -> np.ndarray:
    """The optimal policy ``pi[s, a]`` (one-hot: value iteration's greedy actions) of ``reward[S]``, float64."""
    from psirl.demos import optimal_policy

    r = np.asarray(reward)
    if r.shape != (mdp.n_states,):
        raise ValueError(f"reward has shape {r.shape} but the world has {mdp.n_states} states")
    if not np.all(np.isfinite(r)):
        raise ValueError("reward contains NaN or inf")
    return np.asarray(optimal_policy(mdp, jnp.asarray(r, mdp.probs.dtype)), np.float64)


def headline_policy(world, tree) -> np.ndarray:
    """The optimal policy of a result's headline reward (:func:`psirl.results.headline_reward`)."""
    from psirl.results import headline_reward

    try:
        return optimal_policy_matrix(world.mdp, headline_reward(tree)[0])
    except ValueError as err:
        raise ValueError(f"result's headline {err}") from None


def reward_draw_matrix(tree) -> np.ndarray:
    """A result's reward draws ``[D, S]`` (its ``rewards`` group), refusing a point estimate (one draw)."""
    from psirl.results import reward_draws_array

    draws = reward_draws_array(tree)
    flat = draws.reshape(-1, draws.shape[-1])
    if flat.shape[0] <= 1:
        label = tree.attrs.get("method", "this method")
        raise ValueError(
            f"{label} result has no reward draws (a point estimate: one draw); bound a result with draws "
            "(BIRL, SIRL, DSIRL, EM-MLIRL, or a point fit with --bootstrap B)"
        )
    return flat


def point_masses(tree):
    """``(rewards[K, S], weights[K])`` of a result whose distribution is a weighted set of point rewards
    (EM-MLIRL's components), else ``None``."""
    if "components" in tree.children and {"component_reward", "weights"} <= set(tree["components"].data_vars):
        return np.asarray(tree["components"]["component_reward"].values), np.asarray(tree["components"]["weights"])
    return None


class ResultLosses(NamedTuple):
    """A policy's losses under a result's distribution: ``loss[D]`` over its draws (or its point masses, then
    ``weights[K]``), the zero-range draws, and ``true_loss`` under the world's true reward (``None``: it has none)."""

    loss: np.ndarray
    weights: np.ndarray | None
    zero_range_draws: int
    true_loss: float | None


def result_losses(world, tree, policy) -> ResultLosses:
    """The losses of ``policy[S, A]`` under a result's draws in ``world`` (:func:`policy_losses`), computed once
    for any number of bounds (:func:`bound_from_losses`)."""
    masses = point_masses(tree)
    rewards, weights = masses if masses is not None else (reward_draw_matrix(tree), None)
    losses = policy_losses(world.mdp, rewards, policy)
    true_loss = None
    if bool(world.settings.get("has_true_reward", True)):
        true_loss = float(policy_losses(world.mdp, np.asarray(world.true_reward)[None], policy).loss[0])
    return ResultLosses(losses.loss, weights, losses.zero_range_draws, true_loss)


def bound_from_losses(losses: ResultLosses, *, alpha: float = 0.95, delta: float = 0.05) -> dict:
    """The bound's figures (:data:`BOUND_KEYS`, and ``point_masses``) of :func:`result_losses` at ``alpha`` /
    ``delta``. Weighted point rewards (EM-MLIRL's components, weighted by alpha) are their own exact
    distribution: ``var`` is their weighted alpha-quantile and ``upper`` equals it (no draws, so no sampling
    error); ``n_draws`` then counts the components."""
    if losses.weights is not None:
        q = weighted_quantile(losses.loss, losses.weights, alpha)
        bound = Bound(q, q, 0, 0, len(losses.loss))
        loss_mean = float(np.average(losses.loss, weights=losses.weights))
    else:
        bound = var_bound(losses.loss, alpha, delta)
        loss_mean = float(losses.loss.mean())
    true_loss = losses.true_loss
    return {
        "n_draws": bound.n_draws,
        "loss_mean": loss_mean,
        "var": bound.var,
        "upper": bound.upper,
        "true_loss": true_loss,
        "within_bound": None if true_loss is None else bool(true_loss <= bound.upper),
        "alpha": float(alpha),
        "delta": float(delta),
        "zero_range_draws": losses.zero_range_draws,
        "point_masses": losses.weights is not None,
    }


def bound_of_result(world, tree, policy, *, alpha: float = 0.95, delta: float = 0.05) -> dict:
    """The bound's figures (:data:`BOUND_KEYS`) of ``policy[S, A]`` under a result's draws in ``world``
    (:func:`result_losses`, then :func:`bound_from_losses`); ``true_loss`` and ``within_bound`` are ``None`` when
    the world has no true reward."""
    return bound_from_losses(result_losses(world, tree, policy), alpha=alpha, delta=delta)
