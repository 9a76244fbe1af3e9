"""Tests for psirl.likelihood: the trajectory likelihood g(O | W) (design.md section 6).

Every check compares against something that could disagree: ``jax.grad`` of the NumPyro model's log
density, a hand-written NumPy soft value iteration / forward recursion on the dense ``T[s, a, s']``, and the
other likelihood form. All of it runs in float64 so the tolerances can be tight (~1e-9). Demos are sampled
through the MDP's own dynamics (valid trajectories), and several are ragged (shorter mask prefix).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density
from scipy.special import logsumexp

from psirl.demos import sample_demos
from psirl.envs import grid_transitions, gridworld, objectworld
from psirl.likelihood import (
    causal_log_likelihood,
    demo_counts,
    demo_log_likelihoods,
    maxent_log_likelihood,
    maxent_reward_gradient,
    step_log_policies,
    trajectory_likelihood,
    weighted_counts,
)
from psirl.mdp import Demos, dense_transitions, from_dense, make_demos, make_mdp
from psirl.planning import soft_value_iteration

# Ragged demos: lengths of the 8 demos of horizon 6 (mask prefixes), including a length-1 demo.
HORIZON = 6
LENGTHS = np.array([6, 4, 6, 1, 3, 5, 6, 2])
# float64 analytic vs autodiff vs NumPy: the same sums in different orders, errors ~1e-14; 1e-9 is wide.
TOL = 1e-9


@pytest.fixture(scope="module", autouse=True)
def x64():
    """float64 for this module only (other modules keep JAX's float32 default)."""
    with jax.enable_x64(True):
        yield


def _ragged(mdp, demos: Demos, lengths) -> Demos:
    mask = np.arange(demos.horizon)[None, :] < np.asarray(lengths)[:, None]
    return make_demos(demos.states, demos.actions, mask, n_states=mdp.n_states, n_actions=mdp.n_actions)


def _grid_mdp64(grid_size: int, wind: float, wind_mode: str = "uniform", discount: float = 0.9):
    succ, probs = grid_transitions(grid_size, wind=wind, wind_mode=wind_mode)
    return make_mdp(succ, probs, discount, dtype=jnp.float64)


@pytest.fixture(scope="module")
def worlds(x64, random_dense):
    """Two stochastic MDPs in float64, each with features, a reward to differentiate at, ragged demos."""
    out = {}
    # objectworld 5x5 (preset sirl, wind 0.3): demos from a Boltzmann expert of the true reward
    ow = objectworld(jax.random.key(3), grid_size=5, n_objects=6)
    mdp = _grid_mdp64(5, ow.settings["wind"], ow.settings["wind_mode"])
    np.testing.assert_array_equal(mdp.successors, ow.mdp.successors)
    pol = np_boltzmann(dense_transitions(mdp), np.asarray(ow.true_reward, np.float64), 0.9, 0.5)
    demos = sample_demos(jax.random.key(4), mdp, pol, n=len(LENGTHS), length=HORIZON)
    out["objectworld"] = dict(
        mdp=mdp,
        features=np.asarray(ow.features, np.float64),
        reward=jax.random.normal(jax.random.key(5), (mdp.n_states,), jnp.float64),
        demos=_ragged(mdp, demos, LENGTHS),
    )
    # random sparse-ish dense MDP, non-uniform start distribution, uniformly random expert
    t = random_dense(0)
    init = np.random.default_rng(1).dirichlet(np.ones(t.shape[0]))
    mdp = from_dense(t, 0.9, init, dtype=jnp.float64)
    np.testing.assert_allclose(dense_transitions(mdp), t, rtol=0, atol=1e-15)
    pol = jnp.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions, jnp.float64)
    demos = sample_demos(jax.random.key(6), mdp, pol, n=len(LENGTHS), length=HORIZON)
    out["dense"] = dict(
        mdp=mdp,
        features=np.random.default_rng(2).standard_normal((mdp.n_states, 3)),
        reward=jax.random.normal(jax.random.key(7), (mdp.n_states,), jnp.float64),
        demos=_ragged(mdp, demos, LENGTHS),
    )
    for w in out.values():
        _assert_valid(w["mdp"], w["demos"])
    return out


