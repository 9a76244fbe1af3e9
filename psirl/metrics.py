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
from psirl.planning import expected_next, greedy_policy, policy_evaluation, value_iteration

__all__ = [
    "EVD",
    "optimal_values",
    "evd",
    "evd_function",
    "reward_correlation",
    "misprediction",
    "evaluate_reward",
]


# One compiled evaluation path for V* and V^pi alike, so the true reward's own policy gets EVD exactly 0.
_value_iteration = jax.jit(value_iteration)
_policy_evaluation = jax.jit(policy_evaluation)


class EVD(NamedTuple):
    """The three aggregates of ``V* - V^{pi_W}`` (each ``[B]`` for a batch of rewards, else scalars)."""

    mean: jax.Array
    sum: jax.Array
    l2: jax.Array


def _q_values(mdp: TabularMDP, reward, v) -> jax.Array:
    """``Q[s, a] = r[s] + gamma E[V(s') | s, a]`` for one value vector (the planning core's backup)."""
    return reward[:, None] + mdp.discount * expected_next(mdp, v[:, None])[..., 0]


def optimal_values(mdp: TabularMDP, true_reward) -> tuple[jax.Array, jax.Array]:
    """Exact ``V*`` and an optimal policy: value iteration, then policy iteration to an exact fixed point.

    Value iteration alone stops at a tolerance; the policy-iteration polish makes ``V*`` the exact value of
    an optimal policy, so ``EVD(true reward) = 0`` exactly and EVD is never negative beyond round-off.
    """
    _, q = _value_iteration(mdp, true_reward)
    actions = greedy_policy(q)
    for _ in range(100):
        v = _policy_evaluation(mdp, true_reward, actions)
        q = _q_values(mdp, true_reward, v)
        best = q.max(axis=1)
        # keep the current action unless another is strictly better (avoids cycling on ties)
        improve = best > q[jnp.arange(mdp.n_states), actions] + 1e-6 * (1 + jnp.abs(best))
        if not bool(improve.any()):
            return v, actions
        actions = jnp.where(improve, greedy_policy(q), actions)
    raise RuntimeError("policy iteration did not converge in 100 iterations")


@jax.jit
def _evd_batch(mdp: TabularMDP, true_reward, reward, v_star) -> EVD:
    _, q = value_iteration(mdp, reward)
    v_pi = jax.vmap(policy_evaluation, in_axes=(None, None, 1), out_axes=1)(mdp, true_reward, greedy_policy(q))
    diff = v_star[:, None] - v_pi
    return EVD(diff.mean(axis=0), diff.sum(axis=0), jnp.sqrt((diff**2).sum(axis=0)))


def evd(mdp: TabularMDP, true_reward, reward, *, v_star=None) -> EVD:
    """Expected value difference of reward(s) ``reward[S]`` or ``reward[S, B]`` under ``true_reward``."""
    true_reward = jnp.asarray(true_reward)
    reward = jnp.asarray(reward)
    if v_star is None:
        v_star, _ = optimal_values(mdp, true_reward)
    if reward.ndim == 1:
        return EVD(*(x[0] for x in _evd_batch(mdp, true_reward, reward[:, None], v_star)))
    return _evd_batch(mdp, true_reward, reward, v_star)


def evd_function(mdp: TabularMDP, true_reward):
    """``reward[S, B] -> EVD`` for one world, with ``V*`` computed once (compiled once per batch size)."""
    true_reward = jnp.asarray(true_reward)
    v_star, _ = optimal_values(mdp, true_reward)

    def evd_of(reward) -> EVD:
        return _evd_batch(mdp, true_reward, jnp.asarray(reward), v_star)

    return evd_of


def evd_of_rewards(evd_of, rewards, *, chunk_size: int = 256) -> EVD:
    """EVD of each reward ``rewards[n, S]`` (as numpy arrays ``[n]``), through ``evd_of`` from
    :func:`evd_function`, in fixed-size chunks: one compilation for any ``n``, and the dense ``[B, S, S]``
    policy-evaluation system stays bounded in memory."""
    rewards = np.asarray(rewards)
    n = rewards.shape[0]
    if n == 0:
        raise ValueError("no rewards to evaluate")
    size = max(1, min(int(chunk_size), n))
    padded = np.concatenate([rewards, np.repeat(rewards[-1:], (-n) % size, axis=0)])
    parts = [evd_of(jnp.asarray(padded[i : i + size].T)) for i in range(0, len(padded), size)]
    return EVD(*(np.concatenate([np.asarray(getattr(p, f)) for p in parts])[:n] for f in EVD._fields))


def reward_correlation(true_reward, reward) -> float:
    """Pearson correlation of recovered and true reward over states (NaN if either is constant)."""
    a = np.asarray(true_reward, dtype=np.float64)
    b = np.asarray(reward, dtype=np.float64)
    # exact constancy: the float std of a constant array can be ~1e-16 rather than 0 (e.g. all 0.7)
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def misprediction(mdp: TabularMDP, true_reward, reward) -> float:
    """Fraction of states where the greedy action under ``reward`` is not optimal under ``true_reward``.

    An action counts as optimal if its true ``Q*`` is within a tolerance of the best (ties are not errors).
    """
    v_star, _ = optimal_values(mdp, jnp.asarray(true_reward))
    q_star = _q_values(mdp, jnp.asarray(true_reward), v_star)
    _, q = _value_iteration(mdp, jnp.asarray(reward))
    chosen = q_star[jnp.arange(mdp.n_states), greedy_policy(q)]
    best = q_star.max(axis=1)
    return float(jnp.mean(chosen < best - 1e-6 * (1 + jnp.abs(best))))


def evaluate_reward(mdp: TabularMDP, true_reward, reward) -> dict:
    """The foundation metrics of one reward, as plain floats (the CLI's ``evaluate --json`` keys).

    Raises
    ------
    ValueError
        If ``reward`` or ``true_reward`` is not a finite ``[S]`` vector (a NaN reward has no greedy policy:
        its EVD would be a number about nothing).
    """
    for name, r in (("reward", reward), ("true_reward", true_reward)):
        r = np.asarray(r)
        if r.shape != (mdp.n_states,):
            raise ValueError(f"{name} must have shape ({mdp.n_states},), got {r.shape}")
        if not np.all(np.isfinite(r)):
            bad = int((~np.isfinite(r)).sum())
            raise ValueError(f"{name} is not finite (NaN or inf in {bad} of {r.size} states): cannot evaluate it")
    e = evd(mdp, true_reward, reward)
    return {
        "evd_mean": float(e.mean),
        "evd_sum": float(e.sum),
        "evd_l2": float(e.l2),
        "reward_correlation": reward_correlation(true_reward, reward),
        "misprediction": misprediction(mdp, true_reward, reward),
    }
