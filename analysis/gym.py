"""gymnasium experiment: every method on FrozenLake 8x8 (slippery) and Taxi, scored on held-out demos and by EVD.

A worked example of psirl on environments it did not generate, with nothing tuned for them. Per environment
and trial: the world comes from the environment's own tabular model (:func:`psirl.envs.gymnasium.from_env`;
FrozenLake's reward maps exactly to state rewards, Taxi's only approximately: see that module), demos are
recorded by rolling out an epsilon-noisy optimal policy in the **real** environment
(:func:`psirl.demos.rollout`), split into train and held-out parts (:func:`psirl.demos.split_demos`), every
method is fitted on the train part and scored on the held-out part without the true reward
(:mod:`psirl.heldout`: log predictive density per step, action agreement, visitation distance) and, since
these environments do have a reward, by EVD against it. The report gives both and how well each
ground-truth-free ranking of the methods agrees with the EVD ranking (Kendall's tau per environment and trial,
and whether the held-out winner is the EVD winner). A constant reward (uniform policy) is the reference floor
of the held-out metrics.

Features: one-hot states for FrozenLake (64); for Taxi (500 states), 21 decoded indicators (taxi row and
column, passenger location, destination, "passenger delivered", "passenger in the taxi") so that every method
stays tractable; on every state an episode can reach, the (mapped) Taxi reward is linear in them.

Outputs under ``out``: ``worlds/{env}.nc``, ``demos/{env}_trial{t}_{train,test}.nc``,
``fits/{env}_trial{t}_{method}.nc``, ``figures/gym.png``, ``summary.json``, ``report.*``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import ALL_METHODS, METHOD_LABELS, BIRLSamplers, Budget, fit_method, trial_key
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import mean_se
from psirl.analysis.tables import config_block, diagnostics_tables, fairness_text
from psirl.analysis.tasks import TaskStore, run_task
from psirl.irl.birl import BIRLConfig
from psirl.irl.mcem import SIRLConfig

#: The reference floor: a constant reward (every action ties: a uniform policy).
CONSTANT = "constant"
LABELS = {**METHOD_LABELS, CONSTANT: "constant reward (reference)"}
#: Held-out metrics and whether larger is better.
HELDOUT = {"lpd_per_step": True, "action_agreement": True, "visitation_tv": False}


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """One environment: gymnasium id and keyword arguments, features, discount, the expert and the demos."""

    name: str
    env_id: str
    env_kwargs: tuple[tuple[str, object], ...] = ()
    features: str = "one-hot"  # or "taxi" (decoded indicators)
    discount: float = 0.9
    epsilon: float = 0.1
    n_demos: int = 80
    max_steps: int = 100


FROZENLAKE = EnvSpec("frozenlake8x8", "FrozenLake-v1", (("map_name", "8x8"), ("is_slippery", True)))
TAXI = EnvSpec("taxi", "Taxi-v4", features="taxi", max_steps=60)


@dataclasses.dataclass(frozen=True)
class GymConfig:
    """The gym experiment. Defaults (= :data:`FULL`): both environments, every method, 3 trials."""

    envs: tuple[EnvSpec, ...] = (FROZENLAKE, TAXI)
    budget: Budget = Budget()
    methods: tuple[str, ...] = ALL_METHODS
    test_fraction: float = 0.25
    n_trials: int = 3
    seed: int = 0


FULL = GymConfig(envs=(dataclasses.replace(FROZENLAKE, n_demos=200), dataclasses.replace(TAXI, n_demos=200)))
#: A first look in a few minutes: three methods, small budgets. BIRL runs PolicyWalk here: NUTS on these
#: posteriors (64 one-hot weights on FrozenLake, a hard-max Q) is slow even for 2 x 300 steps (its trees run
#: to the maximum depth); PolicyWalk's 2 x 4000 steps mix slowly in 21-64 dimensions, so its quick numbers
#: are a lower bound on what BIRL can do (run --full).
QUICK = GymConfig(
    envs=(dataclasses.replace(FROZENLAKE, n_demos=40), dataclasses.replace(TAXI, n_demos=40)),
    methods=("maxent", "sirl", "birl"),
    budget=Budget(
        sirl=SIRLConfig(max_iterations=4, n_max=160),
        birl=BIRLConfig(inference="policywalk", num_chains=2, num_warmup=2000, num_samples=2000),
        evd_draws=500,
    ),
    n_trials=1,
)


def taxi_features(env) -> np.ndarray:
    """``[500, 21]`` indicators of Taxi's decoded state: taxi row (5), column (5), passenger location (5: the
    four stands or in the taxi), destination (4), passenger delivered (1), passenger in the taxi (1)."""
    unwrapped = env.unwrapped
    rows = []
    for s in range(env.observation_space.n):
        row, col, passenger, destination = unwrapped.decode(s)
        f = np.zeros(21)
        f[row] = f[5 + col] = f[10 + passenger] = f[15 + destination] = 1.0
        f[19] = float(passenger == destination)
        f[20] = float(passenger == 4)
        rows.append(f)
    return np.asarray(rows)


def make_env(spec: EnvSpec):
    import gymnasium

    return gymnasium.make(spec.env_id, **dict(spec.env_kwargs))


def make_env_world(spec: EnvSpec, env):
    from psirl.envs.gymnasium import from_env

    features = taxi_features(env) if spec.features == "taxi" else None
    world = from_env(env, features, discount=spec.discount)
    world.settings["experiment_env"] = spec.name
    return world


class Task(NamedTuple):
    config: GymConfig
    env: EnvSpec
    trial: int
    progress: bool
    #: the run's BIRL samplers (one compiled program per config and shapes, shared by the tasks)
    samplers: BIRLSamplers | None = None
    #: where finished (environment, trial, method) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


def kendall(a, b) -> float:
    """Kendall's tau-b of two score lists (NaN when either is constant or has fewer than 2 entries)."""
    from scipy import stats

    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(stats.kendalltau(a, b).statistic)