def _assert_valid(mdp, demos: Demos) -> None:
    """Every demonstrated transition has positive probability under the dense dynamics."""
    t = dense_transitions(mdp)
    s, a, m = (np.asarray(x) for x in demos[:3])
    step = m[:, 1:]
    assert (t[s[:, :-1], a[:, :-1], s[:, 1:]][step] > 0).all()


# --------------------------------------------------------------------------------- NumPy references


def np_soft_vi(t: np.ndarray, r: np.ndarray, horizon: int, discount: float = 1.0):
    """Backward soft VI on dense T: ``V[t, s]`` (t = 0..H, V[H] = 0) and ``log pi[t, s, a]``."""
    n_states, n_actions, _ = t.shape
    v = np.zeros((horizon + 1, n_states))
    log_pi = np.zeros((horizon, n_states, n_actions))
    for k in range(horizon - 1, -1, -1):
        q = r[:, None] + discount * t @ v[k + 1]
        v[k] = logsumexp(q, axis=1)
        log_pi[k] = q - v[k][:, None]
    return v, log_pi


def np_boltzmann(t: np.ndarray, r: np.ndarray, gamma: float, temperature: float) -> np.ndarray:
    """A Boltzmann expert ``softmax(Q* / temperature)`` from discounted value iteration (the demo source)."""
    v = np.zeros(t.shape[0])
    for _ in range(300):
        q = r[:, None] + gamma * t @ v
        v = q.max(axis=1)
    z = (q - v[:, None]) / temperature
    return np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)


def _np_demos(demos: Demos):
    s, a, m = (np.asarray(x) for x in demos[:3])
    return s, a, m.sum(axis=1)


def np_causal(t, r, demos, discount=1.0) -> float:
    s, a, lengths = _np_demos(demos)
    horizon = s.shape[1]
    _, log_pi = np_soft_vi(t, r, horizon, discount)
    total = 0.0
    for i, length in enumerate(lengths):
        for k in range(length):  # step k of a length-L demo is scored at time H - L + k
            total += log_pi[horizon - length + k, s[i, k], a[i, k]]
    return total


def np_maxent(t, r, demos, discount=1.0) -> float:
    s, _, lengths = _np_demos(demos)
    horizon = s.shape[1]
    v, _ = np_soft_vi(t, r, horizon, discount)
    return sum(r[s[i, :length]].sum() - v[horizon - length, s[i, 0]] for i, length in enumerate(lengths))


def np_expected_visits(t, r, demos, discount=1.0) -> np.ndarray:
    """Expected visits under the time-dependent soft policy, each demo from its own start and time."""
    s, _, lengths = _np_demos(demos)
    horizon = s.shape[1]
    _, log_pi = np_soft_vi(t, r, horizon, discount)
    pi = np.exp(log_pi)
    total = np.zeros(t.shape[0])
    for i, length in enumerate(lengths):
        d = np.zeros(t.shape[0])
        d[s[i, 0]] = 1.0
        for k in range(horizon - length, horizon):
            total += d
            d = discount * np.einsum("s,sa,sap->p", d, pi[k], t)
    return total


def np_empirical_visits(n_states, demos) -> np.ndarray:
    s, _, lengths = _np_demos(demos)
    return np.bincount(np.concatenate([s[i, :n] for i, n in enumerate(lengths)]), minlength=n_states)


# ------------------------------------------------------------------------------------------ helpers


def model_log_density(mdp, r, demos, form="maxent", discount=1.0):
    return log_density(trajectory_likelihood, (mdp, r, demos), {"form": form, "discount": discount}, {})[0]


