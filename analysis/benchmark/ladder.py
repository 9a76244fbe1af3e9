"""The scale ladder: objectworld N x N with N^2/4 objects and 20 demos of length 5 and N/2, one process per
(N, length) so that each row's peak resident memory is its own.

:func:`bench_scale` runs each row (:func:`measure_ladder_row`) in a subprocess and prints the tables: the first
stage's throughput, MaxEnt, BIRL's gradient, EVD, peak memory, the roofline of each row and BIRL's fits.
:func:`ladder_problem` builds a row's problem (the GPU check uses it too).
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from psirl.analysis.benchmark.timing import peak_rss_mib, timed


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


def measure_ladder_row(n: int, length: int, repeats: int) -> dict:
    """One rung of the scale ladder, in this process (see :func:`bench_scale`)."""
    from numpyro.infer.util import log_density

    import psirl.models.birl as birl_model
    import psirl.models.sirl as linear_sirl
    from psirl import mixture as gmm
    from psirl.envs import objectworld
    from psirl.irl.ascent import Ascent, block_map
    from psirl.irl.maxent import fit_maxent
    from psirl.irl.sirl import draw_subsets
    from psirl.metrics import evd_function, evd_of_rewards
    from psirl.planning import planning_iterations

    out: dict = {"N": n, "S": n * n, "H": length}
    t0 = time.perf_counter()
    world = objectworld(jax.random.key(0), grid_size=n, n_objects=n * n // 4)
    out["world_s_first"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    world = objectworld(jax.random.key(0), grid_size=n, n_objects=n * n // 4)
    out["world_s"] = time.perf_counter() - t0
    out["peak_world_mib"] = peak_rss_mib()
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

    ascent_object, n_samples, args = ascent_case(stage, demos)
    with block_map(ascent_object) as pool_map:
        ascent = functools.partial(ascent_object, map_blocks=pool_map)
        t, c = timed(ascent, *args, repeats=1, min_time=0.0)
        times = [t]
        ref_rates = []
        if reference is not None:
            ref_world, ref_demos, ref_stage = reference
            ref_object, ref_n, ref_args = ascent_case(ref_stage, ref_demos)
            ref_updates = ref_n * m * ref_world.mdp.n_states * ref_demos.horizon
            with block_map(ref_object) as ref_map:
                ref_ascent = functools.partial(ref_object, map_blocks=ref_map)
                for r in range(repeats):
                    ref_t, _ = timed(ref_ascent, *ref_args, repeats=3)
                    ref_rates.append(ref_updates / ref_t)
                    if r:
                        times.append(timed(ascent, *args, repeats=1, min_time=0.0)[0])
        else:
            times = [timed(ascent, *args, repeats=repeats)[0]]
        t = statistics.median(times)
        out.update(block=ascent_object.block, workers=ascent_object.workers, footprint_mib=stage.footprint / 2**20)
    out.update(fs_steps_s=n_samples * m / t, fs_updates_s=n_samples * m * s * length / t, fs_compile_s=c)
    block, workers = ascent_object.block, ascent_object.workers
    out.update(_first_stage_roofline(mdp, length, block, workers, n_samples * m * s * length, t, repeats))
    out["fs_ref_updates_s"] = statistics.median(ref_rates) if ref_rates else out["fs_updates_s"]
    out["peak_first_stage_mib"] = peak_rss_mib()
    # one MCEM iteration of the SIRL driver at N_t = 512 (m = 2): the fit's memory is that of its blocks
    from psirl.irl.sirl import SIRLConfig

    t0 = time.perf_counter()
    linear_sirl.fit(
        jax.random.key(5), mdp, world.features, demos, config=SIRLConfig(n0=512, max_iterations=1, m_steps=2)
    )
    out["sirl_iter512_s"] = time.perf_counter() - t0
    out["peak_sirl_mib"] = peak_rss_mib()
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

    t, c = timed(value_and_grad, jnp.full(features.shape[1], 0.1), repeats=repeats)
    out.update(birl_grad_s=t, birl_grad_compile_s=c)
    out["peak_birl_mib"] = peak_rss_mib()
    out.update(_birl_fits(n, world, demos))
    # EVD over 1000 posterior-like draws (rewards of random weights), V* included
    rewards = np.asarray(jax.random.normal(jax.random.key(4), (1000, features.shape[1])) @ features.T)
    t0 = time.perf_counter()
    evd_of = evd_function(mdp, world.true_reward)
    evd_of_rewards(evd_of, rewards)
    out["evd1000_s_first"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    e = evd_of_rewards(evd_of, rewards)
    out.update(evd1000_s=time.perf_counter() - t0, evd_block=evd_of.block_size, evd_mean=float(np.mean(e.mean)))
    out["peak_evd_mib"] = peak_rss_mib()
    evd_of_rewards(evd_of, rewards[:1])  # compiles the one-reward shape
    t0 = time.perf_counter()
    evd_of_rewards(evd_of, rewards[1:2])
    out["evd1_s"] = time.perf_counter() - t0
    from psirl.metrics import evaluate_reward

    evaluate_reward(mdp, world.true_reward, jnp.asarray(rewards[0]))  # compiles
    t0 = time.perf_counter()
    evaluate_reward(mdp, world.true_reward, jnp.asarray(rewards[1]))
    out["evaluate_reward_s"] = time.perf_counter() - t0
    out["peak_mib"] = peak_rss_mib()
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


def _birl_fits(n: int, world, demos) -> dict:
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
    out["peak_svi_mib"] = peak_rss_mib()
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
    """The scale ladder: one subprocess per (N, length), then one table."""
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
    _print_roofline_table(rows)
    _print_birl_table(rows)


def _print_roofline_table(rows) -> None:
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


def _print_birl_table(rows) -> None:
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
