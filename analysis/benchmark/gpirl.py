"""GPIRL's cost (``--only gpirl``): a whole fit on a 32x32 levine objectworld with 64 demos, and the time of one
objective-and-gradient evaluation against one MaxEnt gradient evaluation on the same world and demos."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from psirl.analysis.benchmark.timing import timed

#: The benchmark's setting: the GPIRL paper's objectworld (levine preset, 2 colours), 32x32, 64 demos of
#: length 8 from the optimal policy, discrete features.
GRID, N_DEMOS, LENGTH = 32, 64, 8


def bench_gpirl(repeats: int) -> None:
    """Print the fit's wall time, its L-BFGS work and the per-evaluation times of GPIRL and MaxEnt."""
    from psirl.demos import optimal_policy, sample_demos
    from psirl.envs import objectworld
    from psirl.irl.first_stage import reward_gradient
    from psirl.irl.gpirl import GPIRLConfig, fit_gpirl, gpirl_data, gpirl_objective, initial_params
    from psirl.likelihood import demo_counts, weighted_counts
    from psirl.metrics import evaluate_reward

    world = objectworld(jax.random.key(0), preset="levine", grid_size=GRID, features="discrete")
    demos = sample_demos(
        jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=N_DEMOS, length=LENGTH
    )
    features = jnp.asarray(world.features)
    print(
        f"\n## GPIRL on a {GRID}x{GRID} levine objectworld ({world.mdp.n_states} states, {features.shape[1]} "
        f"discrete features), {N_DEMOS} demos of length {LENGTH}"
    )
    config = GPIRLConfig()
    t0 = time.perf_counter()
    result = fit_gpirl(jax.random.key(2), world.mdp, features, demos, config=config)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit_gpirl(jax.random.key(3), world.mdp, features, demos, config=config)
    warm = time.perf_counter() - t0
    evaluations = int(result.n_evaluations.sum())
    metrics = evaluate_reward(world.mdp, world.true_reward, result.reward)
    print(
        f"fit (defaults: {config.n_restarts} restarts, at most {config.max_iterations} iterations, "
        f"{len(result.inducing)} inducing points): cold {cold:.2f} s (compile included), warm {warm:.2f} s; "
        f"{int(result.n_iterations.sum())} iterations, {evaluations} evaluations, "
        f"{warm / max(evaluations, 1) * 1e3:.2f} ms per evaluation in the fit; converged {result.converged}; "
        f"EVD {metrics['evd_mean']:.3f}, reward correlation {metrics['reward_correlation']:.3f}"
    )

    data = gpirl_data(world.mdp, features, result.inducing_features, demos, gradient_scale=config.gradient_scale)
    params = initial_params(jax.random.key(4), 1, features.shape[1], len(result.inducing), config, features.dtype)
    gp_step = jax.jit(jax.value_and_grad(lambda p: gpirl_objective(p, data, config)))
    counts = demo_counts(demos, world.mdp.n_states, dtype=features.dtype)
    empirical, starts = weighted_counts(counts, jnp.ones((demos.n_demos, 1), features.dtype))
    weights = jnp.zeros(features.shape[1], features.dtype)

    @jax.jit
    def maxent_step(w):
        return reward_gradient(lambda p: (features @ p)[:, None], world.mdp, w, empirical, starts)

    gp_time, gp_compile = timed(gp_step, params, repeats=repeats)
    me_time, me_compile = timed(maxent_step, weights, repeats=repeats)
    print(f"{'one evaluation':<34} {'median ms':>10} {'compile s':>10}")
    print(f"{'GPIRL objective + gradient':<34} {gp_time * 1e3:>10.3f} {gp_compile:>10.2f}")
    print(f"{'MaxEnt log g + gradient (linear)':<34} {me_time * 1e3:>10.3f} {me_compile:>10.2f}")
    print(f"GPIRL / MaxEnt per evaluation: {gp_time / me_time:.1f}x")
