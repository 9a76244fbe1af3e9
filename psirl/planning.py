"""The planning core: every algorithm in psirl plans through these functions.

Conventions (design.md section 5): ``r[s]`` is received in the current state before the transition,

    Q(s, a) = r(s) + gamma * sum_k probs[s, a, k] * V(successors[s, a, k]).

Every function accepts one reward ``r[S]`` or a batch ``r[S, B]``; the batch axis is **last** (``V[s, b]``,
``Q[s, a, b]``, ``pi[s, a, b]``), which lets a backup gather whole rows ``V[union_successors]`` — on the
benchmark this was faster than ``vmap`` over a per-reward gather. Outputs drop the batch axis when the input
had none.

Differentiability: the finite-horizon functions unroll a static loop and are reverse-differentiable. The
discounted fixed points use ``lax.while_loop`` (forward-mode only) unless ``n_iter`` is given, in which case a
``fori_loop`` with a static bound runs exactly ``n_iter`` backups and reverse mode works.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from psirl.mdp import TabularMDP

__all__ = [
    "SoftPlan",
    "expected_next",
    "finite_horizon_backups",
    "propagate",
    "value_iteration",
    "soft_value_iteration",
    "greedy_policy",
    "policy_matrix",
    "policy_evaluation",
    "occupancy",
]


class SoftPlan(NamedTuple):
    """Result of soft value iteration.

    Finite horizon H: ``values[t, s(, b)]`` for t = 0..H (``values[H] = 0``) and ``policy[t, s, a(, b)]`` for
    t = 0..H-1. Discounted: ``values[s(, b)]``, ``policy[s, a(, b)]`` (stationary).
    """

    values: jax.Array
    policy: jax.Array


def _batched(reward) -> tuple[jax.Array, bool]:
    r = jnp.asarray(reward)
    if r.ndim == 1:
        return r[:, None], True
    if r.ndim != 2:
        raise ValueError(f"reward must have shape [S] or [S, B], got {r.shape}")
    return r, False


def _check_reward(mdp: TabularMDP, r: jax.Array) -> None:
    if r.shape[0] != mdp.successors.shape[0]:
        raise ValueError(f"reward has {r.shape[0]} states, the MDP has {mdp.successors.shape[0]}")


def expected_next(mdp: TabularMDP, values: jax.Array) -> jax.Array:
    """``E[V(s') | s, a]`` for a batch ``values[s', b]``; returns ``[S, A, B]``."""
    return jnp.einsum("saj,sjb->sab", mdp.union_probs, values[mdp.union_successors])


def propagate(mdp: TabularMDP, mass: jax.Array) -> jax.Array:
    """Push state-action mass ``mass[s, a, b]`` through the dynamics; returns next-state mass ``[S, B]``.

    ``d'[s'] = sum_{s, a} mass[s, a] T[s, a, s']``, computed by a gather over the predecessor table (a
    scatter-add is several times slower on CPU).
    """
    n_states, _, n_union = mdp.union_probs.shape
    per_pair = jnp.einsum("saj,sab->sjb", mdp.union_probs, mass).reshape(n_states * n_union, -1)
    # the pad index S * J is out of range: "fill" reads it as 0 (no copy of per_pair with a zero row)
    return per_pair.at[mdp.predecessors].get(mode="fill", fill_value=0).sum(axis=1)


def _soft_backup(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``V = logsumexp_a Q`` and ``pi = exp(Q - V)`` sharing one exponential."""
    m = jax.lax.stop_gradient(q.max(axis=1))
    e = jnp.exp(q - m[:, None, :])
    z = e.sum(axis=1)
    return m + jnp.log(z), e / z[:, None, :]


def _fixed_point(backup, v0, *, tol, max_iter, n_iter):
    if n_iter is not None:
        return jax.lax.fori_loop(0, n_iter, lambda _, v: backup(v), v0)

    def cond(carry):
        i, _, delta = carry
        return (i < max_iter) & (delta > tol)

    def body(carry):
        i, v, _ = carry
        v_new = backup(v)
        return i + 1, v_new, jnp.max(jnp.abs(v_new - v))

    _, v, _ = jax.lax.while_loop(cond, body, (0, v0, jnp.asarray(jnp.inf, v0.dtype)))
    return v


