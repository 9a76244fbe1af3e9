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
    "MatchedEVD",
    "matched_evd",
    "adjusted_rand_index",
    "normalized_mutual_information",
    "clustering_agreement",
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


# ------------------------------------------------------------------------------------- several intents


class MatchedEVD(NamedTuple):
    """Components matched to intents (:func:`matched_evd`).

    Attributes
    ----------
    evd : float64[K_true]
        ``evd[intent]``: the EVD (mean over states) of the intent's component under the intent's true reward.
    assignment : int[K_true]
        ``assignment[intent]``: the component matched to the intent.
    shared : bool[K_true]
        Whether the intent shares its component with another intent (only when there are fewer components than
        intents).
    cost : float64[K_true, K]
        ``cost[intent, component]``: every component's EVD under every intent's reward.
    """

    evd: np.ndarray
    assignment: np.ndarray
    shared: np.ndarray
    cost: np.ndarray

    @property
    def mean(self) -> float:
        """The mean over intents of the matched EVDs."""
        return float(np.mean(self.evd))


def matched_evd(mdp: TabularMDP, true_rewards, component_rewards, *, aggregate: str = "mean") -> MatchedEVD:
    """EVD of each intent under the component matched to it (design.md section 9, "Several intents").

    ``cost[i, k] = EVD_i(component k)`` (``aggregate``: ``"mean"``, ``"sum"`` or ``"l2"`` of :class:`EVD`) for the
    true rewards ``true_rewards[intent, S]`` and ``component_rewards[component, S]``; components are assigned to
    intents one to one by minimum total cost (the Hungarian algorithm, ``scipy.optimize.linear_sum_assignment``).
    With fewer components than intents, every component is assigned once and each intent left over takes its
    cheapest component (``shared``). Relabelling the components permutes ``assignment`` and nothing else.

    Raises
    ------
    ValueError
        If ``true_rewards`` holds fewer than two intents (a one-intent world: use :func:`evd`), or the shapes do not
        match the MDP.
    """
    from scipy.optimize import linear_sum_assignment

    truth = np.asarray(true_rewards)
    comps = np.asarray(component_rewards)
    if truth.ndim != 2 or truth.shape[0] < 2:
        raise ValueError(
            f"matched EVD needs a world with several intents (true_rewards[intent, state], K >= 2), got shape "
            f"{truth.shape}: for a world with one true reward use psirl.metrics.evd"
        )
    for name, r in (("true_rewards", truth), ("component_rewards", comps)):
        if r.ndim != 2 or r.shape[1] != mdp.n_states or r.shape[0] < 1:
            raise ValueError(f"{name} must have shape [K >= 1, {mdp.n_states}], got {r.shape}")
        if not np.all(np.isfinite(r)):
            raise ValueError(f"{name} contains NaN or inf")
    field = {"mean": 0, "sum": 1, "l2": 2}.get(aggregate)
    if field is None:
        raise ValueError(f"aggregate must be 'mean', 'sum' or 'l2', got {aggregate!r}")
    cost = np.stack(
        [np.asarray(evd_function(mdp, jnp.asarray(t))(jnp.asarray(comps.T))[field], dtype=np.float64) for t in truth]
    )
    rows, cols = linear_sum_assignment(cost)
    assignment = np.full(truth.shape[0], -1, dtype=np.int64)
    assignment[rows] = cols
    shared = assignment < 0
    assignment[shared] = np.argmin(cost[shared], axis=1)
    return MatchedEVD(cost[np.arange(truth.shape[0]), assignment], assignment, shared, cost)


def _contingency(labels_true, labels_pred) -> np.ndarray:
    a = np.asarray(labels_true).reshape(-1)
    b = np.asarray(labels_pred).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"label arrays differ in length: {a.size} and {b.size}")
    if a.size == 0:
        raise ValueError("no labels to compare")
    _, ia = np.unique(a, return_inverse=True)
    _, ib = np.unique(b, return_inverse=True)
    table = np.zeros((ia.max() + 1, ib.max() + 1))
    np.add.at(table, (ia, ib), 1.0)
    return table


def adjusted_rand_index(labels_true, labels_pred) -> float:
    """Adjusted Rand index (Hubert & Arabie 1985) of two labellings: 1 for the same partition, about 0 for
    independent ones, invariant to renaming the labels; 1.0 when both put everything in one cluster (or every
    item in its own), as scikit-learn's ``adjusted_rand_score``."""
    table = _contingency(labels_true, labels_pred)
    n = table.sum()

    def pairs(x):
        return float(np.sum(x * (x - 1.0)) / 2.0)

    index = pairs(table)
    rows, cols = pairs(table.sum(axis=1)), pairs(table.sum(axis=0))
    total = n * (n - 1.0) / 2.0
    expected = rows * cols / total if total > 0 else 0.0
    top = 0.5 * (rows + cols)
    if top == expected:  # both partitions trivial (one cluster, or singletons): identical
        return 1.0
    return float((index - expected) / (top - expected))


def normalized_mutual_information(labels_true, labels_pred) -> float:
    """Normalised mutual information ``I(U; V) / ((H(U) + H(V)) / 2)`` (natural logs; the arithmetic
    normalisation, scikit-learn's default): 1 for the same partition, 0 for independent ones, invariant to
    renaming the labels; 1.0 when both labellings have one cluster, 0.0 when only one of them has."""
    table = _contingency(labels_true, labels_pred)
    n = table.sum()
    pu, pv = table.sum(axis=1) / n, table.sum(axis=0) / n
    if len(pu) == len(pv) == 1:
        return 1.0
    if len(pu) == 1 or len(pv) == 1:
        return 0.0
    p = table / n
    nz = p > 0
    mi = float(np.sum(p[nz] * np.log(p[nz] / np.outer(pu, pv)[nz])))
    hu, hv = float(-np.sum(pu * np.log(pu))), float(-np.sum(pv * np.log(pv)))
    return float(max(mi, 0.0) / (0.5 * (hu + hv)))


def clustering_agreement(intent, responsibilities) -> dict:
    """How well each demo's most responsible component matches its true intent: ``{"nmi", "ari", "n_demos"}``.

    ``intent[demo]`` (the demos' true intents, from a demos file of several experts) and
    ``responsibilities[demo, component]``; each demo is labelled by its argmax component.

    Raises
    ------
    ValueError
        Without intents (demos from one expert carry none), or when the lengths differ.
    """
    if intent is None:
        raise ValueError(
            "clustering agreement needs the demos' true intents (intent[demo]): these demos come from one expert; "
            "draw them from a world with several intents (psirl demos --intent-weights)"
        )
    labels = np.asarray(intent).reshape(-1)
    resp = np.asarray(responsibilities)
    if resp.ndim != 2 or resp.shape[0] != labels.size:
        raise ValueError(f"responsibilities must be [{labels.size} demos, K], got shape {resp.shape}")
    predicted = np.argmax(resp, axis=1)
    return {
        "nmi": normalized_mutual_information(labels, predicted),
        "ari": adjusted_rand_index(labels, predicted),
        "n_demos": int(labels.size),
    }