@functools.partial(jax.jit, static_argnames=("discount",))
def _maxent_gradient(mdp, r, emp, starts, discount=1.0):
    return maxent_reward_gradient(mdp, r, emp, starts, discount=discount)


def analytic(mdp, r, demos, discount=1.0):
    """maxent_reward_gradient for one reward and all demos (weight 1): ``(grad[S], log_g)``."""
    counts = demo_counts(demos, mdp.n_states, dtype=jnp.float64)
    emp, starts = weighted_counts(counts, jnp.ones((demos.n_demos, 1), jnp.float64))
    g, log_g = _maxent_gradient(mdp, r[:, None], emp, starts, discount=discount)
    return np.asarray(g[:, 0]), float(log_g[0])


@functools.partial(jax.jit, static_argnames=("form", "discount"))
def _value_and_grad(mdp, r, demos, form="maxent", discount=1.0):
    return jax.value_and_grad(lambda x: model_log_density(mdp, x, demos, form, discount))(r)


@jax.jit
@jax.grad
def _grad_linear(weights, mdp, features, demos):
    """``d log g / d w`` of the maxent-form NumPyro log density with the linear reward ``r = F w``."""
    return model_log_density(mdp, features @ weights, demos)


def autodiff(mdp, r, demos, form="maxent", discount=1.0):
    """``(value, jax.grad)`` of the NumPyro model's log density with respect to the reward."""
    value, grad = _value_and_grad(mdp, r, demos, form=form, discount=discount)
    return float(value), np.asarray(grad)


WORLDS = ["objectworld", "dense"]


# -------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("discount", [1.0, 0.9])
@pytest.mark.parametrize("name", WORLDS)
def test_analytic_gradient_matches_autodiff_on_stochastic_mdp(worlds, name, discount):
    w = worlds[name]
    mdp, r, demos = w["mdp"], w["reward"], w["demos"]
    assert demos.lengths.min() < demos.horizon  # really ragged
    value, grad = autodiff(mdp, r, demos, "maxent", discount)
    g, log_g = analytic(mdp, r, demos, discount)
    np.testing.assert_allclose(g, grad, rtol=0, atol=TOL)
    assert log_g == pytest.approx(value, rel=0, abs=TOL)
    # and both agree with the NumPy value
    t = dense_transitions(mdp)
    assert value == pytest.approx(np_maxent(t, np.asarray(r), demos, discount), rel=0, abs=TOL)


def test_forms_agree_on_deterministic_mdp():
    """Deterministic dynamics: log pi_t(a|s) = r(s) + V_{t+1}(s') - V_t(s) telescopes to the maxent form."""
    gw = gridworld(5, goal=(4, 4), wind=0.0)  # same shapes as the objectworld: compiled code is reused
    mdp = _grid_mdp64(5, wind=0.0)
    t = dense_transitions(mdp)
    assert set(np.unique(t)) == {0.0, 1.0}  # deterministic
    pol = np_boltzmann(t, np.asarray(gw.true_reward, np.float64), 0.9, 0.3)
    demos = _ragged(mdp, sample_demos(jax.random.key(8), mdp, pol, n=len(LENGTHS), length=HORIZON), LENGTHS)
    _assert_valid(mdp, demos)
    r = jax.random.normal(jax.random.key(9), (mdp.n_states,), jnp.float64)
    v_m, g_m = autodiff(mdp, r, demos, "maxent")
    v_c, g_c = autodiff(mdp, r, demos, "causal")
    assert v_m == pytest.approx(v_c, rel=0, abs=TOL)
    np.testing.assert_allclose(g_m, g_c, rtol=0, atol=TOL)
    np.testing.assert_allclose(analytic(mdp, r, demos)[0], g_c, rtol=0, atol=TOL)


