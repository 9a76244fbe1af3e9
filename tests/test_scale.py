"""Scale and tolerance tests: the iterative solves against the dense ones,
relative tolerances (scale invariance, batch independence), compile-once planning, memory-budgeted blocks,
objectworld's distance transforms, and invariants on a 4096-state world."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psirl import memory, planning
from psirl.envs import grid_transitions, objectworld
from psirl.envs.objectworld import _nearest_distances_pairwise, nearest_distances
from psirl.mdp import _operator_tables, from_dense, make_mdp
from psirl.metrics import evd, evd_block_size, evd_function, optimal_values
from psirl.planning import greedy_policy, occupancy, policy_evaluation, soft_value_iteration, value_iteration

FAST = settings(max_examples=20, deadline=None)


def random_dense(rng, n_states, n_actions):
    t = rng.dirichlet(np.full(n_states, 0.5), size=(n_states, n_actions))
    t[:, 0] = rng.dirichlet(np.ones(n_states), size=n_states)  # action 0 reaches every state: fixed table widths
    return t


def np_value_iteration_f64(t, r, gamma):
    """float64 policy iteration: the exact ``V*``."""
    n_states, n_actions, _ = t.shape
    actions = np.zeros(n_states, dtype=int)
    for _ in range(1000):
        p_pi = t[np.arange(n_states), actions]
        v = np.linalg.solve(np.eye(n_states) - gamma * p_pi, r)
        q = r[:, None] + gamma * t @ v
        improve = q.max(axis=1) > q[np.arange(n_states), actions] + 1e-13 * (1 + np.abs(q).max())
        if not improve.any():
            return v
        actions = np.where(improve, q.argmax(axis=1), actions)
    raise AssertionError("policy iteration did not converge")


@st.composite
def cases(draw):
    n_states = draw(st.sampled_from([3, 6]))
    n_actions = draw(st.sampled_from([2, 3]))
    gamma = draw(st.sampled_from([0.5, 0.9, 0.99]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return random_dense(rng, n_states, n_actions), gamma, rng


# ------------------------------------------------------------------------------------ iterative vs dense


def _operator_tables_loop(succ: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-state loop version of :func:`psirl.mdp._operator_tables`: the reference the vectorised one must match."""
    n_states, n_actions, _ = succ.shape
    unions = [np.unique(succ[s][p[s] > 0]) for s in range(n_states)]
    n_union = max(1, max(len(u) for u in unions))
    union = np.repeat(np.arange(n_states)[:, None], n_union, axis=1)
    union_p = np.zeros((n_states, n_actions, n_union))
    for s, u in enumerate(unions):
        union[s, : len(u)] = u
        # position of each original successor in the union row; zero-probability entries are dropped
        pos = np.searchsorted(u, succ[s])
        keep = p[s] > 0
        a_idx = np.broadcast_to(np.arange(n_actions)[:, None], succ[s].shape)
        np.add.at(union_p[s], (a_idx[keep], pos[keep]), p[s][keep])
    flat = union.reshape(-1)
    real = (union_p.sum(axis=1) > 0).reshape(-1)  # padded (s, j) pairs carry no mass
    counts = np.bincount(flat[real], minlength=n_states)
    pred = np.full((n_states, max(1, counts.max())), n_states * n_union)
    fill = np.zeros(n_states, dtype=np.int64)
    for i in np.flatnonzero(real):
        target = flat[i]
        pred[target, fill[target]] = i
        fill[target] += 1
    return union, union_p, pred


