"""Robust experiment: does a risk-averse policy (BROIL) lose less under the true reward when the demos leave it
ambiguous? (psirl.broil)

In each world of the paper's setting, with 1 or 3 optimal demos of length 5, BIRL (by SVI at its defaults:
:attr:`RobustConfig.birl`) gives reward draws. Policies: the optimal policy of the posterior-mean reward, and BROIL
(:func:`psirl.broil.broil_policy`) at each ``lam`` in :attr:`RobustConfig.lams`, robust (``psi = r . u``) and regret
(against the demos' occupancy). Per policy: its true EVD (mean over states of ``V* - V^pi`` under the world's true
reward) and, under the draws, its expected return and CVaR (the robust ``psi``: the frontier). Over worlds the
report gives the true EVD's mean (± s.e.) and 90th percentile, and the paired difference BROIL - mean policy of the
true EVD (mean, 95% t-interval) and of its 90th percentile (95% bootstrap interval over worlds).

The hand-built ambiguous layout (demos that never visit a region of bad reward, as BROIL's lava corridor) is not
part of this run.

Outputs under ``out``: ``figures/robust.png``, ``summary.json``, ``report.*``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import Budget, Setting, fit_method, make_world, trial_key
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import mean_se
from psirl.analysis.tables import config_block, format_interval, format_mean_se, table
from psirl.analysis.tasks import TaskStore, run_task
from psirl.irl.birl import BIRLConfig

#: The tail of the true EVD over worlds that the report gives beside its mean.
TAIL = 0.9


@dataclasses.dataclass(frozen=True)
class RobustConfig:
    """The robust experiment. Defaults (= :data:`FULL`): 50 worlds of the paper's setting, 1 and 3 demos of length
    5, BIRL by SVI at its defaults, BROIL at lam 0 / 0.5 / 0.9 (robust and regret), CVaR at alpha 0.95."""

    setting: Setting = Setting()
    birl: BIRLConfig = BIRLConfig(inference="svi")
    demo_counts: tuple[int, ...] = (1, 3)
    demo_length: int = 5
    lams: tuple[float, ...] = (0.0, 0.5, 0.9)
    alpha: float = 0.95
    n_boot: int = 2000
    n_trials: int = 50
    seed: int = 0


FULL = RobustConfig()
#: A first look: 3 worlds, a short SVI (labelled in the report).
QUICK = RobustConfig(birl=BIRLConfig(inference="svi", svi_steps=300, svi_restarts=2, num_samples=300), n_trials=3)


class Task(NamedTuple):
    config: RobustConfig
    trial: int
    n_demos: int
    store: TaskStore | None = None


def policy_names(config: RobustConfig) -> list[str]:
    """``mean`` and ``broil_{robust,regret}_lam{lam}`` for each lam, in report order."""
    return ["mean", *[f"broil_{kind}_lam{lam:g}" for kind in ("robust", "regret") for lam in config.lams]]


def true_evd(mdp, true_reward, policy) -> float:
    """``mean_s V*(s) - V^pi(s)`` under the true reward (psirl.bounds' loss, scaled back from reward ranges)."""
    from psirl.bounds import policy_losses

    r = np.asarray(true_reward, dtype=np.float64)
    return float(policy_losses(mdp, r[None], policy).loss[0] * (r.max() - r.min()))


def run_world(task: Task) -> dict:
    """One (world, demo count): BIRL's draws, then every policy's true EVD, expected return and CVaR."""
    config = task.config

    def compute():
        from psirl.bounds import optimal_policy_matrix, reward_draw_matrix
        from psirl.broil import broil_policy, demo_occupancy, occupancy_of_policy, return_figures
        from psirl.demos import optimal_policy, sample_demos

        world = make_world(trial_key(config.seed, task.trial, "world"), config.setting)
        mdp = world.mdp
        demos = sample_demos(
            trial_key(config.seed, task.trial, "demos", task.n_demos),
            mdp,
            optimal_policy(mdp, world.true_reward),
            n=task.n_demos,
            length=config.demo_length,
        )
        fit = fit_method(
            "birl", trial_key(config.seed, task.trial, task.n_demos, "birl"), world, demos, Budget(birl=config.birl)
        )
        draws = reward_draw_matrix(fit.tree).astype(np.float64)
        u_e = demo_occupancy(demos, mdp.n_states, mdp.n_actions, float(mdp.discount))
        policies = {"mean": optimal_policy_matrix(mdp, draws.mean(axis=0))}
        status = {}
        for kind in ("robust", "regret"):
            for lam in config.lams:
                res = broil_policy(
                    mdp, draws, lam=lam, alpha=config.alpha, regret_occupancy=u_e if kind == "regret" else None
                )
                policies[f"broil_{kind}_lam{lam:g}"] = res.policy
                status[f"broil_{kind}_lam{lam:g}"] = res.status
        out = {}
        for name, pi in policies.items():
            expected, tail = return_figures(draws, occupancy_of_policy(mdp, pi), config.alpha)  # the robust return
            out[name] = {"true_evd": true_evd(mdp, world.true_reward, pi), "expected_return": expected, "cvar": tail}
        row = {
            "trial": task.trial,
            "n_demos": task.n_demos,
            "policies": out,
            "n_draws": len(draws),
            "wall_time": float(fit.row["wall_time"]),
            "lp_status": status,
        }
        return {"row": row}, {}

    return run_task(task.store, f"trial{task.trial}-n{task.n_demos}", compute)["row"]


def _tail(values) -> float:
    return float(np.quantile(np.asarray(values, dtype=np.float64), TAIL))


def summarise(rows: list[dict], config: RobustConfig) -> dict:
    """Per count and policy: true EVD (mean ± s.e., 90th percentile), expected return and CVaR; paired BROIL - mean
    (t-interval of the per-world differences; bootstrap interval of the difference of 90th percentiles)."""
    rng = np.random.default_rng(config.seed)
    out = []
    for n in config.demo_counts:
        sub = sorted((r for r in rows if r["n_demos"] == n), key=lambda r: r["trial"])
        base = np.array([r["policies"]["mean"]["true_evd"] for r in sub])
        for name in policy_names(config):
            evd = np.array([r["policies"][name]["true_evd"] for r in sub])
            cell = {
                "n_demos": n,
                "policy": name,
                "true_evd": mean_se(evd),
                "true_evd_tail": _tail(evd),
                "expected_return": mean_se([r["policies"][name]["expected_return"] for r in sub]),
                "cvar": mean_se([r["policies"][name]["cvar"] for r in sub]),
            }
            if name != "mean":
                cell["paired"] = {**mean_se(evd - base), "wins": int(np.sum(evd < base))}
                idx = rng.integers(len(evd), size=(config.n_boot, len(evd)))
                boot = np.quantile(evd[idx], TAIL, axis=1) - np.quantile(base[idx], TAIL, axis=1)
                cell["paired_tail"] = {
                    "diff": _tail(evd) - _tail(base),
                    "lo": float(np.quantile(boot, 0.025)),
                    "hi": float(np.quantile(boot, 0.975)),
                }
            out.append(cell)
    return {"cells": out}


@with_staged_output
def run(config: RobustConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.report import save_manifest, write_report

    if config.n_trials < 2 or not config.demo_counts:
        raise ValueError("n_trials must be >= 2 (paired intervals) and demo_counts non-empty")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "robust")
    store = TaskStore.open(out, experiment="robust", config=config)
    tasks = [Task(config, t, n, store) for t in range(config.n_trials) for n in config.demo_counts]
    rows = executor.map(run_world, tasks, on_done=driver.task_meter(say, store, total=len(tasks)))
    summary = summarise(rows, config)
    save_figure(plot_robust(summary, config), out / "figures" / "robust.png")
    payload = {"experiment": "robust", "config": dataclasses.asdict(config), "rows": rows, "summary": summary}
    write_json(out / "summary.json", payload)
    save_manifest(out, "Risk-averse policies (BROIL) under ambiguous demos", _report_blocks(config, summary))
    write_report(out)
    return payload


def plot_robust(summary: dict, config: RobustConfig):
    """Per demo count: the frontier (expected return against CVaR under the draws, ±1 s.e. over worlds) and the
    true EVD per policy (mean ± 1 s.e., and the 90th percentile over worlds)."""
    from matplotlib.figure import Figure

    counts = list(config.demo_counts)
    fig = Figure(figsize=(9.0, 3.4 * len(counts)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(counts), 2))
    names = policy_names(config)
    for row, n in zip(axes, counts, strict=True):
        cells = {c["policy"]: c for c in summary["cells"] if c["n_demos"] == n}
        for i, name in enumerate(names):
            c = cells[name]
            row[0].errorbar(
                c["cvar"]["mean"],
                c["expected_return"]["mean"],
                xerr=np.nan_to_num(c["cvar"]["se"]),
                yerr=np.nan_to_num(c["expected_return"]["se"]),
                fmt="o",
                ms=4,
                capsize=2,
                label=name,
                color=f"C{i}",
            )
        row[0].set_xlabel("CVaR of the return under the draws")
        row[0].set_ylabel("expected return under the draws")
        row[0].set_title(f"{n} demo(s): frontier")
        x = np.arange(len(names))
        row[1].errorbar(
            x,
            [cells[k]["true_evd"]["mean"] for k in names],
            yerr=[np.nan_to_num(cells[k]["true_evd"]["se"]) for k in names],
            fmt="o",
            capsize=2,
            label="mean ± s.e.",
        )
        row[1].plot(x, [cells[k]["true_evd_tail"] for k in names], "v", label=f"{TAIL:.0%} percentile")
        row[1].set_xticks(x, names, rotation=60, fontsize=6)
        row[1].set_ylabel("true EVD mean")
        row[1].set_title(f"{n} demo(s): true EVD over worlds")
        row[1].legend(fontsize=7)
    axes[0, 0].legend(fontsize=6)
    return fig


def _report_blocks(config: RobustConfig, summary: dict) -> list[dict]:
    s = config.setting
    quick = config != FULL
    rows = []
    for c in summary["cells"]:
        paired, tail = c.get("paired"), c.get("paired_tail")
        rows.append(
            [
                str(c["n_demos"]),
                c["policy"],
                format_mean_se(c["true_evd"], 4),
                f"{c['true_evd_tail']:.4f}",
                format_mean_se(c["expected_return"], 3),
                format_mean_se(c["cvar"], 3),
                "–" if paired is None else f"{format_mean_se(paired, 4)} {format_interval(paired, 4)}",
                "–" if tail is None else f"{tail['diff']:.4f} [{tail['lo']:.4f}, {tail['hi']:.4f}]",
            ]
        )
    return [
        {
            "type": "text",
            "text": f"{config.n_trials} worlds of the paper's setting ({s.grid_size}x{s.grid_size} objectworld, "
            f"{s.n_objects} objects), {', '.join(map(str, config.demo_counts))} optimal demo(s) of length "
            f"{config.demo_length}; reward draws from BIRL by {config.birl.inference.upper()}; CVaR at alpha "
            f"{config.alpha:g}. The hand-built ambiguous layout is not part of this run."
            + (" **Reduced budgets (not the full run): read as a first look.**" if quick else ""),
        },
        {
            "type": "figure",
            "path": "figures/robust.png",
            "caption": "Left: expected return against CVaR under the draws (error bars ±1 s.e. over worlds); right: "
            "true EVD per policy (±1 s.e. over worlds, and the 90th percentile); no counterpart in the paper.",
        },
        table(
            "True EVD over worlds (mean ± s.e., 90th percentile), expected return and CVaR under the draws, and "
            "BROIL minus the mean policy world by world (true EVD: mean ± s.e. and 95% t-interval; its 90th "
            "percentile: difference and 95% bootstrap interval over worlds; negative: BROIL better)",
            ["demos", "policy", "true EVD", "90th pct", "E[return]", "CVaR", "BROIL - mean", "tail: BROIL - mean"],
            rows,
        ),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]


#: The command line: ``python -m psirl.analysis.robust`` and ``psirl experiment robust``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/robust",
    full_help="50 worlds, 1 and 3 demos, BIRL by SVI, BROIL at lam 0 / 0.5 / 0.9",
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
