"""Robustness experiment (paper Fig. 2): the generative algorithm's robust solution set.

For each trial world, SIRL and DSIRL are fitted (paper defaults), then Algorithm 2
(:func:`psirl.irl.generative.solution_set`) draws candidate weights from the fitted mixture and keeps those
with ``EVD < eps`` that lie farther than ``delta`` from every member already kept. Thresholds: given in the
config, or (``None``) derived from the fit and recorded: ``eps`` = the :attr:`RobustnessConfig.evd_quantile`
quantile of EVD over 1024 draws, ``delta`` = :attr:`RobustnessConfig.distance_scale` times the median
distance of a draw from the mixture mean.

Outputs under ``out``: ``fits/trial{t}_{method}.nc`` (the fit) and ``fits/trial{t}_{method}_solutions.nc``
(members, EVDs, acceptance statistics as attrs), ``figures/solutions_trial{t}_{method}.png`` (heat maps: true
reward, the mixture mean's reward, each member with its EVD), ``summary.json``, ``report.*``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import METHOD_LABELS, Budget, Setting, fit_method, make_trial, trial_key
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import mean_se, paired_differences
from psirl.analysis.tables import config_block, fairness_text, format_interval, format_mean_se, table
from psirl.analysis.tasks import TaskStore, run_task


@dataclasses.dataclass(frozen=True)
class RobustnessConfig:
    """The robustness experiment. Defaults (= :data:`FULL`): the paper's setting, SIRL and DSIRL, 3 worlds."""

    setting: Setting = Setting()
    budget: Budget = Budget()
    methods: tuple[str, ...] = ("sirl", "dsirl")
    size: int = 6
    evd_below: float | None = None
    evd_quantile: float = 0.5
    min_distance: float | None = None
    distance_scale: float = 0.5
    max_draws: int = 10_000
    n_trials: int = 10
    seed: int = 0
    #: point estimates fitted on the same worlds, the baselines of the paired table
    reference: tuple[str, ...] = ("maxent", "maxent_long")


FULL = RobustnessConfig()
QUICK = RobustnessConfig(n_trials=1, size=4, max_draws=2048)

#: The trials whose solution sets are drawn as figures (the others are in the tables).
FIGURE_TRIALS = 3
#: The set's statistics summarised over worlds (claim C3: rewards of different patterns, all with small EVD).
SET_STATISTICS = {
    "member_evd_mean": "members' EVD, mean",
    "member_evd_max": "members' EVD, max",
    "evd_mixture_mean": "mixture mean's EVD",
    "member_distance_mean": "pairwise ||W - W'||, mean",
    "member_reward_corr_mean": "pairwise reward correlation, mean",
    "member_reward_corr_min": "pairwise reward correlation, min",
    "member_true_corr_mean": "members' correlation with the true reward, mean",
}


#: Draws used to set the data-driven thresholds.
PROBE_DRAWS = 1024


class Task(NamedTuple):
    config: RobustnessConfig
    trial: int
    progress: bool
    #: where finished (trial, method) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


def run_trial(task: Task) -> dict:
    from psirl.metrics import evd_function

    config = task.config
    world, demos = make_trial(trial_key(config.seed, task.trial), config.setting)
    evd_of = evd_function(world.mdp, world.true_reward)
    rows, trees, panels = [], {}, {}
    for name in config.methods:
        compute = functools.partial(_solutions, task, name, world, demos, evd_of)
        done = run_task(task.store, f"trial{task.trial}-{name}", compute)
        rows.append(done["row"])
        trees[name], trees[f"{name}_solutions"] = done["trees"]["fit"], done["trees"]["solutions"]
        panels[name] = [(np.asarray(reward), label) for reward, label in done["panels"]]
    references = []
    for name in config.reference:

        def compute(name=name):
            fit = fit_method(name, trial_key(config.seed, task.trial, name), world, demos, config.budget)
            keys = ("evd_mean", "reward_correlation", "wall_time", "converged")
            return {"row": {"trial": task.trial, "method": name, **{k: fit.row[k] for k in keys}}}, {}

        references.append(run_task(task.store, f"trial{task.trial}-{name}", compute)["row"])
    return {"trial": task.trial, "rows": rows, "references": references, "trees": trees, "panels": panels}


