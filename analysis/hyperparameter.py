"""Hyperparameter experiment (paper Figs. 3-5): EVD against the number of demos, the demo length and eps.

Each sweep varies one quantity, the others stay at the paper's setting (20 demos of length 5, eps 0.95):

- ``n_demos`` in {40, 80, 160, 320, 640, 1280, 2560} (Fig. 3),
- ``demo_length`` in {1, 2, 4, 8, 16, 32, 64} (Fig. 4),
- ``eps`` (SIRL/DSIRL's subset portion) in {0.65, 0.70, ..., 0.95} (Fig. 5).

SIRL and DSIRL run at every grid point; MaxEnt and Deep MaxEnt, at the paper's budget and in a long run, are
the reference lines (they do not use eps, so in the eps sweep they are fitted once per trial and drawn flat);
``--add-reference gpirl`` (:attr:`HyperparameterConfig.reference`) adds GPIRL, or another method, to them.
Trial ``t`` uses the same world at every grid point (common random numbers: the curves differ by the swept
quantity, not by the world); the demos are drawn anew per grid point of the demo-count and length sweeps and
shared by the eps points. EVD is ``EVD mean`` (Levine's); mean ±
standard error over trials.

Outputs under ``out``: ``figures/sweep_{name}.png`` (line plots with shaded ±1 s.e. bands), ``summary.json``
(every fit's row, per-point statistics), ``report.*``. Fits are not saved one by one (a full sweep has
hundreds); their metrics and diagnostics are in the rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import (
    METHOD_LABELS,
    SELECTABLE_METHODS,
    Budget,
    Setting,
    fit_method,
    make_world,
    trial_key,
)
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import paired_differences, summarise, trend
from psirl.analysis.tables import config_block, diagnostics_tables, fairness_text, format_interval, format_mean_se
from psirl.analysis.tasks import TaskStore, run_task
from psirl.irl.mcem import SIRLConfig

SWEEPS = ("n_demos", "demo_length", "eps")
AXIS_LABELS = {"n_demos": "number of demonstrations", "demo_length": "demonstration length", "eps": "eps"}
#: The paper's figure of each sweep.
PAPER_FIGURES = {"n_demos": "Fig. 3", "demo_length": "Fig. 4", "eps": "Fig. 5"}
#: The paired comparisons of the report: (method, baseline) at each grid point, world by world.
PAIRS = (("sirl", "maxent"), ("sirl", "maxent_long"), ("dsirl", "deepmaxent"), ("dsirl", "deepmaxent_long"))


@dataclasses.dataclass(frozen=True)
class HyperparameterConfig:
    """The hyperparameter sweeps. Defaults (= :data:`FULL`): the paper's grids, 10 trials."""

    setting: Setting = Setting()
    budget: Budget = Budget()
    n_demos: tuple[int, ...] = (40, 80, 160, 320, 640, 1280, 2560)
    demo_length: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64)
    eps: tuple[float, ...] = (0.65, 0.70, 0.75, 0.80, 0.85, 0.90, 0.95)
    methods: tuple[str, ...] = ("sirl", "dsirl")
    reference: tuple[str, ...] = ("maxent", "deepmaxent", "maxent_long", "deepmaxent_long")
    sweeps: tuple[str, ...] = SWEEPS
    n_trials: int = 10
    seed: int = 0


FULL = HyperparameterConfig()
#: A first look: three points per sweep, 2 trials, MCEM capped at 8 iterations (N_t up to 1280).
QUICK = HyperparameterConfig(
    n_demos=(40, 160, 640),
    demo_length=(1, 4, 16),
    eps=(0.65, 0.80, 0.95),
    n_trials=2,
    budget=Budget(sirl=SIRLConfig(max_iterations=8)),
)


class Task(NamedTuple):
    config: HyperparameterConfig
    sweep: str
    point: int
    trial: int
    progress: bool
    #: where finished (grid point, trial, method) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


def _point_setting(config: HyperparameterConfig, sweep: str, value) -> tuple[Setting, Budget]:
    if sweep == "eps":
        budget = config.budget
        return config.setting, dataclasses.replace(budget, sirl=dataclasses.replace(budget.sirl, eps=float(value)))
    return dataclasses.replace(config.setting, **{sweep: int(value)}), config.budget


def _point_methods(config: HyperparameterConfig, sweep: str, point: int) -> list[str]:
    """The methods fitted at one grid point: the swept ones, and the references except at eps points past the
    first (the references do not use eps: once per trial there)."""
    return list(config.methods) + (list(config.reference) if sweep != "eps" or point == 0 else [])


