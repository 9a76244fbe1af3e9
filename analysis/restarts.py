"""Restarts experiment (claim C6): does SIRL's Monte Carlo mechanism help by escaping local minima?

The paper credits the first stage's many random starts with escaping local minima. Two tests, on the recovery
experiment's worlds (same seeds, same demos):

- **Linear MaxEnt has no local minima.** Its log-likelihood is concave in W, so every start should reach one
  optimum. MaxEnt is fitted with the library's converging default from :attr:`RestartsConfig.maxent_starts`
  random starts per world; the spread of the final log-likelihoods, weights and EVDs is reported (a spread of
  weights with one log-likelihood means a flat ridge of optima, not local ones).
- **Deep MaxEnt is not concave.** It is fitted from :attr:`RestartsConfig.deep_restarts` random starts
  (the library's converging default, Adam at 0.005); "best of R" keeps the restart with the highest training
  log-likelihood among the first R. Its EVD is compared with DSIRL's, world by world, with the wall time of
  R restarts beside DSIRL's, so the table shows the comparison at equal compute.

Outputs under ``out``: ``figures/restarts.png``, ``summary.json``, ``report.*`` (fits are not kept: their
metrics are in the rows).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import (
    METHOD_LABELS,
    Budget,
    Setting,
    converging_config,
    fit_method,
    make_trial,
    trial_key,
)
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import mean_se, paired_differences
from psirl.analysis.tables import config_block, fairness_text, format_interval, format_mean_se, table
from psirl.analysis.tasks import TaskStore, run_task


@dataclasses.dataclass(frozen=True)
class RestartsConfig:
    """The restarts experiment. Defaults (= :data:`FULL`): the paper's setting, 20 worlds, 20 MaxEnt starts,
    128 Deep MaxEnt restarts (about DSIRL's wall time on 2 cores), best-of-R at powers of two."""

    setting: Setting = Setting()
    budget: Budget = Budget()
    maxent_starts: int = 20
    deep_restarts: int = 128
    best_of: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128)
    n_trials: int = 20
    seed: int = 0


FULL = RestartsConfig()
#: A first look: 2 worlds, 5 MaxEnt starts, 8 Deep MaxEnt restarts.
QUICK = RestartsConfig(maxent_starts=5, deep_restarts=8, best_of=(1, 2, 4, 8), n_trials=2)


class Task(NamedTuple):
    config: RestartsConfig
    trial: int
    progress: bool
    #: where finished (trial, part) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


#: The figure's caption; the paper states claim C6 (Monte Carlo sampling escapes local minima) in words only.
CAPTION = "Best-of-R Deep MaxEnt and DSIRL; ±1 s.e.; no counterpart in the paper, which states claim C6 in words"


def _starts(config: RestartsConfig, trial: int, family: str, n: int, world, demos) -> list[dict]:
    """``n`` fits of ``family`` (``maxent`` / ``deepmaxent``, the converging defaults) from random starts:
    per start its final weights (MaxEnt only: the networks' are not needed), training log-likelihood (the last
    recorded, on the gradient scale), EVD, steps and wall time."""
    from psirl.irl.maxent import ConvergenceWarning, fit_deep_maxent, fit_maxent
    from psirl.metrics import evaluate_reward

    deep = family == "deepmaxent"
    fit = fit_deep_maxent if deep else fit_maxent
    fit_config = converging_config(deep, config.budget)
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        with warnings.catch_warnings():  # convergence is recorded per start
            warnings.simplefilter("ignore", ConvergenceWarning)
            result = fit(
                trial_key(config.seed, trial, family, "start", i), world.mdp, world.features, demos, config=fit_config
            )
        metrics = evaluate_reward(world.mdp, world.true_reward, result.reward)
        out.append(
            {
                "start": i,
                **({} if deep else {"params": np.asarray(result.params).tolist()}),
                "log_likelihood": float(result.log_likelihood[-1]),
                "evd_mean": float(metrics["evd_mean"]),
                "steps": int(len(result.grad_norm)),
                "converged": bool(result.converged),
                "wall_time": time.perf_counter() - t0,
            }
        )
    return out


def maxent_spread(starts: list[dict]) -> dict:
    """How far apart MaxEnt's optima from several starts are: the range of the final log-likelihoods, the largest
    pairwise distance of the weights relative to their mean norm, the range of the EVDs, the starts converged."""
    w = np.asarray([s["params"] for s in starts])
    ll = np.asarray([s["log_likelihood"] for s in starts])
    evd = np.asarray([s["evd_mean"] for s in starts])
    gaps = [float(np.linalg.norm(a - b)) for j, a in enumerate(w) for b in w[j + 1 :]]
    return {
        "ll_range": float(ll.max() - ll.min()),
        "w_max_distance_rel": (max(gaps) / float(np.linalg.norm(w, axis=1).mean())) if gaps else 0.0,
        "evd_range": float(evd.max() - evd.min()),
        "converged": int(sum(s["converged"] for s in starts)),
        "starts": len(starts),
    }