def _pairwise_correlations(rewards: np.ndarray) -> list[float]:
    """Pearson correlations of every pair of rows of ``rewards[member, s]``."""
    corr = np.corrcoef(rewards)
    return [float(corr[i, j]) for i in range(len(rewards)) for j in range(i)]


def set_statistics(members: np.ndarray, member_rewards: np.ndarray, evds, true_reward) -> dict:
    """The spread and quality of a solution set: its members' EVDs (mean, max), the mean pairwise distance of
    their weights, their rewards' pairwise correlations (mean, min: low means different patterns) and their
    correlations with the true reward. ``None`` where the set is too small for the statistic."""
    n = len(members)
    evds = np.asarray(evds, dtype=float)
    distances = [float(np.linalg.norm(a - b)) for j, a in enumerate(members) for b in members[j + 1 :]]
    corr = _pairwise_correlations(member_rewards) if n >= 2 else []
    true = [float(np.corrcoef(r, true_reward)[0, 1]) for r in member_rewards]
    return {
        "member_evd_mean": float(evds.mean()) if n else None,
        "member_evd_max": float(evds.max()) if n else None,
        "member_distance_mean": float(np.mean(distances)) if distances else None,
        "member_reward_corr_mean": float(np.mean(corr)) if corr else None,
        "member_reward_corr_min": float(np.min(corr)) if corr else None,
        "member_true_corr_mean": float(np.mean(true)) if true else None,
    }


def _solutions(task: Task, name: str, world, demos, evd_of):
    """One (trial, method) task: the fit, its solution set, the row and the panels of its figure."""
    from psirl.irl.generative import solution_set
    from psirl.metrics import evd_of_rewards
    from psirl.mixture import sample

    config = task.config
    say = driver.progress_printer(task.progress, "robustness")
    fit = fit_method(
        name, trial_key(config.seed, task.trial, name), world, demos, config.budget, progress=task.progress
    )

    def evd_fn(w, fit=fit):
        return evd_of(fit.rewards_of(w, world.features).T).mean

    k_probe, k_set = jax.random.split(trial_key(config.seed, task.trial, name, "solutions"))
    probe = np.asarray(sample(k_probe, fit.mixture, PROBE_DRAWS))
    probe_evd = evd_of_rewards(evd_of, fit.rewards_of(probe, world.features)).mean
    eps = config.evd_below if config.evd_below is not None else float(np.quantile(probe_evd, config.evd_quantile))
    eps = max(eps, 1e-9)
    delta = (
        config.min_distance
        if config.min_distance is not None
        else config.distance_scale * float(np.median(np.linalg.norm(probe - fit.params, axis=1)))
    )
    found = solution_set(
        k_set, fit.mixture, evd_fn, size=config.size, evd_below=eps, min_distance=delta, max_draws=config.max_draws
    )
    member_rewards = fit.rewards_of(found.members, world.features) if len(found.members) else np.zeros((0, 1))
    gaps = [float(np.linalg.norm(a - b)) for j, a in enumerate(found.members) for b in found.members[j + 1 :]]
    row = {
        "trial": task.trial,
        "method": name,
        "evd_below": eps,
        "min_distance": delta,
        "n_members": int(len(found.members)),
        "n_drawn": int(found.n_drawn),
        "n_below_threshold": int(found.n_below_threshold),
        "n_rejected_separation": int(found.n_rejected_separation),
        "complete": bool(found.complete),
        "member_evds": [float(e) for e in found.evds],
        "min_member_gap": min(gaps) if gaps else None,
        "evd_mixture_mean": fit.row["evd_mean"],
        **set_statistics(np.asarray(found.members), member_rewards, found.evds, np.asarray(world.true_reward)),
    }
    panels = [
        (np.asarray(world.true_reward), "true reward"),
        (fit.reward, f"mixture mean, EVD {row['evd_mixture_mean']:.3f}"),
    ]
    panels += [(r, f"member {j}, EVD {e:.3f}") for j, (r, e) in enumerate(zip(member_rewards, found.evds, strict=True))]
    say(
        f"trial {task.trial} {name}: {row['n_members']}/{config.size} members from {row['n_drawn']} draws "
        f"(eps {eps:.4f}, delta {delta:.3f})"
    )
    trees = {"fit": fit.tree, "solutions": _solutions_tree(found, member_rewards, row)}
    return {"row": row, "panels": panels}, trees


