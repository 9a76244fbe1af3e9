"""The budget panel (claim C1): the baselines' EVD as a function of their training budget.

The paper trains MaxEnt and Deep MaxEnt for 20 plain gradient steps of rate 0.01 (on the mean scale), which
barely moves the weights; SIRL and DSIRL run to their MCEM rule. The panel refits each baseline of a trial
from the *same* random start (the key of its paper-budget fit) for a growing number of steps, with the paper's
update and with Adam at the long run's rate, and once more with the library's converging default (stop at
``grad_tol``), so the report shows where the paper's ordering appears and where it goes away.

- :func:`panel_fits`: the panel's rows for one trial (one fit per family x update x budget).
- :func:`panel_stats`, :func:`panel_paired`: mean ± s.e. per budget; SIRL / DSIRL minus the baseline per
  budget, world by world.
- :func:`plot_panel`, :func:`panel_blocks`: the figure and the report's blocks.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

from psirl.analysis.methods import METHOD_LABELS, Budget, converging_config, trial_key
from psirl.analysis.stats import mean_se

#: The families of the panel: each baseline and the distributional method it is compared with.
FAMILIES = {"maxent": "sirl", "deepmaxent": "dsirl"}
#: The updates of the panel: the paper's (plain gradient ascent at 0.01) and Adam at the long run's rate.
UPDATES = ("paper", "adam")
#: The label of the converging default's point.
CONVERGED = "converged"
#: The panel's caption; the paper reports the baselines at one budget only (its Fig. 1).
BUDGET_CAPTION = (
    "EVD mean against the baselines' budget; error bars ±1 s.e.; no counterpart in the paper, which reports the "
    "baselines at one budget (its Fig. 1)"
)


def _config(family: str, update: str, epochs, budget: Budget):
    from psirl.irl.maxent import PointFitConfig

    deep = family == "deepmaxent"
    if epochs == CONVERGED:  # the library's default: stop at grad_tol, at most its cap
        return converging_config(deep, budget)
    if update == "paper":
        return PointFitConfig.paper(epochs=int(epochs), gradient_scale=budget.gradient_scale)
    return PointFitConfig(
        epochs=int(epochs),
        optimizer="adam",
        learning_rate=budget.deep_long_lr if deep else budget.long_lr,
        stop_at_grad_tol=False,
        gradient_scale=budget.gradient_scale,
    )


def families_of(methods) -> list[str]:
    """The panel's families among a run's methods: a baseline whose paper-budget or long run is there."""
    return [f for f in FAMILIES if f in methods or f"{f}_long" in methods]


def panel_points(epochs: tuple[int, ...]) -> list[tuple[str, object]]:
    """``(update, epochs)`` of every panel fit of a family: each update at each budget, then the converged one."""
    return [(u, int(e)) for u in UPDATES for e in epochs] + [("default", CONVERGED)]


def panel_fits(seed: int, trial: int, world, demos, budget: Budget, epochs: tuple[int, ...], families) -> list[dict]:
    """The panel's rows of one trial: for each family, every :func:`panel_points` fit from the family's
    paper-budget key (``trial_key(seed, trial, family)``), with its EVD mean, steps run and convergence."""
    from psirl.irl.maxent import ConvergenceWarning, fit_deep_maxent, fit_maxent
    from psirl.metrics import evaluate_reward

    rows = []
    for family in families:
        fit = fit_deep_maxent if family == "deepmaxent" else fit_maxent
        for update, e in panel_points(epochs):
            t0 = time.perf_counter()
            with warnings.catch_warnings():  # the rows record convergence
                warnings.simplefilter("ignore", ConvergenceWarning)
                result = fit(
                    trial_key(seed, trial, family),
                    world.mdp,
                    world.features,
                    demos,
                    config=_config(family, update, e, budget),
                )
            metrics = evaluate_reward(world.mdp, world.true_reward, result.reward)
            rows.append(
                {
                    "trial": trial,
                    "family": family,
                    "update": update,
                    "epochs": e,
                    "steps": len(result.grad_norm),
                    "converged": bool(result.converged),
                    "evd_mean": float(metrics["evd_mean"]),
                    "wall_time": time.perf_counter() - t0,
                }
            )
    return rows


def panel_stats(panel: list[dict]) -> dict:
    """``{family: {update: [{"epochs", "evd_mean": mean_se, "steps": mean_se, "converged": count}]}}``."""
    out: dict = {}
    for row in panel:
        out.setdefault(row["family"], {}).setdefault(row["update"], {}).setdefault(row["epochs"], []).append(row)
    return {
        family: {
            update: [
                {
                    "epochs": e,
                    "evd_mean": mean_se([r["evd_mean"] for r in rs]),
                    "steps": mean_se([r["steps"] for r in rs]),
                    "converged": int(sum(r["converged"] for r in rs)),
                }
                for e, rs in points.items()
            ]
            for update, points in updates.items()
        }
        for family, updates in out.items()
    }


def panel_paired(panel: list[dict], rows: list[dict]) -> dict:
    """``{family: {update: [{"epochs", **mean_se, "wins"}]}}``: per budget, the world-by-world difference
    ``EVD(distributional method) - EVD(baseline at that budget)`` (:data:`FAMILIES`), ``wins`` the worlds where
    the distributional method's EVD is lower."""
    out: dict = {}
    for family, method in FAMILIES.items():
        ours = {r["trial"]: r["evd_mean"] for r in rows if r["method"] == method}
        if not ours:
            continue
        for row in panel:
            if row["family"] == family and row["trial"] in ours:
                key = (row["update"], row["epochs"])
                out.setdefault(family, {}).setdefault(key, []).append(ours[row["trial"]] - row["evd_mean"])
    return {
        family: {
            update: [
                {"epochs": e, **mean_se(d), "wins": int(sum(x < 0 for x in d))}
                for (u, e), d in points.items()
                if u == update
            ]
            for update in dict.fromkeys(u for u, _ in points)
        }
        for family, points in out.items()
    }


