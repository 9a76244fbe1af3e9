"""Levine objectworld benchmark (the GPIRL paper, Levine et al. 2011): EVD against the number of demos.

The benchmark that made objectworld known: the levine preset (design.md section 4: the intended move with
probability 0.7, each other action 0.075, so 30% of moves are random; an object in each cell with probability
0.05; reward +5 / -10 / 0 by strict Euclidean thresholds), 32x32 and 2 colours, discount 0.9, demos of length 8
from an expert that is soft-optimal under the true reward (the policy of discounted soft value iteration,
``psirl.planning.soft_value_iteration``: MaxEnt's Boltzmann-rational expert), with discrete and with
continuous features. For each feature kind, demo count and trial every method (GPIRL, MaxEnt and Deep MaxEnt at
the library's converging defaults, SIRL, DSIRL, BIRL) learns a reward on the training world; it is scored by
EVD there and, as the paper's transfer test, on :attr:`LevineConfig.n_test` new random worlds with the same
rule, size and feature kind: each method's learned function of the features is applied to the new world's
features (:meth:`psirl.analysis.methods.MethodFit.reward_on`; GPIRL's through its kernel) and its greedy
policy scored against the new world's own true reward.

Common random numbers: trial ``t`` has one training layout and one set of new layouts, shared by both feature
kinds and every demo count; the demos of each count are drawn anew (``trial_key(seed, t, "demos", n)``) and
shared by the feature kinds (the layout and expert do not depend on the features). Statistics: mean ± s.e.
and 95% t-intervals over trials (worlds); the transfer EVD of a trial is the mean over its new worlds (they
share a learned reward, so they are not independent replicates). Paired: each method minus MaxEnt, world by
world, per feature kind and demo count.

Each (feature kind, demo count, trial, method) is one resumable task (:mod:`psirl.analysis.tasks`). Outputs
under ``out``: ``worlds/train{t}.nc``, ``worlds/test{t}_{j}.nc`` (the discrete-feature copies; the
continuous ones share their layouts), ``figures/levine.png`` (EVD against the number of demos: one row per
feature kind, the training world and the new worlds side by side, one curve per method), ``summary.json``,
``report.*``. Fits are not saved one by one (the full run has hundreds); their metrics and diagnostics are in
the rows.

``python -m psirl.analysis.levine`` runs :data:`QUICK`; ``--full`` runs :data:`FULL` (the paper's setting).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import METHOD_LABELS, SELECTABLE_METHODS, Budget, fit_method, trial_key
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import mean_se, paired_differences
from psirl.analysis.tables import config_block, diagnostics_tables, fairness_text, format_interval, format_mean_se
from psirl.analysis.tasks import TaskStore, run_task
from psirl.choices import OBJECTWORLD_FEATURES
from psirl.irl.birl import BIRLConfig
from psirl.irl.gpirl import GPIRLConfig
from psirl.irl.mcem import SIRLConfig

#: The methods of the benchmark, in report order (MaxEnt and Deep MaxEnt at the library's converging defaults).
LEVINE_METHODS = ("gpirl", "maxent_converged", "deepmaxent_converged", "sirl", "dsirl", "birl")
#: The baseline of the paired tables.
BASELINE = "maxent_converged"
#: The experts demos can come from: ``soft`` (soft-optimal, the GPIRL paper's) or ``optimal`` (deterministic).
EXPERTS = ("soft", "optimal")
#: The GPIRL paper's figure this experiment's figure corresponds to.
PAPER_FIGURE = "the objectworld figure of Levine, Popović and Koltun (NIPS 2011): EVD against the number of examples"


@dataclasses.dataclass(frozen=True)
class LevineConfig:
    """The levine benchmark. Defaults (= :data:`FULL`): the GPIRL paper's setting, 8 worlds.

    ``wind`` is the levine preset's (the intended move with probability ``1 - wind``, each other action
    ``wind / 4``); ``features``: the feature kinds run (a grid axis); ``n_demos``: the demo counts; ``gpirl``:
    GPIRL's config. BIRL runs by SVI (1.5 to 3.5 minutes a fit at 32x32 on 2 busy cores); NUTS, not tried at
    this size, would take thousands of such gradient steps per chain.
    """

    grid_size: int = 32
    n_colours: int = 2
    wind: float = 0.3
    discount: float = 0.9
    features: tuple[str, ...] = ("discrete", "continuous")
    n_demos: tuple[int, ...] = (4, 8, 16, 32, 64, 128)
    demo_length: int = 8
    expert: str = "soft"
    methods: tuple[str, ...] = LEVINE_METHODS
    budget: Budget = Budget(birl=BIRLConfig(inference="svi"), evd_draws=200)
    gpirl: GPIRLConfig = GPIRLConfig()
    n_test: int = 4
    n_trials: int = 8
    seed: int = 0


#: The GPIRL paper's setting, every method at its library default budget. On 2 cores DSIRL dominates: its MCEM
#: (N_t up to 5120 on 1024 states) took 212 s for 7 iterations (N_t to 640) at 32x32 on 2 busy cores, so a full
#: fit is of the order of an hour and a half; SIRL about 10 minutes, GPIRL from under a minute (few demos) to
#: about 10 minutes (128 continuous-feature demos: several hundred inducing points).
FULL = LevineConfig()
#: A first look in a few minutes on 2 cores: 12x12, demo counts 8 and 32, 2 worlds x 2 new layouts; GPIRL (2
#: starts of at most 100 iterations), MaxEnt and Deep MaxEnt (converging defaults) and SIRL with MCEM capped at
#: 3 iterations (N_t up to 40); no DSIRL or BIRL.
QUICK = LevineConfig(
    grid_size=12,
    n_demos=(8, 32),
    methods=("gpirl", "maxent_converged", "deepmaxent_converged", "sirl"),
    budget=Budget(sirl=SIRLConfig(max_iterations=3, n_max=160), birl=BIRLConfig(inference="svi"), evd_draws=100),
    gpirl=GPIRLConfig(n_restarts=2, max_iterations=100),
    n_test=2,
    n_trials=2,
)


def check_config(config: LevineConfig) -> None:
    """Refuse a config the benchmark cannot run, naming the field (ValueError)."""
    if not isinstance(config, LevineConfig):
        raise TypeError(f"config must be a LevineConfig, got {type(config).__name__}")
    for name in ("n_trials", "n_test", "demo_length"):
        if int(getattr(config, name)) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    if not config.features:
        raise ValueError("features: no feature kind to run; choose from " + ", ".join(OBJECTWORLD_FEATURES))
    for kind in config.features:
        if kind not in OBJECTWORLD_FEATURES:
            raise ValueError(f"unknown feature kind {kind!r}; choose from {', '.join(OBJECTWORLD_FEATURES)}")
    if len(set(config.features)) != len(config.features):
        raise ValueError(f"features lists a kind twice: {config.features}")
    if not config.n_demos:
        raise ValueError("n_demos: no demo count to run")
    for n in config.n_demos:
        if isinstance(n, bool) or int(n) != n or int(n) < 1:
            raise ValueError(f"every demo count must be an integer >= 1, got {n!r} in n_demos={config.n_demos}")
    if len(set(config.n_demos)) != len(config.n_demos):
        raise ValueError(f"n_demos lists a count twice: {config.n_demos}")
    if not config.methods:
        raise ValueError("methods: no method to run")
    for name in config.methods:
        if name not in METHOD_LABELS:
            raise ValueError(f"unknown method {name!r}; choose from {', '.join(SELECTABLE_METHODS)}")
    if config.expert not in EXPERTS:
        raise ValueError(f"unknown expert {config.expert!r}; choose from {', '.join(EXPERTS)}")
    if not 0.0 <= float(config.wind) <= 1.0:
        raise ValueError(f"wind must be in [0, 1], got {config.wind}")


def make_world(key, config: LevineConfig, kind: str):
    """A levine objectworld of ``config``'s size and colours with features of ``kind``, from ``key``."""
    from psirl.envs import objectworld

    return objectworld(
        key,
        preset="levine",
        grid_size=config.grid_size,
        n_colours=config.n_colours,
        discount=config.discount,
        features=kind,
        wind=config.wind,
    )