@pytest.mark.parametrize("name", WORLDS)
def test_forms_differ_on_stochastic_mdp(worlds, name):
    w = worlds[name]
    v_m, g_m = autodiff(w["mdp"], w["reward"], w["demos"], "maxent")
    v_c, g_c = autodiff(w["mdp"], w["reward"], w["demos"], "causal")
    # differences are O(1) here (wind 0.3 / random dynamics); 1e-3 is far above round-off
    assert not np.allclose(g_m, g_c, rtol=0, atol=1e-3)
    assert abs(v_m - v_c) > 1e-3


# demo subsets of equal size (one compile per world for the separate calls): column b selects SUBSETS[b]
SUBSETS = [[0, 2, 5, 6], [1, 3, 4, 7], [1, 2, 3, 4]]


@pytest.mark.parametrize("name", WORLDS)
def test_batched_gradient_with_demo_subsets(worlds, name):
    """Column b of the batched call equals a separate call on the demos selected by w[:, b]."""
    w = worlds[name]
    mdp, demos = w["mdp"], w["demos"]
    n, n_states = demos.n_demos, mdp.n_states
    weights = np.zeros((n, len(SUBSETS)))
    for b, rows in enumerate(SUBSETS):
        weights[rows, b] = 1.0
    rewards = jax.random.normal(jax.random.key(10), (n_states, len(SUBSETS)), jnp.float64)
    counts = demo_counts(demos, n_states, dtype=jnp.float64)
    emp, starts = weighted_counts(counts, jnp.asarray(weights))
    g, log_g = _maxent_gradient(mdp, rewards, emp, starts)
    assert g.shape == (n_states, len(SUBSETS)) and log_g.shape == (len(SUBSETS),)
    states, actions, mask = (np.asarray(x) for x in demos[:3])
    for b, rows in enumerate(SUBSETS):
        sub = make_demos(states[rows], actions[rows], mask[rows])
        g_b, log_g_b = analytic(mdp, rewards[:, b], sub)
        np.testing.assert_allclose(np.asarray(g[:, b]), g_b, rtol=0, atol=TOL)
        assert float(log_g[b]) == pytest.approx(log_g_b, rel=0, abs=TOL)
    # all-zero weights score nothing: zero gradient and log g = 0
    g0, log_g0 = _maxent_gradient(mdp, rewards, *weighted_counts(counts, jnp.zeros((n, len(SUBSETS)))))
    np.testing.assert_array_equal(np.asarray(g0), 0.0)
    np.testing.assert_array_equal(np.asarray(log_g0), 0.0)


def test_padding_does_not_change_the_likelihood(worlds):
    """Demos of lengths 1 and 2 padded to horizon 6 score exactly as the same demos at horizon 2."""
    w = worlds["objectworld"]
    mdp, r, demos = w["mdp"], w["reward"], w["demos"]
    rows = [3, 7]
    assert list(demos.lengths[rows]) == [1, 2]
    states, actions, mask = (np.asarray(x) for x in demos[:3])
    padded = make_demos(states[rows], actions[rows], mask[rows])
    trimmed = make_demos(states[rows, :2], actions[rows, :2], mask[rows, :2])
    g_p, log_g_p = analytic(mdp, r, padded)
    g_t, log_g_t = analytic(mdp, r, trimmed)
    np.testing.assert_allclose(g_p, g_t, rtol=0, atol=TOL)
    assert log_g_p == pytest.approx(log_g_t, rel=0, abs=TOL)


@pytest.mark.parametrize("discount", [1.0, 0.9])
@pytest.mark.parametrize("name", WORLDS)
def test_causal_log_density_matches_numpy_loop(worlds, name, discount):
    w = worlds[name]
    mdp, r, demos = w["mdp"], w["reward"], w["demos"]
    t = dense_transitions(mdp)
    expected = np_causal(t, np.asarray(r), demos, discount)
    model, _ = autodiff(mdp, r, demos, "causal", discount)
    direct = float(jax.jit(causal_log_likelihood, static_argnames="discount")(mdp, r, demos, discount=discount))
    assert model == pytest.approx(direct, rel=0, abs=TOL)
    assert model == pytest.approx(expected, rel=0, abs=TOL)
    # the padding is masked: changing padded actions changes nothing
    s, a, m = (np.asarray(x) for x in demos[:3])
    scrambled = Demos(jnp.asarray(s), jnp.asarray(np.where(m, a, (a + 1) % mdp.n_actions)), jnp.asarray(m))
    assert autodiff(mdp, r, scrambled, "causal", discount)[0] == pytest.approx(model, rel=0, abs=TOL)


