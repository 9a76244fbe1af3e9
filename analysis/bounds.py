"""Bounds experiment: is each method's reward distribution a calibrated uncertainty? (psirl.bounds)

For every world of the paper's setting, expert (Boltzmann at beta 1, the model BIRL assumes; optimal, which BIRL's
fixed beta misspecifies) and demo count (1, 5, 9, 20 demos of length 5, as Brown & Niekum), each method is fitted
and its own headline policy is bounded with its own reward draws (:func:`psirl.bounds.policy_losses`,
:func:`psirl.bounds.var_bound`): ``upper`` at several alpha (delta 0.05) against the policy's ``true_loss`` under the
world's true reward. A calibrated method's bound holds in at least ``1 - delta`` of the worlds at each alpha.

Methods: BIRL by NUTS (its R-hat and ESS kept per fit), BIRL by SVI, SIRL (its mixture draws), MaxEnt with a
bootstrap of B refits (:mod:`psirl.irl.bootstrap`), EM-MLIRL with K = 2 (alpha-weighted point masses: its bound is
its exact quantile), and DSIRL at the counts in :attr:`BoundsConfig.dsirl_counts` (its fits are the slowest).

Beside the calibration: demonstration sufficiency (the smallest count whose mean bound falls below
:attr:`BoundsConfig.sufficiency`, beside the count at which the mean true loss does) and policy ranking (BIRL NUTS's
posterior bounds four policies, MaxEnt's, SIRL's, BIRL's own and the uniform random one; Kendall's tau between the
bound order and the true-loss order).

Outputs under ``out``: ``figures/reliability.png``, ``figures/accuracy.png``, ``summary.json``, ``report.*``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.methods import Budget, Setting, converging_config, fit_method, make_world, trial_key
from psirl.analysis.staging import prepare_output, save_figure, with_staged_output, write_json
from psirl.analysis.stats import mean_se
from psirl.analysis.tables import config_block, format_mean_se, table
from psirl.analysis.tasks import TaskStore, run_task
from psirl.irl.birl import BIRLConfig
from psirl.irl.mcem import SIRLConfig

#: The methods of the study, with their labels.
LABELS = {
    "birl": "BIRL (NUTS)",
    "birl_svi": "BIRL (SVI)",
    "sirl": "SIRL (mixture draws)",
    "maxent_boot": "MaxEnt (bootstrap)",
    "emirl": "EM-MLIRL (K=2 point masses)",
    "dsirl": "DSIRL (mixture draws)",
    "uniform": "uniform random policy",
}
METHODS = ("maxent_boot", "emirl", "sirl", "birl_svi", "dsirl", "birl")
#: Brown & Niekum (AAAI 2018), 9x9 gridworld, 200 replicates: the 0.95-VaR bound on EVD at 1 / 5 / 9 demos, and
#: its accuracy (another world, printed for orientation only).
BROWN_NIEKUM = {"demos": (1, 5, 9), "upper": (0.94, 0.26, 0.14), "accuracy": 0.98}


@dataclasses.dataclass(frozen=True)
class BoundsConfig:
    """The bounds study. Defaults (= :data:`FULL`): 50 worlds of the paper's setting, both experts, 1 / 5 / 9 / 20
    demos of length 5, every method at its defaults, B = 100 bootstrap refits."""

    setting: Setting = Setting(demo_length=5)
    budget: Budget = Budget()
    svi: BIRLConfig = BIRLConfig(inference="svi")
    methods: tuple[str, ...] = METHODS
    experts: tuple[str, ...] = ("boltzmann", "optimal")
    demo_counts: tuple[int, ...] = (1, 5, 9, 20)
    dsirl_counts: tuple[int, ...] = (5,)
    alphas: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95, 0.99)
    headline_alpha: float = 0.95
    delta: float = 0.05
    n_boot: int = 100
    sufficiency: float = 0.05
    n_trials: int = 50
    seed: int = 0


FULL = BoundsConfig()
#: A first look in minutes: 2 worlds, 1 and 5 demos, short budgets (labelled in the report).
QUICK = BoundsConfig(
    budget=Budget(
        sirl=SIRLConfig(max_iterations=3, n_max=80, n_draws=200),
        birl=BIRLConfig(num_chains=2, num_warmup=150, num_samples=150),
    ),
    svi=BIRLConfig(inference="svi", svi_steps=300, svi_restarts=2, num_samples=200),
    methods=("maxent_boot", "emirl", "sirl", "birl_svi", "birl"),
    demo_counts=(1, 5),
    n_boot=60,
    n_trials=2,
)


class Task(NamedTuple):
    config: BoundsConfig
    trial: int
    progress: bool
    store: TaskStore | None = None


def demos_of(config: BoundsConfig, trial: int, world, expert: str, n: int):
    """``n`` demos of ``expert`` in ``world`` (keyed by trial, expert and count)."""
    from psirl.demos import expert_policy, sample_demos

    kwargs = {"temperature": 1.0} if expert == "boltzmann" else {}
    policy = expert_policy(world.mdp, world.true_reward, expert, **kwargs)
    key = trial_key(config.seed, trial, "demos", expert, n)
    return sample_demos(key, world.mdp, policy, n=n, length=config.setting.demo_length)


def _fit_tree(config: BoundsConfig, method: str, key, world, demos):
    """``(tree, extra_row)`` of one method's fit."""
    if method in ("birl", "sirl", "dsirl"):
        fit = fit_method(method, key, world, demos, config.budget)
        keep = ("rhat_max", "ess_bulk_min", "ess_tail_min", "divergences", "converged")
        return fit.tree, {k: fit.row[k] for k in keep if k in fit.row} | {"evd_mean": fit.row["evd_mean"]}
    if method == "birl_svi":
        budget = dataclasses.replace(config.budget, birl=config.svi)
        fit = fit_method("birl", key, world, demos, budget)
        return fit.tree, {"evd_mean": fit.row["evd_mean"], "converged": fit.row["converged"]}
    if method == "maxent_boot":
        from psirl.irl.bootstrap import bootstrap_point, resample_key
        from psirl.irl.maxent import ConvergenceWarning, fit_maxent, maxent_model
        from psirl.irl.point_io import bootstrap_datatree, point_fit_datatree

        cfg = converging_config(False, config.budget)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            point = fit_maxent(key, world.mdp, world.features, demos, config=cfg)
        model = maxent_model(world.features, cfg)
        boot = bootstrap_point(
            resample_key(key), world.mdp, world.features, demos, model, config=cfg, n_boot=config.n_boot, init_key=key
        )
        tree = bootstrap_datatree(point_fit_datatree(point, demos), boot)
        return tree, {"converged": bool(point.converged), "boot_converged": int(boot.converged.sum())}
    if method == "emirl":
        from psirl.irl.emirl import EMIRLConfig, fit_emirl
        from psirl.irl.emirl_io import emirl_datatree

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fit_emirl(
                key, world.mdp, world.features, demos, config=EMIRLConfig(n_components=min(2, demos.n_demos))
            )
        return emirl_datatree(result, demos), {"converged": bool(result.converged)}
    raise ValueError(f"unknown method {method!r}")


