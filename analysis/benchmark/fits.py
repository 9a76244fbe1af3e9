"""Benchmarks of whole fits on the paper's world: MaxEnt and Deep MaxEnt (20 epochs), SIRL and DSIRL (MCEM),
and a SIRL fit against the widely used NumPy MaxEnt."""

from __future__ import annotations

import os
import statistics
import sys
import time

import jax
import numpy as np

from psirl.analysis.benchmark.timing import paper_world_and_demos


def bench_maxent(repeats: int) -> None:
    """One 20-epoch MaxEnt fit (and Deep MaxEnt) on the paper's world."""
    from psirl.irl.maxent import fit_deep_maxent, fit_maxent

    world, demos = paper_world_and_demos()
    print("\n## 20-epoch fits on the paper's world (wall time of the fit call)")
    for name, fit in (("MaxEnt", fit_maxent), ("Deep MaxEnt", fit_deep_maxent)):
        times = []
        t0 = time.perf_counter()
        fit(jax.random.key(2), world.mdp, world.features, demos)
        first = time.perf_counter() - t0
        for r in range(repeats):
            t0 = time.perf_counter()
            fit(jax.random.key(3 + r), world.mdp, world.features, demos)
            times.append(time.perf_counter() - t0)
        median = statistics.median(times)
        print(f"{name:<12} median {median * 1e3:8.1f} ms   (first call incl. compile {first:.2f} s)")


def bench_sirl(repeats: int) -> None:
    """Full SIRL and DSIRL fits with the paper's defaults, to the stopping rule or the iteration cap."""
    import psirl.models.dsirl as deep_sirl
    import psirl.models.sirl as linear_sirl
    from psirl.irl.ascent import Ascent

    world, demos = paper_world_and_demos()
    print("\n## Full MCEM fits on the paper's setting, paper defaults (N_0=10 doubling to 5120, m=20, K=3)")
    header = f"{'method':<6} {'cold s':>8} {'warm s':>8} {'reused s':>9} {'iters':>6} {'final N':>8} {'conv':>5} "
    print(header + f"{'steps':>10} {'steps/s whole fit':>18} {'steps/s first stage':>20}")
    for name, module in (("SIRL", linear_sirl), ("DSIRL", deep_sirl)):
        walls, reused = [], []
        for r in range(1 + repeats):
            t0 = time.perf_counter()
            result = module.fit(jax.random.key(10 + r), world.mdp, world.features, demos, progress=False)
            walls.append(time.perf_counter() - t0)
        config = module.CONFIG
        stage = module.first_stage(world.mdp, world.features, demos)
        ascent = Ascent(stage, m_steps=config.m_steps, learning_rate=config.learning_rate)
        for r in range(1 + repeats):  # the first call compiles the shared ascent
            t0 = time.perf_counter()
            module.fit(jax.random.key(10 + r), world.mdp, world.features, demos, progress=False, ascent=ascent)
            reused.append(time.perf_counter() - t0)
        warm = statistics.median(walls[1:])
        n_samples = np.asarray(result.history["n_samples"])
        steps = int(n_samples.sum()) * result.config["m_steps"]
        stage_time = float(np.sum(result.history["first_stage_time"]))
        print(
            f"{name:<6} {walls[0]:>8.2f} {warm:>8.2f} {statistics.median(reused[1:]):>9.2f} {len(n_samples):>6} "
            f"{int(n_samples[-1]):>8} {str(result.converged):>5} {steps:>10,} {steps / warm:>18,.0f} "
            f"{steps / stage_time:>20,.0f}"
        )
    print(
        "(cold: first fit in the process, compilation included; warm: median of later fits, new seeds, each "
        "fit compiling its own first stage; reused: median of later fits sharing one Ascent, fit(..., ascent=))"
    )


def bench_numpy_maxent(repeats: int, checkout: str) -> None:
    """The N = 10 target: a SIRL fit (paper defaults, each fit compiling its own ascent) against one
    20-epoch MaxEnt fit of the widely used NumPy implementation, interleaved in this process.

    ``checkout`` is a local clone of github.com/MatthewJA/Inverse-Reinforcement-Learning (not shipped with
    psirl; nothing is fetched): its ``irl.maxent.irl`` runs on the paper world's dense ``T[s, a, s']`` and the
    same 20 demos, learning rate 0.01 as in its objectworld example."""
    import psirl.models.sirl as linear_sirl
    from psirl.mdp import dense_transitions

    sys.path.insert(0, os.path.abspath(checkout))
    from irl import maxent as numpy_maxent  # the checkout's module

    world, demos = paper_world_and_demos()
    transitions = np.asarray(dense_transitions(world.mdp), dtype=np.float64)
    features = np.asarray(world.features, dtype=np.float64)
    states = np.asarray(demos.states)
    trajectories = np.stack([states, np.asarray(demos.actions), np.zeros_like(states)], axis=-1)  # (T, L, 3)
    linear_sirl.fit(jax.random.key(9), world.mdp, world.features, demos, progress=False)  # compiles the rest
    reference, fits = [], []
    for r in range(repeats):
        np.random.seed(r)  # noqa: NPY002 (the reference draws its initial weights from the global generator)
        t0 = time.perf_counter()
        numpy_maxent.irl(features, transitions.shape[1], world.mdp.discount, transitions, trajectories, 20, 0.01)
        reference.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        linear_sirl.fit(jax.random.key(10 + r), world.mdp, world.features, demos, progress=False)
        fits.append(time.perf_counter() - t0)
    ref, fit = statistics.median(reference), statistics.median(fits)
    print("\n## N = 10 target: SIRL fit vs the NumPy MaxEnt (MatthewJA), 20 epochs, interleaved")
    print(f"NumPy MaxEnt 20 epochs: {ref:.2f} s; SIRL fit, paper defaults: {fit:.2f} s; ratio {fit / ref:.2f}")
