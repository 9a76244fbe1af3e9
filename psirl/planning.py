"""The planning core: every algorithm in psirl plans through these functions.

Conventions (design.md section 5): ``r[s]`` is received in the current state before the transition,

    Q(s, a) = r(s) + gamma * sum_k probs[s, a, k] * V(successors[s, a, k]).

Every function accepts one reward ``r[S]`` or a batch ``r[S, B]``; the batch axis is **last** (``V[s, b]``,
``Q[s, a, b]``, ``pi[s, a, b]``), which lets a backup gather whole rows ``V[union_successors]`` — on the
benchmark this was faster than ``vmap`` over a per-reward gather. Outputs drop the batch axis when the input
had none.

Cost. Every loop over time is a ``lax.scan`` or ``lax.while_loop`` (compile time does not grow with the
horizon), and nothing builds an ``S x S`` matrix except the dense policy-evaluation solve, which is used only
for small worlds (``S <= DENSE_MAX_STATES``); larger worlds solve ``(I - gamma P_pi) V = r`` by successive
approximation on the successor table (:func:`policy_evaluation`, :func:`occupancy`), linear in ``S`` per sweep.

Tolerances are relative: value iteration stops column ``b`` when
``max_s |V_new - V| <= tol * span(r_b) * (1 - gamma) / (2 gamma)`` — the classic ``eps (1 - gamma) / (2 gamma)``
bound with ``eps = tol * span(r_b)``, so the greedy policy is ``tol * span(r_b)``-optimal — or when the change
is at round-off level (``4 eps_machine max_s |V_new|``). Converged columns are frozen, so a column's result
does not depend on the rest of the batch, and scaling a reward scales its values (scale invariance).

Differentiability: the finite-horizon functions are reverse-differentiable (``scan``). The discounted fixed
points use ``lax.while_loop`` (forward-mode only) unless ``n_iter`` is given, in which case a ``fori_loop``
with a static bound runs exactly ``n_iter`` backups and reverse mode works.

Compilation: each public function is a ``jax.jit`` of its implementation with the tolerances, iteration
counts and horizons static, so a direct (un-jitted) call compiles once per shape and is then reused; it can
also be called under an outer ``jit``.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl.mdp import TabularMDP

__all__ = [
    "SoftPlan",
    "DENSE_MAX_STATES",
    "expected_next",
    "soft_backups",
    "soft_backup_values",
    "soft_policy",
    "UNROLL_MAX_HORIZON",
    "UNROLL_MAX_FANIN",
    "WRITTEN_OUT_MIN_ELEMENTS",
    "writes_out",
    "propagate",
    "value_iteration",
    "optimal_q",
    "PLANNING_TOL",
    "planning_iterations",
    "soft_value_iteration",
    "greedy_policy",
    "policy_matrix",
    "policy_evaluation",
    "occupancy",
]

#: Policy evaluation and discounted occupancy use a dense ``S x S`` LU solve up to this many states and
#: successive approximation on the successor table above, where the iterative path is faster
#: (``python -m psirl.analysis.benchmark --only solve``; docs/design.md section 12).
DENSE_MAX_STATES = 512

#: How :func:`optimal_q`'s implicit gradient solves its one occupancy system (``"iterative"``, ``"dense"`` or
#: ``"auto"``: :data:`DENSE_MAX_STATES`). Iterative: the adjoint is one column (or a few) against a
#: ``gamma``-contraction, where successive approximation beats building and factoring ``I - gamma P_pi^T``
#: (``python -m psirl.analysis.benchmark --only birl-gradient``; docs/design.md section 12).
ADJOINT_SOLVE = "iterative"

#: Sparse sums over at most this many actions (:func:`propagate`) or predecessors per state are written out
#: term by term when the arrays outgrow the cache (at least :data:`WRITTEN_OUT_MIN_ELEMENTS` state-batch
#: entries ``S x B``): XLA fuses the terms into one loop over ``[S, B]`` rows instead of materialising the
#: ``[S, J, B]`` / ``[S, I, B]`` intermediates of a batched einsum over tiny ``A x J`` matrices and a padded
#: gather, with results equal up to float summation order. Cache-sized arrays keep the einsum: there the extra
#: terms cost more compile time than they save (docs/design.md section 12, "Measured choices").
UNROLL_MAX_FANIN = 16

#: The smallest ``S x B`` for which :func:`propagate` writes its sums out (see :data:`UNROLL_MAX_FANIN`):
#: 2^17 floats, 512 KiB per ``[S, B]`` array and 2.5 MiB per ``[S, 5, B]``, beyond a core's share of cache.
WRITTEN_OUT_MIN_ELEMENTS = 2**17

#: Relative tolerance of the iterative policy-evaluation / occupancy solve: stop when the bound on the
#: remaining error, ``gamma / (1 - gamma) * max_s |x_new - x|``, is below ``tol * max_s |x|`` (or at round-off).
SOLVE_TOL = {np.dtype(np.float32): 1e-6, np.dtype(np.float64): 1e-12}

#: Iteration cap of the iterative solve (reached only for ``gamma`` very close to 1 in float64).
SOLVE_MAX_ITER = 100_000


#: Default ``gamma^K`` bound that fixes the number of value-iteration backups ``K`` per potential evaluation.
PLANNING_TOL = 1e-6


def planning_iterations(discount: float, tol: float = PLANNING_TOL) -> int:
    """``K = ceil(log(tol) / log(gamma))``: backups after which ``gamma^K <= tol`` (1 when ``gamma = 0``)."""
    gamma = float(discount)
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"discount must be in [0, 1), got {gamma}")
    if not 0.0 < tol < 1.0:
        raise ValueError(f"tol must be in (0, 1), got {tol}")
    if gamma == 0.0:
        return 1
    return max(1, math.ceil(math.log(tol) / math.log(gamma) - 1e-9))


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

    ``d'[s'] = sum_{s, a} mass[s, a] T[s, a, s']``: per ``(s, j)`` pair ``sum_a probs[s, a, j] mass[s, a]``,
    then a gather over the predecessor table (a scatter-add is several times slower on CPU). For arrays
    beyond the cache both sums are written out term by term (:data:`UNROLL_MAX_FANIN`).
    """
    n_states, n_actions, n_union = mdp.union_probs.shape
    written_out = writes_out(n_states, mass.shape[-1])
    if written_out and n_actions <= UNROLL_MAX_FANIN:
        per_pair = mdp.union_probs[:, 0, :, None] * mass[:, 0, None, :]
        for a in range(1, n_actions):
            per_pair = per_pair + mdp.union_probs[:, a, :, None] * mass[:, a, None, :]
    else:
        per_pair = jnp.einsum("saj,sab->sjb", mdp.union_probs, mass)
    return _gather_predecessors(mdp, per_pair.reshape(n_states * n_union, -1), written_out=written_out)