@FAST
@given(cases())
def test_iterative_policy_evaluation_and_occupancy_match_dense(case):
    t, gamma, rng = case
    n_states, n_actions, _ = t.shape
    with jax.enable_x64(True):
        mdp = from_dense(t, gamma, dtype=jnp.float64)
        r = jnp.asarray(rng.normal(size=(n_states, 4)))
        pi = jnp.asarray(rng.dirichlet(np.ones(n_actions), size=(n_states, 4)).transpose(0, 2, 1))
        start = jnp.asarray(rng.dirichlet(np.ones(n_states), size=4).T)
        dense = policy_evaluation(mdp, r, pi, method="dense")
        iterative = policy_evaluation(mdp, r, pi, method="iterative")
        np.testing.assert_allclose(iterative, dense, rtol=1e-6, atol=1e-9 * float(jnp.abs(dense).max()))
        occ_dense = occupancy(mdp, pi, start, method="dense")
        occ_iter = occupancy(mdp, pi, start, method="iterative")
        np.testing.assert_allclose(occ_iter, occ_dense, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(np.asarray(occ_iter).sum(axis=0), 1 / (1 - gamma), rtol=1e-6)
        actions = jnp.asarray(rng.integers(0, n_actions, size=(n_states, 3)))
        np.testing.assert_allclose(
            policy_evaluation(mdp, r[:, 0], actions, method="iterative"),
            policy_evaluation(mdp, r[:, 0], actions, method="dense"),
            rtol=1e-6,
            atol=1e-9 * float(jnp.abs(dense).max()),
        )


def test_auto_method_switches_on_the_state_count():
    assert planning._use_dense("auto", planning.DENSE_MAX_STATES)
    assert not planning._use_dense("auto", planning.DENSE_MAX_STATES + 1)
    assert planning._use_dense("dense", 10**6) and not planning._use_dense("iterative", 2)
    with pytest.raises(ValueError, match="method must be"):
        planning._use_dense("lu", 4)


# ------------------------------------------------------------------------------------ relative tolerances


def test_minimal_case_small_reward():
    # an absolute tolerance 1e-6 stopped after one backup (1.9e-6); exact is 1e-5
    mdp = make_mdp(np.zeros((1, 1, 1), int), np.ones((1, 1, 1)), 0.9)
    v, q = value_iteration(mdp, jnp.array([1e-6]))
    np.testing.assert_allclose(v, [1e-5], rtol=1e-5)
    np.testing.assert_allclose(q, [[1e-5]], rtol=1e-5)


@FAST
@given(cases(), st.sampled_from([1e-6, 1e-3, 1.0, 1e3]))
def test_float32_value_iteration_is_relative(case, scale):
    """float32 VI within a relative error of the float64 fixed point, whatever the reward's scale."""
    t, gamma, rng = case
    r = scale * rng.normal(size=t.shape[0])
    exact = np_value_iteration_f64(t, r, gamma)
    v, _ = value_iteration(from_dense(t, gamma), jnp.asarray(r, jnp.float32))
    value_scale = np.ptp(r) / (1 - gamma) + np.abs(exact).max()
    assert np.max(np.abs(np.asarray(v, np.float64) - exact)) <= 1e-4 * value_scale


@FAST
@given(cases(), st.sampled_from([1e-6, 1e-3, 7.0, 1e3]))
def test_value_iteration_scale_invariant_and_batch_independent(case, scale):
    t, gamma, rng = case
    n_states = t.shape[0]
    with jax.enable_x64(True):
        mdp = from_dense(t, gamma, dtype=jnp.float64)
        rewards = rng.normal(size=(n_states, 3)) * np.array([1.0, 1e-4, 1e4])  # very different columns
        r = jnp.asarray(rewards)
        v, q = value_iteration(mdp, r)
        v_scaled, q_scaled = value_iteration(mdp, scale * r)
        span = np.ptp(rewards, axis=0) / (1 - gamma)
        np.testing.assert_allclose(np.asarray(v_scaled) / scale, v, rtol=0, atol=1e-9 * span.max())
        for b in range(3):
            v_b, q_b = value_iteration(mdp, r[:, b])
            # each column is computed as if alone (converged columns are frozen)
            np.testing.assert_allclose(v[:, b], v_b, rtol=1e-12, atol=1e-12 * span[b])
            np.testing.assert_allclose(q[..., b], q_b, rtol=1e-12, atol=1e-12 * span[b])
            exact = np_value_iteration_f64(t, rewards[:, b], gamma)
            np.testing.assert_allclose(v_b, exact, rtol=0, atol=1e-6 * span[b])
        # a clear greedy choice does not change with the scale
        gap = np.sort(np.asarray(q), axis=1)
        clear = (gap[:, -1] - gap[:, -2]) > 1e-6 * span
        np.testing.assert_array_equal(np.asarray(greedy_policy(q))[clear], np.asarray(greedy_policy(q_scaled))[clear])


@pytest.mark.parametrize("gamma", [0.9, 0.99, 0.999])
def test_evd_of_true_reward_is_zero_and_scale_free(gamma):
    world = objectworld(jax.random.key(0), grid_size=6, n_objects=9, discount=gamma)
    r = world.true_reward
    v_star, _ = optimal_values(world.mdp, r)
    for c in (1.0, 1e-6, 1e3):
        e = evd(world.mdp, r, c * r, v_star=v_star)
        assert abs(float(e.mean)) <= 1e-5 * float(jnp.abs(v_star).max()), (c, float(e.mean))


def test_planning_functions_compile_once():
    # before: a direct call compiled a fresh while_loop each time
    mdp = make_mdp(*grid_transitions(4, wind=0.2, wind_mode="uniform"), 0.9)
    r = jnp.arange(16.0)
    value_iteration(mdp, r)
    soft_value_iteration(mdp, r)
    soft_value_iteration(mdp, r, horizon=4)
    policy_evaluation(mdp, r, jnp.zeros(16, int))
    jitted = (planning._value_iteration, planning._soft_discounted, planning._soft_finite, planning._policy_evaluation)
    sizes = [f._cache_size() for f in jitted]
    for k in range(3):
        value_iteration(mdp, r + k)
        soft_value_iteration(mdp, r * k)
        soft_value_iteration(mdp, r - k, horizon=4)
        policy_evaluation(mdp, r + k, jnp.full(16, k, int))
    assert [f._cache_size() for f in jitted] == sizes


# ------------------------------------------------------------------------------------ memory budgets


def test_block_plan_fits_the_budget():
    assert memory.block_plan(1000, 10**9, max_block=256, max_workers=2) == (256, 2)
    assert memory.block_plan(1000, 300_000, max_block=256, max_workers=2) == (128, 2)
    assert memory.block_plan(1000, 100_000, max_block=256, max_workers=2) == (32, 2)
    assert memory.block_plan(1000, 40_000, max_block=256, max_workers=2) == (32, 1)  # two blocks of 16: too small
    assert memory.block_plan(1000, 1000, max_workers=4) == (1, 1)
    with pytest.raises(ValueError, match="below the footprint of a single item"):
        memory.block_plan(1001, 1000)
    for per_item, budget, workers in ((7, 5000, 3), (123_456, 9_999_999, 8), (1, 1, 1)):
        block, w = memory.block_plan(per_item, budget, max_workers=workers)
        assert block & (block - 1) == 0 and w * block * per_item <= budget and 1 <= w <= workers


def test_parse_bytes():
    assert memory.parse_bytes("4GiB") == 4 * 2**30
    assert memory.parse_bytes("512M") == 512 * 2**20
    assert memory.parse_bytes("1.5gb") == 1_500_000_000
    assert memory.parse_bytes(2048) == 2048
    for bad in ("", "-1G", "lots", "0", "3 parsecs"):
        with pytest.raises(ValueError, match="memory budget"):
            memory.parse_bytes(bad)


def test_first_stage_block_chosen_under_the_budget():
    import psirl.models.sirl as linear_sirl
    from psirl import mixture as gmm
    from psirl.demos import optimal_policy, sample_demos
    from psirl.irl.ascent import Ascent
    from psirl.irl.sirl import draw_subsets

    world = objectworld(jax.random.key(0), grid_size=8, n_objects=16)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=10, length=6)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    # the footprint is at least the H x S x A float32 policies (XLA's own count is checked below)
    assert stage.footprint >= 4 * (6 - 1) * 64 * 5
    budget = 40 * stage.footprint
    small = Ascent(stage, m_steps=3, learning_rate=0.01, memory_budget=budget)
    assert (small.block_per_device, small.workers) == memory.block_plan(
        stage.footprint * jax.device_count(), budget, max_workers=small.workers
    )
    assert small.block_per_device in (16, 32)
    assert small.workers * small.block * stage.footprint <= budget
    big = Ascent(stage, m_steps=3, learning_rate=0.01, memory_budget="8GiB")
    assert big.block_per_device == 256
    # the draws do not depend on the budget, and neither do the ascended weights
    assert small.padded_size(300) == big.padded_size(300) == 512
    mix = gmm.init_mixture(jax.random.key(0), n_components=2, n_features=stage.n_params)
    w = gmm.sample(jax.random.key(1), mix, 512)
    subsets = draw_subsets(jax.random.key(2), demos.n_demos, 512, 9)
    np.testing.assert_array_equal(small(w, subsets)[0], big(w, subsets)[0])
    with pytest.raises(ValueError, match="below the footprint"):
        Ascent(stage, m_steps=3, learning_rate=0.01, memory_budget=stage.footprint // 2)


def test_evd_chunks_under_the_budget_and_match_one_call():
    world = objectworld(jax.random.key(2), grid_size=6, n_objects=9)
    rewards = jax.random.normal(jax.random.key(3), (36, 37))
    whole = evd_function(world.mdp, world.true_reward, memory_budget="4GiB")
    assert whole.block_size == 256
    from psirl.metrics import evd_footprint

    budget = 8 * evd_footprint(world.mdp)
    chunked = evd_function(world.mdp, world.true_reward, memory_budget=budget)
    assert chunked.block_size == 8 == evd_block_size(world.mdp, budget)
    a, b = whole(rewards), chunked(rewards)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert a.mean.shape == (37,)


# ------------------------------------------------------------------------------------ world build


@pytest.mark.parametrize("metric", ["euclidean", "manhattan"])
def test_distance_transform_matches_pairwise(metric):
    rng = np.random.default_rng(4)
    for n, k in ((5, 0), (5, 1), (9, 7), (13, 40), (16, 256)):
        cells = rng.choice(n * n, k, replace=False)
        objs = np.column_stack([cells % n, cells // n, rng.integers(0, 3, (k, 2))]).astype(np.int32)
        fast, slow = nearest_distances(objs, n, 3, metric), _nearest_distances_pairwise(objs, n, 3, metric)
        np.testing.assert_array_equal(np.isinf(fast), np.isinf(slow))
        np.testing.assert_allclose(fast[np.isfinite(fast)], slow[np.isfinite(slow)], rtol=1e-15, atol=0)


def test_vectorised_operator_tables_equal_the_loop():
    rng = np.random.default_rng(5)
    tables = [grid_transitions(6, wind=0.3, wind_mode=m) for m in ("uniform", "others")]
    for _ in range(60):
        s, a, k = rng.integers(1, 7), rng.integers(1, 4), rng.integers(1, 5)
        p = rng.dirichlet(np.ones(k), (s, a))
        p[rng.random(p.shape) < 0.3] = 0.0
        p[..., 0] += p.sum(-1) == 0
        tables.append((rng.integers(0, s, (s, a, k)), p / p.sum(-1, keepdims=True)))
    for succ, probs in tables:
        for fast, slow in zip(_operator_tables(succ, probs), _operator_tables_loop(succ, probs), strict=True):
            assert fast.shape == slow.shape
            np.testing.assert_array_equal(fast, slow)


# ------------------------------------------------------------------------------------ S = 4096 invariants


def test_invariants_at_4096_states():
    world = objectworld(jax.random.key(7), grid_size=64, n_objects=1024)
    mdp, r = world.mdp, world.true_reward
    assert mdp.n_states == 4096 > planning.DENSE_MAX_STATES  # the iterative path
    gamma = mdp.discount
    v_star, actions = optimal_values(mdp, r)
    rng = np.random.default_rng(8)
    pi = jnp.asarray(rng.dirichlet(np.ones(5), size=(4096, 3)).transpose(0, 2, 1), jnp.float32)
    v_pi = policy_evaluation(mdp, r, pi)
    span = float(np.ptp(np.asarray(r))) / (1 - gamma)
    assert float(jnp.min(v_star[:, None] - v_pi)) >= -1e-4 * span  # V* >= V^pi
    # the fixed point holds: V* = r + gamma P_pi* V*
    v_check = policy_evaluation(mdp, r, actions, method="iterative")
    np.testing.assert_allclose(v_check, v_star, rtol=0, atol=1e-4 * span)
    start = jnp.asarray(rng.dirichlet(np.ones(4096), size=2).T, jnp.float32)
    occ = occupancy(mdp, pi[..., :2], start)
    np.testing.assert_allclose(np.asarray(occ).sum(axis=0), 1 / (1 - gamma), rtol=1e-4)
    assert float(jnp.min(occ)) >= 0
    plan = soft_value_iteration(mdp, r, horizon=7)
    occ_h = occupancy(mdp, plan.policy, mdp.init_dist, horizon=7)
    np.testing.assert_allclose(float(occ_h.sum()), 7.0, rtol=1e-4)
    e = evd(mdp, r, jnp.asarray(rng.normal(size=(4096, 4)), jnp.float32), v_star=v_star)
    assert float(jnp.min(e.mean)) >= -1e-4 * span
    assert abs(float(evd(mdp, r, r, v_star=v_star).mean)) <= 1e-5 * span


# ------------------------------------------------------------------------------------ BIRL's Q gradient


def test_optimal_q_implicit_gradient_matches_finite_differences():
    from numpyro.infer.util import log_density

    import psirl.models.birl as birl_model
    from psirl.demos import optimal_policy, sample_demos

    world = objectworld(jax.random.key(0), grid_size=6, n_objects=9)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=8, length=5)
    with jax.enable_x64(True):
        mdp = world.mdp._replace(
            probs=world.mdp.probs.astype(jnp.float64), union_probs=world.mdp.union_probs.astype(jnp.float64)
        )
        features = jnp.asarray(world.features, jnp.float64)
        r = jnp.asarray(np.random.default_rng(0).normal(size=36))
        cotangent = jnp.asarray(np.random.default_rng(1).normal(size=(36, 5)))

        def objective(r):
            return jnp.sum(cotangent * planning.optimal_q(mdp, r, tol=1e-12))

        eps = 1e-6
        fd = np.array([(objective(r + eps * e) - objective(r - eps * e)) / (2 * eps) for e in np.eye(36)])
        np.testing.assert_allclose(jax.grad(objective)(r), fd, rtol=1e-6, atol=1e-6)

        def log_p(w):
            kwargs = dict(beta=1.0, prior="normal", prior_scale=1.0, n_iter=400)
            return log_density(birl_model.model, (mdp, features, demos), kwargs, {"W": w})[0]

        w = jnp.array([0.3, -0.2, 0.5, 0.1])
        fd_w = np.array([(log_p(w + eps * e) - log_p(w - eps * e)) / (2 * eps) for e in np.eye(4)])
        np.testing.assert_allclose(jax.grad(log_p)(w), fd_w, rtol=1e-6)


def test_optimal_q_gradient_is_the_same_with_either_adjoint_solve(monkeypatch):
    # the iterative adjoint (planning.ADJOINT_SOLVE) against the dense LU solve, exact to round-off, in float32
    world = objectworld(jax.random.key(3), grid_size=8, n_objects=12)
    r = jnp.asarray(np.random.default_rng(2).normal(size=64), jnp.float32)
    cotangent = jnp.asarray(np.random.default_rng(3).normal(size=(64, 5)), jnp.float32)
    grads = {}
    for method in ("dense", "iterative"):
        monkeypatch.setattr(planning, "ADJOINT_SOLVE", method)
        grads[method] = np.asarray(jax.grad(lambda r: jnp.sum(cotangent * planning.optimal_q(world.mdp, r)))(r))
    scale = np.max(np.abs(grads["dense"]))
    np.testing.assert_allclose(grads["iterative"], grads["dense"], atol=1e-5 * scale)


def test_budget_option_and_environment(monkeypatch, tmp_path):
    from psirl.cli import main

    assert main(["--memory-budget", "3 parsecs", "world", "--out", str(tmp_path / "w.nc")]) == 2
    assert not (tmp_path / "w.nc").exists()
    monkeypatch.setenv(memory.BUDGET_ENV, "123MiB")
    assert memory.default_budget() == 123 * 2**20
    monkeypatch.setenv(memory.BUDGET_ENV, "lots")
    with pytest.raises(ValueError, match="PSIRL_MEMORY_BUDGET"):
        memory.default_budget()
    monkeypatch.delenv(memory.BUDGET_ENV)
    assert 0 < memory.default_budget() <= memory.DEFAULT_CAP


def test_sirl_fit_does_not_depend_on_the_budget():
    import psirl.models.sirl as linear_sirl
    from psirl.demos import optimal_policy, sample_demos
    from psirl.irl.sirl import SIRLConfig

    world = objectworld(jax.random.key(0), grid_size=6, n_objects=9)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=10, length=4)
    config = SIRLConfig(n0=300, max_iterations=2, m_steps=3)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    fits = [
        linear_sirl.fit(jax.random.key(5), world.mdp, world.features, demos, config=config, memory_budget=b)
        for b in (40 * stage.footprint, "1GiB")  # blocks of 32 (one thread) and of 256 (two threads)
    ]
    for a, b in zip(fits[0].mixture, fits[1].mixture, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_end_to_end_64x64_reduced_sirl_fit():
    """A 64 x 64 world (4096 states, 1024 objects), 20 demos of length 32, SIRL with a reduced budget, then
    EVD over its 1000 draws through the chunked path: everything finite, EVD >= 0, within the memory budget."""
    import psirl.models.sirl as linear_sirl
    from psirl.demos import optimal_policy, sample_demos
    from psirl.irl.sirl import SIRLConfig
    from psirl.metrics import evd_of_rewards

    world = objectworld(jax.random.key(11), grid_size=64, n_objects=1024)
    demos = sample_demos(jax.random.key(12), world.mdp, optimal_policy(world.mdp, world.true_reward), n=20, length=32)
    config = SIRLConfig(n0=64, n_max=256, max_iterations=3, m_steps=5)
    result = linear_sirl.fit(
        jax.random.key(13), world.mdp, world.features, demos, config=config, progress=False, memory_budget="1GiB"
    )
    assert len(result.history["n_samples"]) == 3
    assert all(np.all(np.isfinite(np.asarray(x))) for x in result.mixture)
    draws = np.asarray(result.draws) @ np.asarray(world.features).T  # [1000, S]
    evd_of = evd_function(world.mdp, world.true_reward, memory_budget="1GiB")
    e = evd_of_rewards(evd_of, draws)
    span = float(np.ptp(np.asarray(world.true_reward))) / (1 - world.mdp.discount)
    assert e.mean.shape == (1000,) and np.all(np.isfinite(e.mean)) and e.mean.min() >= -1e-4 * span


# unrolled (H <= 8) and scanned paths; 65x65 with 32 samples: written-out backups, and the unrolled path
# recomputes its policies (more than KEEP_POLICIES_MAX_STATES states)
@pytest.mark.parametrize(
    ("grid", "length", "block"), [(16, 6, 64), (16, 12, 64), (16, 24, 64), (65, 6, 32), (65, 12, 32)]
)
def test_footprint_bounds_the_compiled_ascents_memory(grid, length, block):
    """The per-sample footprint that sizes the blocks against XLA's own count of the compiled block's
    temporary memory (an independent reference): it must not under-count (a plan made from it would exceed
    the budget) and should not over-count by much (blocks would be needlessly small)."""
    import psirl.models.sirl as linear_sirl
    from psirl.demos import optimal_policy, sample_demos
    from psirl.irl.ascent import Ascent

    world = objectworld(jax.random.key(0), grid_size=grid, n_objects=grid * grid // 4)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(1), world.mdp, policy, n=10, length=length)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    w = jnp.zeros((block, stage.n_params))
    subsets = jnp.ones((demos.n_demos, block))
    ascent = Ascent(stage, m_steps=5, learning_rate=0.01, block=block)
    temp = ascent.program.lower(stage.data, w, subsets).compile().memory_analysis().temp_size_in_bytes
    assert temp <= stage.footprint * block
    assert temp >= 0.6 * stage.footprint * block


def test_blocks_are_capped_by_the_worlds_size():
    """The cache-aware cap (psirl.memory.cache_block): at most CACHE_BLOCK_STATES / S samples per block, a power
    of two within [MIN_PARALLEL_BLOCK, MAX_BLOCK]; the Ascent's plan respects it under a budget that would allow
    more, and an explicit block overrides it."""
    import psirl.models.sirl as linear_sirl
    from psirl.demos import optimal_policy, sample_demos
    from psirl.irl.ascent import Ascent

    assert memory.cache_block(100) == memory.MAX_BLOCK
    assert memory.cache_block(64 * 64) == memory.CACHE_BLOCK_STATES // 4096 == 128
    assert memory.cache_block(128 * 128) == memory.MIN_PARALLEL_BLOCK == memory.cache_block(10**9)
    world = objectworld(jax.random.key(0), grid_size=64, n_objects=16)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(1), world.mdp, policy, n=4, length=3)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    assert stage.max_block == 128
    capped = Ascent(stage, m_steps=1, learning_rate=0.01, memory_budget="8GiB")
    assert capped.block_per_device == 128
    assert capped.padded_size(300) == 512  # draws stay in whole 256-sample blocks
    explicit = Ascent(stage, m_steps=1, learning_rate=0.01, memory_budget="8GiB", block=256)
    assert explicit.block_per_device == 256
