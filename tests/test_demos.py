"""Tests for psirl.demos: expert policies and demonstration sampling.

References: a NumPy value iteration on the dense ``T[s, a, s']`` (float64) for the experts; the dense
dynamics for trajectory validity; multinomial standard errors for the sampling frequencies.

Monte Carlo tolerance: given the visits to a state, the actions drawn there are i.i.d. from ``pi(.|s)``
(the policy is stationary and Markov), and given the visits to ``(s, a)`` the next states are i.i.d. from
``T[s, a, .]``, so each count is Binomial(n, p) and we allow 5 standard errors ``5 sqrt(n p (1 - p))``. With
about 200 (s, a) or (s, a, s') cells per check, a correct sampler fails with probability < 1e-4 (and the
keys are fixed, so a pass is reproducible). Each check has a negative control that it must reject.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psirl.demos import (
    boltzmann_policy,
    expert_policy,
    noisy_policy,
    optimal_policy,
    sample_demos,
)
from psirl.envs import gridworld, objectworld
from psirl.mdp import dense_transitions, from_dense

Z_MAX = 5.0  # standard errors allowed (see module docstring)
MIN_VISITS = 50  # only cells with this many draws are checked (the normal approximation is good there)
# sampling compiles once per (MDP, n, length): tests share these shapes
SMALL = dict(n=40, length=8)
LARGE = dict(n=2000, length=10)


@pytest.fixture(scope="module")
def worlds(random_dense):
    """``(mdp, reward)`` of a deterministic gridworld, a windy objectworld and a random sparse MDP."""
    gw = gridworld(4, goal=(3, 3), wind=0.0)
    ow = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    dense = from_dense(random_dense(0), 0.9)
    r_dense = jax.random.normal(jax.random.key(1), (dense.n_states,))
    return {
        "gridworld": (gw.mdp, gw.true_reward),
        "objectworld": (ow.mdp, ow.true_reward),
        "dense": (dense, r_dense),
    }


WORLDS = ["gridworld", "objectworld", "dense"]


def np_q_star(mdp, reward, n_iter: int = 1000) -> np.ndarray:
    """Optimal ``Q*[s, a]`` by float64 value iteration on the dense dynamics (error ~ 0.9**1000)."""
    t = dense_transitions(mdp)
    r = np.asarray(reward, np.float64)
    v = np.zeros(t.shape[0])
    for _ in range(n_iter):
        q = r[:, None] + mdp.discount * t @ v
        v = q.max(axis=1)
    return q


def valid_steps(mdp, demos) -> np.ndarray:
    """``ok[n, t]``: the transition ``s_t -> s_{t+1}`` under ``a_t`` has positive probability."""
    t = dense_transitions(mdp)
    s, a = np.asarray(demos.states), np.asarray(demos.actions)
    return t[s[:, :-1], a[:, :-1], s[:, 1:]] > 0


def max_z(counts: np.ndarray, totals: np.ndarray, probs: np.ndarray) -> float:
    """Largest ``|count - n p| / sqrt(n p (1 - p))`` over cells with ``n >= MIN_VISITS``.

    ``counts[..., k]`` are multinomial counts over the last axis with ``totals[...]`` draws and cell
    probabilities ``probs[..., k]``. A cell with ``p`` in {0, 1} must match exactly (else ``inf``).
    """
    n = np.broadcast_to(totals[..., None], counts.shape)
    keep = n >= MIN_VISITS
    expected = n * probs
    var = n * probs * (1.0 - probs)
    exact = keep & (var < 1e-9 * np.maximum(n, 1))
    if np.any(np.abs(counts - expected)[exact] > 1e-6 * n[exact] + 0.5):
        return float("inf")
    z = np.abs(counts - expected)[keep & ~exact] / np.sqrt(var[keep & ~exact])
    return float(z.max(initial=0.0))


def action_counts(demos, n_states: int, n_actions: int) -> np.ndarray:
    s, a = np.asarray(demos.states).ravel(), np.asarray(demos.actions).ravel()
    return np.bincount(s * n_actions + a, minlength=n_states * n_actions).reshape(n_states, n_actions)


def transition_counts(demos, n_states: int, n_actions: int) -> np.ndarray:
    s, a = np.asarray(demos.states), np.asarray(demos.actions)
    flat = (s[:, :-1] * n_actions + a[:, :-1]) * n_states + s[:, 1:]
    return np.bincount(flat.ravel(), minlength=n_states * n_actions * n_states).reshape(n_states, n_actions, n_states)


# ---------------------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("name", WORLDS)
def test_sampled_demos_are_valid_trajectories(worlds, name):
    mdp, _ = worlds[name]
    uniform = jnp.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)
    demos = sample_demos(jax.random.key(2), mdp, uniform, **SMALL)
    assert demos.states.shape == demos.actions.shape == demos.mask.shape == (40, 8)
    assert demos.states.dtype == demos.actions.dtype == jnp.int32
    assert bool(demos.mask.all())
    s, a = np.asarray(demos.states), np.asarray(demos.actions)
    assert s.min() >= 0 and s.max() < mdp.n_states and a.min() >= 0 and a.max() < mdp.n_actions
    assert valid_steps(mdp, demos).all()
    # negative control: the check rejects a demo whose states were shuffled (the dense MDP has zeros in T)
    if name == "dense":
        broken = demos._replace(states=demos.states.at[0].set(demos.states[0, ::-1]))
        broken = broken._replace(states=broken.states.at[1].set((broken.states[1] + 1) % mdp.n_states))
        assert not valid_steps(mdp, broken).all()


@pytest.mark.parametrize("name", WORLDS)
def test_optimal_expert_takes_optimal_actions(worlds, name):
    mdp, reward = worlds[name]
    pol = np.asarray(optimal_policy(mdp, reward))
    assert set(np.unique(pol)) == {0.0, 1.0} and (pol.sum(axis=1) == 1).all()  # one-hot
    greedy = pol.argmax(axis=1)
    # the policy's action is optimal under an independent float64 Q* (ties, e.g. at walls, are allowed)
    q = np_q_star(mdp, reward)
    assert (q[np.arange(mdp.n_states), greedy] >= q.max(axis=1) - 1e-4).all()
    demos = sample_demos(jax.random.key(3), mdp, pol, **SMALL)
    s, a = np.asarray(demos.states), np.asarray(demos.actions)
    np.testing.assert_array_equal(a, greedy[s])
    assert valid_steps(mdp, demos).all()
    if name == "gridworld":  # deterministic dynamics: the next state is the action's outcome
        t = dense_transitions(mdp)
        np.testing.assert_array_equal(s[:, 1:], t[s[:, :-1], a[:, :-1]].argmax(axis=-1))


def test_same_key_same_demos_different_key_different(worlds):
    mdp, reward = worlds["objectworld"]
    pol = boltzmann_policy(mdp, reward)
    a = sample_demos(jax.random.key(4), mdp, pol, **SMALL)
    b = sample_demos(jax.random.key(4), mdp, pol, **SMALL)
    c = sample_demos(jax.random.key(5), mdp, pol, **SMALL)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.states), np.asarray(c.states))
    assert not np.array_equal(np.asarray(a.actions), np.asarray(c.actions))


@pytest.fixture(scope="module")
def boltzmann_sample(worlds):
    """2000 demos of length 10 from a temperature-1 Boltzmann expert on the 5x5 objectworld."""
    mdp, reward = worlds["objectworld"]
    pol = boltzmann_policy(mdp, reward, temperature=1.0)
    demos = sample_demos(jax.random.key(6), mdp, pol, **LARGE)
    return mdp, reward, np.asarray(pol, np.float64), demos


def test_action_frequencies_match_the_boltzmann_policy(boltzmann_sample):
    mdp, reward, pol, demos = boltzmann_sample
    counts = action_counts(demos, mdp.n_states, mdp.n_actions)
    visits = counts.sum(axis=1)
    assert (visits >= MIN_VISITS).sum() >= 20  # most states are checked
    assert max_z(counts, visits, pol) < Z_MAX
    # negative control: a hotter expert's policy (temperature 2) is rejected by the same check
    hotter = np.asarray(boltzmann_policy(mdp, reward, temperature=2.0), np.float64)
    assert max_z(counts, visits, hotter) > Z_MAX


def test_transition_frequencies_match_the_dynamics(boltzmann_sample):
    mdp, _, _, demos = boltzmann_sample
    counts = transition_counts(demos, mdp.n_states, mdp.n_actions)
    t = dense_transitions(mdp)  # wall outcomes are merged: duplicated successors add up
    assert max_z(counts, counts.sum(axis=2), t) < Z_MAX
    # negative control: the same grid with wind 0.1 instead of 0.3 is rejected
    other = dense_transitions(objectworld(jax.random.key(0), grid_size=5, n_objects=6, wind=0.1).mdp)
    assert max_z(counts, counts.sum(axis=2), other) > Z_MAX


def test_start_distribution_is_respected(worlds, boltzmann_sample):
    mdp, reward, pol, uniform_start = boltzmann_sample
    point = np.zeros(mdp.n_states)
    point[7] = 1.0
    demos = sample_demos(jax.random.key(7), mdp, pol, start_dist=point, **SMALL)
    assert (np.asarray(demos.states[:, 0]) == 7).all()
    # a two-state start, and the default (uniform init_dist): start frequencies within 5 s.e.
    two = np.zeros(mdp.n_states)
    two[[3, 20]] = [0.3, 0.7]
    n = LARGE["n"]
    two_start = sample_demos(jax.random.key(8), mdp, pol, start_dist=two, **LARGE)
    for demos, probs in ((two_start, two), (uniform_start, np.asarray(mdp.init_dist, np.float64))):
        counts = np.bincount(np.asarray(demos.states[:, 0]), minlength=mdp.n_states)
        assert max_z(counts[None], np.array([n]), probs[None]) < Z_MAX
    # negative control: the uniform starts are not from the two-state distribution
    counts = np.bincount(np.asarray(uniform_start.states[:, 0]), minlength=mdp.n_states)
    assert max_z(counts[None], np.array([n]), two[None]) > Z_MAX


# ---------------------------------------------------------------------------------------- policies


def test_boltzmann_policy_rows_and_temperature_limits(worlds):
    mdp, _ = worlds["objectworld"]
    reward = jax.random.normal(jax.random.key(10), (mdp.n_states,))  # a reward with few exact ties
    q = np_q_star(mdp, reward)
    best = q >= q.max(axis=1, keepdims=True) - 1e-5  # optimal set (exact ties at walls included)
    # smallest gap between an optimal and a non-optimal action; the temperatures below go well under it
    gap = np.where(best, np.inf, q.max(axis=1, keepdims=True) - q).min()
    assert gap > 1e-3
    off_mass = []
    for temp in (10.0, 1.0, 0.1, 0.01, 1e-4):
        pol = np.asarray(boltzmann_policy(mdp, reward, temperature=temp), np.float64)
        assert pol.shape == (mdp.n_states, mdp.n_actions) and (pol >= 0).all()
        np.testing.assert_allclose(pol.sum(axis=1), 1.0, atol=1e-6)
        z = (q - q.max(axis=1, keepdims=True)) / temp
        np.testing.assert_allclose(pol, np.exp(z) / np.exp(z).sum(axis=1, keepdims=True), atol=1e-4)
        off_mass.append((pol * ~best).sum(axis=1).max())
    assert all(x >= y for x, y in zip(off_mass, off_mass[1:], strict=False))  # approaches greedy
    assert off_mass[-1] < 1e-6  # exp(-gap / 1e-4) underflows
    # and a very hot expert is uniform
    hot = np.asarray(boltzmann_policy(mdp, reward, temperature=1e6))
    np.testing.assert_allclose(hot, 1.0 / mdp.n_actions, atol=1e-4)


@pytest.mark.parametrize("epsilon", [0.0, 0.25, 1.0])
def test_noisy_policy_mixes_optimal_and_uniform(worlds, epsilon):
    mdp, reward = worlds["dense"]
    onehot = np.eye(mdp.n_actions)[np_q_star(mdp, reward).argmax(axis=1)]
    pol = np.asarray(noisy_policy(mdp, reward, epsilon=epsilon))
    np.testing.assert_allclose(pol, (1 - epsilon) * onehot + epsilon / mdp.n_actions, atol=1e-6)
    np.testing.assert_allclose(pol.sum(axis=1), 1.0, atol=1e-6)


def test_expert_policy_dispatch(worlds):
    mdp, reward = worlds["dense"]
    np.testing.assert_array_equal(expert_policy(mdp, reward), optimal_policy(mdp, reward))
    np.testing.assert_array_equal(
        expert_policy(mdp, reward, "boltzmann", temperature=0.5),
        boltzmann_policy(mdp, reward, temperature=0.5),
    )
    np.testing.assert_array_equal(
        expert_policy(mdp, reward, "noisy", epsilon=0.3), noisy_policy(mdp, reward, epsilon=0.3)
    )


# ------------------------------------------------------------------------------------------ errors


def test_bad_inputs_raise(worlds):
    mdp, reward = worlds["dense"]
    pol = optimal_policy(mdp, reward)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="n >= 1"):
        sample_demos(key, mdp, pol, n=0, length=5)
    with pytest.raises(ValueError, match="length >= 1"):
        sample_demos(key, mdp, pol, n=5, length=0)
    with pytest.raises(ValueError, match="policy must have shape"):
        sample_demos(key, mdp, pol[:, :-1], n=5, length=5)
    with pytest.raises(ValueError, match="policy must have shape"):
        sample_demos(key, mdp, pol[0], n=5, length=5)
    with pytest.raises(ValueError, match="policy rows must be probability"):
        sample_demos(key, mdp, 2.0 * pol, n=5, length=5)
    with pytest.raises(ValueError, match="start_dist must have shape"):
        sample_demos(key, mdp, pol, n=5, length=5, start_dist=np.ones(mdp.n_states + 1) / (mdp.n_states + 1))
    negative = np.full(mdp.n_states, 2.0 / mdp.n_states)
    negative[0] = -1.0 + 2.0 / mdp.n_states  # sums to 1 but has a negative entry
    with pytest.raises(ValueError, match="start_dist must be probability"):
        sample_demos(key, mdp, pol, n=5, length=5, start_dist=negative)
    with pytest.raises(ValueError, match="unknown expert"):
        expert_policy(mdp, reward, "random")
    for temp in (0.0, -1.0):
        with pytest.raises(ValueError, match="temperature"):
            boltzmann_policy(mdp, reward, temperature=temp)
        with pytest.raises(ValueError, match="temperature"):
            expert_policy(mdp, reward, "boltzmann", temperature=temp)
    for eps in (1.5, -0.1):
        with pytest.raises(ValueError, match="epsilon"):
            noisy_policy(mdp, reward, epsilon=eps)
