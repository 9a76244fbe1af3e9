"""The main job: MaxEnt, Deep MaxEnt, SIRL and DSIRL on the paper's setting, over several random worlds.

``python -m analysis.compare`` (quick: 2 worlds) or ``--full`` (10 worlds). Paper setting: 10x10 objectworld,
25 objects, 2 colours, continuous features, gamma 0.9, 20 optimal demos of length 5. For every world seed the
four methods see the same world and demos. Baselines run twice: at the paper's budget (20 epochs, plain
gradient ascent, rate 0.01) and in a long run towards convergence (Adam); SIRL and DSIRL run with every paper
default to the MCEM stopping rule or its iteration cap.

Writes, under ``--out`` (default ``results/compare``): one netCDF DataTree per (world, method), ``summary.json``
and ``report.md`` (EVD mean / sum / L2 as mean ± standard error and a 95% t-interval over worlds, runtimes,
MCEM convergence). The EVD of a distributional method is that of its mixture mean (the paper's headline).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np

#: The paper's reported EVDs (Fig. 1): MaxEnt, DeepMaxEnt, SIRL, DSIRL. Their aggregate is not stated.
PAPER_EVD = {"maxent": 48.9, "deepmaxent": 31.1, "sirl": 33.7, "dsirl": 11.3}


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    """The frozen configuration of a comparison (recorded in every output)."""

    seeds: tuple[int, ...] = (0, 1)
    grid_size: int = 10
    n_objects: int = 25
    n_colours: int = 2
    features: str = "continuous"
    n_demos: int = 20
    demo_length: int = 5
    converged_epochs: int = 2000
    converged_lr: float = 0.05
    deep_converged_lr: float = 0.005
    sirl_max_iterations: int = 15


def mean_se(values) -> dict:
    """Mean, standard error (sd / sqrt(n), ddof=1) and a 95% t-interval; s.e. is NaN for one value."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    n = len(x)
    mean = float(x.mean())
    if n < 2:
        return {"mean": mean, "se": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": n}
    se = float(x.std(ddof=1) / math.sqrt(n))
    half = float(stats.t.ppf(0.975, n - 1)) * se
    return {"mean": mean, "se": se, "lo": mean - half, "hi": mean + half, "n": n}


def _methods(config: CompareConfig):
    import models.dsirl as deep_sirl
    import models.sirl as linear_sirl
    from psirl.irl.maxent import PointFitConfig, fit_deep_maxent, fit_maxent
    from psirl.irl.sirl import SIRLConfig

    budget = PointFitConfig()
    conv = PointFitConfig(epochs=config.converged_epochs, optimizer="adam", learning_rate=config.converged_lr)
    deep_conv = dataclasses.replace(conv, learning_rate=config.deep_converged_lr)
    sirl_cfg = SIRLConfig(max_iterations=config.sirl_max_iterations)
    dsirl_cfg = dataclasses.replace(deep_sirl.CONFIG, max_iterations=config.sirl_max_iterations)
    return {
        "maxent (paper budget)": (
            "point",
            lambda k, w, d: fit_maxent(k, w.mdp, w.features, d, config=budget),
        ),
        "maxent (long run)": ("point", lambda k, w, d: fit_maxent(k, w.mdp, w.features, d, config=conv)),
        "deepmaxent (paper budget)": (
            "point",
            lambda k, w, d: fit_deep_maxent(k, w.mdp, w.features, d, config=budget),
        ),
        "deepmaxent (long run)": (
            "point",
            lambda k, w, d: fit_deep_maxent(k, w.mdp, w.features, d, config=deep_conv),
        ),
        "sirl": ("mcem", linear_sirl, sirl_cfg),
        "dsirl": ("mcem", deep_sirl, dsirl_cfg),
    }


def run(config: CompareConfig, out: Path, *, progress: bool) -> dict:
    from psirl.demos import optimal_policy, sample_demos
    from psirl.envs import objectworld
    from psirl.io import point_fit_datatree, save_result, sirl_datatree
    from psirl.metrics import evaluate_reward, evd_function

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in config.seeds:
        k_world, k_demos, k_fit = jax.random.split(jax.random.key(seed), 3)
        world = objectworld(
            k_world,
            grid_size=config.grid_size,
            n_objects=config.n_objects,
            n_colours=config.n_colours,
            features=config.features,
        )
        policy = optimal_policy(world.mdp, world.true_reward)
        demos = sample_demos(k_demos, world.mdp, policy, n=config.n_demos, length=config.demo_length)
        evd_of = evd_function(world.mdp, world.true_reward)
        for name, spec in _methods(config).items():
            t0 = time.perf_counter()
            if spec[0] == "point":
                result = spec[1](k_fit, world, demos)
                reward = np.asarray(result.reward)
                tree = point_fit_datatree(result, demos, seed=seed)
                extra = {"converged": bool(result.converged)}
            else:
                module, cfg = spec[1], spec[2]
                stage = module.first_stage(world.mdp, world.features, demos)
                result = module.fit(
                    k_fit,
                    world.mdp,
                    world.features,
                    demos,
                    config=cfg,
                    evd_fn=lambda w, stage=stage, evd_of=evd_of: evd_of(stage.reward(w[None])).mean[0],
                    progress=False,
                )
                tree = sirl_datatree(result, stage, demos, method=name, seed=seed)
                reward = tree["mixture"]["mean_reward"].values
                draws = tree["posterior"]["reward"].values[0].T
                heaviest = int(np.argmax(np.asarray(result.mixture.weights)))
                top = evd_of(tree["mixture"]["component_reward"].values[heaviest][:, None])
                over_draws = evd_of(draws)
                extra = {
                    "converged": bool(result.converged),
                    "iterations": int(result.state.iteration),
                    "final_n": int(result.history["n_samples"][-1]),
                    "evd_mean_heaviest_component": float(top.mean[0]),
                    "evd_l2_heaviest_component": float(top.l2[0]),
                    "evd_mean_draws": float(np.mean(over_draws.mean)),
                    "evd_l2_draws": float(np.mean(over_draws.l2)),
                }
            wall = time.perf_counter() - t0
            metrics = evaluate_reward(world.mdp, world.true_reward, reward)
            save_result(tree, out / f"world{seed}_{name.split()[0]}{'_long' if 'long run' in name else ''}.nc")
            rows.append({"seed": seed, "method": name, "wall_time": wall, **metrics, **extra})
            if progress:
                print(
                    f"[compare] world {seed} {name:<26} EVD mean {metrics['evd_mean']:.4f} "
                    f"l2 {metrics['evd_l2']:.3f}  ({wall:.1f}s)",
                    file=sys.stderr,
                )
    summary = _summarise(rows)
    payload = {"config": dataclasses.asdict(config), "rows": rows, "summary": summary}
    (out / "summary.json").write_text(json.dumps(payload, indent=2))
    (out / "report.md").write_text(_report(config, summary, rows))
    return payload


def _summarise(rows: list[dict]) -> dict:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    keys = ("evd_mean", "evd_sum", "evd_l2", "reward_correlation", "misprediction", "wall_time")
    return {m: {k: mean_se([r[k] for r in rows if r["method"] == m]) for k in keys} for m in methods}


def _fmt(stat: dict, digits: int = 3) -> str:
    if math.isnan(stat["se"]):
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['se']:.{digits}f}"