def run_point(task: Task) -> list[dict]:
    """Fit the methods at one grid point of one sweep for one trial; returns their rows."""
    from psirl.demos import optimal_policy, sample_demos

    config = task.config
    say = driver.progress_printer(task.progress, "hyperparameter")
    value = getattr(config, task.sweep)[task.point]
    setting, budget = _point_setting(config, task.sweep, value)
    world = make_world(trial_key(config.seed, task.trial), setting)
    s = SWEEPS.index(task.sweep)
    # eps changes only the fit, so every eps point of a trial sees the same demos (and the references fitted
    # once are exact there); the other sweeps change the demos themselves
    demo_point = 0 if task.sweep == "eps" else task.point
    demos = sample_demos(
        trial_key(config.seed, task.trial, 1 + s, demo_point),
        world.mdp,
        optimal_policy(world.mdp, world.true_reward),
        n=setting.n_demos,
        length=setting.demo_length,
    )
    rows = []
    for name in _point_methods(config, task.sweep, task.point):

        def compute(name=name):
            key = trial_key(config.seed, task.trial, 10 + s, task.point, name)
            fit = fit_method(name, key, world, demos, budget, progress=task.progress)
            row = {"sweep": task.sweep, "point": task.point, "value": value, "trial": task.trial, **fit.row}
            row["key"] = f"{task.sweep}={value}"
            say(
                f"{task.sweep}={value} trial {task.trial} {name:<11} EVD mean {row['evd_mean']:.4f} "
                f"({row['wall_time']:.1f}s)"
            )
            return {"row": row}, {}

        rows.append(run_task(task.store, f"{task.sweep}-{task.point}-trial{task.trial}-{name}", compute)["row"])
    return rows


@with_staged_output
def run(config: HyperparameterConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.report import save_manifest, write_report

    if config.n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {config.n_trials}")
    for name in (*config.methods, *config.reference):
        if name not in METHOD_LABELS:
            raise ValueError(f"unknown method {name!r}; choose from {', '.join(SELECTABLE_METHODS)}")
    if len(set(config.methods + config.reference)) != len(config.methods) + len(config.reference):
        raise ValueError(f"a method is listed twice in methods {config.methods} and reference {config.reference}")
    for sweep in config.sweeps:
        if sweep not in SWEEPS:
            raise ValueError(f"unknown sweep {sweep!r}; choose from {', '.join(SWEEPS)}")
        if not getattr(config, sweep):
            raise ValueError(f"sweep {sweep} has no grid points")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "hyperparameter")
    store = TaskStore.open(out, experiment="hyperparameter", config=config)
    tasks = [
        Task(config, sweep, p, t, progress and executor.name == "inprocess", store)
        for sweep in config.sweeps
        for p in range(len(getattr(config, sweep)))
        for t in range(config.n_trials)
    ]
    total = sum(len(_point_methods(config, task.sweep, task.point)) for task in tasks)
    results = executor.map(run_point, tasks, on_done=driver.task_meter(say, store, total=total))
    rows = [r for res in results for r in res]
    stats = {}
    for sweep in config.sweeps:
        sub = [r for r in rows if r["sweep"] == sweep]
        stats[sweep] = {}
        for m in (*config.methods, *config.reference):
            if sweep == "eps" and m in config.reference:  # one fit per trial, drawn flat
                groups = [(None, [r for r in sub if r["method"] == m])]
            else:
                grid = getattr(config, sweep)
                groups = [(v, [r for r in sub if r["method"] == m and r["point"] == p]) for p, v in enumerate(grid)]
            keys = ("evd_mean", "evd_l2", "wall_time")
            stats[sweep][m] = [{"value": v, **summarise(g, keys=keys)[m]} for v, g in groups if g]
    paired = {sweep: sweep_paired(rows, config, sweep) for sweep in config.sweeps}
    trends = {sweep: sweep_trends(rows, config, sweep) for sweep in config.sweeps}
    figures = []
    for sweep in config.sweeps:
        rel = f"figures/sweep_{sweep}.png"
        save_figure(plot_sweep(stats[sweep], sweep, config), out / rel)
        figures.append((sweep, rel))
    payload = {
        "experiment": "hyperparameter",
        "config": dataclasses.asdict(config),
        "rows": rows,
        "stats": stats,
        "paired": paired,
        "trends": trends,
    }
    write_json(out / "summary.json", payload)
    save_manifest(
        out, "Hyperparameters (paper Figs. 3-5)", _report_blocks(config, stats, rows, figures, paired, trends)
    )
    write_report(out)
    return payload


