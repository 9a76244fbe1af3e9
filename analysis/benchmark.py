"""Benchmarks: print throughput and wall-time figures (never asserted; see DEVELOPERS' standards).

Run: ``python -m psirl.analysis.benchmark`` (``--quick`` for fewer repeats, ``--only planning,maxent,sirl``).
``--scale`` runs the scale ladder instead (issue 9): objectworld N x N with N^2/4 objects and 20 demos of
length 5 and N/2, for N in 10, 32, 64, 128 (``--sizes`` to choose); each (N, length) runs in its own process
so its peak resident memory is its own. Throughput is counted in *sample-state-horizon updates per second*
(samples x ascent steps x S x H per second), which is constant when the cost is linear in S x H.

A "gradient step" is one evaluation of the maxent likelihood gradient for one reward (one backward soft-VI
pass and one forward occupancy pass over the demo horizon); a batch of B rewards doing m steps counts B * m.
Timings are medians over repeats after a warm-up call; compile time is reported separately (first call
minus the median). Peak memory is the process's maximum resident set size.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def _timed(fn, *args, repeats: int, min_time: float = 1.0, max_calls: int = 200):
    """``(median, compile)`` of ``fn(*args)``: the median of at least ``repeats`` calls after the first, and of
    more (up to ``max_calls``) until they add up to ``min_time`` seconds, so that calls of a few milliseconds
    are not timed from three samples of a shared machine's noise; compile = first call minus the median."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times: list[float] = []
    while len(times) < repeats or (sum(times) < min_time and len(times) < max_calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return median, max(0.0, first - median)


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _paper_world_and_demos(seed: int = 0):
    from psirl.demos import optimal_policy, sample_demos
    from psirl.envs import objectworld

    world = objectworld(jax.random.key(seed))
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(seed + 1), world.mdp, policy, n=20, length=5)
    return world, demos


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
        t_vi, c_vi = _timed(svi, rewards, repeats=repeats)
        t_g, c_g = _timed(grad, rewards, repeats=repeats)
        print(f"{n * n:>7} {batch / t_vi:>12,.0f} {batch / t_g:>14,.0f} {c_vi:>13.2f} {c_g:>15.2f}")


def bench_first_stage(repeats: int) -> None:
    """The batched first stage on the paper's world: 5120 samples x 20 steps (the 200,000 steps/s target)."""
    import psirl.models.sirl as linear_sirl
    from psirl import mixture as gmm
    from psirl.irl.first_stage import Ascent
    from psirl.irl.sirl import draw_subsets

    world, demos = _paper_world_and_demos()
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    n, m = 5120, 20
    ascent = Ascent(stage, m_steps=m, learning_rate=0.01)
    mix = gmm.init_mixture(jax.random.key(0), n_components=3, n_features=stage.n_params)
    w = gmm.sample(jax.random.key(1), mix, n)
    weights = draw_subsets(jax.random.key(2), demos.n_demos, n, 19)
    t, c = _timed(ascent, w, weights, repeats=repeats)
    print("\n## SIRL first stage on the paper's world (10x10, 25 objects, 20 demos x 5 steps, linear reward)")
    print(f"{n} samples x {m} steps: median {t:.3f} s -> {n * m / t:,.0f} gradient steps/s (compile {c:.2f} s)")


def bench_maxent(repeats: int) -> None:
    """One 20-epoch MaxEnt fit (and Deep MaxEnt) on the paper's world."""
    from psirl.irl.maxent import fit_deep_maxent, fit_maxent

    world, demos = _paper_world_and_demos()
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
    from psirl.irl.first_stage import Ascent

    world, demos = _paper_world_and_demos()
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
        with Ascent(stage, m_steps=config.m_steps, learning_rate=config.learning_rate) as ascent:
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
    """The N = 10 target of issue 9: a SIRL fit (paper defaults, each fit compiling its own ascent) against one
    20-epoch MaxEnt fit of the widely used NumPy implementation, interleaved in this process.

    ``checkout`` is a local clone of github.com/MatthewJA/Inverse-Reinforcement-Learning (not shipped with
    psirl; nothing is fetched): its ``irl.maxent.irl`` runs on the paper world's dense ``T[s, a, s']`` and the
    same 20 demos, learning rate 0.01 as in its objectworld example."""
    import psirl.models.sirl as linear_sirl
    from psirl.mdp import dense_transitions

    sys.path.insert(0, os.path.abspath(checkout))
    from irl import maxent as numpy_maxent  # the checkout's module

    world, demos = _paper_world_and_demos()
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