def _report(config: CompareConfig, summary: dict, rows: list[dict]) -> str:
    n = len(config.seeds)
    lines = [
        "# psirl comparison on the paper's setting",
        "",
        f"{config.grid_size}x{config.grid_size} objectworld, {config.n_objects} objects, {config.n_colours} colours, "
        f"{config.features} features, gamma 0.9, {config.n_demos} optimal demos of length {config.demo_length}; "
        f"{n} random world(s) (seeds {list(config.seeds)}), the same world and demos for every method.",
        "",
        "**Fairness.** MaxEnt and Deep MaxEnt are run at the paper's budget (20 epochs of plain gradient ascent, "
        f"rate 0.01) and in a long run towards convergence (Adam, {config.converged_epochs} epochs); rows say "
        "which. SIRL and DSIRL use every paper default and stop by the MCEM rule or after "
        f"{config.sirl_max_iterations} iterations; their EVD is that of the mixture mean (the paper's headline).",
        "",
        "**EVD aggregate.** `evd_mean` is Levine's definition (mean over states of V* - V^pi, design.md section 9); "
        "`evd_sum` sums over states, `evd_l2` is the Euclidean norm. The paper reports 48.9 / 31.1 / 33.7 / 11.3 "
        "(MaxEnt / DeepMaxEnt / SIRL / DSIRL) without naming its aggregate; their scale fits `evd_l2`. They are "
        "not the same measurement (other worlds, other code), so no row here reproduces them.",
        "",
        "Values: mean ± standard error over worlds; 95% t-intervals in summary.json. `converged` counts the worlds "
        "where the fit met its own criterion (baselines: final gradient norm per demo step below 1e-3; SIRL/DSIRL: "
        "the MCEM rule). Deep MaxEnt's likelihood has no maximum for a flexible reward on stochastic dynamics "
        "(it can grow without bound), so its long run is a long run, not a converged one.",
        "",
        "| method | EVD mean | EVD sum | EVD L2 | reward corr. | mispredicted | wall s | converged | paper |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for method, s in summary.items():
        flags = [r["converged"] for r in rows if r["method"] == method]
        paper = PAPER_EVD.get(method.split()[0])
        paper_text = f"{paper}" if paper is not None and "long run" not in method else ""
        lines.append(
            f"| {method} | {_fmt(s['evd_mean'], 4)} | {_fmt(s['evd_sum'], 2)} | {_fmt(s['evd_l2'], 2)} | "
            f"{_fmt(s['reward_correlation'])} | {_fmt(s['misprediction'])} | {_fmt(s['wall_time'], 2)} | "
            f"{sum(flags)}/{len(flags)} | {paper_text} |"
        )
    lines += [
        "",
        "## Distributional methods: mixture mean, heaviest component, draws",
        "",
        "The mixture mean averages parameters across components; for DSIRL these are network weights, whose average "
        "need not be a good network, so the heaviest component's mean and the EVD over draws are shown too.",
        "",
        "| method | EVD mean: mixture mean | heaviest comp. | over draws | EVD L2: mixture mean | heaviest | draws |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = ("evd_mean", "evd_mean_heaviest_component", "evd_mean_draws", "evd_l2", "evd_l2_heaviest_component")
    for method in summary:
        sub = [r for r in rows if r["method"] == method and "iterations" in r]
        if sub:
            cols = [mean_se([r[k] for r in sub]) for k in (*keys, "evd_l2_draws")]
            digits = [4, 4, 4, 2, 2, 2]
            lines.append(f"| {method} | " + " | ".join(_fmt(c, k) for c, k in zip(cols, digits, strict=True)) + " |")
    lines += [
        "",
        "## MCEM convergence",
        "",
        "| world | method | converged | iterations | final N_t |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        if "iterations" in r:
            lines.append(f"| {r['seed']} | {r['method']} | {r['converged']} | {r['iterations']} | {r['final_n']} |")
    lines += [
        "",
        "Not converged means the 3-consecutive relative-change rule (eps_mcem = 1e-2) did not trigger before the "
        "iteration cap; the covariances keep shrinking slowly (design.md section 7). That is the algorithm.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Compare MaxEnt, Deep MaxEnt, SIRL and DSIRL (paper setting).")
    parser.add_argument("--full", action="store_true", help="10 random worlds instead of 2")
    parser.add_argument("--seeds", type=int, default=None, help="number of random worlds")
    parser.add_argument("--out", type=Path, default=Path("results/compare"), help="output folder")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    args = parser.parse_args(argv)
    n = args.seeds if args.seeds is not None else (10 if args.full else 2)
    if n < 1:
        parser.error("--seeds must be >= 1")
    from psirl.runtime import enable_compilation_cache

    enable_compilation_cache()
    config = CompareConfig(seeds=tuple(range(n)))
    payload = run(config, args.out, progress=not args.quiet and sys.stderr.isatty())
    print((args.out / "report.md").read_text())
    print(f"results written to {args.out}/ ({len(payload['rows'])} fits)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