@pytest.mark.parametrize("name", WORLDS)
def test_linear_reward_gradient_is_feature_count_difference(worlds, name):
    w = worlds[name]
    mdp, demos, feats = w["mdp"], w["demos"], jnp.asarray(w["features"])
    t = dense_transitions(mdp)
    weights = jax.random.normal(jax.random.key(11), (feats.shape[1],), jnp.float64)
    r = np.asarray(feats @ weights)
    expected = np_expected_visits(t, r, demos)
    empirical = np_empirical_visits(mdp.n_states, demos)
    n_steps = int(np.asarray(demos.mask).sum())
    assert expected.sum() == pytest.approx(n_steps, abs=1e-9)
    assert empirical.sum() == n_steps
    # analytic: grad_r = empirical - expected
    g, _ = analytic(mdp, jnp.asarray(r), demos)
    np.testing.assert_allclose(empirical - g, expected, rtol=0, atol=TOL)
    # autodiff through r = F w of the NumPyro log density: grad_w = F^T (empirical - expected)
    grad_w = _grad_linear(weights, mdp, feats, demos)
    f = np.asarray(feats)
    np.testing.assert_allclose(np.asarray(grad_w), f.T @ (empirical - expected), rtol=0, atol=1e-8)


def test_unknown_form_raises(worlds):
    w = worlds["dense"]
    with pytest.raises(ValueError, match="unknown likelihood form"):
        trajectory_likelihood(w["mdp"], w["reward"], w["demos"], form="bogus")
    with pytest.raises(ValueError, match="unknown likelihood form"):
        model_log_density(w["mdp"], w["reward"], w["demos"], form="Maxent")


# ------------------------------------------------------------------------------------ per-demo likelihoods


@pytest.mark.parametrize("discount", [1.0, 0.9])
@pytest.mark.parametrize("name", WORLDS)
def test_demo_log_likelihoods_sum_to_the_totals(worlds, name, discount):
    """Summed over demos, the per-demo values are maxent_log_likelihood / causal_log_likelihood (and the NumPy
    references); a batch of rewards ``[S, B]`` gives the columns of separate calls."""
    w = worlds[name]
    mdp, r, demos = w["mdp"], w["reward"], w["demos"]
    t = dense_transitions(mdp)
    for form, total, reference in (
        ("maxent", maxent_log_likelihood, np_maxent),
        ("causal", causal_log_likelihood, np_causal),
    ):
        per_demo = demo_log_likelihoods(mdp, r, demos, form=form, discount=discount)
        assert per_demo.shape == (demos.n_demos,)
        assert float(per_demo.sum()) == pytest.approx(float(total(mdp, r, demos, discount=discount)), rel=0, abs=TOL)
        assert float(per_demo.sum()) == pytest.approx(reference(t, np.asarray(r), demos, discount), rel=0, abs=TOL)
        batch = jnp.stack([r, 2.0 * r - 1.0], axis=1)
        both = demo_log_likelihoods(mdp, batch, demos, form=form, discount=discount)
        assert both.shape == (demos.n_demos, 2)
        np.testing.assert_allclose(both[:, 0], per_demo, rtol=0, atol=TOL)
        second = demo_log_likelihoods(mdp, batch[:, 1], demos, form=form, discount=discount)
        np.testing.assert_allclose(both[:, 1], second, rtol=0, atol=TOL)
    with pytest.raises(ValueError, match="unknown likelihood form"):
        demo_log_likelihoods(mdp, r, demos, form="bogus")