def best_of(restarts: list[dict], r: int) -> dict:
    """The restart with the highest training log-likelihood among the first ``r``, and the wall time of all
    ``r``."""
    first = restarts[:r]
    best = max(first, key=lambda s: s["log_likelihood"])
    return {**best, "r": r, "total_wall_time": float(sum(s["wall_time"] for s in first))}


def run_trial(task: Task) -> dict:
    """One world: MaxEnt from many starts, Deep MaxEnt's restarts, DSIRL (each a resumable task)."""
    config = task.config
    say = driver.progress_printer(task.progress, "restarts")
    world, demos = make_trial(trial_key(config.seed, task.trial), config.setting)

    def maxent():
        starts = _starts(config, task.trial, "maxent", config.maxent_starts, world, demos)
        return {"starts": starts}, {}

    def deep():
        return {"starts": _starts(config, task.trial, "deepmaxent", config.deep_restarts, world, demos)}, {}

    def dsirl():
        fit = fit_method("dsirl", trial_key(config.seed, task.trial, "dsirl"), world, demos, config.budget)
        keys = ("evd_mean", "wall_time", "converged")
        return {"row": {"trial": task.trial, "method": "dsirl", **{k: fit.row[k] for k in keys}}}, {}

    linear = run_task(task.store, f"trial{task.trial}-maxent-starts", maxent)["starts"]
    restarts = run_task(task.store, f"trial{task.trial}-deepmaxent-restarts", deep)["starts"]
    dsirl_row = run_task(task.store, f"trial{task.trial}-dsirl", dsirl)["row"]
    say(
        f"trial {task.trial}: MaxEnt log-likelihood range {maxent_spread(linear)['ll_range']:.2e}, "
        f"DSIRL EVD {dsirl_row['evd_mean']:.3f}"
    )
    return {"trial": task.trial, "maxent": linear, "deep": restarts, "dsirl": dsirl_row}


@with_staged_output
def run(config: RestartsConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.report import save_manifest, write_report

    if config.n_trials < 1 or config.maxent_starts < 2 or config.deep_restarts < 1:
        raise ValueError("n_trials and deep_restarts must be >= 1 and maxent_starts >= 2")
    if not config.best_of or any(r < 1 or r > config.deep_restarts for r in config.best_of):
        raise ValueError(f"best_of values must lie in 1..deep_restarts={config.deep_restarts}, got {config.best_of}")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "restarts")
    store = TaskStore.open(out, experiment="restarts", config=config)
    tasks = [Task(config, t, progress and executor.name == "inprocess", store) for t in range(config.n_trials)]
    results = executor.map(run_trial, tasks, on_done=driver.task_meter(say, store, total=3 * len(tasks)))

    spreads = [{"trial": res["trial"], **maxent_spread(res["maxent"])} for res in results]
    rows = [res["dsirl"] for res in results]
    for res in results:
        for r in config.best_of:
            b = best_of(res["deep"], r)
            rows.append(
                {
                    "trial": res["trial"],
                    "method": f"deepmaxent_best_of_{r}",
                    "evd_mean": b["evd_mean"],
                    "wall_time": b["total_wall_time"],
                    "converged": b["converged"],
                }
            )
    summary = {
        "maxent": {k: mean_se([s[k] for s in spreads]) for k in ("ll_range", "w_max_distance_rel", "evd_range")},
        "maxent_converged": int(sum(s["converged"] for s in spreads)),
        "maxent_fits": int(sum(s["starts"] for s in spreads)),
        "best_of": {
            r: {
                "evd_mean": mean_se([x["evd_mean"] for x in rows if x["method"] == f"deepmaxent_best_of_{r}"]),
                "wall_time": mean_se([x["wall_time"] for x in rows if x["method"] == f"deepmaxent_best_of_{r}"]),
                # DSIRL minus best-of-R, world by world
                "dsirl_minus": {
                    k: v
                    for k, v in paired_differences(
                        [x for x in rows if x["method"] in ("dsirl", f"deepmaxent_best_of_{r}")],
                        baseline=f"deepmaxent_best_of_{r}",
                    )["dsirl"].items()
                    if k != "differences"
                },
            }
            for r in config.best_of
        },
        "dsirl": {k: mean_se([x[k] for x in rows if x["method"] == "dsirl"]) for k in ("evd_mean", "wall_time")},
    }
    save_figure(plot_restarts(summary, config), out / "figures" / "restarts.png")
    payload = {
        "experiment": "restarts",
        "config": dataclasses.asdict(config),
        "maxent_spread": spreads,
        "rows": rows,
        "summary": summary,
    }
    write_json(out / "summary.json", payload)
    save_manifest(out, "Restarts and local minima (claim C6)", _report_blocks(config, summary))
    write_report(out)
    return payload


