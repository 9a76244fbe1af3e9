"""Benchmark of the planning core: soft value iteration and batched MaxEnt gradients on grid worlds."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from psirl.analysis.benchmark.timing import timed


def bench_planning(repeats: int) -> None:
    """Soft VI and batched MaxEnt gradients over 256 rewards at 100, 1024 and 4096 states."""
    from psirl.demos import optimal_policy, sample_demos
    from psirl.envs import gridworld
    from psirl.likelihood import demo_counts, maxent_reward_gradient, weighted_counts
    from psirl.planning import soft_value_iteration

    batch, horizon = 256, 5
    print(f"\n## Planning core, batch of {batch} rewards, horizon {horizon} (float32)")
    print(f"{'states':>7} {'soft VI /s':>12} {'grad steps/s':>14} {'compile VI s':>13} {'compile grad s':>15}")
    for n in (10, 32, 64):
        world = gridworld(n, goal=(n - 1, n - 1))
        mdp = world.mdp
        demos = sample_demos(jax.random.key(1), mdp, optimal_policy(mdp, world.true_reward), n=20, length=horizon)
        counts = demo_counts(demos, mdp.n_states)
        emp, starts = weighted_counts(counts, jnp.ones((demos.n_demos, batch)))
        rewards = jax.random.normal(jax.random.key(0), (mdp.n_states, batch))
        svi = jax.jit(lambda r, mdp=mdp: soft_value_iteration(mdp, r, horizon=horizon).values[0])
        grad = jax.jit(lambda r, mdp=mdp, e=emp, s=starts: maxent_reward_gradient(mdp, r, e, s)[0])
        t_vi, c_vi = timed(svi, rewards, repeats=repeats)
        t_g, c_g = timed(grad, rewards, repeats=repeats)
        print(f"{n * n:>7} {batch / t_vi:>12,.0f} {batch / t_g:>14,.0f} {c_vi:>13.2f} {c_g:>15.2f}")