def expert_policy(world, expert: str):
    """The expert's policy ``pi[s, a]`` under the world's true reward: soft-optimal (the policy of discounted
    soft value iteration, temperature 1) or the deterministic optimal policy."""
    from psirl.demos import optimal_policy
    from psirl.planning import soft_value_iteration

    if expert == "soft":
        return soft_value_iteration(world.mdp, world.true_reward).policy
    return optimal_policy(world.mdp, world.true_reward)


def make_demos(config: LevineConfig, trial: int, n: int, world):
    """The ``n`` demos of trial ``trial`` (the same for every feature kind: they depend on the layout only)."""
    from psirl.demos import sample_demos

    policy = expert_policy(world, config.expert)
    key = trial_key(config.seed, trial, "demos", int(n))
    return sample_demos(key, world.mdp, policy, n=int(n), length=config.demo_length)


def new_worlds(config: LevineConfig, trial: int, kind: str) -> list:
    """The new worlds of trial ``trial``: fresh layouts with the same size, rule and feature kind."""
    return [make_world(trial_key(config.seed, trial, "test", j), config, kind) for j in range(config.n_test)]


class Task(NamedTuple):
    config: LevineConfig
    kind: str
    point: int
    trial: int
    progress: bool
    #: where finished (feature kind, demo count, trial, method) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


