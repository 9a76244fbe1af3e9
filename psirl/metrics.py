"""Metrics: expected value difference (design.md section 9), reward correlation, policy misprediction.

``EVD(W) = mean_s [ V*_true(s) - V^{pi_W}_true(s) ]`` (Levine et al. 2011, uniform start), where ``pi_W`` is
the greedy policy of value iteration on ``r_W`` and both values come from exact policy evaluation under the
true reward. ``evd_sum`` sums over states instead, ``evd_l2`` is ``||V* - V^{pi_W}||_2``. The paper does not
say which aggregate its figures use.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl.mdp import TabularMDP
from psirl.planning import greedy_policy, policy_evaluation, value_iteration

__all__ = ["EVD", "optimal_values", "evd", "reward_correlation", "misprediction", "evaluate_reward"]


class EVD(NamedTuple):
    """The three aggregates of ``V* - V^{pi_W}`` (each ``[B]`` for a batch of rewards, else scalars)."""

    mean: jax.Array
    sum: jax.Array
    l2: jax.Array


def optimal_values(mdp: TabularMDP, true_reward) -> tuple[jax.Array, jax.Array]:
    """Exact ``V*`` and an optimal policy: value iteration, then policy iteration to an exact fixed point.

    Value iteration alone stops at a tolerance; the policy-iteration polish makes ``V*`` the exact value of
    an optimal policy, so ``EVD(true reward) = 0`` exactly and EVD is never negative beyond round-off.
    """
    _, q = value_iteration(mdp, true_reward)
    actions = greedy_policy(q)
    for _ in range(100):
        v = policy_evaluation(mdp, true_reward, actions)
        q = true_reward[:, None] + mdp.discount * jnp.einsum("sak,sak->sa", mdp.probs, v[mdp.successors])
        best = q.max(axis=1)
        # keep the current action unless another is strictly better (avoids cycling on ties)
        improve = best > q[jnp.arange(mdp.n_states), actions] + 1e-6 * (1 + jnp.abs(best))
        if not bool(improve.any()):
            return v, actions
        actions = jnp.where(improve, greedy_policy(q), actions)
    raise RuntimeError("policy iteration did not converge in 100 iterations")


def evd(mdp: TabularMDP, true_reward, reward, *, v_star=None) -> EVD:
    """Expected value difference of reward(s) ``reward[S]`` or ``reward[S, B]`` under ``true_reward``."""
    true_reward = jnp.asarray(true_reward)
    reward = jnp.asarray(reward)
    if v_star is None:
        v_star, _ = optimal_values(mdp, true_reward)
    _, q = value_iteration(mdp, reward)
    v_pi = policy_evaluation(mdp, true_reward, greedy_policy(q))
    diff = v_star[:, None] - v_pi if v_pi.ndim == 2 else v_star - v_pi
    return EVD(diff.mean(axis=0), diff.sum(axis=0), jnp.sqrt((diff**2).sum(axis=0)))


def reward_correlation(true_reward, reward) -> float:
    """Pearson correlation of recovered and true reward over states (NaN if either is constant)."""
    a = np.asarray(true_reward, dtype=np.float64)
    b = np.asarray(reward, dtype=np.float64)
    if a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def misprediction(mdp: TabularMDP, true_reward, reward) -> float:
    """Fraction of states where the greedy action under ``reward`` is not optimal under ``true_reward``.

    An action counts as optimal if its true ``Q*`` is within a tolerance of the best (ties are not errors).
    """
    v_star, _ = optimal_values(mdp, jnp.asarray(true_reward))
    q_star = jnp.asarray(true_reward)[:, None] + mdp.discount * jnp.einsum(
        "sak,sak->sa", mdp.probs, v_star[mdp.successors]
    )
    _, q = value_iteration(mdp, jnp.asarray(reward))
    chosen = q_star[jnp.arange(mdp.n_states), greedy_policy(q)]
    best = q_star.max(axis=1)
    return float(jnp.mean(chosen < best - 1e-6 * (1 + jnp.abs(best))))


def evaluate_reward(mdp: TabularMDP, true_reward, reward) -> dict:
    """The foundation metrics of one reward, as plain floats (the CLI's ``evaluate --json`` keys)."""
    e = evd(mdp, true_reward, reward)
    return {
        "evd_mean": float(e.mean),
        "evd_sum": float(e.sum),
        "evd_l2": float(e.l2),
        "reward_correlation": reward_correlation(true_reward, reward),
        "misprediction": misprediction(mdp, true_reward, reward),
    }