def _solutions_tree(found, member_rewards, row):
    import xarray as xr

    ds = xr.Dataset(
        {
            "W": (("member", "weight"), np.asarray(found.members)),
            "evd": (("member",), np.asarray(found.evds)),
            "reward": (("member", "state"), member_rewards if len(found.members) else np.zeros((0, 0))),
        },
        attrs={k: v for k, v in row.items() if isinstance(v, int | float | str) and not isinstance(v, bool)}
        | {"complete": int(row["complete"])},
    )
    return xr.DataTree.from_dict({"/": xr.Dataset(attrs={"method": "solution_set"}), "solutions": ds})


@with_staged_output
def run(config: RobustnessConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.plots import plot_reward_panels
    from psirl.report import save_manifest, write_report
    from psirl.results import save_result

    if config.n_trials < 1 or config.size < 1:
        raise ValueError("n_trials and size must be >= 1")
    for name in config.methods:
        if name not in ("sirl", "dsirl"):
            raise ValueError(f"robustness needs a mixture: method {name!r} is not sirl or dsirl")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "robustness")
    store = TaskStore.open(out, experiment="robustness", config=config)
    tasks = [Task(config, t, progress and executor.name == "inprocess", store) for t in range(config.n_trials)]
    meter = driver.task_meter(say, store, total=len(tasks) * len(config.methods))
    results = executor.map(run_trial, tasks, on_done=meter)
    rows, references, figures = [], [], []
    for res in results:
        t = res["trial"]
        for name, tree in res["trees"].items():
            save_result(tree, out / "fits" / f"trial{t}_{name}.nc")
        if t < FIGURE_TRIALS:
            for name, panels in res["panels"].items():
                rel = f"figures/solutions_trial{t}_{name}.png"
                save_figure(plot_reward_panels(panels, grid_size=config.setting.grid_size, ncols=4), out / rel)
                figures.append((t, name, rel))
        rows += res["rows"]
        references += res["references"]
    sets = set_summary(rows, config.methods)
    paired = set_paired(rows, references, config)
    payload = {
        "experiment": "robustness",
        "config": dataclasses.asdict(config),
        "rows": rows,
        "references": references,
        "sets": sets,
        "paired": paired,
    }
    write_json(out / "summary.json", payload)
    blocks = _report_blocks(config, rows, figures, sets, paired)
    save_manifest(out, "Robustness: the robust solution set (paper Fig. 2)", blocks)
    write_report(out)
    return payload


def set_summary(rows: list[dict], methods) -> dict:
    """``{method: {statistic: mean_se over worlds}}`` of :data:`SET_STATISTICS`, over the worlds where the
    statistic is defined (a set of one member has no pairwise statistic; a constant reward no correlation)."""
    out = {}
    for m in methods:
        out[m] = {}
        for k in SET_STATISTICS:
            values = [r[k] for r in rows if r["method"] == m and r.get(k) is not None and math.isfinite(r[k])]
            if values:
                out[m][k] = mean_se(values)
    return out


#: The paired table's comparisons: a solution-set quantity of each mixture method against each point estimate.
PAIRED_QUANTITIES = {
    "evd_mixture_mean": "mixture mean",
    "member_evd_mean": "members' mean",
    "member_evd_max": "members' max",
}


def set_paired(rows: list[dict], references: list[dict], config: RobustnessConfig) -> dict:
    """``{"METHOD:QUANTITY-BASELINE": paired difference}``: world by world, a quantity's EVD (the mixture mean's,
    the members' mean or max) minus the baseline's EVD (:func:`psirl.analysis.stats.paired_differences`)."""
    out = {}
    for method in config.methods:
        for quantity in PAIRED_QUANTITIES:
            ours = [
                {"trial": r["trial"], "method": "set", "evd_mean": r[quantity]}
                for r in rows
                if r["method"] == method and r.get(quantity) is not None
            ]
            for baseline in config.reference:
                base = [r for r in references if r["method"] == baseline]
                d = paired_differences(ours + base, baseline=baseline).get("set")
                if d:
                    out[f"{method}:{quantity}-{baseline}"] = {k: v for k, v in d.items() if k != "differences"}
    return out


