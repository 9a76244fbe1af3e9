"""Recovery experiment (paper Fig. 1): every method on the same random worlds and demonstrations.

For each trial (a random world and its optimal demos; seeds from :attr:`RecoveryConfig.seed` and the trial
index), MaxEnt and Deep MaxEnt (paper budget and long run), SIRL, DSIRL and BIRL are fitted and evaluated
against the true reward. Outputs under ``out``:

- ``worlds/trial{t}.nc``, ``worlds/demos{t}.nc``: the worlds and demos; ``fits/trial{t}_{method}.nc``: every
  result DataTree (psirl.results layout);
- ``figures/recovery.png``: for the first trial, one row per method (true reward first): the reward, its
  optimal value and its optimal policy (arrows);
- ``figures/budget_panel.png`` (with :attr:`RecoveryConfig.budget_panel`): the baselines' EVD against their
  training budget beside SIRL's and DSIRL's (:mod:`psirl.analysis.budget_panel`);
- ``summary.json``: the config, one row of metrics per fit, mean ± s.e. and 95% t-intervals per method;
- ``report.json`` → ``report.md`` and ``report.html`` (:mod:`psirl.report`).

``python -m psirl.analysis.recovery`` runs :data:`QUICK`; ``--full`` runs :data:`FULL` (the paper's setting, 10
worlds, the budget panel); ``psirl compare`` is this experiment.
"""

from __future__ import annotations

import dataclasses
import os
import socket
from typing import NamedTuple

import numpy as np

from psirl.analysis import budget_panel, driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import (
    ALL_METHODS,
    DISTRIBUTIONAL,
    METHOD_LABELS,
    SELECTABLE_METHODS,
    BIRLSamplers,
    Budget,
    Setting,
    fit_method,
    make_trial,
    policy_and_value,
    trial_key,
)
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import PAIRED_BASELINE, paired_differences, summarise
from psirl.analysis.tables import (
    config_block,
    diagnostics_tables,
    evd_table,
    fairness_text,
    format_mean_se,
    paired_table,
    runtime_table,
)
from psirl.analysis.tasks import TaskStore, run_task
from psirl.irl.birl import BIRLConfig


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """The recovery experiment. Defaults: the paper's setting, every method, 10 worlds, no budget panel.

    ``budget_panel``: the baselines' budgets (gradient steps) of the budget panel
    (:mod:`psirl.analysis.budget_panel`); empty: no panel."""

    setting: Setting = Setting()
    budget: Budget = Budget()
    methods: tuple[str, ...] = ALL_METHODS
    n_trials: int = 10
    seed: int = 0
    budget_panel: tuple[int, ...] = ()


#: The budgets of the full run's panel (the paper's 20 steps first).
PANEL_EPOCHS = (20, 50, 100, 200, 500)
#: The paper's scale, with the budget panel.
FULL = RecoveryConfig(budget_panel=PANEL_EPOCHS)
#: A first look: 2 worlds, BIRL with 4 chains x 300 draws after 300 warm-up steps, a panel of three budgets.
QUICK = RecoveryConfig(
    n_trials=2, budget=Budget(birl=BIRLConfig(num_warmup=300, num_samples=300)), budget_panel=(20, 100, 500)
)


#: The budget panel's figure, under ``figures/``.
PANEL_FIGURE = "budget_panel.png"


class Task(NamedTuple):
    config: RecoveryConfig
    trial: int
    progress: bool
    #: the run's BIRL samplers (one compiled program per config and shapes, shared by the trials)
    samplers: BIRLSamplers | None = None
    #: where finished (trial, method) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


