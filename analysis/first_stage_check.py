"""Does SIRL's first stage converge? The paper's m = 20 steps of 0.01 per sample, measured on three worlds.

MaxEnt's default now trains to convergence (``grad_tol`` on the gradient norm per demo step). SIRL's first
stage runs the paper's ascent: m = 20 plain gradient steps of rate lambda = 0.01 per Monte Carlo sample
(mean scale), restarted each MCEM iteration from draws of the current mixture, so the mixture moves at most
20 small steps per iteration and MCEM's relative-change rule can stop it while it is still moving. This
script measures it: on the paper's world (three trials), FrozenLake 8x8 and Taxi (200 demos each, the gym
experiment's experts), SIRL is fitted with the paper's first stage and with :data:`LONG_STAGE` (``psirl fit sirl
--m-steps 100 --lr 0.05``), and the mixture mean is scored on all demos: the gradient
norm of ``(1/|O|) log g`` per demo step (MaxEnt's convergence test, ``grad_tol`` = 1e-3), the log-likelihood
per demo against a converged MaxEnt's, and the EVD.

``python -m psirl.analysis.first_stage_check [--out DIR]`` prints a table and writes ``first_stage.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np

#: The longer first stage that is compared with the paper's: 5 times the steps at 5 times the rate.
LONG_STAGE = {"m_steps": 100, "learning_rate": 0.05}
#: The paper's world's trials that are measured.
PAPER_TRIALS = (0, 1, 2)


def score(world, demos, w) -> dict:
    """The linear reward ``features @ w`` on all ``demos``: ``(1/|O|) log g`` and the gradient norm of ``log g``
    per demo step (the quantity MaxEnt compares with ``grad_tol``)."""
    from psirl.irl.first_stage import reward_gradient
    from psirl.likelihood import demo_counts, weighted_counts

    features = jnp.asarray(world.features)
    counts = demo_counts(demos, world.mdp.n_states, dtype=features.dtype)
    empirical, starts = weighted_counts(counts, jnp.ones((demos.n_demos, 1), features.dtype))
    g, log_g = reward_gradient(
        lambda p: features @ p[:, None], world.mdp, jnp.asarray(w, features.dtype), empirical, starts
    )
    return {
        "log_g_per_demo": float(log_g[0]) / demos.n_demos,
        "grad_norm_per_step": float(jnp.linalg.norm(g)) / float(np.asarray(demos.mask).sum()),
    }


def worlds():
    """``(name, world, demos)``: the paper's world's trials and the gym experiment's two environments."""
    from psirl.analysis import gym
    from psirl.analysis.methods import Setting, make_trial, trial_key
    from psirl.demos import noisy_policy, rollout

    for t in PAPER_TRIALS:
        world, demos = make_trial(trial_key(0, t), Setting())
        yield f"objectworld trial {t}", world, demos
    for spec in (gym.FROZENLAKE, gym.TAXI):
        spec = dataclasses.replace(spec, n_demos=200)
        env = gym.make_env(spec)
        try:
            world = gym.make_env_world(spec, env)
            expert = noisy_policy(world.mdp, world.true_reward, epsilon=spec.epsilon)
            demos = rollout(trial_key(0, spec.name, 0, "demos"), env, expert, spec.n_demos, spec.max_steps)
        finally:
            env.close()
        yield spec.name, world, demos


def measure(name, world, demos) -> list[dict]:
    """MaxEnt (converging default) and SIRL with the paper's and the long first stage on one world."""
    import psirl.models.sirl as linear_sirl
    from psirl.analysis.methods import trial_key
    from psirl.irl.maxent import ConvergenceWarning, fit_maxent
    from psirl.irl.mcem import SIRLConfig
    from psirl.irl.sirl import mixture_mean
    from psirl.metrics import evaluate_reward

    rows = []
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        maxent = fit_maxent(trial_key(0, name, "maxent"), world.mdp, world.features, demos)
    rows.append(
        {
            "world": name,
            "fit": "MaxEnt (converging default)",
            "steps": len(maxent.grad_norm),
            "converged": bool(maxent.converged),
            **score(world, demos, maxent.params),
            "evd_mean": float(evaluate_reward(world.mdp, world.true_reward, maxent.reward)["evd_mean"]),
            "wall_time": time.perf_counter() - t0,
        }
    )
    for label, changes in (("SIRL, paper first stage (m=20, lr 0.01)", {}), ("SIRL, m=100, lr 0.05", LONG_STAGE)):
        config = SIRLConfig(**changes)
        t0 = time.perf_counter()
        result = linear_sirl.fit(trial_key(0, name, "sirl"), world.mdp, world.features, demos, config=config)
        w = np.asarray(mixture_mean(result.mixture))
        reward = np.asarray(world.features) @ w
        rows.append(
            {
                "world": name,
                "fit": label,
                "steps": int(result.state.iteration) * config.m_steps,
                "converged": bool(result.converged),
                "iterations": int(result.state.iteration),
                "n_falling": int(np.sum(result.history["n_falling"])),
                **score(world, demos, w),
                "evd_mean": float(evaluate_reward(world.mdp, world.true_reward, reward)["evd_mean"]),
                "wall_time": time.perf_counter() - t0,
            }
        )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/first_stage"))
    args = parser.parse_args(argv)
    rows = []
    for name, world, demos in worlds():
        rows += measure(name, world, demos)
        for r in rows[-3:]:
            print(
                f"{r['world']:<22} {r['fit']:<40} steps/sample-iter {r['steps']:>6}  "
                f"(1/|O|) log g {r['log_g_per_demo']:+.4f}  grad/step {r['grad_norm_per_step']:.2e}  "
                f"EVD {r['evd_mean']:.4f}  {r['wall_time']:.1f}s",
                flush=True,
            )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "first_stage.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