def trial_data(config: GymConfig, spec: EnvSpec, trial: int):
    """``(world, train, test)`` of one (environment, trial): the environment's world, ``spec.n_demos`` demos
    rolled out in the real environment by the eps-noisy expert, and their train / held-out split (the same
    in every process: the keys come from the config)."""
    from psirl.demos import noisy_policy, rollout, split_demos

    env = make_env(spec)
    try:
        world = make_env_world(spec, env)
        expert = noisy_policy(world.mdp, world.true_reward, epsilon=spec.epsilon)
        demos = rollout(trial_key(config.seed, spec.name, trial, "demos"), env, expert, spec.n_demos, spec.max_steps)
    finally:
        env.close()
    train, test, _, _ = split_demos(trial_key(config.seed, spec.name, trial, "split"), demos, config.test_fraction)
    return world, train, test


def _base(spec: EnvSpec, trial: int, train, test) -> dict:
    return {"env": spec.name, "trial": trial, "n_train": train.n_demos, "n_test": test.n_demos}


def _fit(task: Task, name: str, world, train, test) -> dict:
    """The (environment, trial, method) task: the fit and its held-out metrics (kept in ``task.store``)."""
    from psirl.heldout import evaluate_heldout

    config, spec = task.config, task.env
    say = driver.progress_printer(task.progress, f"gym {spec.name}")
    base = _base(spec, task.trial, train, test)

    def compute():
        key = trial_key(config.seed, spec.name, task.trial, name)
        fit = fit_method(name, key, world, train, config.budget, samplers=task.samplers)
        held = evaluate_heldout(world.mdp, fit.tree, test)
        say(
            f"trial {task.trial} {name:<12} EVD {fit.row['evd_mean']:.4f}  held-out lpd/step "
            f"{held['lpd_per_step']:.4f}  agreement {held['action_agreement']:.3f}"
        )
        return {"row": {**base, "fit": f"{spec.name} trial {task.trial}", **fit.row, **held}}, {"fit": fit.tree}

    return run_task(task.store, f"{spec.name}-trial{task.trial}-{name}", compute)


class FitTask(NamedTuple):
    """One method's fit on one (environment, trial): the unit a parallel executor runs."""

    trial: Task
    method: str


def run_fit(task: FitTask) -> dict:
    """Fit one method on one (environment, trial), or load it from the store; returns its row."""
    world, train, test = trial_data(task.trial.config, task.trial.env, task.trial.trial)
    return _fit(task.trial, task.method, world, train, test)["row"]


#: The methods' order in a parallel run, slowest first (BIRL's NUTS, DSIRL, SIRL), so that no long fit starts
#: last and leaves the other workers idle: longest-first scheduling.
SLOWEST_FIRST = ("birl", "dsirl", "sirl")


def fit_tasks(config: GymConfig, tasks: list[Task]) -> list[FitTask]:
    """Every (environment, trial, method) fit of ``tasks``, :data:`SLOWEST_FIRST`, the environment listed last
    (the larger, Taxi) first."""
    rank = {m: i for i, m in enumerate(SLOWEST_FIRST)}
    order = {e.name: -i for i, e in enumerate(config.envs)}
    units = [FitTask(t, m) for t in tasks for m in config.methods]
    return sorted(units, key=lambda u: (rank.get(u.method, len(rank)), order[u.trial.env.name], u.trial.trial))