def _headline_actions(world, tree) -> np.ndarray:
    from psirl.bounds import headline_policy

    return np.argmax(headline_policy(world, tree), axis=1)


def bound_row(config: BoundsConfig, world, tree, policy) -> dict:
    """The bound of ``policy`` under ``tree``'s draws at every alpha (``None`` where the draws are too few for
    it), its mean loss and its true loss; the losses are computed once."""
    from psirl.bounds import bound_from_losses, order_statistic_index, result_losses

    losses = result_losses(world, tree, policy)
    base = bound_from_losses(losses, alpha=0.5, delta=0.5)  # the figures that need no alpha
    out = {"upper": {}, "var": {}, **{k: base[k] for k in ("n_draws", "loss_mean", "true_loss", "zero_range_draws")}}
    for alpha in config.alphas:
        if not base["point_masses"]:
            try:
                order_statistic_index(base["n_draws"], alpha, config.delta)
            except ValueError:  # too few draws for this alpha: no bound there, said in the report
                out["upper"][str(alpha)] = out["var"][str(alpha)] = None
                continue
        b = bound_from_losses(losses, alpha=alpha, delta=config.delta)
        out["upper"][str(alpha)], out["var"][str(alpha)] = b["upper"], b["var"]
    return out


def _one_hot(actions, n_actions: int) -> np.ndarray:
    return np.eye(n_actions)[np.asarray(actions)]