def task_key(kind: str, n: int, trial: int, method: str) -> str:
    """The task key of one fit."""
    return f"{kind}-n{n}-trial{trial}-{method}"


def run_point(task: Task) -> list[dict]:
    """Fit every method at one (feature kind, demo count, trial) and score it here and on the new worlds."""
    from psirl.metrics import evaluate_reward, evd_function, evd_of_rewards

    config = task.config
    say = driver.progress_printer(task.progress, "levine")
    n = int(config.n_demos[task.point])
    world = make_world(trial_key(config.seed, task.trial), config, task.kind)
    demos = make_demos(config, task.trial, n, world)
    tests = None
    rows = []
    for name in config.methods:

        def compute(name=name):
            nonlocal tests
            if tests is None:  # built once per point, and only when a task has to be computed
                tests = [(t, evd_function(t.mdp, t.true_reward)) for t in new_worlds(config, task.trial, task.kind)]
            key = trial_key(config.seed, task.trial, task.kind, n, name)
            fit = fit_method(name, key, world, demos, config.budget, progress=task.progress, gpirl=config.gpirl)
            transfer = []
            for j, (test, evd_of) in enumerate(tests):
                reward = fit.reward_on(test.features)
                t_row = {"test": j, **evaluate_reward(test.mdp, test.true_reward, reward)}
                if fit.draws is not None:
                    t_row["evd_mean_draws"] = float(np.mean(evd_of_rewards(evd_of, fit.draws_on(test.features)).mean))
                transfer.append(t_row)
            row = {
                "features": task.kind,
                "n_demos": n,
                "trial": task.trial,
                "key": f"{task.kind} n={n} trial {task.trial}",
                **fit.row,
                "transfer_evd_mean": float(np.mean([r["evd_mean"] for r in transfer])),
                "transfer_evd_l2": float(np.mean([r["evd_l2"] for r in transfer])),
                "transfer": transfer,
            }
            say(
                f"{task.kind} n={n} trial {task.trial} {name:<20} EVD {row['evd_mean']:.4f}, new worlds "
                f"{row['transfer_evd_mean']:.4f} ({row['wall_time']:.1f}s)"
            )
            return {"row": row}, {}

        rows.append(run_task(task.store, task_key(task.kind, n, task.trial, name), compute)["row"])
    return rows