def bench_birl(repeats: int) -> None:
    """BIRL by NUTS and by PolicyWalk on the paper's world: 4 chains x 1000 draws (one run each; ``repeats``
    is not used, a run is long). Wall time includes compilation; "compile" is the wall time of the same fit
    with 1 warm-up step and 1 draw, and the last column divides ESS by the wall time minus that."""
    import arviz as az

    from psirl.irl.birl import BIRLConfig, fit_birl
    from psirl.irl.birl_io import birl_datatree
    from psirl.models.birl import model

    del repeats
    world, demos = _paper_world_and_demos()
    runs = (
        ("NUTS", dict(inference="nuts", num_warmup=500)),
        ("PolicyWalk", dict(inference="policywalk", num_warmup=1000)),
        # NumPyro's num_samples counts steps before thinning: 10,000 steps keep 1000 draws
        ("PolicyWalk thin 10", dict(inference="policywalk", num_warmup=1000, num_samples=10_000, thinning=10)),
    )
    print("\n## BIRL on the paper's world (beta 1, Normal(0, 1) prior, K = 132 backups), 4 chains x 1000 draws")
    print("NUTS: 500 warm-up; PolicyWalk: step 0.1, 1000 burn-in steps; chain method: mapped (lax.map)")
    header = f"{'sampler':<19} {'wall s':>7} {'compile s':>9} {'accept':>7} {'div':>4} {'R-hat max':>9} "
    print(header + f"{'ESS bulk min/med':>17} {'ESS/s min/med':>14} {'(excl. compile)':>16}")
    for name, options in runs:
        t0 = time.perf_counter()
        fit_args = {**options, "num_warmup": 1, "num_samples": 1, "thinning": 1}
        fit_birl(
            jax.random.key(0),
            world.mdp,
            world.features,
            demos,
            model=model,
            config=BIRLConfig(**fit_args),
            progress=False,
        )
        compile_s = time.perf_counter() - t0
        config = BIRLConfig(**options)
        result = fit_birl(
            jax.random.key(1), world.mdp, world.features, demos, model=model, config=config, progress=False
        )
        tree = birl_datatree(result, demos, world.features)
        ess = np.asarray(az.ess(tree, var_names=["W"], method="bulk")["W"].values)
        rhat = float(np.max(az.rhat(tree, var_names=["W"])["W"].values))
        stats = tree["sample_stats"]
        wall = result.wall_time
        sampling = max(wall - compile_s, 1e-9)
        e_min, e_med = float(ess.min()), float(np.median(ess))
        print(
            f"{name:<19} {wall:>7.1f} {compile_s:>9.1f} {float(stats['acceptance_rate'].mean()):>7.2f} "
            f"{int(stats['diverging'].values.sum()):>4} {rhat:>9.3f} {e_min:>8.0f}/{e_med:<8.0f} "
            f"{e_min / wall:>6.1f}/{e_med / wall:<7.1f} {e_min / sampling:>7.1f}/{e_med / sampling:<8.1f}"
        )
        # within-chain efficiency, whatever the mode each chain sits in: bulk ESS of each chain alone, summed
        w = tree["posterior"]["W"].values
        per_chain = np.array([[az.ess(w[c : c + 1, :, d]) for d in range(w.shape[2])] for c in range(w.shape[0])])
        summed = per_chain.sum(axis=0)
        lp = stats["lp"].values.mean(axis=1)  # a chain far below the others sits in a minor mode
        print(
            f"{'':<19} mean log density per chain: {', '.join(f'{v:.1f}' for v in lp)}; per-chain ESS summed "
            f"min/med {summed.min():.0f}/{np.median(summed):.0f} -> {summed.min() / sampling:.1f}/"
            f"{np.median(summed) / sampling:.1f} per s (excl. compile)"
        )