def writes_out(n_states: int, n_batch: int) -> bool:
    """Whether sums and backups over ``[S, ..., B]`` arrays are written out term by term (at least
    :data:`WRITTEN_OUT_MIN_ELEMENTS` state-batch entries)."""
    return n_states * n_batch >= WRITTEN_OUT_MIN_ELEMENTS


def _gather_predecessors(mdp: TabularMDP, per_pair: jax.Array, *, written_out: bool | None = None) -> jax.Array:
    """``sum`` of ``per_pair[(s, j), b]`` over the pairs leading to each state: ``[S, B]``."""
    pred = mdp.predecessors
    if written_out is None:
        written_out = writes_out(pred.shape[0], per_pair.shape[1])
    if not written_out or pred.shape[1] > UNROLL_MAX_FANIN:
        # the pad index S * J is out of range: "fill" reads it as 0 (no copy of per_pair with a zero row)
        return per_pair.at[pred].get(mode="fill", fill_value=0).sum(axis=1)
    # one whole-row gather per predecessor slot, summed: XLA fuses them into one loop over [S, B] (no
    # [S, I, B] intermediate, no per-element bounds check); pad slots read row 0 and are masked to 0
    valid = pred < per_pair.shape[0]
    index = jnp.where(valid, pred, 0)
    total = jnp.where(valid[:, 0, None], per_pair.at[index[:, 0]].get(mode="promise_in_bounds"), 0)
    for i in range(1, pred.shape[1]):
        total = total + jnp.where(valid[:, i, None], per_pair.at[index[:, i]].get(mode="promise_in_bounds"), 0)
    return total