#: The metrics the benchmark reports: EVD mean on the training world and on the new worlds (trial mean).
METRICS = {"evd_mean": "training world", "transfer_evd_mean": "new worlds"}


def _rows_at(rows: list[dict], kind: str, n: int, method: str | None = None) -> list[dict]:
    return [r for r in rows if r["features"] == kind and r["n_demos"] == n and method in (None, r["method"])]


def levine_stats(rows: list[dict], config: LevineConfig) -> dict:
    """``{kind: {metric: {method: [per demo count: {"n_demos", **mean_se}]}}}`` over trials, and
    ``wall_time`` the same way."""
    out: dict = {}
    for kind in config.features:
        out[kind] = {}
        for metric in (*METRICS, "wall_time"):
            out[kind][metric] = {}
            for m in config.methods:
                points = []
                for n in config.n_demos:
                    values = [r[metric] for r in _rows_at(rows, kind, n, m)]
                    if values:
                        points.append({"n_demos": int(n), **mean_se(values)})
                out[kind][metric][m] = points
    return out


def levine_paired(rows: list[dict], config: LevineConfig, *, baseline: str = BASELINE) -> dict:
    """``{kind: {metric: {method: [per demo count: {"n_demos", **paired difference}]}}}``: each method minus
    ``baseline``, world by world (:func:`psirl.analysis.stats.paired_differences`); ``{}`` without the baseline."""
    if baseline not in config.methods:
        return {}
    out: dict = {}
    for kind in config.features:
        out[kind] = {}
        for metric in METRICS:
            out[kind][metric] = {}
            for m in config.methods:
                if m == baseline:
                    continue
                points = []
                for n in config.n_demos:
                    d = paired_differences(_rows_at(rows, kind, n), baseline=baseline, metric=metric).get(m)
                    if d:
                        points.append({"n_demos": int(n), **d})
                out[kind][metric][m] = points
    return out


@with_staged_output
def run(config: LevineConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    """Run the benchmark, write every output under ``out`` and return the summary payload."""
    from psirl.io import save_world
    from psirl.report import save_manifest, write_report

    check_config(config)
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "levine")
    store = TaskStore.open(out, experiment="levine", config=config)
    verbose = progress and executor.name == "inprocess"
    tasks = [
        Task(config, kind, p, t, verbose, store)
        for kind in config.features
        for p in range(len(config.n_demos))
        for t in range(config.n_trials)
    ]
    meter = driver.task_meter(say, store, total=len(tasks) * len(config.methods))
    rows = [r for res in executor.map(run_point, tasks, on_done=meter) for r in res]
    kind = config.features[0]
    for t in range(config.n_trials):
        save_world(make_world(trial_key(config.seed, t), config, kind), out / "worlds" / f"train{t}.nc")
        for j, test in enumerate(new_worlds(config, t, kind)):
            save_world(test, out / "worlds" / f"test{t}_{j}.nc")
    stats = levine_stats(rows, config)
    paired = levine_paired(rows, config)
    save_figure(plot_levine(stats, config), out / "figures" / FIGURE)
    payload = {
        "experiment": "levine",
        "config": dataclasses.asdict(config),
        "rows": rows,
        "stats": stats,
        "paired": paired,
    }
    write_json(out / "summary.json", payload)
    save_manifest(out, "Levine objectworld benchmark (GPIRL paper)", _report_blocks(config, stats, paired, rows))
    write_report(out)
    return payload


#: The figure, under ``figures/``.
FIGURE = "levine.png"