def value_iteration(
    mdp: TabularMDP, reward, *, tol: float = 1e-6, max_iter: int = 10_000, n_iter: int | None = None
) -> tuple[jax.Array, jax.Array]:
    """Discounted hard value iteration, ``V(s) = max_a Q(s, a)``.

    Stops when ``max_s |V_new - V| <= tol`` or after ``max_iter`` backups (or exactly ``n_iter`` backups,
    which makes it reverse-differentiable). Returns ``(V[S(, B)], Q[S, A(, B)])``.
    """
    r, squeeze = _batched(reward)
    _check_reward(mdp, r)
    gamma = mdp.discount

    def backup(v):
        return (r[:, None, :] + gamma * expected_next(mdp, v)).max(axis=1)

    v = _fixed_point(backup, jnp.zeros_like(r), tol=tol, max_iter=max_iter, n_iter=n_iter)
    q = r[:, None, :] + gamma * expected_next(mdp, v)
    v = q.max(axis=1)
    return (v[:, 0], q[:, :, 0]) if squeeze else (v, q)


def soft_value_iteration(
    mdp: TabularMDP,
    reward,
    *,
    horizon: int | None = None,
    discount: float | None = None,
    tol: float = 1e-6,
    max_iter: int = 10_000,
    n_iter: int | None = None,
) -> SoftPlan:
    """Soft (MaxCausalEnt) value iteration.

    Finite horizon ``H`` (design.md section 6): ``V_H = 0``,
    ``Q_t[s, a] = r[s] + discount * sum_s' T[s, a, s'] V_{t+1}[s']``, ``V_t = logsumexp_a Q_t``,
    ``pi_t = exp(Q_t - V_t)``; ``discount`` defaults to 1 (undiscounted). With ``horizon=None`` the
    discounted infinite-horizon fixed point with ``discount`` (default ``mdp.discount``) is computed.
    """
    r, squeeze = _batched(reward)
    _check_reward(mdp, r)
    if horizon is not None:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        gamma = 1.0 if discount is None else discount
        values, policies = finite_horizon_backups(mdp, r, int(horizon), gamma)
        values, policies = [*values, jnp.zeros_like(r)], policies
        values = jnp.stack(values)
        policy = jnp.stack(policies)
        if squeeze:
            return SoftPlan(values[..., 0], policy[..., 0])
        return SoftPlan(values, policy)

    gamma = mdp.discount if discount is None else discount

    def backup(v):
        return _soft_backup(r[:, None, :] + gamma * expected_next(mdp, v))[0]

    v = _fixed_point(backup, jnp.zeros_like(r), tol=tol, max_iter=max_iter, n_iter=n_iter)
    v, pi = _soft_backup(r[:, None, :] + gamma * expected_next(mdp, v))
    return SoftPlan(v[:, 0], pi[:, :, 0]) if squeeze else SoftPlan(v, pi)


def finite_horizon_backups(
    mdp: TabularMDP, reward: jax.Array, horizon: int, discount: float = 1.0
) -> tuple[list[jax.Array], list[jax.Array]]:
    """The finite-horizon soft backups behind :func:`soft_value_iteration`, for a batch ``reward[S, B]``.

    Returns Python lists ``values[t]`` (``V_t[S, B]``) and ``policies[t]`` (``pi_t[S, A, B]``) for
    t = 0..H-1 (``V_H = 0`` is not included), so hot loops (the maxent gradient) can use them unstacked.
    The last step is closed-form: ``Q_{H-1} = r`` for every action, so ``V_{H-1} = r + log A`` and
    ``pi_{H-1}`` is uniform (no exponentials).
    """
    n_states, n_actions = mdp.n_states, mdp.n_actions
    v = reward + jnp.log(n_actions).astype(reward.dtype)
    values = [v]
    policies = [jnp.full((n_states, n_actions, reward.shape[1]), 1.0 / n_actions, reward.dtype)]
    for _ in range(1, horizon):
        v, pi = _soft_backup(reward[:, None, :] + discount * expected_next(mdp, v))
        values.append(v)
        policies.append(pi)
    return values[::-1], policies[::-1]


def greedy_policy(q: jax.Array) -> jax.Array:
    """Deterministic greedy actions ``argmax_a Q[s, a(, b)]`` (ties: lowest action index)."""
    return jnp.argmax(q, axis=1)