def run_trial(task: Task) -> dict:
    """Fit every method on trial ``task.trial``; returns rows, result trees and the Fig. 1 maps."""
    config = task.config
    say = driver.progress_printer(task.progress, "recovery")
    key = trial_key(config.seed, task.trial)
    world, demos = make_trial(key, config.setting)
    policy, value = policy_and_value(world.mdp, world.true_reward)
    maps = [{"label": "true", "reward": np.asarray(world.true_reward), "value": value, "policy": policy}]
    rows, trees = [], {}
    for name in config.methods:

        def compute(name=name):
            say(f"trial {task.trial} {name:<16} fitting ...")
            fit = fit_method(
                name,
                trial_key(config.seed, task.trial, name),
                world,
                demos,
                config.budget,
                progress=task.progress,
                samplers=task.samplers,
            )
            row = {"trial": task.trial, **fit.row}
            say(f"trial {task.trial} {name:<16} EVD mean {row['evd_mean']:.4f}  ({row['wall_time']:.1f}s)")
            return {"row": row, "reward": fit.reward}, {"fit": fit.tree}

        done = run_task(task.store, f"trial{task.trial}-{name}", compute)
        rows.append(done["row"])
        trees[name] = done["trees"]["fit"]
        reward = np.asarray(done["reward"])
        policy, value = policy_and_value(world.mdp, reward)
        maps.append({"label": METHOD_LABELS[name], "reward": reward, "value": value, "policy": policy})
    panel = []
    families = budget_panel.families_of(config.methods) if config.budget_panel else []
    if families:

        def compute_panel():
            say(f"trial {task.trial} budget panel ({', '.join(families)}) ...")
            fits = budget_panel.panel_fits(
                config.seed, task.trial, world, demos, config.budget, config.budget_panel, families
            )
            return {"rows": fits}, {}

        panel = run_task(task.store, f"trial{task.trial}-panel", compute_panel)["rows"]
    worker = {"trial": task.trial, "pid": os.getpid(), "host": socket.gethostname()}
    return {
        "trial": task.trial,
        "rows": rows,
        "panel": panel,
        "trees": trees,
        "maps": maps,
        "world": world,
        "demos": demos,
        "worker": worker,
    }


@with_staged_output
def run(config: RecoveryConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    """Run the experiment, write every output under ``out`` and return the summary payload."""
    from psirl.io import save_demos, save_world
    from psirl.plots import plot_recovery
    from psirl.report import save_manifest, write_report
    from psirl.results import save_result

    if config.n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {config.n_trials}")
    for name in config.methods:
        if name not in METHOD_LABELS:
            raise ValueError(f"unknown method {name!r}; choose from {', '.join(SELECTABLE_METHODS)}")
    if any(int(e) < 1 for e in config.budget_panel):
        raise ValueError(f"budget_panel budgets must be >= 1 step, got {config.budget_panel}")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "recovery")
    samplers = BIRLSamplers()
    store = TaskStore.open(out, experiment="recovery", config=config)
    verbose = progress and executor.name == "inprocess"
    tasks = [Task(config, t, verbose, samplers, store) for t in range(config.n_trials)]
    panel_tasks = 1 if budget_panel.families_of(config.methods) and config.budget_panel else 0
    meter = driver.task_meter(say, store, total=config.n_trials * (len(config.methods) + panel_tasks))
    results = executor.map(run_trial, tasks, on_done=meter)

    rows = []
    for res in results:
        t = res["trial"]
        save_world(res["world"], out / "worlds" / f"trial{t}.nc")
        save_demos(res["demos"], out / "worlds" / f"demos{t}.nc")
        for name, tree in res["trees"].items():
            save_result(tree, out / "fits" / f"trial{t}_{name}.nc")
        rows += res["rows"]
    grid = config.setting.grid_size
    save_figure(plot_recovery(results[0]["maps"], grid_size=grid), out / "figures" / "recovery.png")

    summary = summarise(rows)
    extra_keys = ("evd_mean_draws", "evd_l2_draws", "evd_mean_heaviest_component", "cov_diag_max", "cov_diag_mean")
    distributional = summarise([r for r in rows if r["method"] in DISTRIBUTIONAL], keys=extra_keys)
    paired = paired_differences(rows)
    panel_rows = [r for res in results for r in res["panel"]]
    panel = None
    if panel_rows:
        panel = {
            "epochs": list(config.budget_panel),
            "rows": panel_rows,
            "stats": budget_panel.panel_stats(panel_rows),
            "paired": budget_panel.panel_paired(panel_rows, rows),
        }
        figure = budget_panel.plot_panel(panel["stats"], summary, config.budget_panel)
        save_figure(figure, out / "figures" / PANEL_FIGURE)
    payload = {
        "experiment": "recovery",
        "config": dataclasses.asdict(config),
        "rows": rows,
        "summary": summary,
        "distributional": distributional,
        "paired": paired,
        **({"budget_panel": panel} if panel else {}),
        # where each trial ran (the executor's worker processes); not a result: it differs between runs
        "execution": {"executor": executor.name, "driver_pid": os.getpid(), "trials": [r["worker"] for r in results]},
    }
    write_json(out / "summary.json", payload)
    blocks = _report_blocks(config, summary, distributional, rows, paired)
    if panel:
        at = next((i for i, b in enumerate(blocks) if b.get("text") == "Distributional methods"), len(blocks))
        blocks[at:at] = budget_panel.panel_blocks(panel["stats"], panel["paired"], f"figures/{PANEL_FIGURE}")
    save_manifest(out, "Recovery (paper Fig. 1)", blocks)
    write_report(out)
    return payload