def plot_levine(stats: dict, config: LevineConfig):
    """EVD mean against the number of demos (log2 axis), error bars ±1 s.e. over worlds: one row per feature
    kind, the training world and the new worlds side by side, one curve per method."""
    from matplotlib.figure import Figure

    kinds = list(config.features)
    fig = Figure(figsize=(10.5, 3.6 * len(kinds)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(kinds), len(METRICS), squeeze=False))
    counts = np.asarray(config.n_demos, dtype=float)
    for row, kind in enumerate(kinds):
        for col, (metric, where) in enumerate(METRICS.items()):
            ax = axes[row, col]
            for m in config.methods:
                points = stats[kind][metric][m]
                if not points:
                    continue
                x = np.array([p["n_demos"] for p in points], dtype=float)
                mean = np.array([p["mean"] for p in points])
                se = np.array([0.0 if math.isnan(p["se"]) else p["se"] for p in points])
                ax.errorbar(x, mean, yerr=se, marker="o", capsize=3, label=METHOD_LABELS[m])
            ax.set_xscale("log", base=2)
            ax.set_xticks(counts, [f"{v:g}" for v in counts])
            ax.set_xlabel("number of demonstrations")
            ax.set_ylabel("EVD mean (± s.e. over worlds)")
            ax.set_title(f"{kind} features, {where}", fontsize=10)
            if row == 0 and col == 0:
                ax.legend(fontsize=7)
    fig.suptitle(
        f"Levine objectworld {config.grid_size}x{config.grid_size}, {config.n_trials} world(s): cf. Levine et al. "
        "2011, objectworld figure (the SIRL paper has none)",
        fontsize=10,
    )
    return fig


def _cell(d: dict | None, digits: int = 3, wins: bool = False) -> str:
    if not d:
        return "–"
    text = f"{format_mean_se(d, digits)} {format_interval(d, digits)}".replace(" –", "")
    return f"{text} {d['wins']}/{d['n']}" if wins else text


def _evd_tables(config: LevineConfig, stats: dict, kind: str) -> list[dict]:
    blocks = []
    methods = [m for m in config.methods if any(stats[kind][metric][m] for metric in METRICS)]
    for metric, where in METRICS.items():
        rows = []
        for n in config.n_demos:
            cells = [str(n)]
            for m in methods:
                cells.append(_cell(next((p for p in stats[kind][metric][m] if p["n_demos"] == n), None)))
            rows.append(cells)
        blocks.append(
            {
                "type": "table",
                "caption": f"{kind} features, EVD mean on the {where}"
                + (" (per world: the mean over its new worlds)" if metric != "evd_mean" else "")
                + f": mean ± s.e. over {config.n_trials} world(s) [95% t-interval]",
                "columns": ["demos", *[METHOD_LABELS[m] for m in methods]],
                "rows": rows,
            }
        )
    return blocks


def _paired_tables(config: LevineConfig, paired: dict, kind: str) -> list[dict]:
    label = METHOD_LABELS[BASELINE]
    if not paired:
        return [
            {
                "type": "text",
                "text": f"No paired comparisons: the baseline {label} was not run (add {BASELINE} to --methods).",
            }
        ]
    blocks = []
    for metric, where in METRICS.items():
        methods = [m for m in paired[kind][metric] if paired[kind][metric][m]]
        rows = []
        for n in config.n_demos:
            cells = [str(n)]
            for m in methods:
                cells.append(_cell(next((p for p in paired[kind][metric][m] if p["n_demos"] == n), None), wins=True))
            rows.append(cells)
        blocks.append(
            {
                "type": "table",
                "caption": f"{kind} features, paired differences in EVD mean on the {where} against {label}, world "
                "by world: mean ± s.e. of (method − baseline) [95% t-interval] and wins / worlds (negative: better "
                "than the baseline)",
                "columns": ["demos", *[f"{METHOD_LABELS[m]} − {label}" for m in methods]],
                "rows": rows,
            }
        )
    return blocks