def _summary_blocks(config, sets: dict, paired: dict) -> list[dict]:
    n = config.n_trials
    stat_rows = [
        [label, *(format_mean_se(sets[m][k], 3) if k in sets[m] else "–" for m in config.methods)]
        for k, label in SET_STATISTICS.items()
    ]
    paired_rows = []
    for key, d in paired.items():
        method, rest = key.split(":")
        quantity, baseline = rest.split("-")
        paired_rows.append(
            [
                f"{METHOD_LABELS[method].split(' (')[0]}: {PAIRED_QUANTITIES[quantity]}",
                METHOD_LABELS[baseline],
                format_mean_se(d, 4),
                format_interval(d, 4),
                f"{d['wins']}/{d['n']}",
            ]
        )
    return [
        {"type": "heading", "text": "The solution sets over worlds", "level": 2},
        table(
            f"The solution set's EVDs and spread, mean ± s.e. over {n} world(s) (correlations of the members' "
            "rewards: low means rewards of different patterns, the paper's Fig. 2 claim)",
            ["statistic", *(METHOD_LABELS[m].split(" (")[0] for m in config.methods)],
            stat_rows,
        ),
        table(
            "Paired differences in EVD mean against the point estimates fitted on the same worlds and demos: "
            "mean ± s.e. of (set quantity − baseline), 95% t-interval, wins / worlds (negative: the set's EVD is "
            "lower)",
            ["set quantity", "baseline", "EVD difference", "95% CI", "wins / worlds"],
            paired_rows,
        ),
    ]


def _report_blocks(config, rows, figures, sets=None, paired=None) -> list[dict]:
    table_rows = [
        [
            str(r["trial"]),
            METHOD_LABELS[r["method"]],
            f"{r['evd_mixture_mean']:.4f}",
            f"{r['evd_below']:.4f}",
            f"{r['min_distance']:.3f}",
            str(r["n_drawn"]),
            str(r["n_below_threshold"]),
            str(r["n_rejected_separation"]),
            f"{r['n_members']}/{config.size}",
            f"{r['n_members'] / r['n_drawn']:.4f}",
            "–" if r["min_member_gap"] is None else f"{r['min_member_gap']:.3f}",
            ", ".join(f"{e:.3f}" for e in r["member_evds"]),
        ]
        for r in rows
    ]
    eps_rule = (
        f"eps = {config.evd_below}"
        if config.evd_below is not None
        else f"eps = the {config.evd_quantile:.0%} quantile of EVD over 1024 draws of the fitted mixture"
    )
    delta_rule = (
        f"delta = {config.min_distance}"
        if config.min_distance is not None
        else f"delta = {config.distance_scale} x the median distance of a draw from the mixture mean"
    )
    return [
        {
            "type": "text",
            "text": f"Algorithm 2 on {config.n_trials} world(s) of the paper's setting "
            f"({config.setting.grid_size}x{config.setting.grid_size}, {config.setting.n_objects} objects, "
            f"{config.setting.n_demos} demos of length {config.setting.demo_length}). A candidate W drawn from "
            "the fitted mixture joins the set when EVD(W) < eps and ||W - W'|| > delta for every member W' "
            f"(design.md's correction of the paper's test against a single member). {eps_rule}; {delta_rule}; "
            f"at most {config.max_draws} draws for {config.size} members. EVD is `EVD mean` (Levine's).",
        },
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, config.methods)],
        {
            "type": "table",
            "caption": "Acceptance statistics (min gap: smallest distance between two members, always > delta)",
            "columns": [
                "trial",
                "method",
                "EVD mixture mean",
                "eps",
                "delta",
                "drawn",
                "EVD < eps",
                "rejected: too close",
                "members",
                "accepted / drawn",
                "min gap",
                "member EVDs",
            ],
            "rows": table_rows,
        },
        *_summary_blocks(config, sets if sets is not None else {}, paired if paired is not None else {}),
        *[
            {
                "type": "figure",
                "path": rel,
                "caption": f"Trial {t}, {METHOD_LABELS[name]} (paper Fig. 2): the true reward, the mixture mean's "
                "reward and the members of the solution set with their EVDs (each panel on its own colour scale; "
                "one world, so no error bars: the tables above give the spread over worlds).",
            }
            for t, name, rel in figures
        ],
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]


#: The command line: ``python -m psirl.analysis.robustness`` and ``psirl experiment robustness``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/robustness",
    full_help="the full configuration (10 worlds, 6 members, MaxEnt baselines)",
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