def _rows_at(rows: list[dict], config: HyperparameterConfig, sweep: str, method: str, point: int | None) -> list[dict]:
    """The rows of ``method`` in ``sweep`` at grid ``point`` (every point with ``None``); a reference of the eps
    sweep is fitted at point 0 only and stands for every point (same world, same demos)."""
    once = sweep == "eps" and method in config.reference
    return [
        r
        for r in rows
        if r["sweep"] == sweep and r["method"] == method and (point is None or r["point"] == (0 if once else point))
    ]


def sweep_paired(rows: list[dict], config: HyperparameterConfig, sweep: str) -> dict:
    """``{"METHOD-BASELINE": [per grid point: {"value", **paired difference}]}`` for each pair of :data:`PAIRS`
    that ran (:func:`psirl.analysis.stats.paired_differences`, world by world; per-world differences dropped)."""
    out = {}
    for method, baseline in PAIRS:
        points = []
        for p, value in enumerate(getattr(config, sweep)):
            sub = _rows_at(rows, config, sweep, method, p) + _rows_at(rows, config, sweep, baseline, p)
            d = paired_differences(sub, baseline=baseline).get(method)
            if d:
                points.append({"value": value, **{k: v for k, v in d.items() if k != "differences"}})
        if points:
            out[f"{method}-{baseline}"] = points
    return out


def sweep_trends(rows: list[dict], config: HyperparameterConfig, sweep: str) -> dict:
    """Per method that varies along ``sweep``, :func:`psirl.analysis.stats.trend` of EVD mean against the swept
    value (``log2`` of the demo count or length; eps as it is): the paper's claim (Figs. 3-5) is that SIRL's and
    DSIRL's EVD falls."""
    methods = [m for m in (*config.methods, *config.reference) if not (sweep == "eps" and m in config.reference)]
    found = {m: trend(_rows_at(rows, config, sweep, m, None), log_x=sweep != "eps") for m in methods}
    return {m: t for m, t in found.items() if t}