def plot_restarts(summary: dict, config: RestartsConfig):
    """Deep MaxEnt's EVD (best of R restarts by training likelihood) against R, DSIRL's as a band; error bars
    ±1 s.e. over worlds."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.subplots()
    rs = list(config.best_of)
    mean = [summary["best_of"][r]["evd_mean"]["mean"] for r in rs]
    se = [np.nan_to_num(summary["best_of"][r]["evd_mean"]["se"]) for r in rs]
    ax.errorbar(rs, mean, yerr=se, fmt="-o", capsize=3, label="Deep MaxEnt, best of R restarts")
    d = summary["dsirl"]["evd_mean"]
    line = ax.axhline(d["mean"], color="C1", label=METHOD_LABELS["dsirl"])
    half = 0.0 if math.isnan(d["se"]) else d["se"]
    ax.axhspan(d["mean"] - half, d["mean"] + half, color=line.get_color(), alpha=0.2)
    ax.set_xscale("log", base=2)
    ax.set_xticks(rs, [str(r) for r in rs])
    ax.minorticks_off()
    ax.set_xlabel("restarts R (best by training log-likelihood)")
    ax.set_ylabel("EVD mean (mean ± s.e. over worlds)")
    ax.set_title(f"Restarts vs DSIRL ({config.n_trials} worlds; no paper figure: claim C6)")
    ax.legend(fontsize=8)
    return fig


def _report_blocks(config: RestartsConfig, summary: dict) -> list[dict]:
    s = config.setting
    m = summary["maxent"]
    dsirl_wall = summary["dsirl"]["wall_time"]["mean"]
    rows = []
    for r in config.best_of:
        b = summary["best_of"][r]
        d = b["dsirl_minus"]
        rows.append(
            [
                str(r),
                format_mean_se(b["evd_mean"], 4),
                format_mean_se(b["wall_time"], 1),
                f"{b['wall_time']['mean'] / dsirl_wall:.2f}",
                format_mean_se(d, 4),
                format_interval(d, 4),
                f"{d['wins']}/{d['n']}",
            ]
        )
    return [
        {
            "type": "text",
            "text": f"The recovery experiment's worlds ({s.grid_size}x{s.grid_size} objectworld, {s.n_objects} "
            f"objects, {s.n_demos} optimal demos of length {s.demo_length}), {config.n_trials} worlds.",
        },
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, ("maxent", "deepmaxent", "dsirl"))],
        {"type": "heading", "text": "Linear MaxEnt: one optimum", "level": 2},
        table(
            f"MaxEnt (converging default) from {config.maxent_starts} random starts per world: the spread of what "
            f"the starts reach, mean ± s.e. over worlds ({summary['maxent_converged']}/{summary['maxent_fits']} "
            "fits converged)",
            ["quantity", "spread over starts"],
            [
                ["range of the final training log-likelihood", format_mean_se(m["ll_range"], 6)],
                ["largest pairwise ||W - W'|| / mean ||W||", format_mean_se(m["w_max_distance_rel"], 4)],
                ["range of EVD mean", format_mean_se(m["evd_range"], 4)],
            ],
        ),
        {"type": "heading", "text": "Deep MaxEnt with restarts against DSIRL", "level": 2},
        {"type": "figure", "path": "figures/restarts.png", "caption": CAPTION},
        table(
            "Deep MaxEnt, best of the first R restarts by training log-likelihood, and DSIRL minus it world by "
            f"world (negative: DSIRL better). DSIRL's wall time: {format_mean_se(summary['dsirl']['wall_time'], 1)} s "
            f"per world; its EVD {format_mean_se(summary['dsirl']['evd_mean'], 4)}. Equal compute is the row "
            "whose wall-time ratio is near 1 (both measured in this run).",
            ["R", "EVD best of R", "wall s (R fits)", "wall / DSIRL's", "DSIRL − best of R", "95% CI", "DSIRL wins"],
            rows,
        ),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]


#: The command line: ``python -m psirl.analysis.restarts`` and ``psirl experiment restarts``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/restarts",
    full_help="20 worlds, 20 MaxEnt starts, 128 Deep MaxEnt restarts",
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
