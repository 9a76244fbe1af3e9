"""Active experiment: does asking the expert where the reward draws disagree beat asking at random? (psirl.active)

In each world of the paper's setting BIRL (by SVI: :attr:`ActiveConfig.birl`) is fitted on
:attr:`ActiveConfig.n_start` optimal demos of length :attr:`ActiveConfig.demo_length`. Then, for
:attr:`ActiveConfig.rounds` rounds, one state is queried, the expert's (optimal) action there is added as a demo of
one step, and BIRL is refitted; after every fit the true EVD of the posterior-mean reward's policy is recorded. Two
strategies share each world and its starting demos: ``active`` asks at the state with the highest query score
(:func:`psirl.active.query_scores`, Lopes, Melo & Montesano 2009), ``random`` at a uniformly random state. The
report gives EVD against the number of queries (±1 s.e. over worlds) and the paired difference active - random per
round with its 95% interval.

Outputs under ``out``: ``figures/active.png``, ``summary.json``, ``report.*``.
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

STRATEGIES = ("active", "random")


@dataclasses.dataclass(frozen=True)
class ActiveConfig:
    """The active experiment. Defaults (= :data:`FULL`): 20 worlds of the paper's setting, 2 starting demos of
    length 5, 20 queries, BIRL by SVI at its defaults."""

    setting: Setting = Setting()
    birl: BIRLConfig = BIRLConfig(inference="svi")
    n_start: int = 2
    demo_length: int = 5
    rounds: int = 20
    n_trials: int = 20
    seed: int = 0


FULL = ActiveConfig()
#: A first look: 2 worlds, 4 queries, a short SVI (labelled in the report).
QUICK = ActiveConfig(
    birl=BIRLConfig(inference="svi", svi_steps=300, svi_restarts=2, num_samples=200), rounds=4, n_trials=2
)


class Task(NamedTuple):
    config: ActiveConfig
    trial: int
    strategy: str
    progress: bool
    store: TaskStore | None = None


def _with_query(demos, state: int, action: int):
    """``demos`` plus a one-step demo ``(state, action)`` (padded and masked to their horizon)."""
    from psirl.mdp import make_demos

    states, actions, mask = (np.asarray(x) for x in demos[:3])
    one = np.zeros((1, states.shape[1]), states.dtype)
    row_s, row_a = one.copy(), one.copy()
    row_s[0, 0], row_a[0, 0] = state, action
    row_m = np.zeros((1, states.shape[1]), bool)
    row_m[0, 0] = True
    return make_demos(np.vstack([states, row_s]), np.vstack([actions, row_a]), np.vstack([mask, row_m]))


def run_strategy(task: Task) -> dict:
    """One world and strategy: the starting fit, then ``rounds`` queries and refits (one resumable task)."""
    config = task.config

    def compute():
        import jax

        from psirl.active import query_scores
        from psirl.bounds import reward_draw_matrix
        from psirl.demos import optimal_policy, sample_demos

        world = make_world(trial_key(config.seed, task.trial, "world"), config.setting)
        expert = np.argmax(np.asarray(optimal_policy(world.mdp, world.true_reward)), axis=1)
        demos = sample_demos(
            trial_key(config.seed, task.trial, "demos"),
            world.mdp,
            optimal_policy(world.mdp, world.true_reward),
            n=config.n_start,
            length=config.demo_length,
        )
        budget = Budget(birl=config.birl)
        rng = np.random.default_rng(np.asarray(jax.random.key_data(trial_key(config.seed, task.trial, "random"))))
        evd, queries, wall = [], [], 0.0
        for r in range(config.rounds + 1):
            # round 0 is the same fit for both strategies (same demos, same key): their paired difference starts at 0
            key = (
                trial_key(config.seed, task.trial, "fit", 0)
                if r == 0
                else trial_key(config.seed, task.trial, task.strategy, r)
            )
            fit = fit_method("birl", key, world, demos, budget)
            evd.append(float(fit.row["evd_mean"]))
            wall += float(fit.row["wall_time"])
            if r == config.rounds:
                break
            if task.strategy == "active":
                scores = query_scores(world.mdp, reward_draw_matrix(fit.tree), beta=config.birl.beta)
                state = int(np.argmax(scores))
            else:
                state = int(rng.integers(world.mdp.n_states))
            queries.append(state)
            demos = _with_query(demos, state, int(expert[state]))
        row = {"trial": task.trial, "strategy": task.strategy, "evd": evd, "queries": queries, "wall_time": wall}
        return {"row": row}, {}

    return run_task(task.store, f"trial{task.trial}-{task.strategy}", compute)["row"]


def summarise(rows: list[dict], config: ActiveConfig) -> dict:
    """EVD per round and strategy (mean ± s.e. over worlds) and the paired difference active - random."""
    out = {"evd": {}, "paired": []}
    for strategy in STRATEGIES:
        sub = [r for r in rows if r["strategy"] == strategy]
        out["evd"][strategy] = [mean_se([r["evd"][k] for r in sub]) for k in range(config.rounds + 1)]
    by = {(r["trial"], r["strategy"]): r for r in rows}
    trials = sorted({r["trial"] for r in rows})
    for k in range(config.rounds + 1):
        diffs = [by[(t, "active")]["evd"][k] - by[(t, "random")]["evd"][k] for t in trials]
        out["paired"].append({**mean_se(diffs), "wins": int(sum(d < 0 for d in diffs))})
    return out


@with_staged_output
def run(config: ActiveConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.report import save_manifest, write_report

    if config.n_trials < 1 or config.rounds < 1 or config.n_start < 1:
        raise ValueError("n_trials, rounds and n_start must be >= 1")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "active")
    store = TaskStore.open(out, experiment="active", config=config)
    tasks = [
        Task(config, t, s, progress and executor.name == "inprocess", store)
        for t in range(config.n_trials)
        for s in STRATEGIES
    ]
    rows = executor.map(run_strategy, tasks, on_done=driver.task_meter(say, store, total=len(tasks)))
    summary = summarise(rows, config)
    save_figure(plot_active(summary, config), out / "figures" / "active.png")
    payload = {"experiment": "active", "config": dataclasses.asdict(config), "rows": rows, "summary": summary}
    write_json(out / "summary.json", payload)
    save_manifest(out, "Active IRL: where to ask the expert next", _report_blocks(config, summary))
    write_report(out)
    return payload


def plot_active(summary: dict, config: ActiveConfig):
    """True EVD of the posterior-mean policy against queries, per strategy (±1 s.e. over worlds), and the paired
    difference active - random (95% interval)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 3.8), layout="constrained")
    left, right = fig.subplots(1, 2)
    k = np.arange(config.rounds + 1)
    for strategy in STRATEGIES:
        stats = summary["evd"][strategy]
        left.errorbar(
            k,
            [s["mean"] for s in stats],
            yerr=[np.nan_to_num(s["se"]) for s in stats],
            fmt="-o",
            ms=3,
            capsize=2,
            label=strategy,
        )
    left.set_xlabel("queries")
    left.set_ylabel("true EVD mean of the posterior-mean policy")
    left.legend()
    p = summary["paired"]
    mean = np.array([d["mean"] for d in p])
    lo = np.array([np.nan_to_num(d["mean"] - d["lo"]) for d in p])
    hi = np.array([np.nan_to_num(d["hi"] - d["mean"]) for d in p])
    right.errorbar(k, mean, yerr=[lo, hi], fmt="-o", ms=3, capsize=2, color="C2")
    right.axhline(0, color="k", lw=1)
    right.set_xlabel("queries")
    right.set_ylabel("active - random (95% interval)")
    fig.suptitle(f"Active IRL, {config.n_trials} worlds (no counterpart in the paper)")
    return fig


