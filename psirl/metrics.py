"""Metrics: expected value difference (design.md section 9), reward correlation, policy misprediction.

``EVD(W) = mean_s [ V*_true(s) - V^{pi_W}_true(s) ]`` (Levine et al. 2011, uniform start), where ``pi_W`` is
the greedy policy of value iteration on ``r_W`` and both values come from exact policy evaluation under the
true reward. ``evd_sum`` sums over states instead, ``evd_l2`` is ``||V* - V^{pi_W}||_2``. The paper does not
say which aggregate its figures use.

Scale: policy evaluation is the planning core's (dense for small worlds, iterative on the successor table
above :data:`psirl.planning.DENSE_MAX_STATES`), and EVD over many rewards always goes through
:func:`evd_function`, whose callable splits a batch into blocks sized from a memory budget
(:func:`evd_block_size`): the CLI, the analysis drivers and BIRL share this one path.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl import memory
from psirl.mdp import TabularMDP
from psirl.planning import DENSE_MAX_STATES, expected_next, greedy_policy, policy_evaluation, value_iteration

__all__ = [
    "EVD",
    "optimal_values",
    "evd",
    "evd_function",
    "evd_of_rewards",
    "evd_block_size",
    "reward_correlation",
    "misprediction",
    "evaluate_reward",
]


# One compiled evaluation path for V* and V^pi alike, so the true reward's own policy gets EVD exactly 0.
_value_iteration = jax.jit(value_iteration)
_policy_evaluation = jax.jit(policy_evaluation)

#: Relative margin of the policy-iteration polish: an action replaces the current one only if its Q is
#: higher by more than ``POLISH_TOL * span(r) / (1 - gamma)`` (the scale of the values), or by more than
#: round-off when the reward is constant. Scale-free: ``c * r`` is polished exactly like ``r``.
POLISH_TOL = 1e-6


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
    r = np.asarray(true_reward)
    value_scale = float(np.ptp(r)) / (1.0 - float(mdp.discount))
    for _ in range(100):
        v = _policy_evaluation(mdp, true_reward, actions)
        q = _q_values(mdp, true_reward, v)
        best = q.max(axis=1)
        margin = jnp.maximum(POLISH_TOL * value_scale, 8 * jnp.finfo(q.dtype).eps * jnp.abs(best))
        # keep the current action unless another is strictly better (avoids cycling on ties)
        improve = best > q[jnp.arange(mdp.n_states), actions] + margin
        if not bool(improve.any()):
            return v, actions
        actions = jnp.where(improve, greedy_policy(q), actions)
    raise RuntimeError("policy iteration did not converge in 100 iterations")


@jax.jit
def _evd_batch(mdp: TabularMDP, true_reward, reward, v_star) -> EVD:
    _, q = value_iteration(mdp, reward)
    v_pi = policy_evaluation(mdp, true_reward, greedy_policy(q))  # one shared reward, a batch of policies
    diff = v_star[:, None] - v_pi
    return EVD(diff.mean(axis=0), diff.sum(axis=0), jnp.sqrt((diff**2).sum(axis=0)))


def evd(mdp: TabularMDP, true_reward, reward, *, v_star=None) -> EVD:
    """Expected value difference of reward(s) ``reward[S]`` or ``reward[S, B]`` under ``true_reward``.

    A batch goes through :func:`evd_function` (in blocks under a memory budget).
    """
    true_reward = jnp.asarray(true_reward)
    reward = jnp.asarray(reward)
    if v_star is None:
        v_star, _ = optimal_values(mdp, true_reward)
    if reward.ndim == 1:
        return EVD(*(x[0] for x in _evd_batch(mdp, true_reward, reward[:, None], v_star)))
    return _blocked_evd(mdp, true_reward, v_star, evd_block_size(mdp))(reward)


def evd_footprint(mdp: TabularMDP, itemsize: int = 4) -> int:
    """Working bytes per reward of one EVD evaluation: value iteration's ``Q[S, A]`` and its gathered successor
    values, then policy evaluation (a dense ``S x S`` system and its LU factors for small worlds; the policy's
    transition weights and gathered values ``[S, J]`` on the iterative path)."""
    s, a, j = mdp.n_states, mdp.n_actions, int(mdp.union_successors.shape[1])
    vi = s * (3 * a + 2 * j + 6)
    pe = 3 * s * s if s <= DENSE_MAX_STATES else s * (3 * j + a + 6)
    return itemsize * (vi + pe)


def evd_block_size(mdp: TabularMDP, memory_budget: int | str | None = None, *, max_block: int = 256) -> int:
    """Rewards per compiled EVD call: the largest power of two ``<= max_block`` whose working memory
    (:func:`evd_footprint`) fits ``memory_budget`` (default :func:`psirl.memory.default_budget`)."""
    budget = memory.default_budget() if memory_budget is None else memory.parse_bytes(memory_budget)
    itemsize = jnp.dtype(mdp.probs.dtype).itemsize
    return memory.block_plan(evd_footprint(mdp, itemsize), budget, max_block=max_block)[0]


def _blocked_evd(mdp, true_reward, v_star, block: int):
    def evd_of(reward) -> EVD:
        reward = jnp.asarray(reward)
        if reward.ndim != 2 or reward.shape[0] != mdp.n_states:
            raise ValueError(f"rewards must have shape [{mdp.n_states}, B], got {reward.shape}")
        n = reward.shape[1]
        if n <= block:  # one call (compiled once per batch size)
            return _evd_batch(mdp, true_reward, reward, v_star)
        # whole blocks, the last padded by repeating its last reward: one compilation for any n
        padded = jnp.concatenate([reward, jnp.repeat(reward[:, -1:], (-n) % block, axis=1)], axis=1)
        parts = [_evd_batch(mdp, true_reward, padded[:, i : i + block], v_star) for i in range(0, n, block)]
        return EVD(*(jnp.concatenate([getattr(p, f) for p in parts])[:n] for f in EVD._fields))

    evd_of.block_size = block
    return evd_of


def evd_function(mdp: TabularMDP, true_reward, *, memory_budget: int | str | None = None):
    """``reward[S, B] -> EVD`` for one world, with ``V*`` computed once.

    Batches larger than :func:`evd_block_size` (from ``memory_budget``, default half the available memory)
    run in whole blocks, so memory stays bounded for any ``B`` and one compilation serves them all; smaller
    batches run in one call. The block size is the callable's ``block_size`` attribute.
    """
    true_reward = jnp.asarray(true_reward)
    v_star, _ = optimal_values(mdp, true_reward)
    return _blocked_evd(mdp, true_reward, v_star, evd_block_size(mdp, memory_budget))


def evd_of_rewards(evd_of, rewards, *, block_size: int | None = None) -> EVD:
    """EVD of each reward ``rewards[n, S]`` (as numpy arrays ``[n]``) through ``evd_of`` from
    :func:`evd_function` (which makes blocks under its memory budget; ``block_size`` caps the block further)."""
    rewards = np.asarray(rewards)
    n = rewards.shape[0]
    if n == 0:
        raise ValueError("no rewards to evaluate")
    size = n if block_size is None else max(1, min(int(block_size), n))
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


#: The quantiles :func:`draws_summary` reports.
SUMMARY_QUANTILES = (0.05, 0.50, 0.95)


def draws_summary(values) -> dict:
    """``{"mean", "q05", "q50", "q95"}`` of a metric over draws (e.g. EVD of each posterior draw): the one
    summary ``psirl evaluate`` reports for every distributional method."""
    import numpy as np

    values = np.asarray(values, dtype=float).reshape(-1)
    summary = {"mean": float(values.mean())}
    summary.update({f"q{round(100 * q):02d}": float(np.quantile(values, q)) for q in SUMMARY_QUANTILES})
    return summary