def run_trial(task: Task) -> dict:
    """One (environment, trial): every method's fit (from the store where :func:`run_fit` ran it), the constant
    reward's row and the ranking of the methods by each held-out metric against EVD."""
    from psirl.heldout import heldout_metrics
    from psirl.metrics import evaluate_reward

    world, train, test = trial_data(task.config, task.env, task.trial)
    base = _base(task.env, task.trial, train, test)
    rows, trees = [], {}
    for name in task.config.methods:
        done = _fit(task, name, world, train, test)
        trees[name] = done["trees"]["fit"]
        rows.append(done["row"])
    zero = np.zeros((1, world.mdp.n_states))
    metrics = evaluate_reward(world.mdp, world.true_reward, zero[0])
    metrics.pop("reward_correlation")  # undefined for a constant reward
    rows.append({**base, "method": CONSTANT, **metrics, **heldout_metrics(world.mdp, zero, test)})
    ranking = {}
    fitted = [r for r in rows if r["method"] != CONSTANT]
    evd = [-r["evd_mean"] for r in fitted]  # larger is better throughout
    for key, larger in HELDOUT.items():
        score = [r[key] if larger else -r[key] for r in fitted]
        ranking[key] = {
            "kendall_tau": kendall(score, evd),
            "same_winner": bool(int(np.argmax(score)) == int(np.argmax(evd))) if fitted else None,
        }
    return {**base, "rows": rows, "trees": trees, "world": world, "train": train, "test": test, "ranking": ranking}


@with_staged_output
def run(config: GymConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.io import save_demos, save_world
    from psirl.report import save_manifest, write_report
    from psirl.results import save_result

    if config.n_trials < 1 or not config.envs:
        raise ValueError("need n_trials >= 1 and at least one environment")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "gym")
    samplers = BIRLSamplers()
    store = TaskStore.open(out, experiment="gym", config=config)
    tasks = [
        Task(config, e, t, progress and executor.name == "inprocess", samplers, store)
        for e in config.envs
        for t in range(config.n_trials)
    ]
    meter = driver.task_meter(say, store, total=len(tasks) * len(config.methods))
    if executor.name != "inprocess":  # one fit per unit, slowest first: no worker waits on another's trial
        executor.map(run_fit, fit_tasks(config, tasks), on_done=meter)
        meter = None
    results = InProcess().map(run_trial, tasks, on_done=meter)  # in a parallel run, every fit from the store
    rows, rankings = [], []
    for res in results:
        name, t = res["env"], res["trial"]
        if t == 0:
            save_world(res["world"], out / "worlds" / f"{name}.nc")
        save_demos(res["train"], out / "demos" / f"{name}_trial{t}_train.nc", attrs={"env": name, "part": "train"})
        save_demos(res["test"], out / "demos" / f"{name}_trial{t}_test.nc", attrs={"env": name, "part": "test"})
        for method, tree in res["trees"].items():
            save_result(tree, out / "fits" / f"{name}_trial{t}_{method}.nc")
        rows += res["rows"]
        rankings.append({"env": name, "trial": t, **res["ranking"]})
    stats = summarise(rows, config)
    save_figure(plot_gym(stats, config), out / "figures" / "gym.png")
    payload = {
        "experiment": "gym",
        "config": dataclasses.asdict(config),
        "rows": rows,
        "stats": stats,
        "rankings": rankings,
    }
    write_json(out / "summary.json", payload)
    save_manifest(
        out, "Outside environments: gymnasium FrozenLake and Taxi", _report_blocks(config, stats, rows, rankings)
    )
    write_report(out)
    return payload


KEYS = ("evd_mean", "lpd_per_step", "lpd_per_step_se", "action_agreement", "visitation_tv", "wall_time")


def summarise(rows: list[dict], config: GymConfig) -> dict:
    """``{env: {method: {key: mean_se over trials}}}`` for :data:`KEYS`."""
    out: dict = {}
    for spec in config.envs:
        out[spec.name] = {}
        for method in (*config.methods, CONSTANT):
            mine = [r for r in rows if r["env"] == spec.name and r["method"] == method]
            if mine:
                out[spec.name][method] = {k: mean_se([r[k] for r in mine if k in r]) for k in KEYS if k in mine[0]}
    return out