def _paired_report_blocks(config: RecoveryConfig, paired: dict) -> list[dict]:
    heading = {"type": "heading", "text": "Paired comparisons", "level": 2}
    if PAIRED_BASELINE not in config.methods:
        return [
            heading,
            {
                "type": "text",
                "text": f"No paired comparisons: the baseline {METHOD_LABELS[PAIRED_BASELINE]} was not run "
                "(add it to --methods).",
            },
        ]
    methods = [m for m in config.methods if m != PAIRED_BASELINE]
    text = (
        "Every method sees the same worlds, so each world gives a pair of EVDs; the differences remove the spread "
        "between worlds that the unpaired intervals above carry."
    )
    if config.n_trials < 2:
        text += " With one world there is no interval."
    return [heading, {"type": "text", "text": text}, paired_table(paired, methods)]


def _report_blocks(
    config: RecoveryConfig, summary: dict, distributional: dict, rows: list[dict], paired: dict | None = None
) -> list[dict]:
    s = config.setting
    methods = [m for m in config.methods if m in summary]
    dist_rows = []
    for m in methods:
        if m not in distributional:
            continue
        d = distributional[m]
        dist_rows.append(
            [
                METHOD_LABELS[m],
                format_mean_se(summary[m]["evd_mean"], 4),
                format_mean_se(d["evd_mean_heaviest_component"], 4) if "evd_mean_heaviest_component" in d else "–",
                format_mean_se(d["evd_mean_draws"], 4),
                format_mean_se(d["evd_l2_draws"], 3),
                format_mean_se(d["cov_diag_max"], 3),
                format_mean_se(d["cov_diag_mean"], 3),
            ]
        )
    return [
        {
            "type": "text",
            "text": f"{s.grid_size}x{s.grid_size} objectworld, {s.n_objects} objects, {s.n_colours} colours, "
            f"{s.features} features, gamma 0.9, {s.n_demos} optimal demos of length {s.demo_length}; "
            f"{config.n_trials} random world(s) (seed {config.seed}, trials 0..{config.n_trials - 1}); every "
            "method sees the same world and demos in each trial.",
        },
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, config.methods)],
        {"type": "heading", "text": "Expected value difference", "level": 2},
        evd_table(summary, methods, caption="EVD of the headline reward: mean ± s.e. over worlds, 95% t-interval"),
        *_paired_report_blocks(config, paired if paired is not None else paired_differences(rows)),
        {"type": "heading", "text": "Distributional methods", "level": 2},
        {
            "type": "text",
            "text": "The mixture mean averages parameters across components; for DSIRL these are network "
            "weights, whose average need not be a good network, so the heaviest component's mean and the EVD "
            "averaged over draws are shown too. `Σ diag max` is the largest diagonal entry of any component's "
            "covariance (BIRL: of the posterior covariance), the paper's 'covariance on each coordinate'.",
        },
        {
            "type": "table",
            "caption": "Distributional methods (mean ± s.e. over worlds)",
            "columns": [
                "method",
                "EVD mean: headline",
                "heaviest component",
                "over draws",
                "EVD L2 over draws",
                "Σ diag max",
                "Σ diag mean",
            ],
            "rows": dist_rows,
        },
        {"type": "heading", "text": "Runtimes", "level": 2},
        runtime_table(summary, methods),
        {"type": "heading", "text": "Diagnostics", "level": 2},
        *diagnostics_tables(rows),
        {
            "type": "text",
            "text": "MCEM 'not converged' means the 3-consecutive relative-change rule did not trigger before the "
            "iteration cap: the covariances keep shrinking slowly (design.md section 7). That is the algorithm.",
        },
        {"type": "heading", "text": "Figures", "level": 2},
        {
            "type": "figure",
            "path": "figures/recovery.png",
            "caption": "Trial 0 (paper Fig. 1): true and recovered rewards (rows), their optimal values and optimal "
            "policies. Each panel has its own colour scale (IRL rewards are identified up to shift and scale); one "
            "world, so no error bars: the tables give the spread over worlds.",
        },
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]


#: The command line: ``python -m psirl.analysis.recovery`` and ``psirl experiment recovery``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/recovery",
    full_help="the paper's scale (10 worlds, full BIRL budget)",
    methods=SELECTABLE_METHODS,
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
