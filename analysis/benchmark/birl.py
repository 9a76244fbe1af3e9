"""Benchmark of BIRL's samplers (NUTS and PolicyWalk) on the paper's world: wall time, R-hat and ESS."""

from __future__ import annotations

import time

import jax
import numpy as np

from psirl.analysis.benchmark.timing import paper_world_and_demos


def bench_birl(repeats: int) -> None:
    """BIRL by NUTS and by PolicyWalk on the paper's world: 4 chains x 1000 draws (one run each; ``repeats``
    is not used, a run is long). Wall time includes compilation; "compile" is the wall time of the same fit
    with 1 warm-up step and 1 draw, and the last column divides ESS by the wall time minus that."""
    import arviz as az

    from psirl.irl.birl import BIRLConfig, fit_birl
    from psirl.irl.birl_io import birl_datatree
    from psirl.models.birl import model

    del repeats
    world, demos = paper_world_and_demos()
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
