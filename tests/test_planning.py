"""Tests for psirl.planning (and the MDP constructors it relies on) against independent references.

References are written here in plain float64 NumPy with dense ``T[s, a, s']``: closed forms on tiny MDPs,
``numpy.linalg.solve`` for policy values and discounted occupancies, policy iteration for ``V*``, and loops
for the finite-horizon recursions. Convention: ``Q(s, a) = r(s) + gamma * sum_s' T[s, a, s'] V(s')``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

from psirl.envs import grid_transitions, objectworld_from_objects
from psirl.mdp import dense_transitions, from_dense, make_demos, make_mdp
from psirl.planning import (
    PLANNING_TOL,
    greedy_policy,
    occupancy,
    planning_iterations,
    policy_evaluation,
    policy_matrix,
    soft_backups,
    soft_value_iteration,
    value_iteration,
)

FAST = settings(max_examples=15, deadline=None)
LOG2 = np.log(2.0)

# Compiles dominate the run time: an eager ``lax.while_loop`` re-traces and re-compiles its body on every
# call, and eager code compiles each primitive for each new shape. So the randomised tests call jitted entry
# points (the MDP is a pytree argument, discounts are traced) and draw (S, A) from a few sizes spanning S in
# 2..6 and A in 1..3. The hand-derived, gradient and bad-input tests call the functions eagerly.
vi_jit = jax.jit(value_iteration, static_argnames=("tol", "max_iter", "n_iter"))
soft_jit = jax.jit(soft_value_iteration, static_argnames=("horizon", "tol", "max_iter", "n_iter"))
occ_jit = jax.jit(occupancy, static_argnames=("horizon",))
pe_jit = jax.jit(policy_evaluation)
SIZES = [(2, 2), (3, 1), (5, 3), (6, 2)]


# ------------------------------------------------------------------------------------ NumPy references


def np_policy_transitions(t, pi):
    """``P_pi[s, s'] = sum_a pi[s, a] T[s, a, s']``."""
    return np.einsum("sa,sap->sp", pi, t)


def np_policy_evaluation(t, r, pi, gamma):
    """Solve ``(I - gamma P_pi) V = r``."""
    return np.linalg.solve(np.eye(t.shape[0]) - gamma * np_policy_transitions(t, pi), r)


def np_policy_iteration(t, r, gamma):
    """Exact ``V*`` by policy iteration (switch action only on a strict improvement)."""
    n_states, n_actions, _ = t.shape
    actions = np.zeros(n_states, dtype=int)
    for _ in range(1000):
        v = np_policy_evaluation(t, r, np.eye(n_actions)[actions], gamma)
        q = r[:, None] + gamma * t @ v
        best = q.argmax(axis=1)
        improve = q[np.arange(n_states), best] > q[np.arange(n_states), actions] + 1e-12
        if not improve.any():
            return v
        actions = np.where(improve, best, actions)
    raise AssertionError("policy iteration did not converge")


def np_soft_finite(t, r, horizon, discount=1.0):
    """Finite-horizon soft VI: ``values[0..H]`` (``values[H] = 0``) and ``policy[0..H-1]``."""
    v = np.zeros(t.shape[0])
    values, policies = [v], []
    for _ in range(horizon):
        q = r[:, None] + discount * t @ v
        v = logsumexp(q, axis=1)
        values.append(v)
        policies.append(np.exp(q - v[:, None]))
    return np.stack(values[::-1]), np.stack(policies[::-1])


def np_occupancy_finite(t, pi, start, horizon):
    """``sum_{t<H} d_t`` with ``d_{t+1}[s'] = sum_{s,a} d_t[s] pi_t[s, a] T[s, a, s']``; ``pi[t, s, a]``."""
    d = np.asarray(start, dtype=np.float64)
    total = np.zeros_like(d)
    for step in range(horizon):
        total += d
        d = np.einsum("s,sa,sap->p", d, pi[step], t)
    return total


def np_occupancy_discounted(t, pi, start, gamma):
    """``sum_t gamma^t d_t``, by ``(I - gamma P_pi^T) D = start``."""
    return np.linalg.solve(np.eye(t.shape[0]) - gamma * np_policy_transitions(t, pi).T, start)


def dense_from_sparse(successors, probs):
    """Dense ``T`` from a sparse table by explicit loops (independent of ``dense_transitions``)."""
    n_states, n_actions, n_succ = successors.shape
    t = np.zeros((n_states, n_actions, n_states))
    for s in range(n_states):
        for a in range(n_actions):
            for k in range(n_succ):
                t[s, a, successors[s, a, k]] += probs[s, a, k]
    return t


# ------------------------------------------------------------------------------------ random MDPs


def random_dense(rng, n_states, n_actions):
    """Dirichlet rows with some entries zeroed (so from_dense pads rows), renormalised.

    Action 0 keeps every successor, so the derived table widths (K, J, I) all equal S and array shapes depend
    on (S, A) only: that bounds the number of jit compiles.
    """
    t = rng.dirichlet(np.full(n_states, 0.7), size=(n_states, n_actions))
    keep = rng.random(t.shape) < 0.6
    s_idx, a_idx = np.indices((n_states, n_actions))
    keep[s_idx, a_idx, t.argmax(axis=2)] = True
    keep[:, 0] = True
    t = t * keep
    return t / t.sum(axis=2, keepdims=True)


def sparse_with_duplicates(rng, t):
    """A sparse table for dense ``t`` in which every successor appears twice, plus a zero-probability one."""
    n_states, n_actions, _ = t.shape
    split = rng.uniform(0.1, 0.9, size=t.shape)
    states = np.broadcast_to(np.arange(n_states), t.shape)
    junk = rng.integers(0, n_states, size=(n_states, n_actions, 1))
    succ = np.concatenate([states, states, junk], axis=2)
    probs = np.concatenate([t * split, t * (1 - split), np.zeros((n_states, n_actions, 1))], axis=2)
    perm = rng.permutation(succ.shape[2])
    return succ[..., perm], probs[..., perm]


@st.composite
def mdp_cases(draw):
    """``(t, r, gamma, rng)``: dense T with (S, A) from ``SIZES``, reward ~ N(0, 1), gamma in [0, 0.95]."""
    n_states, n_actions = draw(st.sampled_from(SIZES))
    gamma = draw(st.floats(0.0, 0.95))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    t = random_dense(rng, n_states, n_actions)
    r = rng.normal(size=n_states)
    return t, r, gamma, rng


def one_state_mdp(n_actions, gamma, dtype=jnp.float32):
    """One state, ``n_actions`` self-loops."""
    return make_mdp(np.zeros((1, n_actions, 1), int), np.ones((1, n_actions, 1)), gamma, dtype=dtype)


def two_state_mdp(dtype=jnp.float32):
    """State 0: action 0 "go" -> 1, action 1 "stay" -> 0. State 1 absorbing (both actions self-loop).

    Reward r = [0, 1], gamma = 1/2.
    """
    succ = np.array([[[1], [0]], [[1], [1]]])
    return make_mdp(succ, np.ones((2, 2, 1)), 0.5, dtype=dtype)


# ------------------------------------------------------------------------------------ closed forms


@pytest.mark.parametrize("n_actions", [1, 3])
@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9])
def test_one_state_closed_forms(n_actions, gamma):
    mdp = one_state_mdp(n_actions, gamma)
    for r in (-1.0, 2.0):
        v, q = vi_jit(mdp, jnp.array([r]))
        np.testing.assert_allclose(v, [r / (1 - gamma)], rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(q, np.full((1, n_actions), r / (1 - gamma)), rtol=1e-5, atol=1e-4)
        plan = soft_jit(mdp, jnp.array([r]))
        # V = r + log A + gamma V (A identical actions)
        np.testing.assert_allclose(plan.values, [(r + np.log(n_actions)) / (1 - gamma)], rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(plan.policy, np.full((1, n_actions), 1 / n_actions), rtol=1e-6)
        np.testing.assert_allclose(pe_jit(mdp, jnp.array([r]), jnp.array([0])), [r / (1 - gamma)], rtol=1e-6)
        np.testing.assert_allclose(occ_jit(mdp, plan.policy, jnp.ones(1)), [1 / (1 - gamma)], rtol=1e-6)


@pytest.mark.parametrize("n_actions", [1, 3])
@pytest.mark.parametrize("discount", [None, 0.5])
def test_one_state_finite_horizon_closed_form(n_actions, discount):
    # V_H = 0, Q_t = r + g V_{t+1} for every action,
    # V_t = logsumexp of A equal values = r + log A + g V_{t+1},
    # so V_t = (r + log A) * sum_{k=0}^{H-t-1} g^k, i.e. (H - t)(r + log A) when g = 1.
    horizon, r = 4, 0.7
    mdp = one_state_mdp(n_actions, 0.9)
    plan = soft_jit(mdp, jnp.array([r]), horizon=horizon, discount=discount)
    g = 1.0 if discount is None else discount
    expected = [(r + np.log(n_actions)) * sum(g**k for k in range(horizon - t)) for t in range(horizon + 1)]
    assert plan.values.shape == (horizon + 1, 1)
    assert plan.policy.shape == (horizon, 1, n_actions)
    np.testing.assert_allclose(plan.values[:, 0], expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(plan.policy, 1 / n_actions, rtol=1e-6)
    np.testing.assert_allclose(occ_jit(mdp, plan.policy, jnp.array([2.0]), horizon=horizon), [2.0 * horizon])


def test_two_state_hard_vi_hand_derived():
    # State 1 absorbing: V(1) = 1 / (1 - 1/2) = 2. State 0: go gives 0 + V(1)/2 = 1, stay gives V(0)/2,
    # so V(0) = 1 (go). Q(0, go) = 1, Q(0, stay) = V(0)/2 = 0.5, Q(1, .) = 1 + 2/2 = 2.
    mdp = two_state_mdp()
    v, q = value_iteration(mdp, jnp.array([0.0, 1.0]), tol=1e-7)
    np.testing.assert_allclose(v, [1.0, 2.0], atol=1e-5)
    np.testing.assert_allclose(q, [[1.0, 0.5], [2.0, 2.0]], atol=1e-5)
    np.testing.assert_array_equal(greedy_policy(q), [0, 0])  # tie in state 1: lowest index
    np.testing.assert_allclose(policy_evaluation(mdp, jnp.array([0.0, 1.0]), jnp.array([0, 1])), [1.0, 2.0], atol=1e-6)
    # always "stay": V(0) = 0, V(1) = 2
    np.testing.assert_allclose(policy_evaluation(mdp, jnp.array([0.0, 1.0]), jnp.array([1, 1])), [0.0, 2.0], atol=1e-6)


def test_two_state_soft_vi_hand_derived():
    # State 1: V1 = (1 + log 2) / (1 - 1/2) = 2 + 2 log 2, so exp(V1 / 2) = 2e.
    # State 0: V0 = log(exp(V1 / 2) + exp(V0 / 2)). With y = exp(V0 / 2): y^2 = y + 2e,
    # y = (1 + sqrt(1 + 8e)) / 2 ~ 2.8847, V0 = 2 log y ~ 2.1188.
    # pi(stay | 0) = exp(V0 / 2 - V0) = 1 / y, pi(go | 0) = 2e / y^2 = 1 - 1 / y; pi(. | 1) = 1/2.
    with jax.enable_x64(True):
        mdp = two_state_mdp(jnp.float64)
        plan = soft_value_iteration(mdp, jnp.array([0.0, 1.0]), tol=1e-13)
        y = (1 + np.sqrt(1 + 8 * np.e)) / 2
        np.testing.assert_allclose(plan.values, [2 * np.log(y), 2 + 2 * LOG2], rtol=1e-11)
        np.testing.assert_allclose(plan.policy, [[1 - 1 / y, 1 / y], [0.5, 0.5]], rtol=1e-11)
        assert abs(2 * np.log(y) - 2.1188) < 1e-4


def test_two_state_finite_horizon_hand_derived():
    # H = 2, undiscounted. V_2 = 0. V_1 = r + log 2 = [log 2, 1 + log 2], pi_1 uniform.
    # Q_0(0, go) = 0 + V_1(1) = 1 + log 2, Q_0(0, stay) = V_1(0) = log 2, so
    # V_0(0) = log 2 + log(1 + e) and pi_0(go | 0) = e / (1 + e); V_0(1) = 1 + (1 + log 2) + log 2.
    # Occupancy from state 0 over 2 steps: d_0 = [1, 0], d_1 = [1 / (1 + e), e / (1 + e)].
    mdp = two_state_mdp()
    plan = soft_value_iteration(mdp, jnp.array([0.0, 1.0]), horizon=2)
    expected_v = [[LOG2 + np.log1p(np.e), 2 + 2 * LOG2], [LOG2, 1 + LOG2], [0.0, 0.0]]
    np.testing.assert_allclose(plan.values, expected_v, rtol=1e-6)
    pe = np.e / (1 + np.e)
    np.testing.assert_allclose(plan.policy[0], [[pe, 1 - pe], [0.5, 0.5]], rtol=1e-6)
    np.testing.assert_allclose(plan.policy[1], 0.5, rtol=1e-6)
    d = occupancy(mdp, plan.policy, jnp.array([1.0, 0.0]), horizon=2)
    np.testing.assert_allclose(d, [1 + 1 / (1 + np.e), pe], rtol=1e-6)


# ------------------------------------------------------------------------------------ planning K


@pytest.mark.parametrize("gamma", [0.3, 0.5, 0.8, 0.9, 0.95, 0.99])
def test_planning_iterations_is_the_smallest_k_with_gamma_k_below_tol(gamma):
    k = planning_iterations(gamma)
    assert gamma**k <= 1e-6 < gamma ** (k - 1)


def test_planning_iterations_values_and_validation():
    assert PLANNING_TOL == 1e-6
    assert planning_iterations(0.9) == 132  # ceil(log(1e-6) / log(0.9)) = ceil(131.1)
    assert planning_iterations(0.0) == 1
    assert planning_iterations(0.5, tol=0.25) == 2
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="discount"):
            planning_iterations(bad)


# ------------------------------------------------------------------------------------ soft backups


@pytest.mark.parametrize("keep_policies", [True, False])
@pytest.mark.parametrize("horizon", [1, 3, 12])  # unrolled (<= UNROLL_MAX_HORIZON) and scanned
def test_soft_backups_returns_stacked_values_and_policies(horizon, keep_policies):
    """``values[H, S, B]`` (``V_0..V_{H-1}``) and ``policies[H-1, S, A, B]`` (``pi_0..pi_{H-2}``, the uniform last
    one left out) as arrays on both paths; ``keep_policies=False`` gives the same values and no policies."""
    rng = np.random.default_rng(horizon)
    t = random_dense(rng, 5, 3)
    rewards = rng.normal(size=(5, 2))
    with jax.enable_x64(True):
        mdp = from_dense(t, 0.9, dtype=jnp.float64)
        values, policies = soft_backups(mdp, jnp.asarray(rewards), horizon, 0.8, keep_policies=keep_policies)
    assert isinstance(values, jax.Array) and values.shape == (horizon, 5, 2)
    for b in range(2):
        ref_v, ref_pi = np_soft_finite(t, rewards[:, b], horizon, 0.8)
        np.testing.assert_allclose(values[..., b], ref_v[:horizon], rtol=1e-12, atol=1e-12)
        if keep_policies:
            np.testing.assert_allclose(policies[..., b], ref_pi[: horizon - 1], rtol=1e-12, atol=1e-12)
    if keep_policies:
        assert isinstance(policies, jax.Array) and policies.shape == (horizon - 1, 5, 3, 2)
    else:
        assert policies is None


# ------------------------------------------------------------------------------- random MDPs, exact solves


@FAST
@given(mdp_cases())
def test_hard_vi_random(case):
    t, r, gamma, _ = case
    with jax.enable_x64(True):
        mdp = from_dense(t, gamma, dtype=jnp.float64)
        v, q = vi_jit(mdp, jnp.asarray(r), tol=1e-12)
        v, q = np.asarray(v), np.asarray(q)
        assert v.dtype == np.float64 and v.shape == r.shape and q.shape == t.shape[:2]
        q_ref = r[:, None] + gamma * t @ v
        np.testing.assert_allclose(q, q_ref, atol=1e-9)
        np.testing.assert_allclose(v, q_ref.max(axis=1), atol=1e-9)  # Bellman optimality
        np.testing.assert_allclose(v, np_policy_iteration(t, r, gamma), atol=1e-8)
        greedy = np.asarray(greedy_policy(jnp.asarray(q)))
        np.testing.assert_allclose(v, np_policy_evaluation(t, r, np.eye(t.shape[1])[greedy], gamma), atol=1e-8)
        np.testing.assert_allclose(pe_jit(mdp, jnp.asarray(r), jnp.asarray(greedy)), v, atol=1e-8)


@FAST
@given(mdp_cases())
def test_policy_evaluation_random(case):
    t, r, gamma, rng = case
    n_states, n_actions, _ = t.shape
    pi = rng.dirichlet(np.ones(n_actions), size=n_states)
    actions = rng.integers(0, n_actions, size=n_states)
    with jax.enable_x64(True):
        mdp = from_dense(t, gamma, dtype=jnp.float64)
        np.testing.assert_allclose(
            pe_jit(mdp, jnp.asarray(r), jnp.asarray(pi)),
            np_policy_evaluation(t, r, pi, gamma),
            rtol=1e-10,
            atol=1e-10,
        )
        np.testing.assert_allclose(
            pe_jit(mdp, jnp.asarray(r), jnp.asarray(actions)),
            np_policy_evaluation(t, r, np.eye(n_actions)[actions], gamma),
            rtol=1e-10,
            atol=1e-10,
        )
        np.testing.assert_allclose(policy_matrix(jnp.asarray(actions), n_actions), np.eye(n_actions)[actions])
        # discount override
        np.testing.assert_allclose(
            pe_jit(mdp, jnp.asarray(r), jnp.asarray(pi), discount=0.3),
            np_policy_evaluation(t, r, pi, 0.3),
            rtol=1e-10,
            atol=1e-10,
        )


@FAST
@given(mdp_cases())
def test_soft_vi_discounted_random(case):
    t, r, gamma, _ = case
    with jax.enable_x64(True):
        mdp = from_dense(t, gamma, dtype=jnp.float64)
        plan = soft_jit(mdp, jnp.asarray(r), tol=1e-12)
        v, pi = np.asarray(plan.values), np.asarray(plan.policy)
        q = r[:, None] + gamma * t @ v
        np.testing.assert_allclose(v, logsumexp(q, axis=1), atol=1e-9)  # soft Bellman equation
        np.testing.assert_allclose(pi, np.exp(q - v[:, None]), atol=1e-9)
        np.testing.assert_allclose(pi.sum(axis=1), 1.0, atol=1e-12)
        # V is the value of pi with the entropy bonus: (I - gamma P_pi) V = r + H(pi)
        entropy = -np.sum(pi * np.log(pi), axis=1)
        np.testing.assert_allclose(v, np_policy_evaluation(t, r + entropy, pi, gamma), atol=1e-8)
        d = np.asarray(occ_jit(mdp, plan.policy, mdp.init_dist))
        np.testing.assert_allclose(
            d, np_occupancy_discounted(t, pi, np.asarray(mdp.init_dist), gamma), rtol=1e-10, atol=1e-10
        )
        np.testing.assert_allclose(d.sum(), 1 / (1 - gamma), rtol=1e-10)


@FAST
@given(mdp_cases(), st.integers(1, 4), st.sampled_from([None, 0.8]))
def test_soft_vi_finite_random(case, horizon, discount):
    t, r, _, rng = case
    n_states = t.shape[0]
    start = 2.5 * rng.dirichlet(np.ones(n_states))  # start mass 2.5
    with jax.enable_x64(True):
        mdp = from_dense(t, 0.9, dtype=jnp.float64)
        plan = soft_jit(mdp, jnp.asarray(r), horizon=horizon, discount=discount)
        values_ref, policy_ref = np_soft_finite(t, r, horizon, 1.0 if discount is None else discount)
        np.testing.assert_allclose(plan.values, values_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(plan.policy, policy_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(plan.policy).sum(axis=2), 1.0, atol=1e-12)
        d = np.asarray(occ_jit(mdp, plan.policy, jnp.asarray(start), horizon=horizon))
        np.testing.assert_allclose(d, np_occupancy_finite(t, policy_ref, start, horizon), rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(d.sum(), 2.5 * horizon, rtol=1e-12)
        # a stationary policy is the same as repeating it at every step
        stationary = np.asarray(plan.policy)[0]
        np.testing.assert_allclose(
            occ_jit(mdp, jnp.asarray(stationary), jnp.asarray(start), horizon=horizon),
            np_occupancy_finite(t, np.broadcast_to(stationary, (horizon, *stationary.shape)), start, horizon),
            rtol=1e-11,
            atol=1e-12,
        )


@FAST
@given(mdp_cases())
def test_occupancy_random_policy(case):
    t, _, gamma, rng = case
    n_states, n_actions, _ = t.shape
    horizon = 3
    pi_t = rng.dirichlet(np.ones(n_actions), size=(horizon, n_states))
    start = rng.dirichlet(np.ones(n_states))
    with jax.enable_x64(True):
        mdp = from_dense(t, gamma, dtype=jnp.float64)
        finite = occ_jit(mdp, jnp.asarray(pi_t), jnp.asarray(start), horizon=horizon)
        np.testing.assert_allclose(finite, np_occupancy_finite(t, pi_t, start, horizon), rtol=1e-11, atol=1e-12)
        disc = np.asarray(occ_jit(mdp, jnp.asarray(pi_t[0]), jnp.asarray(start)))
        np.testing.assert_allclose(disc, np_occupancy_discounted(t, pi_t[0], start, gamma), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(disc.sum(), 1 / (1 - gamma), rtol=1e-10)
        np.testing.assert_allclose(
            occ_jit(mdp, jnp.asarray(pi_t[0]), jnp.asarray(start), discount=0.2),
            np_occupancy_discounted(t, pi_t[0], start, 0.2),
            rtol=1e-10,
            atol=1e-12,
        )


def test_float32_default_dtype():
    rng = np.random.default_rng(3)
    t = random_dense(rng, 5, 3)
    r = rng.normal(size=5)
    mdp = from_dense(t, 0.9)
    assert mdp.probs.dtype == jnp.float32
    v, _ = vi_jit(mdp, jnp.asarray(r, jnp.float32))
    assert v.dtype == jnp.float32
    np.testing.assert_allclose(v, np_policy_iteration(t, r, 0.9), atol=1e-4)
    plan = soft_jit(mdp, jnp.asarray(r, jnp.float32), horizon=5)
    np.testing.assert_allclose(plan.values, np_soft_finite(t, r, 5)[0], rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------ sparse vs dense


def _assert_same_plans(sparse, dense, t, r, rng):
    """VI, soft VI (finite + discounted), occupancy and policy evaluation agree on two encodings of ``t``."""
    n_states, n_actions, _ = t.shape
    gamma = sparse.discount
    np.testing.assert_allclose(dense_transitions(sparse), t, atol=1e-12)
    np.testing.assert_allclose(dense_transitions(dense), t, atol=1e-12)
    r = jnp.asarray(r)
    for a, b in zip(vi_jit(sparse, r, tol=1e-12), vi_jit(dense, r, tol=1e-12), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)
    soft_s, soft_d = soft_jit(sparse, r, tol=1e-12), soft_jit(dense, r, tol=1e-12)
    np.testing.assert_allclose(soft_s.values, soft_d.values, atol=1e-9)
    np.testing.assert_allclose(soft_s.policy, soft_d.policy, atol=1e-9)
    fin_s, fin_d = soft_jit(sparse, r, horizon=3), soft_jit(dense, r, horizon=3)
    np.testing.assert_allclose(fin_s.values, fin_d.values, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fin_s.policy, fin_d.policy, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fin_s.values, np_soft_finite(t, np.asarray(r), 3)[0], rtol=1e-12, atol=1e-12)
    start = jnp.asarray(rng.dirichlet(np.ones(n_states)))
    np.testing.assert_allclose(
        occ_jit(sparse, fin_s.policy, start, horizon=3),
        occ_jit(dense, fin_s.policy, start, horizon=3),
        rtol=1e-12,
        atol=1e-12,
    )
    np.testing.assert_allclose(
        occ_jit(sparse, soft_s.policy, start), occ_jit(dense, soft_s.policy, start), rtol=1e-10, atol=1e-12
    )
    pi = jnp.asarray(rng.dirichlet(np.ones(n_actions), size=n_states))
    np.testing.assert_allclose(pe_jit(sparse, r, pi), pe_jit(dense, r, pi), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(
        pe_jit(sparse, r, pi), np_policy_evaluation(t, np.asarray(r), pi, gamma), rtol=1e-10, atol=1e-10
    )


@FAST
@given(mdp_cases())
def test_sparse_with_duplicates_matches_dense(case):
    t, r, gamma, rng = case
    succ, probs = sparse_with_duplicates(rng, t)
    np.testing.assert_allclose(dense_from_sparse(succ, probs), t, atol=1e-15)
    with jax.enable_x64(True):
        sparse = make_mdp(succ, probs, gamma, dtype=jnp.float64)
        dense = from_dense(t, gamma, dtype=jnp.float64)
        _assert_same_plans(sparse, dense, t, r, rng)


@pytest.mark.parametrize("wind_mode", ["uniform", "others"])
@pytest.mark.parametrize("wind", [0.0, 0.3])
def test_grid_transitions_sparse_matches_dense(wind_mode, wind):
    succ, probs = grid_transitions(3, wind=wind, wind_mode=wind_mode)  # walls repeat successors
    t = dense_from_sparse(succ, probs)
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        sparse = make_mdp(succ, probs, 0.9, dtype=jnp.float64)
        dense = from_dense(t, 0.9, dtype=jnp.float64)
        _assert_same_plans(sparse, dense, t, rng.normal(size=9), rng)


def test_objectworld_mdp_matches_dense():
    world = objectworld_from_objects([(0, 0, 1, 0), (2, 2, 1, 1)], preset="levine", grid_size=4)
    t = dense_transitions(world.mdp)
    np.testing.assert_allclose(t.sum(axis=2), 1.0, atol=1e-6)
    dense = from_dense(t, world.mdp.discount)
    r = world.true_reward
    v_s, q_s = vi_jit(world.mdp, r)
    v_d, q_d = vi_jit(dense, r)
    np.testing.assert_allclose(v_s, v_d, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(q_s, q_d, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(v_s, np_policy_iteration(t, np.asarray(r, np.float64), 0.9), rtol=1e-4, atol=1e-3)
    fin_s = soft_jit(world.mdp, r, horizon=6)
    np.testing.assert_allclose(fin_s.values, soft_jit(dense, r, horizon=6).values, rtol=1e-5, atol=1e-5)
    occ = occ_jit(world.mdp, fin_s.policy, world.mdp.init_dist, horizon=6)
    np.testing.assert_allclose(occ, occ_jit(dense, fin_s.policy, dense.init_dist, horizon=6), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.sum(occ), 6.0, rtol=1e-5)


# ------------------------------------------------------------------------------------ batching


@pytest.fixture(scope="module")
def batch_case():
    succ, probs = grid_transitions(3, wind=0.3, wind_mode="uniform")
    rng = np.random.default_rng(11)
    return succ, probs, rng.normal(size=(9, 3)), rng


def test_batched_matches_columns(batch_case):
    succ, probs, rewards, rng = batch_case
    n_batch = rewards.shape[1]
    starts = rng.dirichlet(np.ones(9), size=n_batch).T  # [S, B]
    close = np.testing.assert_allclose
    with jax.enable_x64(True):
        mdp = make_mdp(succ, probs, 0.9, dtype=jnp.float64)
        r = jnp.asarray(rewards)
        v, q = vi_jit(mdp, r, tol=1e-12)
        soft = soft_jit(mdp, r, tol=1e-12)
        fin = soft_jit(mdp, r, horizon=4)
        assert v.shape == (9, n_batch) and q.shape == (9, 5, n_batch)
        assert soft.values.shape == (9, n_batch) and soft.policy.shape == (9, 5, n_batch)
        assert fin.values.shape == (5, 9, n_batch) and fin.policy.shape == (4, 9, 5, n_batch)
        occ_fin = occ_jit(mdp, fin.policy, jnp.asarray(starts), horizon=4)
        occ_disc = occ_jit(mdp, soft.policy, jnp.asarray(starts))
        pe_shared = pe_jit(mdp, r[:, 0], soft.policy)  # one reward [S] shared by a batch of policies
        pe_batch = pe_jit(mdp, r, soft.policy)
        pe_actions = pe_jit(mdp, r, greedy_policy(q))  # [S, B] integer actions
        v, q, occ_fin, occ_disc, pe_shared, pe_batch, pe_actions = map(
            np.asarray, (v, q, occ_fin, occ_disc, pe_shared, pe_batch, pe_actions)
        )
        for b in range(n_batch):
            r_b, start_b = jnp.asarray(rewards[:, b]), jnp.asarray(starts[:, b])
            v_b, q_b = vi_jit(mdp, r_b, tol=1e-12)
            close(v[:, b], v_b, atol=1e-9)
            close(q[..., b], q_b, atol=1e-9)
            soft_b = soft_jit(mdp, r_b, tol=1e-12)
            close(np.asarray(soft.values)[:, b], soft_b.values, atol=1e-9)
            close(np.asarray(soft.policy)[..., b], soft_b.policy, atol=1e-9)
            fin_b = soft_jit(mdp, r_b, horizon=4)
            close(np.asarray(fin.values)[..., b], fin_b.values, rtol=1e-12, atol=1e-12)
            close(np.asarray(fin.policy)[..., b], fin_b.policy, rtol=1e-12, atol=1e-12)
            close(occ_fin[:, b], occ_jit(mdp, fin_b.policy, start_b, horizon=4), rtol=1e-12, atol=1e-12)
            close(occ_disc[:, b], occ_jit(mdp, soft_b.policy, start_b), rtol=1e-9, atol=1e-12)
            close(pe_shared[:, b], pe_jit(mdp, r[:, 0], soft_b.policy), rtol=1e-10, atol=1e-10)
            close(pe_batch[:, b], pe_jit(mdp, r_b, soft_b.policy), rtol=1e-10, atol=1e-10)
            close(pe_actions[:, b], v[:, b], atol=1e-8)  # the greedy policy's value is V*


def test_batched_starts_share_one_policy(batch_case):
    # Regression: with a stationary [S, A] policy and a batch of starts [S, B], the finite-horizon branch
    # broadcast [S, 1, B] * [S, A] (an error, or garbage when S == A == B); the discounted branch handled it.
    succ, probs, rewards, rng = batch_case
    starts = rng.dirichlet(np.ones(9), size=4).T  # [S, B=4]
    t = dense_from_sparse(succ, probs)
    with jax.enable_x64(True):
        mdp = make_mdp(succ, probs, 0.9, dtype=jnp.float64)
        pi = np.asarray(soft_jit(mdp, jnp.asarray(rewards[:, 0])).policy)  # [S, A]
        for horizon in (None, 3):
            batched = np.asarray(occ_jit(mdp, jnp.asarray(pi), jnp.asarray(starts), horizon=horizon))
            assert batched.shape == (9, 4)
            for b in range(4):
                if horizon is None:
                    ref = np_occupancy_discounted(t, pi, starts[:, b], 0.9)
                else:
                    ref = np_occupancy_finite(t, np.broadcast_to(pi, (horizon, 9, 5)), starts[:, b], horizon)
                np.testing.assert_allclose(batched[:, b], ref, rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------------------------ differentiability


def test_grad_finite_horizon_soft_vi_matches_finite_differences():
    rng = np.random.default_rng(5)
    t = random_dense(rng, 4, 3)
    r0 = rng.normal(size=4)
    horizon = 5
    with jax.enable_x64(True):
        mdp = from_dense(t, 0.9, dtype=jnp.float64)

        def objective(r):
            return soft_value_iteration(mdp, r, horizon=horizon).values[0].sum()

        grad = np.asarray(jax.grad(objective)(jnp.asarray(r0)))
        eps = 1e-6
        fd = np.array(
            [
                (objective(jnp.asarray(r0 + eps * e)) - objective(jnp.asarray(r0 - eps * e))) / (2 * eps)
                for e in np.eye(4)
            ]
        )
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)
        # MaxEnt identity: d sum_s V_0(s) / dr = visitation counts from a unit start mass in every state
        policy = soft_value_iteration(mdp, jnp.asarray(r0), horizon=horizon).policy
        np.testing.assert_allclose(grad, occupancy(mdp, policy, jnp.ones(4), horizon=horizon), rtol=1e-10)


def test_grad_discounted_with_n_iter():
    rng = np.random.default_rng(6)
    t = random_dense(rng, 4, 3)
    r0 = rng.normal(size=4)
    gamma = 0.5
    with jax.enable_x64(True):
        mdp = from_dense(t, gamma, dtype=jnp.float64)
        grad_hard = np.asarray(jax.grad(lambda r: value_iteration(mdp, r, n_iter=100)[0].sum())(jnp.asarray(r0)))
        assert np.all(np.isfinite(grad_hard))
        # VI is piecewise linear in r: the gradient is the discounted occupancy of the greedy policy
        _, q = value_iteration(mdp, jnp.asarray(r0), tol=1e-13)
        greedy = np.eye(3)[np.asarray(greedy_policy(q))]
        np.testing.assert_allclose(grad_hard, np_occupancy_discounted(t, greedy, np.ones(4), gamma), rtol=1e-8)

        grad_soft = jax.grad(lambda r: soft_value_iteration(mdp, r, n_iter=100).values.sum())(jnp.asarray(r0))
        pi = np.asarray(soft_value_iteration(mdp, jnp.asarray(r0), tol=1e-13).policy)
        np.testing.assert_allclose(grad_soft, np_occupancy_discounted(t, pi, np.ones(4), gamma), rtol=1e-8)
        # without n_iter the while_loop fixed point is forward-differentiable
        _, tangent = jax.jvp(lambda r: value_iteration(mdp, r, tol=1e-13)[0], (jnp.asarray(r0),), (jnp.ones(4),))
        np.testing.assert_allclose(tangent, np_policy_evaluation(t, np.ones(4), greedy, gamma), rtol=1e-8)


# ------------------------------------------------------------------------------------ bad inputs


def _ok_sparse():
    return np.array([[[0, 1]], [[1, 0]]]), np.array([[[0.5, 0.5]], [[1.0, 0.0]]])


@pytest.mark.parametrize(
    ("succ", "probs", "discount", "match"),
    [
        (np.zeros((2, 2), int), np.ones((2, 2)), 0.9, r"successors must have shape \[S, A, K\]"),
        (_ok_sparse()[0], np.ones((2, 1, 3)) / 3, 0.9, r"probs shape .* does not match successors shape"),
        (_ok_sparse()[0].astype(float), _ok_sparse()[1], 0.9, r"successors must be integers"),
        (np.zeros((2, 0, 1), int), np.zeros((2, 0, 1)), 0.9, r"must be non-empty"),
        (_ok_sparse()[0], np.array([[[0.5, 0.4]], [[1.0, 0.0]]]), 0.9, r"must sum to 1 .*s=0, a=0"),
        (_ok_sparse()[0], np.array([[[1.5, -0.5]], [[1.0, 0.0]]]), 0.9, r"must be non-negative"),
        (_ok_sparse()[0], np.array([[[np.nan, 0.5]], [[1.0, 0.0]]]), 0.9, r"NaN or inf"),
        (
            np.array([[[0, 2]], [[1, 0]]]),
            _ok_sparse()[1],
            0.9,
            r"successor state indices must be in \[0, 2\)",
        ),
        (
            np.array([[[0, -1]], [[1, 0]]]),
            _ok_sparse()[1],
            0.9,
            r"successor state indices must be in \[0, 2\)",
        ),
        (*_ok_sparse(), 1.0, r"discount must be in \[0, 1\)"),
        (*_ok_sparse(), -0.1, r"discount must be in \[0, 1\)"),
        (*_ok_sparse(), float("nan"), r"discount must be in \[0, 1\)"),
        (*_ok_sparse(), "high", r"discount must be a number"),
    ],
)
def test_make_mdp_rejects(succ, probs, discount, match):
    with pytest.raises(ValueError, match=match):
        make_mdp(succ, probs, discount)


@pytest.mark.parametrize(
    ("init", "match"),
    [(np.ones(3) / 3, r"init_dist must have shape \(2,\)"), ([0.7, 0.7], r"init_dist must be a probability")],
)
def test_make_mdp_rejects_init_dist(init, match):
    with pytest.raises(ValueError, match=match):
        make_mdp(*_ok_sparse(), 0.9, init)


@pytest.mark.parametrize(
    ("dense", "discount", "match"),
    [
        (np.ones((2, 1, 3)) / 3, 0.9, r"dense transitions must have shape \[S, A, S\]"),
        (np.ones((2, 2)) / 2, 0.9, r"dense transitions must have shape \[S, A, S\]"),
        (np.array([[[0.5, 0.4]], [[0.0, 1.0]]]), 0.9, r"must sum to 1"),
        (np.array([[[1.5, -0.5]], [[0.0, 1.0]]]), 0.9, r"must be non-negative"),
        (np.array([[[np.nan, 1.0]], [[0.0, 1.0]]]), 0.9, r"NaN or inf"),
        (np.array([[[0.5, 0.5]], [[0.0, 1.0]]]), 1.0, r"discount must be in \[0, 1\)"),
        (np.array([[[0.5, 0.5]], [[0.0, 1.0]]]), -0.1, r"discount must be in \[0, 1\)"),
    ],
)
def test_from_dense_rejects(dense, discount, match):
    with pytest.raises(ValueError, match=match):
        from_dense(dense, discount)


def test_planning_rejects_bad_reward():
    mdp = make_mdp(*_ok_sparse(), 0.9)
    for bad in (jnp.zeros(3), jnp.zeros((3, 2))):
        with pytest.raises(ValueError, match=r"reward has 3 states, the MDP has 2"):
            value_iteration(mdp, bad)
        with pytest.raises(ValueError, match=r"reward has 3 states, the MDP has 2"):
            soft_value_iteration(mdp, bad)
        with pytest.raises(ValueError, match=r"reward has 3 states, the MDP has 2"):
            soft_value_iteration(mdp, bad, horizon=2)
        with pytest.raises(ValueError, match=r"reward has 3 states, the MDP has 2"):
            policy_evaluation(mdp, bad, jnp.array([0, 0]))
    with pytest.raises(ValueError, match=r"reward must have shape \[S\] or \[S, B\]"):
        value_iteration(mdp, jnp.zeros((2, 1, 1)))
    with pytest.raises(ValueError, match=r"horizon must be >= 1, got 0"):
        soft_value_iteration(mdp, jnp.zeros(2), horizon=0)


@pytest.mark.parametrize(
    ("states", "actions", "mask", "match"),
    [
        (np.zeros((0, 3), int), np.zeros((0, 3), int), None, r"demos must be non-empty"),
        (np.zeros((2, 0), int), np.zeros((2, 0), int), None, r"demos must be non-empty"),
        (np.zeros((2, 3), int), np.zeros((2, 2), int), None, r"actions shape .* does not match states shape"),
        (np.zeros((2, 3)), np.zeros((2, 3), int), None, r"must be integers"),
        (
            np.zeros((2, 3), int),
            np.zeros((2, 3), int),
            np.ones((2, 2), bool),
            r"mask shape .* does not match",
        ),
        (np.zeros((2, 3), int), np.zeros((2, 3), int), [[1, 1, 0], [0, 0, 0]], r"demo 1 is empty"),
        (np.zeros((2, 3), int), np.zeros((2, 3), int), [[1, 0, 1], [1, 1, 1]], r"mask must be a prefix"),
        ([[0, 1, 4]], [[0, 1, 1]], None, r"demo state indices must be in \[0, 4\)"),
        ([[0, -1, 2]], [[0, 1, 1]], None, r"demo state indices must be in \[0, 4\)"),
        ([[0, 1, 2]], [[0, 2, 1]], None, r"demo action indices must be in \[0, 2\)"),
        ([[0, 1, 2]], [[0, -1, 1]], None, r"demo action indices must be in \[0, 2\)"),
    ],
)
def test_make_demos_rejects(states, actions, mask, match):
    with pytest.raises(ValueError, match=match):
        make_demos(states, actions, mask, n_states=4, n_actions=2)


def test_make_demos_ignores_padding():
    # out-of-range values in the padding are fine (and zeroed); the valid prefix is checked
    demos = make_demos(
        [[0, 3, 99], [1, 2, 3]], [[1, 0, -5], [0, 1, 1]], [[1, 1, 0], [1, 1, 1]], n_states=4, n_actions=2
    )
    np.testing.assert_array_equal(demos.states, [[0, 3, 0], [1, 2, 3]])
    np.testing.assert_array_equal(demos.actions, [[1, 0, 0], [0, 1, 1]])
    np.testing.assert_array_equal(demos.lengths, [2, 3])


@pytest.mark.parametrize("written_out", [True, False])
@pytest.mark.parametrize(
    "n_states, n_actions, hub",
    [
        (6, 3, False),  # few actions and predecessors: the written-out sums when the arrays are large
        (7, 20, False),  # more actions than UNROLL_MAX_FANIN: the einsum over actions
        (24, 2, True),  # every state leads to state 0: more predecessors than UNROLL_MAX_FANIN, the padded gather
    ],
)
def test_propagate_matches_dense_on_every_path(n_states, n_actions, hub, written_out, monkeypatch):
    from psirl import planning

    # the written-out sums are chosen for S x B >= WRITTEN_OUT_MIN_ELEMENTS: a threshold of 0 selects them here
    monkeypatch.setattr(planning, "WRITTEN_OUT_MIN_ELEMENTS", 0 if written_out else planning.WRITTEN_OUT_MIN_ELEMENTS)
    rng = np.random.default_rng(n_states * 100 + n_actions)
    t = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    t[t < 0.1] = 0.0
    if hub:
        t[:, :, 0] += 0.5
    t /= t.sum(axis=2, keepdims=True)
    mass = rng.random((n_states, n_actions, 3))
    with jax.enable_x64(True):
        mdp = from_dense(t, 0.9, dtype=jnp.float64)
        assert (n_actions > planning.UNROLL_MAX_FANIN) == (n_actions == 20)
        assert (mdp.predecessors.shape[1] > planning.UNROLL_MAX_FANIN) == hub
        n_pairs = mdp.union_probs.shape[0] * mdp.union_probs.shape[2]
        if n_actions < 20:  # in-degrees differ, so padded predecessor slots exist (the masked reads are tested)
            assert len(set(np.sum(np.asarray(mdp.predecessors) < n_pairs, axis=1))) > 1
        got = np.asarray(planning.propagate(mdp, jnp.asarray(mass)))
    np.testing.assert_allclose(got, np.einsum("sab,sap->pb", mass, t), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got.sum(axis=0), mass.sum(axis=(0, 1)), rtol=1e-12)  # mass is conserved


@pytest.mark.parametrize("written_out", [True, False])
@pytest.mark.parametrize("n_states, n_actions", [(6, 3), (7, 20)])  # 20 actions: past UNROLL_MAX_FANIN, einsum
def test_soft_backup_values_matches_dense(n_states, n_actions, written_out, monkeypatch):
    """One values-only soft backup, written out or not, against the dense float64 ``logsumexp_a (r + T V')``."""
    from psirl import planning

    monkeypatch.setattr(planning, "WRITTEN_OUT_MIN_ELEMENTS", 0 if written_out else planning.WRITTEN_OUT_MIN_ELEMENTS)
    rng = np.random.default_rng(n_states * 10 + n_actions)
    t = np.zeros((n_states, n_actions, n_states))
    for state in range(n_states):  # 2 or 3 successors per state: union rows of unequal width, some padded
        near = rng.choice(n_states, size=2 + state % 2, replace=False)
        t[state][:, near] = rng.dirichlet(np.ones(len(near)), size=n_actions)
    reward = rng.normal(size=(n_states, 3)) * 5.0
    v_next = rng.normal(size=(n_states, 3)) * 50.0  # large values: the max shift must keep exp finite
    with jax.enable_x64(True):
        mdp = from_dense(t, 0.9, dtype=jnp.float64)
        assert mdp.union_probs.shape[2] == 3  # a sparse table; states with 2 successors have a padded slot
        args = mdp, jnp.asarray(reward), jnp.asarray(v_next), 0.7
        got = np.asarray(planning.soft_backup_values(*args))
        # the written-out form has no dot: it is the path under test when chosen (a new lambda per trace:
        # make_jaxpr caches traces by function and shapes, and the choice reads a patched module constant)
        uses_dot = "dot_general" in str(jax.make_jaxpr(lambda *a: planning.soft_backup_values(*a))(*args))
        assert uses_dot == (not written_out or n_actions > planning.UNROLL_MAX_FANIN)
        with pytest.raises(ValueError, match=r"must both have shape \[S, B\]"):
            planning.soft_backup_values(mdp, jnp.asarray(reward[:, 0]), jnp.asarray(v_next[:, 0]))
    q = reward[:, None, :] + 0.7 * np.einsum("sap,pb->sab", t, v_next)
    np.testing.assert_allclose(got, logsumexp(q, axis=1), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("horizon", [5, 12])  # unrolled and scanned gradient
def test_written_out_first_stage_matches_einsum(horizon, monkeypatch):
    """The maxent gradient through the written-out sums and backups equals the einsum path's (float64, an
    objectworld); at length 5 (unrolled) also with the policies recomputed (KEEP_POLICIES_MAX_STATES 0)."""
    from psirl import likelihood, planning
    from psirl.envs import objectworld
    from psirl.likelihood import maxent_reward_gradient

    with jax.enable_x64(True):
        world = objectworld(jax.random.key(0), grid_size=6, n_objects=6)
        mdp = world.mdp._replace(**{k: getattr(world.mdp, k).astype(jnp.float64) for k in ("probs", "union_probs")})
        reward = jax.random.normal(jax.random.key(1), (36, 4), dtype=jnp.float64)
        starts = jnp.zeros((horizon, 36, 4), jnp.float64).at[0, 3].set(1.0).at[4, 20].set(2.0)
        empirical = jnp.ones((36, 4), jnp.float64)
        results = []
        for threshold, keep in ((planning.WRITTEN_OUT_MIN_ELEMENTS, 10**9), (0, 10**9), (0, 0)):
            monkeypatch.setattr(planning, "WRITTEN_OUT_MIN_ELEMENTS", threshold)
            monkeypatch.setattr(likelihood, "KEEP_POLICIES_MAX_STATES", keep)
            results.append(maxent_reward_gradient(mdp, reward, empirical, starts))
    for other in results[1:]:
        for a, b in zip(results[0], other, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_unwritten_unrolled_gradient_keeps_its_policies(monkeypatch):
    """Above KEEP_POLICIES_MAX_STATES the unrolled gradient recomputes its policies only when its backups are
    written out: a single reward (MaxEnt) keeps them, so its program computes no exponentials twice."""
    from psirl import likelihood, planning
    from psirl.envs import objectworld

    world = objectworld(jax.random.key(0), grid_size=6, n_objects=6)
    horizon = 5
    starts = jnp.zeros((horizon, 36, 1)).at[0, 3].set(1.0)

    def n_exps(keep_max_states):
        monkeypatch.setattr(likelihood, "KEEP_POLICIES_MAX_STATES", keep_max_states)
        args = world.mdp, jnp.ones((36, 1)), jnp.ones((36, 1)), starts
        jaxpr = jax.make_jaxpr(lambda *a: likelihood.maxent_reward_gradient(*a))(*args)  # uncached: a new lambda
        return str(jaxpr).count("= exp ")

    kept = n_exps(10**9)
    assert kept == horizon - 1  # one [S, A, B] exponential per backup, reused by the forward pass
    assert n_exps(0) == kept  # not written out (36 x 1 entries): still kept
    monkeypatch.setattr(planning, "WRITTEN_OUT_MIN_ELEMENTS", 0)
    # written out: A exponentials per values-only backup, then one per recomputed policy
    assert n_exps(0) == (horizon - 1) * (world.mdp.n_actions + 1)
