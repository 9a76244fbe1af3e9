"""Transfer experiment (not in the paper, which claims transferability without testing it).

Each trial learns every method's reward on one world (the paper's setting) and applies it, through the
features, to ``n_test`` fresh worlds with new object layouts (same size, object count and colours): the
learned function of the features is evaluated on the new world's features and its greedy policy is scored by
EVD against that world's true reward. Distributional methods are scored at their headline reward (mixture
mean / posterior mean) and averaged over draws. A constant reward (no information) is the floor reference.

Statistics: per trial, the mean over its test worlds; then mean ± s.e. and 95% intervals over trials (test
worlds of one trial share a learned reward, so they are not independent replicates).

Outputs under ``out``: ``fits/trial{t}_{method}.nc`` (the learned results), ``worlds/``,
``figures/transfer.png`` (in-domain vs transfer EVD per method), ``figures/transfer_rewards.png`` (trial 0,
test world 0: the true reward and each method's transferred reward), ``summary.json``, ``report.*``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import (
    ALL_METHODS,
    METHOD_LABELS,
    SELECTABLE_METHODS,
    BIRLSamplers,
    Budget,
    Setting,
    fit_method,
    make_trial,
    make_world,
    trial_key,
)
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import mean_se, paired_differences
from psirl.analysis.tables import (
    config_block,
    diagnostics_tables,
    fairness_text,
    format_interval,
    format_mean_se,
    paired_table,
)
from psirl.analysis.tasks import TaskStore, run_task
from psirl.irl.birl import BIRLConfig

#: The no-information reference (a constant reward).
CONSTANT = "constant"
LABELS = {**METHOD_LABELS, CONSTANT: "constant reward (reference)"}


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """The transfer experiment. Defaults (= :data:`FULL`): paper setting, every method, 5 x 5 worlds."""

    setting: Setting = Setting()
    budget: Budget = Budget()
    methods: tuple[str, ...] = ALL_METHODS
    n_trials: int = 5
    n_test: int = 5
    seed: int = 0


FULL = TransferConfig()
QUICK = TransferConfig(n_trials=2, n_test=3, budget=Budget(birl=BIRLConfig(num_warmup=300, num_samples=300)))


class Task(NamedTuple):
    config: TransferConfig
    trial: int
    progress: bool
    #: the run's BIRL samplers (one compiled program per config and shapes, shared by the trials)
    samplers: BIRLSamplers | None = None
    #: where finished (trial, method) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


def run_trial(task: Task) -> dict:
    from psirl.metrics import evaluate_reward, evd_function

    config = task.config
    world, demos = make_trial(trial_key(config.seed, task.trial), config.setting)
    tests = [make_world(trial_key(config.seed, task.trial, 1000 + j), config.setting) for j in range(config.n_test)]
    evd_ofs = [evd_function(test.mdp, test.true_reward) for test in tests]  # V* of each new world, once
    rows, trees, maps = [], {}, []
    if tests:
        maps.append((np.asarray(tests[0].true_reward), "test world 0: true reward"))
    for name in config.methods:
        compute = functools.partial(_transfer, task, name, world, demos, tests, evd_ofs)
        done = run_task(task.store, f"trial{task.trial}-{name}", compute)
        trees[name] = done["trees"]["fit"]
        rows += done["rows"]
        if done["map"] is not None:
            maps.append((np.asarray(done["map"][0]), done["map"][1]))
    for j, test in enumerate(tests):
        constant = np.zeros(test.mdp.n_states)
        metrics = evaluate_reward(test.mdp, test.true_reward, constant)
        metrics.pop("reward_correlation")  # undefined for a constant reward
        rows.append({"trial": task.trial, "test": j, "method": CONSTANT, **metrics})
    return {"trial": task.trial, "rows": rows, "trees": trees, "maps": maps, "world": world, "tests": tests}


def _transfer(task: Task, name: str, world, demos, tests, evd_ofs):
    """One (trial, method) task: the fit and its rewards on every new world (rows, and test world 0's map)."""
    from psirl.metrics import evaluate_reward, evd_of_rewards

    config = task.config
    say = driver.progress_printer(task.progress, "transfer")
    fit = fit_method(
        name,
        trial_key(config.seed, task.trial, name),
        world,
        demos,
        config.budget,
        progress=task.progress,
        samplers=task.samplers,
    )
    rows, first_map = [], None
    for j, test in enumerate(tests):
        reward = fit.reward_on(test.features)
        row = {
            "trial": task.trial,
            "test": j,
            "method": name,
            "train_evd_mean": fit.row["evd_mean"],
            **evaluate_reward(test.mdp, test.true_reward, reward),
        }
        if fit.draws is not None:
            over_draws = evd_of_rewards(evd_ofs[j], fit.draws_on(test.features))
            row["evd_mean_draws"] = float(np.mean(over_draws.mean))
        rows.append(row)
        if j == 0:
            first_map = (reward, f"{LABELS[name]}, EVD {row['evd_mean']:.3f}")
    if rows:
        rows[-1]["warnings"] = fit.row["warnings"]  # the fit's diagnostics, once per (trial, method)
        for key in (
            "iterations",
            "final_n",
            "converged",
            "last_relative_change",
            "rhat_max",
            "ess_bulk_min",
            "ess_tail_min",
            "divergences",
            "acceptance_rate",
            "restarts_agreeing",
            "objective_spread",
            "n_inducing",
        ):
            if key in fit.row:
                rows[-1][key] = fit.row[key]
        mean_transfer = np.mean([r["evd_mean"] for r in rows])
        say(f"trial {task.trial} {name:<16} EVD here {fit.row['evd_mean']:.4f}, on new worlds {mean_transfer:.4f}")
    return {"rows": rows, "map": first_map}, {"fit": fit.tree}


def per_trial_means(rows: list[dict], key: str) -> dict:
    """``{method: [mean of rows[key] over the trial's test worlds, per trial]}``."""
    out: dict[str, list[float]] = {}
    for m in dict.fromkeys(r["method"] for r in rows):
        trials = sorted({r["trial"] for r in rows if r["method"] == m and key in r})
        out[m] = [
            float(np.mean([r[key] for r in rows if r["method"] == m and r["trial"] == t and key in r])) for t in trials
        ]
    return {m: v for m, v in out.items() if v}


@with_staged_output
def run(config: TransferConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.io import save_world
    from psirl.plots import plot_reward_panels
    from psirl.report import save_manifest, write_report
    from psirl.results import save_result

    if config.n_trials < 1 or config.n_test < 1:
        raise ValueError("n_trials and n_test must be >= 1")
    for name in config.methods:
        if name not in METHOD_LABELS:
            raise ValueError(f"unknown method {name!r}; choose from {', '.join(SELECTABLE_METHODS)}")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "transfer")
    samplers = BIRLSamplers()
    store = TaskStore.open(out, experiment="transfer", config=config)
    verbose = progress and executor.name == "inprocess"
    tasks = [Task(config, t, verbose, samplers, store) for t in range(config.n_trials)]
    meter = driver.task_meter(say, store, total=len(tasks) * len(config.methods))
    results = executor.map(run_trial, tasks, on_done=meter)
    rows = []
    for res in results:
        t = res["trial"]
        save_world(res["world"], out / "worlds" / f"train{t}.nc")
        for j, test in enumerate(res["tests"]):
            save_world(test, out / "worlds" / f"test{t}_{j}.nc")
        for name, tree in res["trees"].items():
            save_result(tree, out / "fits" / f"trial{t}_{name}.nc")
        rows += res["rows"]
    stats = {
        key: {m: mean_se(v) for m, v in per_trial_means(rows, key).items()}
        for key in ("train_evd_mean", "evd_mean", "evd_l2", "evd_mean_draws", "reward_correlation")
    }
    save_figure(plot_transfer(stats, config), out / "figures" / "transfer.png")
    save_figure(
        plot_reward_panels(results[0]["maps"], grid_size=config.setting.grid_size, ncols=4),
        out / "figures" / "transfer_rewards.png",
    )
    paired = transfer_paired(rows)
    payload = {
        "experiment": "transfer",
        "config": dataclasses.asdict(config),
        "rows": rows,
        "stats": stats,
        "paired": paired,
    }
    write_json(out / "summary.json", payload)
    save_manifest(out, "Transfer to new layouts", _report_blocks(config, stats, rows, paired))
    write_report(out)
    return payload


def plot_transfer(stats: dict, config: TransferConfig):
    """Bars: EVD mean in the training world and on new worlds, per method (error bars: ±1 s.e.)."""
    from matplotlib.figure import Figure

    methods = [m for m in (*config.methods, CONSTANT) if m in stats["evd_mean"]]
    fig = Figure(figsize=(8.5, 4.2), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(methods))
    for offset, key, label in ((-0.2, "train_evd_mean", "training world"), (0.2, "evd_mean", "new worlds")):
        mean = [stats[key][m]["mean"] if m in stats[key] else np.nan for m in methods]
        se = [np.nan_to_num(stats[key][m]["se"]) if m in stats[key] else 0.0 for m in methods]
        ax.bar(x + offset, mean, width=0.4, yerr=se, capsize=3, label=label)
    ax.set_xticks(x, [LABELS[m] for m in methods], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("EVD mean (mean ± s.e. over trials)")
    ax.set_title(f"Transfer: {config.n_trials} training worlds x {config.n_test} new layouts")
    ax.legend()
    return fig


#: The baselines of the paired tables: MaxEnt at the paper's budget and in the long run.
PAIRED_BASELINES = ("maxent", "maxent_long")


def transfer_paired(rows: list[dict]) -> dict:
    """``{baseline: {method: paired difference}}``: per trial, the method's EVD mean on the new worlds (averaged
    over them) minus the baseline's, trial by trial (:func:`psirl.analysis.stats.paired_differences`)."""
    means = [
        {"trial": t, "method": m, "evd_mean": v}
        for m, values in per_trial_means(rows, "evd_mean").items()
        for t, v in zip(sorted({r["trial"] for r in rows if r["method"] == m}), values, strict=True)
    ]
    out = {}
    for baseline in PAIRED_BASELINES:
        found = paired_differences(means, baseline=baseline)
        if found:
            out[baseline] = {m: {k: v for k, v in d.items() if k != "differences"} for m, d in found.items()}
    return out


def _report_blocks(config: TransferConfig, stats: dict, rows: list[dict], paired: dict | None = None) -> list[dict]:
    paired = paired if paired is not None else transfer_paired(rows)
    methods = [m for m in (*config.methods, CONSTANT) if m in stats["evd_mean"]]
    table = []
    for m in methods:
        train = stats["train_evd_mean"].get(m)
        draws = stats["evd_mean_draws"].get(m)
        table.append(
            [
                LABELS[m],
                format_mean_se(train, 4) if train else "–",
                format_mean_se(stats["evd_mean"][m], 4),
                format_interval(stats["evd_mean"][m], 4),
                format_mean_se(stats["evd_l2"][m], 3),
                format_mean_se(draws, 4) if draws else "–",
                format_mean_se(stats["reward_correlation"][m]) if m in stats["reward_correlation"] else "–",
            ]
        )
    fit_rows = [r for r in rows if "warnings" in r]
    return [
        {
            "type": "text",
            "text": f"Rewards learned on one world of the paper's setting ({config.setting.grid_size}x"
            f"{config.setting.grid_size}, {config.setting.n_objects} objects, {config.setting.n_demos} demos of "
            f"length {config.setting.demo_length}) are applied through the features to {config.n_test} new "
            f"layouts per trial, {config.n_trials} trials. Per trial the EVD is averaged over its new worlds; "
            "the table gives mean ± s.e. and the 95% t-interval over trials. The constant reward is the "
            "no-information floor (its greedy policy takes the first action everywhere).",
        },
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, config.methods)],
        {
            "type": "table",
            "caption": "EVD mean in the training world and on new layouts",
            "columns": [
                "method",
                "EVD training world",
                "EVD new worlds",
                "95% CI",
                "EVD L2 new worlds",
                "EVD over draws, new worlds",
                "reward corr., new worlds",
            ],
            "rows": table,
        },
        {"type": "heading", "text": "Paired comparisons", "level": 2},
        {
            "type": "text",
            "text": "Each trial's new-world EVD (averaged over its new worlds) against the baseline's on the same "
            "trial: the pairs remove the spread between training worlds.",
        },
        *[paired_table(paired[b], [m for m in methods if m != b], baseline=b) for b in PAIRED_BASELINES if b in paired],
        {
            "type": "figure",
            "path": "figures/transfer.png",
            "caption": "In-domain and transfer EVD per method (error bars: ±1 s.e. over trials). The paper has no "
            "transfer figure: it claims transferability without testing it.",
        },
        {
            "type": "figure",
            "path": "figures/transfer_rewards.png",
            "caption": "Trial 0, new world 0: the true reward and each method's transferred reward (one world: no "
            "error bars; no counterpart in the paper).",
        },
        {"type": "heading", "text": "Diagnostics of the training fits", "level": 2},
        *diagnostics_tables(fit_rows),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]


#: The command line: ``python -m psirl.analysis.transfer`` and ``psirl experiment transfer``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/transfer",
    full_help="5 training worlds x 5 new layouts, full budgets",
    methods=SELECTABLE_METHODS,
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