def _soft_backup(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``V = logsumexp_a Q`` and ``pi = exp(Q - V)`` sharing one exponential."""
    m = jax.lax.stop_gradient(q.max(axis=1))
    e = jnp.exp(q - m[:, None, :])
    z = e.sum(axis=1)
    return m + jnp.log(z), e / z[:, None, :]


def _roundoff(v: jax.Array) -> jax.Array:
    """Per column: a change this small is round-off (``4 eps max_s |v|``, a few ulps of the largest value)."""
    return 4 * jnp.finfo(v.dtype).eps * jnp.max(jnp.abs(v), axis=0)


def value_tolerance(reward: jax.Array, gamma, tol: float, *, offset: float = 0.0) -> jax.Array:
    """Per-column stopping threshold of value iteration: ``tol * (span(r_b) + offset) * (1 - gamma) / (2 gamma)``.

    With ``eps = tol * (span(r_b) + offset)``, a sup-norm change below ``eps (1 - gamma) / (2 gamma)`` means
    ``||V - V*|| < eps / 2`` and an ``eps``-optimal greedy policy (Puterman 1994, Thm 6.3.1). ``offset`` is
    ``log A`` for soft value iteration, whose values are not shift-invariant in the temperature.
    """
    span = jnp.max(reward, axis=0) - jnp.min(reward, axis=0) + offset
    gamma = jnp.asarray(gamma, reward.dtype)
    # gamma = 0: one backup is exact
    return jnp.where(gamma > 0, tol * span * (1 - gamma) / (2 * jnp.maximum(gamma, 1e-30)), jnp.inf)


def _fixed_point(backup, v0, threshold, *, max_iter, n_iter):
    """Iterate ``backup`` from ``v0[S, B]``; column ``b`` stops (is frozen) when its change is below
    ``threshold[b]`` or at round-off. ``n_iter``: exactly that many backups of every column instead."""
    if n_iter is not None:
        return jax.lax.fori_loop(0, n_iter, lambda _, v: backup(v), v0)

    def cond(carry):
        i, _, done = carry
        return (i < max_iter) & ~jnp.all(done)

    def body(carry):
        i, v, done = carry
        v_new = jnp.where(done, v, backup(v))
        delta = jnp.max(jnp.abs(v_new - v), axis=0)
        return i + 1, v_new, done | (delta <= jnp.maximum(threshold, _roundoff(v_new)))

    _, v, _ = jax.lax.while_loop(cond, body, (0, v0, jnp.zeros(v0.shape[1], bool)))
    return v


def value_iteration(
    mdp: TabularMDP, reward, *, tol: float = 1e-6, max_iter: int = 10_000, n_iter: int | None = None
) -> tuple[jax.Array, jax.Array]:
    """Discounted hard value iteration, ``V(s) = max_a Q(s, a)``.

    Column ``b`` stops when ``max_s |V_new - V| <= tol * span(r_b) * (1 - gamma) / (2 gamma)`` (relative to
    the reward's span: its greedy policy is ``tol * span(r_b)``-optimal) or the change is at round-off, or
    after ``max_iter`` backups; ``n_iter`` runs exactly that many backups instead, which makes it
    reverse-differentiable. Returns ``(V[S(, B)], Q[S, A(, B)])``.
    """
    r, squeeze = _batched(reward)
    _check_reward(mdp, r)
    v, q = _value_iteration(mdp, r, tol=float(tol), max_iter=int(max_iter), n_iter=n_iter)
    return (v[:, 0], q[:, :, 0]) if squeeze else (v, q)


@functools.partial(jax.jit, static_argnames=("tol", "max_iter", "n_iter"))
def _value_iteration(mdp, r, *, tol, max_iter, n_iter):
    gamma = mdp.discount

    def backup(v):
        return (r[:, None, :] + gamma * expected_next(mdp, v)).max(axis=1)

    threshold = value_tolerance(r, gamma, tol)
    v = _fixed_point(backup, jnp.zeros_like(r), threshold, max_iter=max_iter, n_iter=n_iter)
    q = r[:, None, :] + gamma * expected_next(mdp, v)
    return q.max(axis=1), q


def optimal_q(mdp: TabularMDP, reward, *, tol: float = 1e-6, max_iter: int = 10_000) -> jax.Array:
    """``Q*[S, A(, B)]`` of :func:`value_iteration`, reverse-differentiable by the implicit function theorem.

    The forward pass is the tolerance-stopped value iteration (no tape). At the fixed point
    ``V = (I - gamma P_pi)^{-1} r`` for the greedy policy ``pi`` (piecewise linear in ``r``), so the
    vector-Jacobian product of ``Q = r + gamma E[V]`` is ``r_bar = sum_a q_bar + (I - gamma P_pi^T)^{-1}
    gamma T^T q_bar``: one discounted-occupancy solve (dense or iterative, :func:`occupancy`) instead of
    backing up through every value-iteration step. Ties in the greedy action take the lowest index (a
    subgradient, as the unrolled loop's ``max`` does).
    """
    r, squeeze = _batched(reward)
    _check_reward(mdp, r)
    q = _optimal_q(mdp, r, float(tol), int(max_iter))
    return q[:, :, 0] if squeeze else q


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _optimal_q(mdp, r, tol, max_iter):
    return _value_iteration(mdp, r, tol=tol, max_iter=max_iter, n_iter=None)[1]


def _optimal_q_fwd(mdp, r, tol, max_iter):
    q = _optimal_q(mdp, r, tol, max_iter)
    return q, (mdp, q)


def _optimal_q_bwd(_tol, _max_iter, residuals, q_bar):
    mdp, q = residuals
    gamma = mdp.discount
    pi = jax.nn.one_hot(greedy_policy(q), q.shape[1], dtype=q.dtype, axis=1)  # [S, A, B]
    v_bar = gamma * propagate(mdp, q_bar)
    dense = _use_dense(ADJOINT_SOLVE, q.shape[0])
    tol = _solve_tol(None, q.dtype)
    x = _occupancy_discounted(mdp, pi, v_bar, gamma, dense=dense, tol=tol, max_iter=SOLVE_MAX_ITER)
    return None, q_bar.sum(axis=1) + x


_optimal_q.defvjp(_optimal_q_fwd, _optimal_q_bwd)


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
    discounted infinite-horizon fixed point with ``discount`` (default ``mdp.discount``) is computed, to the
    relative tolerance of :func:`value_iteration` (span of ``r_b`` plus ``log A``).
    """
    r, squeeze = _batched(reward)
    _check_reward(mdp, r)
    if horizon is not None:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        gamma = 1.0 if discount is None else discount
        values, policy = _soft_finite(mdp, r, gamma, horizon=int(horizon))
        if squeeze:
            return SoftPlan(values[..., 0], policy[..., 0])
        return SoftPlan(values, policy)
    gamma = mdp.discount if discount is None else discount
    v, pi = _soft_discounted(mdp, r, gamma, tol=float(tol), max_iter=int(max_iter), n_iter=n_iter)
    return SoftPlan(v[:, 0], pi[:, :, 0]) if squeeze else SoftPlan(v, pi)


@functools.partial(jax.jit, static_argnames=("horizon",))
def _soft_finite(mdp, r, gamma, *, horizon):
    values, policies = soft_backups(mdp, r, horizon, gamma)
    n_actions = mdp.successors.shape[1]
    last = jnp.full((1, r.shape[0], n_actions, r.shape[1]), 1.0 / n_actions, r.dtype)
    return jnp.concatenate([values, jnp.zeros_like(r)[None]]), jnp.concatenate([policies, last])


@functools.partial(jax.jit, static_argnames=("tol", "max_iter", "n_iter"))
def _soft_discounted(mdp, r, gamma, *, tol, max_iter, n_iter):
    def backup(v):
        return _soft_backup(r[:, None, :] + gamma * expected_next(mdp, v))[0]

    threshold = value_tolerance(r, gamma, tol, offset=float(np.log(mdp.successors.shape[1])))
    v = _fixed_point(backup, jnp.zeros_like(r), threshold, max_iter=max_iter, n_iter=n_iter)
    return _soft_backup(r[:, None, :] + gamma * expected_next(mdp, v))


#: Horizons up to this length are unrolled in Python (XLA fuses across steps, faster at the paper's length 5);
#: longer ones run as one ``lax.scan``, so compile time stops growing with H.
UNROLL_MAX_HORIZON = 8


def soft_backups(
    mdp: TabularMDP, reward: jax.Array, horizon: int, discount=1.0, *, keep_policies: bool = True
) -> tuple[jax.Array, jax.Array | None]:
    """The finite-horizon soft backups behind :func:`soft_value_iteration`, for a batch ``reward[S, B]``.

    Returns ``values[t, s, b]`` (``V_t``) for t = 0..H-1 (``V_H = 0`` is not included) and
    ``policies[t, s, a, b]`` (``pi_t``) for t = 0..H-2: the last policy ``pi_{H-1}`` is uniform and left out
    (``Q_{H-1} = r`` for every action, so ``V_{H-1} = r + log A`` in closed form). Up to
    :data:`UNROLL_MAX_HORIZON` steps the loop is unrolled (XLA fuses across steps), beyond it is one
    ``lax.scan`` over time started at ``V_H = 0`` (compile time independent of ``H``). The policies are the
    memory footprint of a call, ``(H - 1) S A B`` floats; ``keep_policies=False`` keeps only the values, ``A``
    times less memory, each from :func:`soft_backup_values` (written out for large arrays), and returns
    ``policies=None``: a forward pass then recomputes ``pi_t = exp(r + discount E[V_{t+1}] - V_t)`` from them
    (:func:`soft_policy`), as the maxent gradient does (:func:`psirl.likelihood.maxent_reward_gradient`).
    """
    n_actions = mdp.successors.shape[1]
    horizon = int(horizon)
    if horizon <= UNROLL_MAX_HORIZON:
        v = reward + jnp.log(n_actions).astype(reward.dtype)
        values, policies = [v], []
        for _ in range(1, horizon):
            if keep_policies:
                v, pi = _soft_backup(reward[:, None, :] + discount * expected_next(mdp, v))
                policies.append(pi)
            else:
                v = soft_backup_values(mdp, reward, v, discount)
            values.append(v)
        if not keep_policies:
            return jnp.stack(values[::-1]), None
        if not policies:  # horizon 1
            return jnp.stack(values), jnp.zeros((0, reward.shape[0], n_actions, reward.shape[1]), reward.dtype)
        return jnp.stack(values[::-1]), jnp.stack(policies[::-1])

    def backup(v_next, _):
        if not keep_policies:
            v = soft_backup_values(mdp, reward, v_next, discount)
            return v, v
        v, pi = _soft_backup(reward[:, None, :] + discount * expected_next(mdp, v_next))
        return v, (v, pi)

    _, out = jax.lax.scan(backup, jnp.zeros_like(reward), None, length=horizon, reverse=True)
    if not keep_policies:
        return out, None
    values, policies = out
    return values, policies[:-1]


def soft_backup_values(mdp: TabularMDP, reward: jax.Array, v_next: jax.Array, discount=1.0) -> jax.Array:
    """One soft backup's values only: ``V_t[s, b] = logsumexp_a (r[s, b] + discount * E[V_{t+1} | s, a])`` for
    ``reward[S, B]`` and ``v_next[S, B]``; returns ``[S, B]``.

    For arrays beyond the cache (:data:`WRITTEN_OUT_MIN_ELEMENTS`, at most :data:`UNROLL_MAX_FANIN` actions and
    successors) the backup is written out over ``[S, B]`` rows: ``J`` whole-row gathers of ``V_{t+1}``, the
    ``A x J`` products, the max, the exponentials and the log are one loop fusion that writes only ``V_t``,
    where the einsum form materialises the gathered ``[S, J, B]`` and works through ``[S, A, B]`` arrays;
    results are equal up to float summation order (speed: docs/design.md section 12). Smaller arrays, or wider
    tables, take the einsum and :func:`_soft_backup`.
    """
    if reward.ndim != 2 or v_next.shape != reward.shape:
        raise ValueError(f"reward and v_next must both have shape [S, B], got {reward.shape} and {v_next.shape}")
    n_states, n_actions, n_union = mdp.union_probs.shape
    if not writes_out(n_states, v_next.shape[-1]) or max(n_actions, n_union) > UNROLL_MAX_FANIN:
        return _soft_backup(reward[:, None, :] + discount * expected_next(mdp, v_next))[0]
    # union rows are padded with the state itself (probability 0), so every index is in bounds
    rows = [v_next.at[mdp.union_successors[:, j]].get(mode="promise_in_bounds") for j in range(n_union)]
    q = []
    for a in range(n_actions):
        e = mdp.union_probs[:, a, 0, None] * rows[0]
        for j in range(1, n_union):
            e = e + mdp.union_probs[:, a, j, None] * rows[j]
        q.append(reward + discount * e)
    m = jax.lax.stop_gradient(functools.reduce(jnp.maximum, q))
    return m + jnp.log(functools.reduce(jnp.add, [jnp.exp(qa - m) for qa in q]))


def soft_policy(mdp: TabularMDP, reward: jax.Array, v: jax.Array, v_next: jax.Array, discount=1.0) -> jax.Array:
    """``pi_t[s, a, b] = exp(Q_t - V_t)``, ``Q_t = r + discount * E[V_{t+1}]``, from the values ``V_t = v`` and
    ``V_{t+1} = v_next`` (``[S, B]``) of a finite-horizon soft backup (recomputed rather than stored)."""
    q = reward[:, None, :] + discount * expected_next(mdp, v_next)
    return jnp.exp(q - v[:, None, :])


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


def _use_dense(method: str, n_states: int) -> bool:
    if method not in ("auto", "dense", "iterative"):
        raise ValueError(f"method must be 'auto', 'dense' or 'iterative', got {method!r}")
    return method == "dense" or (method == "auto" and n_states <= DENSE_MAX_STATES)


def _solve_tol(tol: float | None, dtype) -> float:
    return SOLVE_TOL.get(np.dtype(dtype), 1e-6) if tol is None else float(tol)


def _successive_approximation(apply, rhs, gamma, tol, max_iter):
    """Solve ``x = rhs + gamma M x`` (``apply(x) = M x``, ``M`` stochastic) column by column from ``x = rhs``.

    Column ``b`` stops when ``gamma / (1 - gamma) * max|x_new - x| <= tol * max|x_new|`` (the remaining error
    bound of a ``gamma``-contraction, relative) or the change is at round-off; converged columns are frozen.
    """
    gamma = jnp.asarray(gamma, rhs.dtype)
    factor = gamma / jnp.maximum(1 - gamma, jnp.finfo(rhs.dtype).tiny)

    def cond(carry):
        i, _, done = carry
        return (i < max_iter) & ~jnp.all(done)

    def body(carry):
        i, x, done = carry
        x_new = jnp.where(done, x, rhs + gamma * apply(x))
        scale = jnp.max(jnp.abs(x_new), axis=0)
        delta = jnp.max(jnp.abs(x_new - x), axis=0)
        return i + 1, x_new, done | (factor * delta <= tol * scale) | (delta <= _roundoff(x_new))

    _, x, _ = jax.lax.while_loop(cond, body, (0, rhs, jnp.zeros(rhs.shape[1], bool)))
    return x


def policy_evaluation(
    mdp: TabularMDP,
    reward,
    policy,
    *,
    discount: float | None = None,
    method: str = "auto",
    tol: float | None = None,
    max_iter: int = SOLVE_MAX_ITER,
) -> jax.Array:
    """Discounted values of a policy: the solution of ``(I - gamma P_pi) V = r``.

    ``policy`` is actions ``[S(, B)]`` or probabilities ``pi[s, a(, b)]``; ``reward`` is ``[S]`` (shared by
    the batch) or ``[S, B]``. Returns ``V[S(, B)]``.

    ``method="auto"`` (default) solves densely (LU, exact to round-off, cubic in S) when
    ``S <= DENSE_MAX_STATES``, else iteratively: successive approximation ``V <- r + gamma P_pi V`` on the
    successor table (``O(S * J)`` per sweep per column, no ``S x S`` matrix) until the error bound
    ``gamma / (1 - gamma) * max|V_new - V|`` is below ``tol * max|V|`` (``tol`` default :data:`SOLVE_TOL`
    of the dtype: 1e-12 in float64, 1e-6 in float32) or at round-off. ``"dense"`` / ``"iterative"`` force one.
    """
    pi = policy_matrix(policy, mdp.n_actions)
    squeeze = pi.ndim == 2
    if squeeze:
        pi = pi[..., None]
    r, r_squeeze = _batched(reward)
    _check_reward(mdp, r)
    gamma = mdp.discount if discount is None else discount
    dense = _use_dense(method, mdp.n_states)
    v = _policy_evaluation(
        mdp, r, pi.astype(r.dtype), gamma, dense=dense, tol=_solve_tol(tol, r.dtype), max_iter=int(max_iter)
    )
    return v[:, 0] if (squeeze and r_squeeze) else v


@functools.partial(jax.jit, static_argnames=("dense", "tol", "max_iter"))
def _policy_evaluation(mdp, r, pi, gamma, *, dense, tol, max_iter):
    n_batch = max(r.shape[1], pi.shape[2])
    r = jnp.broadcast_to(r, (r.shape[0], n_batch))
    pi = jnp.broadcast_to(pi, pi.shape[:2] + (n_batch,))
    if dense:
        p_pi = _state_transitions(mdp, pi)
        eye = jnp.eye(mdp.n_states, dtype=r.dtype)
        return jnp.linalg.solve(eye - gamma * p_pi, r.T[..., None])[..., 0].T
    mix = jnp.einsum("saj,sab->sjb", mdp.union_probs, pi)  # P_pi on the union successors: [S, J, B]

    def apply(v):
        return jnp.einsum("sjb,sjb->sb", mix, v[mdp.union_successors])

    return _successive_approximation(apply, r, gamma, tol, max_iter)


def occupancy(
    mdp: TabularMDP,
    policy: jax.Array,
    start,
    *,
    horizon: int | None = None,
    discount: float | None = None,
    method: str = "auto",
    tol: float | None = None,
    max_iter: int = SOLVE_MAX_ITER,
) -> jax.Array:
    """Expected state visitation counts.

    Finite horizon (``horizon=H``): ``D[s] = sum_{t=0}^{H-1} d_t[s]`` with ``d_0 = start`` and
    ``d_{t+1}[s'] = sum_{s,a} d_t[s] pi_t[a|s] T[s, a, s']``; ``policy`` is time-dependent ``[H, S, A(, B)]``
    or stationary ``[S, A(, B)]``. ``sum_s D = H * sum_s start``. One ``lax.scan`` over time.

    Discounted (``horizon=None``): ``D = sum_t gamma^t d_t``, the solution of ``(I - gamma P_pi^T) D = start``
    (``sum_s D = sum_s start / (1 - gamma)``), dense or iterative as in :func:`policy_evaluation` (the
    iterative sweep ``D <- start + gamma P_pi^T D`` gathers over the predecessor table).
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
        dense = _use_dense(method, mdp.n_states)
        out = _occupancy_discounted(
            mdp, pi.astype(d.dtype), d, gamma, dense=dense, tol=_solve_tol(tol, d.dtype), max_iter=int(max_iter)
        )
        return out[:, 0] if squeeze else out
    horizon = int(horizon)
    time_dependent = pi.ndim == (4 if not squeeze else 3)
    if squeeze or pi.ndim == 2:  # a stationary unbatched policy is shared by a batch of starts
        pi = pi[..., None]
    out = _occupancy_finite(mdp, pi, d, horizon=horizon, time_dependent=time_dependent)
    return out[:, 0] if squeeze else out


@functools.partial(jax.jit, static_argnames=("horizon", "time_dependent"))
def _occupancy_finite(mdp, pi, d, *, horizon, time_dependent):
    def step(carry, pi_t):
        d, total = carry
        d = propagate(mdp, d[:, None, :] * (pi_t if time_dependent else pi))
        return (d, total + d), None

    xs = pi[: horizon - 1] if time_dependent else None
    (_, total), _ = jax.lax.scan(step, (d, d), xs, length=horizon - 1)
    return total


@functools.partial(jax.jit, static_argnames=("dense", "tol", "max_iter"))
def _occupancy_discounted(mdp, pi, d, gamma, *, dense, tol, max_iter):
    if dense:
        p_pi = _state_transitions(mdp, pi)
        eye = jnp.eye(mdp.n_states, dtype=d.dtype)
        return jnp.linalg.solve(eye - gamma * jnp.swapaxes(p_pi, 1, 2), d.T[..., None])[..., 0].T
    n_states, _, n_union = mdp.union_probs.shape
    mix = jnp.einsum("saj,sab->sjb", mdp.union_probs, pi).reshape(n_states * n_union, -1)

    def apply(x):
        return _gather_predecessors(mdp, mix * jnp.repeat(x, n_union, axis=0))

    return _successive_approximation(apply, d, gamma, tol, max_iter)