def plot_gym(stats: dict, config: GymConfig):
    """Per environment: held-out log predictive density per step against EVD, one point per method (error bars:
    s.e. over trials; with one trial, the lpd's s.e. over held-out demos and no EVD bar)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(config.envs), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(config.envs)))
    for ax, spec in zip(axes, config.envs, strict=True):
        for method, s in stats[spec.name].items():
            if method == CONSTANT:
                ax.axhline(s["lpd_per_step"]["mean"], color="grey", ls=":", label="constant reward")
                continue
            yerr = s["lpd_per_step"]["se"]
            if not np.isfinite(yerr):  # one trial: the standard error over held-out demos
                yerr = s["lpd_per_step_se"]["mean"]
            ax.errorbar(
                s["evd_mean"]["mean"],
                s["lpd_per_step"]["mean"],
                xerr=np.nan_to_num(s["evd_mean"]["se"]),
                yerr=np.nan_to_num(yerr),
                fmt="o",
                capsize=3,
                label=LABELS[method],
            )
        ax.set_xlabel("EVD mean (true reward)")
        ax.set_ylabel("held-out log predictive density / step")
        ax.set_title(spec.name)
        ax.legend(fontsize=7)
    return fig


def _format_number(x, digits: int = 4) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _report_blocks(config: GymConfig, stats: dict, rows: list[dict], rankings: list[dict]) -> list[dict]:
    blocks: list[dict] = [
        {
            "type": "text",
            "text": f"Demos: an epsilon-noisy optimal expert rolled out in the real gymnasium environment, split "
            f"{1 - config.test_fraction:.0%} train / {config.test_fraction:.0%} held out; {config.n_trials} "
            "trial(s) per environment. Held-out metrics need no true reward (psirl.heldout): log predictive "
            "density per step (each method's action predictive, log of the mean likelihood over its draws; "
            "larger is better), action agreement of the learned optimal policy (larger is better), total "
            "variation between held-out and predicted state visitation (smaller is better); ± one standard "
            "error over held-out demos (visitation: jackknife). EVD uses the environment's reward mapped to "
            "state rewards (exact for FrozenLake, approximate for Taxi: psirl.envs.gymnasium).",
        },
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, config.methods)],
    ]
    for spec in config.envs:
        table = []
        for r in rows:
            if r["env"] != spec.name:
                continue
            table.append(
                [
                    LABELS[r["method"]],
                    str(r["trial"]),
                    _format_number(r["evd_mean"]),
                    f"{_format_number(r['lpd_per_step'])} ± {_format_number(r['lpd_per_step_se'])}",
                    f"{_format_number(r['action_agreement'], 3)} ± {_format_number(r['action_agreement_se'], 3)}",
                    f"{_format_number(r['visitation_tv'], 3)} ± {_format_number(r['visitation_tv_se'], 3)}",
                    _format_number(r.get("wall_time"), 1),
                ]
            )
        blocks.append(
            {
                "type": "table",
                "caption": f"{spec.name} ({spec.env_id}): EVD and held-out metrics per fit",
                "columns": ["method", "trial", "EVD mean", "lpd / step", "action agreement", "visitation TV", "s"],
                "rows": table,
            }
        )
    rank_rows = []
    for rk in rankings:
        for key in HELDOUT:
            rank_rows.append(
                [
                    rk["env"],
                    str(rk["trial"]),
                    key,
                    _format_number(rk[key]["kendall_tau"], 2),
                    str(rk[key]["same_winner"]),
                ]
            )
    blocks += [
        {
            "type": "table",
            "caption": "Agreement of each ground-truth-free ranking with the EVD ranking (Kendall's tau over the "
            "fitted methods; 1 = the same order)",
            "columns": ["env", "trial", "held-out metric", "Kendall tau vs EVD", "same best method"],
            "rows": rank_rows,
        },
        {
            "type": "figure",
            "path": "figures/gym.png",
            "caption": "Held-out log predictive density against EVD (error bars: s.e. over trials; with one trial, "
            "over held-out demos); no counterpart in the paper, which has no outside environment.",
        },
        {"type": "heading", "text": "Diagnostics of the fits", "level": 2},
        *diagnostics_tables([r for r in rows if "warnings" in r], key="fit"),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]
    return blocks


def _add_options(parser) -> None:
    parser.add_argument(
        "--envs",
        default=None,
        help="comma-separated subset of the environments (frozenlake8x8, taxi): a part of the run that fits one "
        "sitting, in its own --out folder (default: every environment)",
    )


def _apply_options(args, config: GymConfig) -> GymConfig:
    if getattr(args, "envs", None) is None:
        return config
    names = [n.strip() for n in args.envs.split(",") if n.strip()]
    known = {spec.name: spec for spec in config.envs}
    unknown = [n for n in names if n not in known]
    if unknown or not names or len(set(names)) != len(names):
        raise ValueError(f"--envs must name distinct environments of {', '.join(known)}, got {args.envs!r}")
    return dataclasses.replace(config, envs=tuple(known[n] for n in names))


#: The command line: ``python -m psirl.analysis.gym`` and ``psirl experiment gym``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/gym",
    full_help="200 demos per environment, every method, full budgets, 3 trials",
    methods=ALL_METHODS,
    extra_arguments=_add_options,
    apply_extra_arguments=_apply_options,
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