def _method_row(config: BoundsConfig, trial: int, world, expert: str, demos, method: str, actions: dict):
    """One (expert, count, method) task: the fit, its own headline policy's bound and true loss (BIRL NUTS: also
    the ranking of the policies in ``actions``, the earlier methods' headline actions)."""
    t0 = time.perf_counter()
    n = demos.n_demos
    key = trial_key(config.seed, trial, expert, n, method)
    tree, extra = _fit_tree(config, method, key, world, demos)
    own = _headline_actions(world, tree)
    row = {
        "trial": trial,
        "expert": expert,
        "n_demos": n,
        "method": method,
        **bound_row(config, world, tree, _one_hot(own, world.mdp.n_actions)),
        **extra,
        "actions": own.tolist(),
    }
    if method == "birl":  # the ranking: BIRL's posterior bounds four policies
        row["ranking"] = _ranking(config, world, tree, actions, own)
    row["wall_time"] = time.perf_counter() - t0
    return {"row": row}, {}


def run_trial(task: Task) -> list[dict]:
    """One world: every (expert, count, method) fit and bound (each a resumable task), then the ranking."""
    config = task.config
    say = driver.progress_printer(task.progress, "bounds")
    world = make_world(trial_key(config.seed, task.trial, "world"), config.setting)
    rows = []
    for expert in config.experts:
        for n in config.demo_counts:
            demos = demos_of(config, task.trial, world, expert, n)
            actions = {}
            for method in config.methods:
                if method == "dsirl" and n not in config.dsirl_counts:
                    continue

                compute = functools.partial(_method_row, config, task.trial, world, expert, demos, method, actions)
                key = f"trial{task.trial}-{expert}-n{n}-{method}"
                row = run_task(task.store, key, compute)["row"]
                actions[method] = np.asarray(row["actions"])
                say(
                    f"trial {task.trial} {expert} n={n} {method:<11} upper@{config.headline_alpha} "
                    f"{row['upper'][str(config.headline_alpha)]:.4f} true {row['true_loss']:.4f}"
                )
                rows.append(row)
    return rows


