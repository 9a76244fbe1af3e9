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
from typing import NamedTuple

import jax
import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import METHOD_LABELS, Budget, Setting, fit_method, make_trial, trial_key
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.tables import config_block, fairness_text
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
    n_trials: int = 3
    seed: int = 0


FULL = RobustnessConfig()
QUICK = RobustnessConfig(n_trials=1, size=4, max_draws=2048)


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
    return {"trial": task.trial, "rows": rows, "trees": trees, "panels": panels}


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
    rows, figures = [], []
    for res in results:
        t = res["trial"]
        for name, tree in res["trees"].items():
            save_result(tree, out / "fits" / f"trial{t}_{name}.nc")
        for name, panels in res["panels"].items():
            rel = f"figures/solutions_trial{t}_{name}.png"
            save_figure(plot_reward_panels(panels, grid_size=config.setting.grid_size, ncols=4), out / rel)
            figures.append((t, name, rel))
        rows += res["rows"]
    payload = {"experiment": "robustness", "config": dataclasses.asdict(config), "rows": rows}
    write_json(out / "summary.json", payload)
    save_manifest(out, "Robustness: the robust solution set (paper Fig. 2)", _report_blocks(config, rows, figures))
    write_report(out)
    return payload


def _report_blocks(config, rows, figures) -> list[dict]:
    table = [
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
            "rows": table,
        },
        *[
            {
                "type": "figure",
                "path": rel,
                "caption": f"Trial {t}, {METHOD_LABELS[name]}: the true reward, the mixture mean's reward and the "
                "members of the solution set with their EVDs (each panel on its own colour scale).",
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
    full_help="the full configuration (3 worlds, 6 members)",
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