def _runtime_table(config: LevineConfig, stats: dict) -> dict:
    rows = []
    for kind in config.features:
        for n in config.n_demos:
            cells = [kind, str(n)]
            for m in config.methods:
                cells.append(_cell(next((p for p in stats[kind]["wall_time"][m] if p["n_demos"] == n), None), 2))
            rows.append(cells)
    return {
        "type": "table",
        "caption": "Wall time per fit, seconds (compilation included): mean ± s.e. over worlds [95% t-interval]",
        "columns": ["features", "demos", *[METHOD_LABELS[m] for m in config.methods]],
        "rows": rows,
    }


def _report_blocks(config: LevineConfig, stats: dict, paired: dict, rows: list[dict]) -> list[dict]:
    expert = (
        "soft-optimal under the true reward (the policy of discounted soft value iteration, MaxEnt's "
        "Boltzmann-rational expert)"
        if config.expert == "soft"
        else "optimal (deterministic) under the true reward"
    )
    blocks = [
        {
            "type": "text",
            "text": f"Levine objectworld (preset levine), {config.grid_size}x{config.grid_size}, {config.n_colours} "
            f"colours, {config.wind:.0%} of moves random, discount {config.discount}; demos of length "
            f"{config.demo_length} from an expert {expert}; demo counts {', '.join(map(str, config.n_demos))}; "
            f"feature kinds {', '.join(config.features)}; {config.n_trials} training world(s), each with "
            f"{config.n_test} new world(s) of the same rule, size and feature kind for the transfer test (the "
            "paper's): each method's learned function of the features is applied to the new world's features and "
            "its greedy policy scored by EVD against that world's true reward. Every method sees the same worlds "
            "and demos; the feature kinds share layouts and demos.",
        },
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, config.methods, gpirl=config.gpirl)],
        {"type": "heading", "text": "EVD against the number of demonstrations", "level": 2},
        {
            "type": "figure",
            "path": f"figures/{FIGURE}",
            "caption": f"EVD mean against the number of demonstrations, on the training world and on new worlds, "
            f"per feature kind (error bars: ±1 s.e. over worlds; the tables give 95% intervals). It corresponds to "
            f"{PAPER_FIGURE}; the SIRL paper has no such figure. No number here is a reproduction of the GPIRL "
            "paper's: other code, other worlds, other budgets.",
        },
    ]
    for kind in config.features:
        blocks += [
            {"type": "heading", "text": f"{kind.capitalize()} features", "level": 2},
            *_evd_tables(config, stats, kind),
            {"type": "heading", "text": f"Paired comparisons, {kind} features", "level": 3},
            *_paired_tables(config, paired, kind),
        ]
    blocks += [
        {"type": "heading", "text": "Runtimes", "level": 2},
        _runtime_table(config, stats),
        {"type": "heading", "text": "Diagnostics", "level": 2},
        *diagnostics_tables(rows, key="key", per_fit=False),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]
    return blocks


def _add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--features", default=None, help=f"comma-separated feature kinds, a subset of {','.join(OBJECTWORLD_FEATURES)}"
    )
    parser.add_argument("--demo-counts", default=None, help="comma-separated demo counts (e.g. 4,8,16)")


def _apply_options(args, config: LevineConfig) -> LevineConfig:
    changes: dict = {}
    if args.features:
        changes["features"] = driver.split_commas(args.features)
    if args.demo_counts:
        try:
            changes["n_demos"] = tuple(int(v) for v in driver.split_commas(args.demo_counts))
        except ValueError:
            raise ValueError(f"--demo-counts must be comma-separated integers, got {args.demo_counts!r}") from None
    config = dataclasses.replace(config, **changes)
    check_config(config)
    return config


#: The command line: ``python -m psirl.analysis.levine`` and ``psirl experiment levine``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/levine",
    full_help="the GPIRL paper's setting: 32x32, demo counts 4-128, both feature kinds, 8 worlds x 4 new worlds",
    methods=SELECTABLE_METHODS,
    extra_arguments=_add_options,
    apply_extra_arguments=_apply_options,
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