def _report_blocks(config: ActiveConfig, summary: dict) -> list[dict]:
    s = config.setting
    quick = config != FULL
    rows = []
    for k in range(config.rounds + 1):
        d = summary["paired"][k]
        rows.append(
            [
                str(k),
                format_mean_se(summary["evd"]["active"][k], 4),
                format_mean_se(summary["evd"]["random"][k], 4),
                format_mean_se(d, 4),
                format_interval(d, 4),
                f"{d['wins']}/{d['n']}",
            ]
        )
    return [
        {
            "type": "text",
            "text": f"{config.n_trials} worlds of the paper's setting ({s.grid_size}x{s.grid_size} objectworld, "
            f"{s.n_objects} objects), {config.n_start} optimal demos of length {config.demo_length} to start, then "
            f"{config.rounds} queries of one state each (the expert's optimal action there), BIRL refitted by "
            f"{config.birl.inference.upper()} after each."
            + (" **Reduced budgets (not the full run): read as a first look.**" if quick else ""),
        },
        {
            "type": "figure",
            "path": "figures/active.png",
            "caption": "True EVD against queries (error bars ±1 s.e. over worlds) and the paired difference "
            "active - random (95% t-intervals); no counterpart in the paper.",
        },
        table(
            "True EVD mean of the posterior-mean policy after k queries (mean ± s.e. over worlds) and active minus "
            "random, world by world (negative: active better)",
            ["queries", "active", "random", "active - random", "95% CI", "active wins"],
            rows,
        ),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]


#: The command line: ``python -m psirl.analysis.active`` and ``psirl experiment active``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/active",
    full_help="20 worlds, 2 starting demos, 20 queries, BIRL by SVI at its defaults",
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