def plot_panel(stats: dict, summary: dict, epochs: tuple[int, ...]):
    """EVD mean ± s.e. of each baseline against its budget (log axis; the converged default at the right), with
    SIRL's and DSIRL's EVD as horizontal bands (paper Fig. 1's comparison, over budgets)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.2, 4.4), layout="constrained")
    ax = fig.subplots()
    x_conv = max(epochs) * 2.5
    labels = {"paper": "plain gradient, rate 0.01 (the paper's)", "adam": "Adam"}
    for family, updates in stats.items():
        for update, points in updates.items():
            if update == "default":
                p = points[0]
                ax.errorbar(
                    [x_conv],
                    [p["evd_mean"]["mean"]],
                    yerr=[0.0 if math.isnan(p["evd_mean"]["se"]) else p["evd_mean"]["se"]],
                    fmt="s",
                    capsize=3,
                    label=f"{METHOD_LABELS[family].split(' (')[0]}, converged default",
                )
                continue
            x = [p["epochs"] for p in points]
            y = np.array([p["evd_mean"]["mean"] for p in points])
            se = np.array([0.0 if math.isnan(p["evd_mean"]["se"]) else p["evd_mean"]["se"] for p in points])
            ax.errorbar(
                x,
                y,
                yerr=se,
                fmt="--o" if update == "paper" else "-o",
                capsize=3,
                label=f"{METHOD_LABELS[family].split(' (')[0]}, {labels[update]}",
            )
    for method, colour, style in (("sirl", "black", "-"), ("dsirl", "dimgrey", ":")):
        if method in summary:
            s = summary[method]["evd_mean"]
            se = 0.0 if s["se"] is None or math.isnan(s["se"]) else s["se"]
            ax.axhline(s["mean"], lw=1.5, color=colour, ls=style, label=f"{METHOD_LABELS[method]} ± s.e.")
            ax.axhspan(s["mean"] - se, s["mean"] + se, color=colour, alpha=0.12)
    ax.set_xscale("log")
    ticks = [*epochs, x_conv]
    ax.set_xticks(ticks, [*map(str, epochs), "conv."])
    ax.minorticks_off()
    ax.set_xlabel("training budget (gradient steps)")
    ax.set_ylabel("EVD mean (mean ± s.e. over worlds)")
    ax.set_title("Baselines' EVD against their budget (paper Fig. 1 compares at 20 steps)")
    ax.legend(fontsize=7)
    return fig


def panel_blocks(stats: dict, paired: dict, figure: str) -> list[dict]:
    """The report's budget-panel section: the figure and the paired table per family and budget."""
    from psirl.analysis.tables import format_interval, format_mean_se

    rows = []
    for family, updates in paired.items():
        method = FAMILIES[family]
        for update, points in updates.items():
            steps = {p["epochs"]: p for p in stats[family][update]}
            for p in points:
                s = steps[p["epochs"]]
                rows.append(
                    [
                        f"{METHOD_LABELS[method]} − {METHOD_LABELS[family].split(' (')[0]}",
                        {"paper": "plain 0.01", "adam": "Adam", "default": "converged default"}[update],
                        str(p["epochs"]),
                        format_mean_se(s["steps"], 0),
                        f"{s['converged']}/{s['evd_mean']['n']}",
                        format_mean_se(s["evd_mean"], 4),
                        format_mean_se(p, 4),
                        format_interval(p, 4),
                        f"{p['wins']}/{p['n']}",
                    ]
                )
    return [
        {"type": "heading", "text": "Budget panel", "level": 2},
        {
            "type": "text",
            "text": "Each baseline refitted from the same random start as its paper-budget fit, for a growing "
            "number of steps (the paper's update: plain gradient ascent at 0.01; and Adam at the long run's rate), "
            "and with the library's converging default (stop when the gradient norm per demo step is below "
            "grad_tol). The paper's ordering (Fig. 1) holds where the paired difference's interval lies below zero.",
        },
        {"type": "figure", "path": figure, "caption": BUDGET_CAPTION},
        {
            "type": "table",
            "caption": "The distributional method minus the baseline at each budget, world by world: mean ± s.e., "
            "95% t-interval, wins / worlds (negative: SIRL / DSIRL better)",
            "columns": [
                "comparison",
                "update",
                "budget",
                "steps run",
                "converged",
                "baseline EVD",
                "difference",
                "95% CI",
                "wins / worlds",
            ],
            "rows": rows,
        },
    ]
