"""Benchmark of SIRL's batched first stage (gradient ascent of many samples) on the paper's world."""

from __future__ import annotations

import jax

from psirl.analysis.benchmark.timing import paper_world_and_demos, timed


def bench_first_stage(repeats: int) -> None:
    """The batched first stage on the paper's world: 5120 samples x 20 steps (the 200,000 steps/s target)."""
    import psirl.models.sirl as linear_sirl
    from psirl import mixture as gmm
    from psirl.irl.ascent import Ascent, block_map
    from psirl.irl.sirl import draw_subsets

    world, demos = paper_world_and_demos()
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    n, m = 5120, 20
    ascent = Ascent(stage, m_steps=m, learning_rate=0.01)
    mix = gmm.init_mixture(jax.random.key(0), n_components=3, n_features=stage.n_params)
    w = gmm.sample(jax.random.key(1), mix, n)
    weights = draw_subsets(jax.random.key(2), demos.n_demos, n, 19)
    with block_map(ascent) as pool_map:  # whole blocks side by side, as a fit runs them
        t, c = timed(lambda *a: ascent(*a, map_blocks=pool_map), w, weights, repeats=repeats)
    print("\n## SIRL first stage on the paper's world (10x10, 25 objects, 20 demos x 5 steps, linear reward)")
    print(f"{n} samples x {m} steps: median {t:.3f} s -> {n * m / t:,.0f} gradient steps/s (compile {c:.2f} s)")