def plot_sweep(stats: dict, sweep: str, config: HyperparameterConfig):
    """EVD mean ± 1 s.e. (shaded) against the swept value: SIRL/DSIRL solid, references dashed."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.subplots()
    values = np.asarray(getattr(config, sweep), dtype=float)
    for m in (*config.methods, *config.reference):
        points = stats[m]
        if not points:
            continue
        mean = np.array([p["evd_mean"]["mean"] for p in points])
        se = np.array([0.0 if math.isnan(p["evd_mean"]["se"]) else p["evd_mean"]["se"] for p in points])
        style = "-" if m in config.methods else "--"
        if points[0]["value"] is None:  # fitted once per trial (eps references): a flat line over the grid
            x, mean, se = values, np.repeat(mean, len(values)), np.repeat(se, len(values))
        else:
            x = np.array([p["value"] for p in points], dtype=float)
        (line,) = ax.plot(x, mean, style, marker="o" if style == "-" else None, label=METHOD_LABELS[m])
        ax.fill_between(x, mean - se, mean + se, color=line.get_color(), alpha=0.2)
    if sweep != "eps":
        ax.set_xscale("log", base=2)
        ax.set_xticks(values, [f"{v:g}" for v in values])
    ax.set_xlabel(AXIS_LABELS[sweep])
    ax.set_ylabel("EVD mean (mean ± s.e. over trials)")
    ax.set_title(f"EVD vs {AXIS_LABELS[sweep]}, paper {PAPER_FIGURES[sweep]} ({config.n_trials} trials)")
    ax.legend(fontsize=8)
    return fig


def _paired_block(config: HyperparameterConfig, sweep: str, paired: dict) -> list[dict]:
    if not paired:
        return []
    pairs = list(paired)
    rows = []
    for value in getattr(config, sweep):
        cells = [f"{value:g}"]
        for pair in pairs:
            d = next((q for q in paired[pair] if q["value"] == value), None)
            cells.append(f"{format_mean_se(d, 3)} {format_interval(d, 3)} {d['wins']}/{d['n']}" if d else "–")
        rows.append(cells)
    labels = [f"{METHOD_LABELS[m]} − {METHOD_LABELS[b]}" for m, b in (p.split("-") for p in pairs)]
    return [
        {
            "type": "table",
            "caption": f"Paired differences in EVD mean at each {sweep} value, world by world: mean ± s.e., 95% "
            "t-interval, wins / worlds (negative: the first method is better)",
            "columns": [sweep, *labels],
            "rows": rows,
        }
    ]


def _trend_block(sweep: str, trends: dict) -> list[dict]:
    if not trends:
        return []
    per = "per doubling" if sweep != "eps" else "per unit of eps"
    rows = [
        [
            METHOD_LABELS[m],
            format_mean_se(t["slope"], 4),
            format_interval(t["slope"], 4),
            f"{t['falls']}/{t['worlds']}",
            f"{t['spearman_rho']:+.3f} (p = {t['spearman_p']:.2g})",
        ]
        for m, t in trends.items()
    ]
    return [
        {
            "type": "table",
            "caption": f"Trend of EVD mean along {sweep} ({PAPER_FIGURES[sweep]}: the paper says it falls): the "
            f"least-squares slope {per} fitted in each world (mean ± s.e. over worlds, 95% t-interval), the worlds "
            "whose slope is negative, and Spearman's rho over every (value, EVD) pair",
            "columns": ["method", f"slope {per}", "95% CI", "falling worlds", "Spearman rho"],
            "rows": rows,
        }
    ]


def _report_blocks(config, stats, rows, figures, paired=None, trends=None) -> list[dict]:
    paired = paired if paired is not None else {s: sweep_paired(rows, config, s) for s in config.sweeps}
    trends = trends if trends is not None else {s: sweep_trends(rows, config, s) for s in config.sweeps}
    blocks = [
        {
            "type": "text",
            "text": f"Paper setting ({config.setting.grid_size}x{config.setting.grid_size} objectworld, "
            f"{config.setting.n_objects} objects; {config.setting.n_demos} demos of length "
            f"{config.setting.demo_length}, eps {config.budget.sirl.eps} unless swept); {config.n_trials} trials "
            "(random worlds), the same world at every grid point of a trial. SIRL/DSIRL at every point; MaxEnt "
            "and Deep MaxEnt (paper budget and long run) as dashed reference lines, fitted once per trial in the "
            "eps sweep, which they do not use.",
        },
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, (*config.methods, *config.reference))],
    ]
    for sweep, rel in figures:
        methods = [m for m in (*config.methods, *config.reference) if stats[sweep][m]]
        table_rows = []
        for value in getattr(config, sweep):
            cells = [f"{value:g}"]
            for m in methods:
                pts = stats[sweep][m]
                point = pts[0] if pts[0]["value"] is None else next((q for q in pts if q["value"] == value), None)
                cells.append(format_mean_se(point["evd_mean"], 4) if point else "–")
            table_rows.append(cells)
        blocks += [
            {"type": "heading", "text": f"EVD vs {AXIS_LABELS[sweep]}", "level": 2},
            {
                "type": "figure",
                "path": rel,
                "caption": f"EVD mean against {AXIS_LABELS[sweep]} (paper {PAPER_FIGURES[sweep]}); bands: ±1 s.e.",
            },
            {
                "type": "table",
                "caption": f"EVD mean (mean ± s.e. over {config.n_trials} trials)",
                "columns": [sweep, *[METHOD_LABELS[m] for m in methods]],
                "rows": table_rows,
            },
            *_paired_block(config, sweep, paired[sweep]),
            *_trend_block(sweep, trends[sweep]),
        ]
    runtime = summarise(rows, keys=("wall_time",))
    blocks += [
        {"type": "heading", "text": "Runtimes and diagnostics", "level": 2},
        {
            "type": "table",
            "caption": "Wall time per fit over all grid points, seconds (mean ± s.e.)",
            "columns": ["method", "wall s", "fits"],
            "rows": [
                [METHOD_LABELS[m], format_mean_se(s["wall_time"], 2), str(s["wall_time"]["n"])]
                for m, s in runtime.items()
            ],
        },
        *diagnostics_tables(rows, key="key", per_fit=False),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]
    return blocks


def _add_sweeps_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sweeps", default=None, help=f"comma-separated subset of {','.join(SWEEPS)}")
    parser.add_argument(
        "--add-reference",
        default=None,
        help="comma-separated methods added to the reference lines (maxent, deepmaxent, maxent_long, "
        f"deepmaxent_long), e.g. gpirl; from {','.join(m for m in SELECTABLE_METHODS if m not in FULL.reference)}",
    )


def _apply_sweeps_option(args, config: HyperparameterConfig) -> HyperparameterConfig:
    if args.sweeps:
        config = dataclasses.replace(config, sweeps=driver.split_commas(args.sweeps))
    if getattr(args, "add_reference", None):
        extra = tuple(m for m in driver.split_commas(args.add_reference) if m not in config.reference)
        for name in extra:
            if name not in METHOD_LABELS:
                raise ValueError(
                    f"unknown method {name!r} in --add-reference; choose from {', '.join(SELECTABLE_METHODS)}"
                )
        config = dataclasses.replace(config, reference=config.reference + extra)
    return config


#: The command line: ``python -m psirl.analysis.hyperparameter`` and ``psirl experiment hyperparameter``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/hyperparameter",
    full_help="the paper's grids, 10 trials",
    extra_arguments=_add_sweeps_option,
    apply_extra_arguments=_apply_sweeps_option,
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
