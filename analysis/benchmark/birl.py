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


def bench_birl_gradient(repeats: int) -> None:
    """One gradient of BIRL's log posterior (what NUTS pays per leapfrog step) with the implicit gradient's
    occupancy solve dense and iterative (:data:`psirl.planning.ADJOINT_SOLVE`): the paper's world and, with
    gymnasium installed, the gym experiment's FrozenLake 8x8 and Taxi (trial 0's demos)."""
    import jax.numpy as jnp

    from psirl import planning
    from psirl.analysis.benchmark.timing import timed
    from psirl.likelihood import boltzmann_log_likelihoods

    worlds = [("paper's world", *paper_world_and_demos())]
    try:
        from psirl.analysis.gym import FULL, trial_data

        for spec in FULL.envs:
            world, train, _ = trial_data(FULL, spec, 0)
            worlds.append((spec.name, world, train))
    except ImportError as err:  # gymnasium is an extra
        print(f"(gym worlds left out: {err})")
    print("\n## BIRL's potential gradient (value and gradient of the log likelihood), median ms")
    print(f"{'world':<16} {'states':>6} {'dense':>8} {'iterative':>10} {'ratio':>6} {'max rel. diff':>14}")
    saved = planning.ADJOINT_SOLVE
    try:
        for name, world, demos in worlds:
            features = jnp.asarray(world.features, jnp.float32)
            n_iter = planning.planning_iterations(world.mdp.discount)

            def log_lik(w, world=world, features=features, demos=demos, n_iter=n_iter):
                return boltzmann_log_likelihoods(world.mdp, features @ w, demos, beta=1.0, n_iter=n_iter).sum()

            w = 0.3 * jax.random.normal(jax.random.key(1), (features.shape[1],))
            times, grads = {}, {}
            for method in ("dense", "iterative"):
                planning.ADJOINT_SOLVE = method  # read when the gradient is traced: a fresh jit per method
                grad = jax.jit(jax.value_and_grad(log_lik))
                times[method], _ = timed(grad, w, repeats=repeats)
                grads[method] = np.asarray(grad(w)[1])
            diff = np.max(np.abs(grads["dense"] - grads["iterative"])) / np.max(np.abs(grads["dense"]))
            print(
                f"{name:<16} {world.mdp.n_states:>6} {times['dense'] * 1e3:>8.2f} {times['iterative'] * 1e3:>10.2f} "
                f"{times['dense'] / times['iterative']:>6.2f} {diff:>14.1e}"
            )
    finally:
        planning.ADJOINT_SOLVE = saved