@pytest.mark.parametrize("name", WORLDS)
def test_subset_weighted_demo_log_likelihoods_are_the_gradients_log_g(worlds, name):
    """``sum_i w[i, b] log g_i`` of the per-demo maxent values is the ``log g[b]`` that maxent_reward_gradient
    returns from its own backward pass, for the 0/1 subset weights of SUBSETS (the first stage's scores)."""
    w = worlds[name]
    mdp, demos = w["mdp"], w["demos"]
    n = demos.n_demos
    weights = np.zeros((n, len(SUBSETS)))
    for b, rows in enumerate(SUBSETS):
        weights[rows, b] = 1.0
    rewards = jax.random.normal(jax.random.key(12), (mdp.n_states, len(SUBSETS)), jnp.float64)
    counts = demo_counts(demos, mdp.n_states, dtype=jnp.float64)
    _, log_g = _maxent_gradient(mdp, rewards, *weighted_counts(counts, jnp.asarray(weights)))
    per_demo = np.asarray(demo_log_likelihoods(mdp, rewards, demos))  # [n, B]
    np.testing.assert_allclose(np.sum(weights * per_demo, axis=0), log_g, rtol=0, atol=TOL)


def _tiny_mdp():
    """3 states, 2 actions, stochastic: action 0 mostly stays, action 1 mostly moves to the next state."""
    t = np.zeros((3, 2, 3))
    for s in range(3):
        t[s, 0, s], t[s, 0, (s + 1) % 3] = 0.8, 0.2
        t[s, 1, (s + 1) % 3], t[s, 1, (s + 2) % 3] = 0.7, 0.3
    return t, from_dense(t, 0.9, dtype=jnp.float64)


@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_causal_demo_log_likelihoods_by_hand_from_soft_value_iteration(discount):
    """Demo ``i`` of length ``L_i`` scores ``sum_k log pi_{H - L_i + k}(a_k | s_k)`` with ``pi_t`` the
    finite-horizon soft policy of :func:`psirl.planning.soft_value_iteration` (horizon H, the padded length)."""
    t, mdp = _tiny_mdp()
    states = np.array([[0, 0, 1, 2], [1, 2, 0, 0], [2, 2, 2, 0]])
    actions = np.array([[0, 1, 1, 0], [1, 1, 0, 0], [0, 0, 1, 1]])
    lengths = np.array([4, 2, 3])
    mask = np.arange(4)[None, :] < lengths[:, None]
    demos = make_demos(states, actions, mask)
    _assert_valid(mdp, demos)
    r = jnp.asarray([0.3, -1.2, 2.0], jnp.float64)
    plan = soft_value_iteration(mdp, r, horizon=4, discount=discount)
    log_pi = np.log(np.asarray(plan.policy))  # [H, S, A]
    hand = [sum(log_pi[4 - n + k, states[i, k], actions[i, k]] for k in range(n)) for i, n in enumerate(lengths)]
    got = demo_log_likelihoods(mdp, r, demos, form="causal", discount=discount)
    np.testing.assert_allclose(got, hand, rtol=0, atol=TOL)
    # the logits the causal NumPyro model samples from are the same log policies, step by step
    steps = np.asarray(step_log_policies(mdp, r, demos, discount=discount))  # [n, T, A]
    for i, n in enumerate(lengths):
        for k in range(n):
            np.testing.assert_allclose(steps[i, k], log_pi[4 - n + k, states[i, k]], rtol=0, atol=TOL)
    # and the NumPy reference on the dense T agrees demo by demo
    for i in range(len(lengths)):
        one = make_demos(states[i : i + 1], actions[i : i + 1], mask[i : i + 1])
        assert float(got[i]) == pytest.approx(np_causal(t, np.asarray(r), one, discount), rel=0, abs=TOL)