def _ranking(config: BoundsConfig, world, tree, actions: dict, own) -> dict:
    """BIRL NUTS's bound (at the headline alpha) and the true loss of MaxEnt's, SIRL's, BIRL's own and the uniform
    policy; Kendall's tau between the two orders."""
    from scipy import stats

    from psirl.bounds import bound_of_result

    n_states, n_actions = world.mdp.n_states, world.mdp.n_actions
    policies = {"birl": _one_hot(own, n_actions), "uniform": np.full((n_states, n_actions), 1.0 / n_actions)}
    for name in ("maxent_boot", "sirl"):
        if name in actions:
            policies[name] = _one_hot(actions[name], n_actions)
    upper, true = {}, {}
    for name, pi in policies.items():
        b = bound_of_result(world, tree, pi, alpha=config.headline_alpha, delta=config.delta)
        upper[name], true[name] = b["upper"], b["true_loss"]
    names = list(policies)
    tau = stats.kendalltau([upper[k] for k in names], [true[k] for k in names]).statistic
    return {"upper": upper, "true_loss": true, "tau": None if not np.isfinite(tau) else float(tau)}


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) interval of a binomial proportion ``k / n``."""
    from scipy import stats

    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def passes_diagnostics(row: dict) -> bool:
    """A BIRL NUTS fit passes when its R-hat and ESS meet psirl's thresholds (:mod:`psirl.checks`); every other
    fit passes (their spreads have no MCMC diagnostics)."""
    from psirl.checks import ESS_MIN_PER_CHAIN, RHAT_MAX

    if row["method"] != "birl":
        return True
    rhat, ess = row.get("rhat_max"), row.get("ess_bulk_min")
    return rhat is not None and ess is not None and rhat <= RHAT_MAX and ess >= ESS_MIN_PER_CHAIN


def coverage(rows: list[dict], alpha: float) -> dict | None:
    """How often ``true_loss <= upper`` at ``alpha``, with its Clopper-Pearson interval, over the fits with a bound
    there (``None`` when none has: too few draws)."""
    rows = [r for r in rows if r["upper"][str(alpha)] is not None]
    if not rows:
        return None
    hits = sum(r["true_loss"] <= r["upper"][str(alpha)] for r in rows)
    lo, hi = clopper_pearson(hits, len(rows))
    return {"rate": hits / len(rows), "k": int(hits), "n": len(rows), "lo": lo, "hi": hi}


def _mean_se_or_none(values):
    return mean_se(values) if values else None


def summarise(rows: list[dict], config: BoundsConfig) -> dict:
    """Per method, expert and count: coverage at each alpha (all fits, and those passing their diagnostics), mean
    bound error, mean true loss; sufficiency per method and expert; the ranking's tau."""
    out = {"cells": [], "sufficiency": [], "ranking": []}
    a = str(config.headline_alpha)
    for method in [m for m in config.methods if any(r["method"] == m for r in rows)]:
        for expert in config.experts:
            counts = sorted({r["n_demos"] for r in rows if r["method"] == method and r["expert"] == expert})
            first_bound = first_true = None
            for n in counts:
                sub = [r for r in rows if (r["method"], r["expert"], r["n_demos"]) == (method, expert, n)]
                passing = [r for r in sub if passes_diagnostics(r)]
                cell = {
                    "method": method,
                    "expert": expert,
                    "n_demos": n,
                    "coverage": {str(al): coverage(sub, al) for al in config.alphas},
                    "coverage_passing": {str(al): coverage(passing, al) for al in config.alphas} if passing else None,
                    "n_passing": len(passing),
                    "bound_error": _mean_se_or_none(
                        [r["upper"][a] - r["true_loss"] for r in sub if r["upper"][a] is not None]
                    ),
                    "upper": _mean_se_or_none([r["upper"][a] for r in sub if r["upper"][a] is not None]),
                    "true_loss": mean_se([r["true_loss"] for r in sub]),
                }
                out["cells"].append(cell)
                if first_bound is None and cell["upper"] is not None and cell["upper"]["mean"] < config.sufficiency:
                    first_bound = n
                if first_true is None and cell["true_loss"]["mean"] < config.sufficiency:
                    first_true = n
            out["sufficiency"].append({"method": method, "expert": expert, "bound": first_bound, "true": first_true})
    for expert in config.experts:
        for n in config.demo_counts:
            taus = [
                r["ranking"]["tau"]
                for r in rows
                if r["method"] == "birl"
                and (r["expert"], r["n_demos"]) == (expert, n)
                and r["ranking"]["tau"] is not None
            ]
            if taus:
                out["ranking"].append({"expert": expert, "n_demos": n, "tau": mean_se(taus)})
    return out


