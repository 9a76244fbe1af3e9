"""Benchmarks of deciding with a reward distribution: the bootstrap's cost per refit (psirl.irl.bootstrap) and
BROIL's linear program by world size and number of draws (psirl.broil)."""

from __future__ import annotations

import statistics
import time
import tracemalloc
import warnings

import jax
import numpy as np

from psirl.analysis.benchmark.timing import paper_world_and_demos

#: BROIL's sizes: (grid side, reward draws). 32x32 with 1,000 draws is the target the issue names.
BROIL_CASES = ((10, 1000), (32, 1000), (64, 250), (64, 1000))


def bench_bootstrap(repeats: int) -> None:
    """A converging MaxEnt fit on the paper's world, and B = 10 / 100 bootstrap refits of it in one batch: the
    wall time per refit (median of ``repeats`` runs after a compiling one)."""
    from psirl.irl.bootstrap import bootstrap_point, resample_key
    from psirl.irl.maxent import ConvergenceWarning, PointFitConfig, fit_maxent, maxent_model

    world, demos = paper_world_and_demos()
    config = PointFitConfig()
    model = maxent_model(world.features, config)
    print("\n## Bootstrap of a converging MaxEnt fit on the paper's world (20 demos of length 5)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        times = []
        fit_maxent(jax.random.key(0), world.mdp, world.features, demos, config=config)
        for r in range(repeats):
            t0 = time.perf_counter()
            fit_maxent(jax.random.key(1 + r), world.mdp, world.features, demos, config=config)
            times.append(time.perf_counter() - t0)
        point = statistics.median(times)
        print(f"point fit           median {point:7.3f} s")
        for n_boot in (10, 100):
            key = jax.random.key(7)
            t0 = time.perf_counter()
            bootstrap_point(
                resample_key(key), world.mdp, world.features, demos, model, config=config, n_boot=n_boot, init_key=key
            )
            first = time.perf_counter() - t0
            walls = []
            for r in range(repeats):
                key = jax.random.key(8 + r)
                t0 = time.perf_counter()
                boot = bootstrap_point(
                    resample_key(key),
                    world.mdp,
                    world.features,
                    demos,
                    model,
                    config=config,
                    n_boot=n_boot,
                    init_key=key,
                )
                walls.append(time.perf_counter() - t0)
            wall = statistics.median(walls)
            print(
                f"B = {n_boot:<4} refits   median {wall:7.3f} s  = {wall / n_boot * 1e3:7.1f} ms per refit "
                f"({wall / n_boot / point:.2f} x one point fit; first call incl. compile {first:.2f} s; "
                f"{int(boot.converged.sum())}/{n_boot} met grad_tol)"
            )


def bench_broil(repeats: int) -> None:
    """BROIL's LP (lam 0.5, alpha 0.95) on objectworlds of several sizes with normal reward draws: HiGHS's wall
    time (median of ``repeats``) and the peak Python-allocated memory of building and solving it (tracemalloc)."""
    from psirl.broil import broil_policy
    from psirl.envs import objectworld

    print("\n## BROIL's linear program (HiGHS), lam 0.5, alpha 0.95")
    print(f"{'world':>8} {'draws':>6} {'variables':>10} {'median s':>9} {'peak MiB':>9}")
    for n, n_draws in BROIL_CASES:
        world = objectworld(jax.random.key(0), grid_size=n, n_objects=max(4, n * n // 4))
        rng = np.random.default_rng(0)
        w = rng.normal(size=(n_draws, world.features.shape[1]))
        draws = w @ np.asarray(world.features).T
        walls, peak = [], 0.0
        for _ in range(max(1, repeats if n < 64 else 1)):
            tracemalloc.start()
            t0 = time.perf_counter()
            broil_policy(world.mdp, draws, lam=0.5, alpha=0.95)
            walls.append(time.perf_counter() - t0)
            peak = max(peak, tracemalloc.get_traced_memory()[1] / 2**20)
            tracemalloc.stop()
        n_vars = world.mdp.n_states * world.mdp.n_actions + 1 + n_draws
        print(f"{n:>4}x{n:<3} {n_draws:>6} {n_vars:>10,} {statistics.median(walls):9.2f} {peak:9.0f}")
