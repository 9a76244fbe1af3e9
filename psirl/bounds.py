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
    "headline_policy",
    "optimal_policy_matrix",
    "point_masses",
    "reward_draw_matrix",
    "PolicyLosses",
    "Bound",
    "normalise_ranges",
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
    r = np.asarray(rewards)
    if r.ndim != 2 or r.shape[1] != mdp.n_states or r.shape[0] == 0:
        raise ValueError(f"rewards must have shape [n_draws >= 1, {mdp.n_states}], got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reward draws contain NaN or inf")
    pi = jnp.asarray(check_policy(policy, mdp.n_states, mdp.n_actions), mdp.probs.dtype)
    scaled, zero = normalise_ranges(r)
    n = scaled.shape[0]
    size = min(BOUND_BLOCK, n)
    padded = np.concatenate([scaled, np.repeat(scaled[-1:], (-n) % size, axis=0)])
    parts = [
        np.asarray(_losses_block(mdp, jnp.asarray(padded[i : i + size].T, mdp.probs.dtype), pi), np.float64)
        for i in range(0, len(padded), size)
    ]
    loss = np.concatenate(parts)[:n]
    loss = np.where(zero, 0.0, loss)
    return PolicyLosses(loss, int(zero.sum()))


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
    from psirl.planning import policy_matrix

    r = np.asarray(reward)
    if r.shape != (mdp.n_states,):
        raise ValueError(f"reward has shape {r.shape} but the world has {mdp.n_states} states")
    if not np.all(np.isfinite(r)):
        raise ValueError("reward contains NaN or inf")
    _, q = value_iteration(mdp, jnp.asarray(r, mdp.probs.dtype))
    return np.asarray(policy_matrix(greedy_policy(q), mdp.n_actions), np.float64)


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


def bound_of_result(world, tree, policy, *, alpha: float = 0.95, delta: float = 0.05) -> dict:
    """The bound's figures (:data:`BOUND_KEYS`) of ``policy[S, A]`` under a result's draws in ``world``;
    ``true_loss`` and ``within_bound`` are ``None`` when the world has no true reward.

    A result of weighted point rewards (EM-MLIRL: its components, weighted by alpha) is its own exact
    distribution: ``var`` is the weighted alpha-quantile of the components' losses and ``upper`` equals it
    (there are no draws, so no sampling error); ``n_draws`` counts the components and ``point_masses`` is
    true."""
    masses = point_masses(tree)
    if masses is not None:
        losses = policy_losses(world.mdp, masses[0], policy)
        q = weighted_quantile(losses.loss, masses[1], alpha)
        bound = Bound(q, q, 0, 0, len(losses.loss))
        loss_mean = float(np.average(losses.loss, weights=masses[1]))
    else:
        losses = policy_losses(world.mdp, reward_draw_matrix(tree), policy)
        bound = var_bound(losses.loss, alpha, delta)
        loss_mean = float(losses.loss.mean())
    true_loss = within = None
    if bool(world.settings.get("has_true_reward", True)):
        true_loss = float(policy_losses(world.mdp, np.asarray(world.true_reward)[None], policy).loss[0])
        within = bool(true_loss <= bound.upper)
    return {
        "n_draws": bound.n_draws,
        "loss_mean": loss_mean,
        "var": bound.var,
        "upper": bound.upper,
        "true_loss": true_loss,
        "within_bound": within,
        "alpha": float(alpha),
        "delta": float(delta),
        "zero_range_draws": losses.zero_range_draws,
        "point_masses": masses is not None,
    }