@with_staged_output
def run(config: BoundsConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.report import save_manifest, write_report

    if config.n_trials < 1 or not config.demo_counts or min(config.demo_counts) < 1:
        raise ValueError("n_trials must be >= 1 and demo_counts positive")
    unknown = [m for m in config.methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    if config.headline_alpha not in config.alphas:
        raise ValueError(f"headline_alpha {config.headline_alpha} must be one of alphas {config.alphas}")
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "bounds")
    store = TaskStore.open(out, experiment="bounds", config=config)
    per_trial = sum(
        1
        for _ in config.experts
        for n in config.demo_counts
        for m in config.methods
        if m != "dsirl" or n in config.dsirl_counts
    )
    tasks = [Task(config, t, progress and executor.name == "inprocess", store) for t in range(config.n_trials)]
    results = executor.map(run_trial, tasks, on_done=driver.task_meter(say, store, total=per_trial * len(tasks)))
    rows = [r for res in results for r in res]
    summary = summarise(rows, config)
    save_figure(plot_reliability(summary, config), out / "figures" / "reliability.png")
    save_figure(plot_accuracy(summary, config), out / "figures" / "accuracy.png")
    payload = {"experiment": "bounds", "config": dataclasses.asdict(config), "rows": rows, "summary": summary}
    write_json(out / "summary.json", payload)
    save_manifest(out, "Bounds on a policy's loss: whose uncertainty is calibrated", _report_blocks(config, summary))
    write_report(out)
    return payload


def _methods_in(summary: dict) -> list[str]:
    return list(dict.fromkeys(c["method"] for c in summary["cells"]))


def plot_reliability(summary: dict, config: BoundsConfig):
    """Coverage of the bound against alpha, per method (all demo counts pooled), one panel per expert; error
    bars: Clopper-Pearson 95% intervals; the dashed line is the promised rate ``1 - delta``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(config.experts), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(config.experts), sharey=True))
    for ax, expert in zip(axes, config.experts, strict=True):
        for i, method in enumerate(_methods_in(summary)):
            cells = [c for c in summary["cells"] if (c["method"], c["expert"]) == (method, expert)]
            xs, rates, lo, hi = [], [], [], []
            for al in config.alphas:
                covered = [c["coverage"][str(al)] for c in cells if c["coverage"][str(al)] is not None]
                if not covered:  # too few draws for this alpha
                    continue
                k, n = sum(c["k"] for c in covered), sum(c["n"] for c in covered)
                low, high = clopper_pearson(k, n)
                xs.append(al)
                rates.append(k / n)
                lo.append(k / n - low)
                hi.append(high - k / n)
            x = np.asarray(xs) + 0.004 * (i - 2)
            ax.errorbar(x, rates, yerr=[lo, hi], fmt="-o", capsize=2, ms=3, label=LABELS[method])
        ax.axhline(1 - config.delta, ls="--", color="k", lw=1, label=f"promised {1 - config.delta:g}")
        ax.set_xlabel("alpha (quantile bounded)")
        ax.set_title(f"{expert} expert")
    axes[0].set_ylabel("fraction of fits with true loss <= bound")
    axes[-1].legend(fontsize=7, loc="lower left")
    return fig


def plot_accuracy(summary: dict, config: BoundsConfig):
    """Mean bound (at the headline alpha) and mean true loss against the demo count, per method; ±1 s.e. over
    worlds; one panel per expert."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(config.experts), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(config.experts), sharey=True))
    for ax, expert in zip(axes, config.experts, strict=True):
        for i, method in enumerate(_methods_in(summary)):
            cells = [
                c for c in summary["cells"] if (c["method"], c["expert"]) == (method, expert) and c["upper"] is not None
            ]
            n = [c["n_demos"] for c in cells]
            for key, style in (("upper", "-o"), ("true_loss", ":x")):
                ax.errorbar(
                    n,
                    [c[key]["mean"] for c in cells],
                    yerr=[np.nan_to_num(c[key]["se"]) for c in cells],
                    fmt=style,
                    color=f"C{i}",
                    capsize=2,
                    ms=3,
                    label=f"{LABELS[method]} ({'bound' if key == 'upper' else 'true loss'})",
                )
        ax.set_xscale("log")
        ax.set_xlabel("demos")
        ax.set_title(f"{expert} expert")
    axes[0].set_ylabel(f"loss (reward ranges): {config.headline_alpha:g}-VaR bound, true")
    axes[-1].legend(fontsize=6)
    return fig


def _pct(c: dict | None) -> str:
    if c is None:
        return "– (too few draws)"
    return f"{c['rate']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}] ({c['k']}/{c['n']})"


def _passing(cell: dict, alpha: str) -> str:
    """The coverage over the fits that pass their diagnostics, or why there is none."""
    if not cell["n_passing"]:
        return "– (no fit passed its diagnostics)"
    return _pct(cell["coverage_passing"][alpha])


def _report_blocks(config: BoundsConfig, summary: dict) -> list[dict]:
    s, a = config.setting, str(config.headline_alpha)
    quick = config != FULL
    cells = summary["cells"]
    return [
        {
            "type": "text",
            "text": f"{config.n_trials} worlds of the paper's setting ({s.grid_size}x{s.grid_size} objectworld, "
            f"{s.n_objects} objects, {s.features} features), demos of length {s.demo_length} from a Boltzmann "
            f"(beta 1) or optimal expert. Each method's own headline policy is bounded with its own reward draws "
            f"(delta {config.delta:g}); the loss is EVD mean in reward ranges (psirl.bounds)."
            + (" **Reduced budgets (not the full study): read as a first look.**" if quick else ""),
        },
        {"type": "heading", "text": f"Calibration at alpha {a}", "level": 2},
        table(
            f"Fraction of worlds whose true loss is within the {a}-VaR bound (Clopper-Pearson 95% interval; a "
            f"calibrated bound holds in >= {1 - config.delta:g}), the same over the BIRL NUTS fits that pass their "
            "diagnostics, the mean bound error (upper - true) and the mean true loss (± s.e. over worlds)",
            ["method", "expert", "demos", "accuracy", "accuracy (diagnostics pass)", "bound - true", "true loss"],
            [
                [
                    LABELS[c["method"]],
                    c["expert"],
                    str(c["n_demos"]),
                    _pct(c["coverage"][a]),
                    _passing(c, a) if c["method"] == "birl" else "",
                    "–" if c["bound_error"] is None else format_mean_se(c["bound_error"], 4),
                    format_mean_se(c["true_loss"], 4),
                ]
                for c in cells
            ],
        ),
        {
            "type": "figure",
            "path": "figures/reliability.png",
            "caption": "Reliability: coverage of the bound at each alpha (demo counts pooled; error bars: "
            "Clopper-Pearson 95% intervals); no counterpart in the paper. Brown & Niekum report 98% at 0.95 on their "
            "gridworld.",
        },
        {
            "type": "figure",
            "path": "figures/accuracy.png",
            "caption": "The 0.95-VaR bound and the true loss against the number of demos (±1 s.e. over worlds); "
            "no counterpart in the paper (Brown & Niekum 2018 measured it on another world).",
        },
        table(
            "Brown & Niekum (AAAI 2018), another world (9x9 gridworld, 200 replicates), for orientation only",
            ["demos", "0.95-VaR bound on EVD", "accuracy"],
            [
                [str(d), f"{u:g}", f"{BROWN_NIEKUM['accuracy']:g}"]
                for d, u in zip(*list(BROWN_NIEKUM.values())[:2], strict=True)
            ],
        ),
        {"type": "heading", "text": "Demonstration sufficiency and policy ranking", "level": 2},
        table(
            f"The smallest demo count whose mean bound falls below {config.sufficiency:g}, beside the count at which "
            "the mean true loss does ('never': not within the counts run)",
            ["method", "expert", "bound < threshold", "true loss < threshold"],
            [
                [LABELS[x["method"]], x["expert"], str(x["bound"] or "never"), str(x["true"] or "never")]
                for x in summary["sufficiency"]
            ],
        ),
        table(
            "BIRL NUTS's posterior bounds MaxEnt's, SIRL's, its own and the uniform policy: Kendall's tau between the "
            "bound order and the true-loss order (mean ± s.e. over worlds)",
            ["expert", "demos", "tau"],
            [[x["expert"], str(x["n_demos"]), format_mean_se(x["tau"], 3)] for x in summary["ranking"]],
        ),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]


#: The command line: ``python -m psirl.analysis.bounds`` and ``psirl experiment bounds``.
COMMAND = driver.ExperimentCommand(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/bounds",
    full_help="50 worlds, both experts, 1/5/9/20 demos, every method at its defaults",
    methods=METHODS,
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