def policy_matrix(policy, n_actions: int) -> jax.Array:
    """Action probabilities ``pi[s, a(, b)]`` from actions ``[S(, B)]`` (int) or probabilities."""
    p = jnp.asarray(policy)
    if jnp.issubdtype(p.dtype, jnp.integer):
        return jnp.moveaxis(jax.nn.one_hot(p, n_actions), -1, 1)
    return p


def _state_transitions(mdp: TabularMDP, pi: jax.Array) -> jax.Array:
    """Dense ``P_pi[b, s, s'] = sum_a pi[s, a, b] T[s, a, s']`` for ``pi[s, a, b]``."""
    n_states = mdp.n_states
    w = jnp.einsum("sab,sak->bsak", pi, mdp.probs).reshape(pi.shape[-1], n_states, -1)
    rows = jnp.broadcast_to(jnp.arange(n_states)[:, None], (n_states, w.shape[-1]))
    cols = mdp.successors.reshape(n_states, -1)
    return jnp.zeros((pi.shape[-1], n_states, n_states), pi.dtype).at[:, rows, cols].add(w)


def policy_evaluation(mdp: TabularMDP, reward, policy, *, discount: float | None = None) -> jax.Array:
    """Exact discounted values of a policy: solves ``(I - gamma P_pi) V = r`` (dense linear solve).

    ``policy`` is actions ``[S(, B)]`` or probabilities ``pi[s, a(, b)]``; ``reward`` is ``[S]`` (shared by
    the batch) or ``[S, B]``. Returns ``V[S(, B)]``. Cost is cubic in S: meant for metrics and tests.
    """
    pi = policy_matrix(policy, mdp.n_actions)
    squeeze = pi.ndim == 2
    if squeeze:
        pi = pi[..., None]
    r, r_squeeze = _batched(reward)
    _check_reward(mdp, r)
    gamma = mdp.discount if discount is None else discount
    p_pi = _state_transitions(mdp, pi.astype(r.dtype))
    eye = jnp.eye(mdp.n_states, dtype=r.dtype)
    rhs = jnp.broadcast_to(r.T, (p_pi.shape[0], r.shape[0]))[..., None]
    v = jnp.linalg.solve(eye - gamma * p_pi, rhs)[..., 0].T
    return v[:, 0] if (squeeze and r_squeeze) else v


def occupancy(
    mdp: TabularMDP, policy: jax.Array, start, *, horizon: int | None = None, discount: float | None = None
) -> jax.Array:
    """Expected state visitation counts.

    Finite horizon (``horizon=H``): ``D[s] = sum_{t=0}^{H-1} d_t[s]`` with ``d_0 = start`` and
    ``d_{t+1}[s'] = sum_{s,a} d_t[s] pi_t[a|s] T[s, a, s']``; ``policy`` is time-dependent ``[H, S, A(, B)]``
    or stationary ``[S, A(, B)]``. ``sum_s D = H * sum_s start``.

    Discounted (``horizon=None``): ``D = sum_t gamma^t d_t``, by the exact solve
    ``(I - gamma P_pi^T) D = start``; ``sum_s D = sum_s start / (1 - gamma)``.
    """
    start = jnp.asarray(start)
    squeeze = start.ndim == 1
    d = start[:, None] if squeeze else start
    pi = jnp.asarray(policy)
    if horizon is None:
        if pi.ndim == 2:
            pi = pi[..., None]
        pi = jnp.broadcast_to(pi, pi.shape[:2] + (d.shape[1],))
        gamma = mdp.discount if discount is None else discount
        p_pi = _state_transitions(mdp, pi.astype(d.dtype))
        eye = jnp.eye(mdp.n_states, dtype=d.dtype)
        out = jnp.linalg.solve(eye - gamma * jnp.swapaxes(p_pi, 1, 2), d.T[..., None])[..., 0].T
        return out[:, 0] if squeeze else out
    horizon = int(horizon)
    time_dependent = pi.ndim == (4 if not squeeze else 3)
    if squeeze or pi.ndim == 2:  # a stationary unbatched policy is shared by a batch of starts
        pi = pi[..., None]
    total = d
    for t in range(horizon - 1):
        pi_t = pi[t] if time_dependent else pi
        d = propagate(mdp, d[:, None, :] * pi_t)
        total = total + d
    return total[:, 0] if squeeze else total