def ladder_problem(n: int, length: int, world=None):
    """``(world, demos, stage)`` of a ladder row: objectworld N x N with N^2/4 objects (``world`` if given, else
    built), 20 optimal demos, SIRL's first stage."""
    import psirl.models.sirl as linear_sirl
    from psirl.demos import optimal_policy, sample_demos
    from psirl.envs import objectworld

    if world is None:
        world = objectworld(jax.random.key(0), grid_size=n, n_objects=n * n // 4)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(1), world.mdp, policy, n=20, length=length)
    return world, demos, linear_sirl.first_stage(world.mdp, world.features, demos)


def _scale_case(n: int, length: int, repeats: int) -> dict:
    """One rung of the scale ladder, in this process (see :func:`bench_scale`)."""
    from numpyro.infer.util import log_density

    import psirl.models.birl as birl_model
    import psirl.models.sirl as linear_sirl
    from psirl import mixture as gmm
    from psirl.envs import objectworld
    from psirl.irl.birl import planning_iterations
    from psirl.irl.first_stage import Ascent
    from psirl.irl.maxent import fit_maxent
    from psirl.irl.sirl import draw_subsets
    from psirl.metrics import evd_function, evd_of_rewards

    out: dict = {"N": n, "S": n * n, "H": length}
    t0 = time.perf_counter()
    world = objectworld(jax.random.key(0), grid_size=n, n_objects=n * n // 4)
    out["world_s_first"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    world = objectworld(jax.random.key(0), grid_size=n, n_objects=n * n // 4)
    out["world_s"] = time.perf_counter() - t0
    out["peak_world_mib"] = _peak_mib()
    world, demos, stage = ladder_problem(n, length, world)  # the world just timed, not a third build
    mdp, s = world.mdp, n * n
    # first stage: the paper's m = 20 steps on one round of concurrent blocks (the same m on every row, so the
    # per-update figures compare). The 10x10, length-5 reference is timed in this process too, alternating with
    # this row's calls, so the ratio of the two is measured in one run (a shared machine's speed drifts by tens
    # of percent between the rows' processes).
    m = 20
    reference = ladder_problem(10, 5) if (n, length) != (10, 5) else None

    def ascent_case(stage_, demos_):
        ascent_ = Ascent(stage_, m_steps=m, learning_rate=0.01)
        n_samples_ = ascent_.block * ascent_.workers
        mix = gmm.init_mixture(jax.random.key(0), n_components=3, n_features=stage_.n_params)
        w = gmm.sample(jax.random.key(1), mix, n_samples_)
        weights = draw_subsets(jax.random.key(2), demos_.n_demos, n_samples_, 19)
        return ascent_, n_samples_, (w, weights)

    ascent, n_samples, args = ascent_case(stage, demos)
    with ascent:
        t, c = _timed(ascent, *args, repeats=1, min_time=0.0)
        times = [t]
        ref_rates = []
        if reference is not None:
            ref_world, ref_demos, ref_stage = reference
            ref_ascent, ref_n, ref_args = ascent_case(ref_stage, ref_demos)
            ref_updates = ref_n * m * ref_world.mdp.n_states * ref_demos.horizon
            with ref_ascent:
                for r in range(repeats):
                    ref_t, _ = _timed(ref_ascent, *ref_args, repeats=3)
                    ref_rates.append(ref_updates / ref_t)
                    if r:
                        times.append(_timed(ascent, *args, repeats=1, min_time=0.0)[0])
        else:
            times = [_timed(ascent, *args, repeats=repeats)[0]]
        t = statistics.median(times)
        out.update(block=ascent.block, workers=ascent.workers, footprint_mib=stage.footprint / 2**20)
    out.update(fs_steps_s=n_samples * m / t, fs_updates_s=n_samples * m * s * length / t, fs_compile_s=c)
    out.update(_first_stage_roofline(mdp, length, ascent.block, ascent.workers, n_samples * m * s * length, t, repeats))
    out["fs_ref_updates_s"] = statistics.median(ref_rates) if ref_rates else out["fs_updates_s"]
    out["peak_first_stage_mib"] = _peak_mib()
    # one MCEM iteration of the SIRL driver at N_t = 512 (m = 2): the fit's memory is that of its blocks
    from psirl.irl.sirl import SIRLConfig

    t0 = time.perf_counter()
    linear_sirl.fit(
        jax.random.key(5), mdp, world.features, demos, config=SIRLConfig(n0=512, max_iterations=1, m_steps=2)
    )
    out["sirl_iter512_s"] = time.perf_counter() - t0
    out["peak_sirl_mib"] = _peak_mib()
    # MaxEnt: one 20-epoch fit
    t0 = time.perf_counter()
    fit_maxent(jax.random.key(2), mdp, world.features, demos)
    first = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        fit_maxent(jax.random.key(3 + r), mdp, world.features, demos)
        times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    out.update(maxent_s=t, maxent_compile_s=max(0.0, first - t), maxent_updates_s=20 * s * length / t)
    # BIRL: value and gradient of the log density (the NUTS leapfrog's cost)
    n_iter = planning_iterations(mdp.discount)
    kwargs = dict(beta=1.0, prior="normal", prior_scale=1.0, n_iter=n_iter)
    features = jnp.asarray(world.features)

    @jax.jit
    def value_and_grad(wt):
        return jax.value_and_grad(lambda x: log_density(birl_model.model, (mdp, features, demos), kwargs, {"W": x})[0])(
            wt
        )

    t, c = _timed(value_and_grad, jnp.full(features.shape[1], 0.1), repeats=repeats)
    out.update(birl_grad_s=t, birl_grad_compile_s=c)
    out["peak_birl_mib"] = _peak_mib()
    out.update(_birl_rows(n, world, demos))
    # EVD over 1000 posterior-like draws (rewards of random weights), V* included
    rewards = np.asarray(jax.random.normal(jax.random.key(4), (1000, features.shape[1])) @ features.T)
    t0 = time.perf_counter()
    evd_of = evd_function(mdp, world.true_reward)
    evd_of_rewards(evd_of, rewards)
    out["evd1000_s_first"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    e = evd_of_rewards(evd_of, rewards)
    out.update(evd1000_s=time.perf_counter() - t0, evd_chunk=evd_of.chunk_size, evd_mean=float(np.mean(e.mean)))
    out["peak_evd_mib"] = _peak_mib()
    evd_of_rewards(evd_of, rewards[:1])  # compiles the one-reward shape
    t0 = time.perf_counter()
    evd_of_rewards(evd_of, rewards[1:2])
    out["evd1_s"] = time.perf_counter() - t0
    from psirl.metrics import evaluate_reward

    evaluate_reward(mdp, world.true_reward, jnp.asarray(rewards[0]))  # compiles
    t0 = time.perf_counter()
    evaluate_reward(mdp, world.true_reward, jnp.asarray(rewards[1]))
    out["evaluate_reward_s"] = time.perf_counter() - t0
    out["peak_mib"] = _peak_mib()
    return out


def _first_stage_roofline(
    mdp, length: int, block: int, workers: int, updates: float, seconds: float, repeats: int
) -> dict:
    """The first stage's roofline (:mod:`psirl.analysis.roofline`): the machine's peaks measured now, the
    counts of the path the row takes, XLA's count of its pieces, and soft VI and occupancy timed alone."""
    from psirl.analysis import roofline
    from psirl.likelihood import KEEP_POLICIES_MAX_STATES
    from psirl.planning import UNROLL_MAX_HORIZON, writes_out

    peak = roofline.machine_peak()
    s = mdp.n_states
    a, j, i = roofline.table_sizes(mdp)
    keep = length <= UNROLL_MAX_HORIZON and (s <= KEEP_POLICIES_MAX_STATES or not writes_out(s, block))
    cost = roofline.first_stage_cost(a, j, i, block, keep_policies=keep)
    live = cost.bytes * length * s * block * workers  # the stacks of the concurrent blocks

    line = roofline.roofline(cost, updates, seconds, peak, live_bytes=live)
    out = {
        "peak_flops_s": peak.flops_s,
        "peak_bytes_s": peak.bytes_s,
        "peak_exp_s": peak.exp_s,
        "fs_path": "kept policies" if keep else "recomputed policies",
        "fs_flops": cost.flops,
        "fs_trans": cost.transcendentals,
        "fs_bytes": cost.bytes,
        "fs_streamed": cost.streamed,
        **{f"fs_{k}": v for k, v in line.items()},
    }
    planning = roofline.planning_rooflines(mdp, length, block, peak, repeats=min(repeats, 3))
    for name, row in planning.items():
        out.update({f"{name}_{k}": v for k, v in row.items()})
    return out


#: BIRL on the ladder: NUTS on the small rows only (its cost per draw is dozens of gradients), SVI on every row.
LADDER_NUTS_MAX_N = 32
LADDER_NUTS = dict(num_chains=2, num_warmup=200, num_samples=200)


def _birl_rows(n: int, world, demos) -> dict:
    """BIRL fits of the row: SVI with the library's defaults on every row, a short NUTS run on N <= 32."""
    import psirl.models.birl as birl_model
    from psirl.irl.birl import BIRLConfig, fit_birl

    out: dict = {}
    config = BIRLConfig(inference="svi")
    t0 = time.perf_counter()
    fit = fit_birl(jax.random.key(7), world.mdp, world.features, demos, model=birl_model.model, config=config)
    out["svi_s"] = time.perf_counter() - t0
    steps = (config.svi_restarts - 1) * min(config.svi_screen_steps, config.svi_steps) + config.svi_steps
    out.update(svi_steps=steps, svi_steps_s=steps / out["svi_s"], svi_elbo=float(np.mean(fit.elbo[-100:])))
    out["peak_svi_mib"] = _peak_mib()
    if n <= LADDER_NUTS_MAX_N:
        t0 = time.perf_counter()
        nuts = fit_birl(
            jax.random.key(8),
            world.mdp,
            world.features,
            demos,
            model=birl_model.model,
            config=BIRLConfig(**LADDER_NUTS),
        )
        out["nuts_s"] = time.perf_counter() - t0
        out["nuts_draws"] = int(np.asarray(nuts.W).shape[0] * np.asarray(nuts.W).shape[1])
    return out


def bench_scale(repeats: int, sizes=(10, 32, 64, 128)) -> None:
    """The scale ladder (issue 9 item 4): one subprocess per (N, length), then one table."""
    rows = []
    for n in sizes:
        for length in sorted({5, max(1, n // 2)}):
            cmd = [sys.executable, "-m", "psirl.analysis.benchmark", "--scale-case", f"{n},{length}"]
            cmd += ["--repeats", str(repeats)]
            proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
            if proc.returncode != 0 or not lines:
                print(f"N={n} length={length}: failed (rc {proc.returncode})\n{proc.stderr[-2000:]}")
                continue
            rows.append(json.loads(lines[-1]))
            print(f"  done N={n} length={length}", file=sys.stderr)
    print("\n## Scale ladder: objectworld N x N, N^2/4 objects, 20 demos (float32; one process per row)")
    print("updates/s = sample-state-horizon updates per second (samples x steps x S x H / s); warm medians")
    header = (
        "| N | S | H | world s | 1st stage updates/s | block x threads | 1st stage compile s | MaxEnt 20 ep. s "
        "| MaxEnt updates/s | MaxEnt compile s | BIRL grad s | BIRL grad compile s | EVD 1 reward s "
        "| evaluate_reward s | EVD 1000 draws s | SIRL iteration (512 x 2 steps, cold) s | peak RSS MiB |"
    )
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for r in rows:
        print(
            f"| {r['N']} | {r['S']} | {r['H']} | {r['world_s']:.2f} | {r['fs_updates_s']:.3g} | "
            f"{r['block']} x {r['workers']} | {r['fs_compile_s']:.2f} | {r['maxent_s']:.3f} | "
            f"{r['maxent_updates_s']:.3g} | {r['maxent_compile_s']:.2f} | {r['birl_grad_s']:.4f} | "
            f"{r['birl_grad_compile_s']:.2f} | {r['evd1_s']:.3f} | {r['evaluate_reward_s']:.3f} | "
            f"{r['evd1000_s']:.1f} | {r['sirl_iter512_s']:.1f} | {r['peak_mib']:,.0f} |"
        )
    print("\nPeak RSS (MiB) of each row's process after each part (cumulative: the process's peak so far)")
    print("| N | H | world | + first stage | + SIRL iteration | + MaxEnt, BIRL grad | + EVD 1000 |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        parts = ("peak_world_mib", "peak_first_stage_mib", "peak_sirl_mib", "peak_birl_mib", "peak_evd_mib")
        print(f"| {r['N']} | {r['H']} | " + " | ".join(f"{r[k]:,.0f}" for k in parts) + " |")
    for r in rows:
        print(
            f"N={r['N']} H={r['H']}: first-stage updates/s relative to 10x10, length 5 timed alternately in the "
            f"same process: {r['fs_updates_s'] / r['fs_ref_updates_s']:.2f} ({r['fs_ref_updates_s']:.3g} there)"
        )
    _print_rooflines(rows)
    _print_birl(rows)


def _print_rooflines(rows) -> None:
    print("\n## Roofline per row (psirl.analysis.roofline): counts per update, the machine's peaks measured in the")
    print("row's process, and the fraction of the binding bound achieved (bound time / measured time)")
    print(
        "| N | H | peak GFLOP/s | peak GB/s | peak Gexp/s | part | path | FLOP/update (exp) | compulsory B "
        "| streamed B | XLA FLOP, B | updates/s | achieved GFLOP/s | binding | fraction of bound |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        peaks = f"{r['peak_flops_s'] / 1e9:.0f} | {r['peak_bytes_s'] / 1e9:.1f} | {r['peak_exp_s'] / 1e9:.2f}"
        parts = [
            (
                "first stage",
                r["fs_path"],
                r["fs_flops"],
                r["fs_trans"],
                r["fs_bytes"],
                r["fs_streamed"],
                None,
                None,
                r["fs_updates_s"],
                r["fs_achieved_flops_s"],
                r["fs_binding"],
                r["fs_fraction"],
            ),
        ]
        for name in ("soft_vi", "occupancy"):
            parts.append(
                (
                    name.replace("_", " "),
                    "values only" if name == "soft_vi" else "pi[H,S,A,B]",
                    r[f"{name}_flops"],
                    np.nan,
                    r[f"{name}_bytes"],
                    r[f"{name}_streamed"],
                    r[f"{name}_xla_flops"],
                    r[f"{name}_xla_bytes"],
                    r[f"{name}_updates_s"],
                    r[f"{name}_achieved_flops_s"],
                    r[f"{name}_binding"],
                    r[f"{name}_fraction"],
                )
            )
        for part, path, flops, trans, bts, streamed, xf, xb, ups, ach, binding, frac in parts:
            exp = "" if not np.isfinite(trans) else f" ({trans:.0f})"
            xla = "" if xf is None else f"{xf:.0f}, {xb:.0f}"
            print(
                f"| {r['N']} | {r['H']} | {peaks} | {part} | {path} | {flops:.0f}{exp} | {bts:.0f} | {streamed:.0f} "
                f"| {xla} | {ups:.3g} | {ach / 1e9:.1f} | {binding} | {frac:.2f} |"
            )


def _print_birl(rows) -> None:
    print("\n## BIRL per row: SVI with the defaults (AutoNormal, 8 restarts screened for 200 steps, 1000 steps, 1000")
    print(
        f"draws), and NUTS ({LADDER_NUTS['num_chains']} chains x ({LADDER_NUTS['num_warmup']} warm-up + "
        f"{LADDER_NUTS['num_samples']})) on N <= {LADDER_NUTS_MAX_N}; wall times include compilation"
    )
    print(
        "| N | S | H | SVI fit s | SVI gradient steps | SVI steps/s | final ELBO | peak RSS after SVI MiB "
        "| NUTS fit s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        nuts = f"{r['nuts_s']:.1f} ({r['nuts_draws']} draws)" if "nuts_s" in r else "-"
        print(
            f"| {r['N']} | {r['S']} | {r['H']} | {r['svi_s']:.1f} | {r['svi_steps']} | {r['svi_steps_s']:.1f} | "
            f"{r['svi_elbo']:.1f} | {r['peak_svi_mib']:,.0f} | {nuts} |"
        )


def bench_cli(repeats: int) -> None:
    """Start-up time of ``psirl --help`` in a fresh interpreter (target < 0.5 s: no JAX, no experiment module
    is imported to list the commands), beside the time of importing JAX alone."""
    import subprocess
    import sys

    def run(code: str) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    help_s = run("from psirl.cli import main; main(['--help'])")
    jax_s = run("import jax")
    bare_s = run("pass")
    print("\n## Command line start-up (fresh interpreter, median of repeats)")
    print(f"psirl --help: {help_s:.3f} s   python alone: {bare_s:.3f} s   import jax alone: {jax_s:.3f} s")


BENCHES = {
    "planning": bench_planning,
    "first_stage": bench_first_stage,
    "maxent": bench_maxent,
    "sirl": bench_sirl,
    "birl": bench_birl,
    "cli": bench_cli,
}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--only", default=",".join(BENCHES), help=f"comma-separated subset of {list(BENCHES)}")
    parser.add_argument("--scale", action="store_true", help="the scale ladder (N = 10, 32, 64, 128) instead")
    parser.add_argument("--sizes", default="10,32,64,128", help="grid sides of the scale ladder")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats (default 7, --quick 3)")
    parser.add_argument(
        "--numpy-maxent",
        default=None,
        metavar="DIR",
        help="a local clone of MatthewJA/Inverse-Reinforcement-Learning: time its 20-epoch MaxEnt against a SIRL fit",
    )
    parser.add_argument("--scale-case", default=None, help=argparse.SUPPRESS)  # "N,length": one rung, JSON out
    args = parser.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 7)
    if args.scale_case is not None:
        n, length = (int(v) for v in args.scale_case.split(","))
        print(json.dumps(_scale_case(n, length, repeats)))
        return
    platform = f"jax {jax.__version__} on {jax.devices()[0].platform}, {jax.device_count()} device(s)"
    if args.scale:
        print(f"{platform}; repeats={repeats}")
        bench_scale(repeats, tuple(int(v) for v in args.sizes.split(",")))
        return
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {jax.device_count()} device(s); repeats={repeats}")
    for name in args.only.split(","):
        BENCHES[name.strip()](repeats if name != "sirl" else (1 if args.quick else 2))
    if args.numpy_maxent is not None:
        bench_numpy_maxent(repeats, args.numpy_maxent)
    print(f"\npeak resident memory: {_peak_mib():,.0f} MiB")


if __name__ == "__main__":
    main()
