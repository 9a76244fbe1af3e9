"""The report's prose and tables that every experiment shares (blocks of :mod:`psirl.report` manifests).

- :func:`format_mean_se`, :func:`format_interval`: a :func:`psirl.analysis.stats.mean_se` as text.
- :func:`table`: a table block; :func:`evd_table`, :func:`paired_table`, :func:`runtime_table` and
  :func:`diagnostics_tables` build the tables of EVD, paired differences, wall times and diagnostics.
- :func:`fairness_text`: the fairness and EVD-aggregate statements every report carries.
- :func:`config_block`: the run's configuration as a code block.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from psirl.analysis.methods import ALL_METHODS, METHOD_LABELS, Budget
from psirl.analysis.stats import PAIRED_BASELINE

#: The paper's reported EVDs (Fig. 1) for MaxEnt, DeepMaxEnt, SIRL, DSIRL. Their aggregate is not stated.
PAPER_EVD = {"maxent": 48.9, "deepmaxent": 31.1, "sirl": 33.7, "dsirl": 11.3}

#: The MCEM stopping rule, as the convergence tables state it.
MCEM_RULE = "rule: relative change < eps_mcem = 1e-2, 3 consecutive times"


def format_mean_se(stat: dict, digits: int = 3) -> str:
    """``mean ± se`` (just the mean when there is one value)."""
    if math.isnan(stat["se"]):
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['se']:.{digits}f}"


def format_interval(stat: dict, digits: int = 3) -> str:
    """``[lo, hi]`` of the 95% interval, or an en dash when there is one value."""
    if math.isnan(stat["se"]):
        return "–"
    return f"[{stat['lo']:.{digits}f}, {stat['hi']:.{digits}f}]"


def table(caption: str, columns: list[str], rows: list[list[str]]) -> dict:
    """A report table block."""
    return {"type": "table", "caption": caption, "columns": columns, "rows": rows}


def config_block(config) -> dict:
    """The config (a dataclass) as a JSON code block."""
    return {"type": "code", "text": json.dumps(dataclasses.asdict(config), indent=1)}


#: The MaxEnt-family baselines, in report order.
BASELINES = ("maxent", "maxent_long", "maxent_converged", "deepmaxent", "deepmaxent_long", "deepmaxent_converged")


def fairness_text(budget: Budget, methods=ALL_METHODS, *, gpirl=None) -> list[str]:
    """The fairness statement (for the methods run) and the EVD-aggregate statement every report carries.
    ``gpirl``: the :class:`psirl.irl.gpirl.GPIRLConfig` GPIRL runs with (default: the library's defaults)."""
    parts = ["**Fairness.** Every method sees the same worlds and the same demonstrations."]
    if any(m in methods for m in (*BASELINES, "sirl", "dsirl")):
        scale = (
            "the average per-demonstration log-likelihood (1/|O|) log g (gradient scale 'mean')"
            if budget.gradient_scale == "mean"
            else "the summed log-likelihood log g over the demonstrations (gradient scale 'sum')"
        )
        parts.append(
            f"Every gradient-based method (MaxEnt, Deep MaxEnt, the SIRL/DSIRL first stage) ascends {scale}, so "
            "a learning rate means the same step for each of them."
        )
    baselines = [m for m in BASELINES if m in methods]
    if baselines:
        text = f"Baselines: {', '.join(METHOD_LABELS[m] for m in baselines)}."
        if any(m in methods for m in ("maxent", "maxent_long", "deepmaxent", "deepmaxent_long")):
            text += (
                " 'Paper budget' is the paper's 20 epochs of plain gradient ascent at rate 0.01; 'long run' is a run "
                f"towards convergence (Adam, {budget.long_epochs} epochs, rate {budget.long_lr} for MaxEnt, "
                f"{budget.deep_long_lr} for Deep MaxEnt)."
            )
        if any(m in methods for m in ("maxent_converged", "deepmaxent_converged")):
            from psirl.irl.maxent import DEEP_MAXENT_CONFIG, PointFitConfig

            fit, deep = PointFitConfig(), DEEP_MAXENT_CONFIG
            text += (
                f" 'Converging default' is the library's default fit (Adam, rate {fit.learning_rate} for MaxEnt, "
                f"{deep.learning_rate} for Deep MaxEnt, stopping at the first step whose per-demo-step gradient norm "
                f"is below {fit.grad_tol}, at most {fit.epochs} steps)."
            )
        parts.append(text)
        if budget.gradient_scale == "mean" and any(m in methods for m in ("maxent", "deepmaxent")):
            parts.append(
                "On the mean scale the paper's budget (20 steps of 0.01 on the per-demonstration log-likelihood) "
                "moves a baseline little from its random start: read the paper-budget rows as what that budget "
                "buys and the long-run rows as where the likelihood leads."
            )
    if any(m in methods for m in ("sirl", "dsirl")):
        parts.append(
            "SIRL and DSIRL use every paper default and stop by the MCEM rule or after "
            f"{budget.sirl.max_iterations} iterations (N_t capped at {budget.sirl.n_max}, eps {budget.sirl.eps} "
            "unless swept); their headline EVD is that of the mixture mean, as in the paper."
        )
    if "birl" in methods and budget.birl.inference == "svi":
        parts.append(
            f"BIRL fits a variational approximation by SVI ({budget.birl.guide} guide, "
            f"{budget.birl.svi_restarts} restarts, {budget.birl.svi_steps} steps, {budget.birl.svi_draws} draws); "
            "its headline is the approximate posterior-mean reward."
        )
    elif "birl" in methods:
        parts.append(
            f"BIRL draws {budget.birl.num_chains} chains x {budget.birl.num_samples} by "
            f"{budget.birl.inference.upper()} after {budget.birl.num_warmup} warm-up steps; its headline is the "
            "posterior-mean reward."
        )
    if "gpirl" in methods:
        from psirl.irl.gpirl import GPIRLConfig

        g = GPIRLConfig() if gpirl is None else gpirl
        parts.append(
            f"GPIRL maximises its objective (the {g.likelihood} likelihood on the '{g.gradient_scale}' gradient "
            f"scale, whatever the other methods' scale, plus the GP prior and hyperprior) by L-BFGS from "
            f"{g.n_restarts} starts, each to a gradient norm below {g.grad_tol} or a relative change below "
            f"{g.rel_tol}, at most {g.max_iterations} iterations, keeping the best; {g.n_inducing} inducing "
            "points (more when the demos visit more distinct feature vectors); its headline is the GP-mean "
            "reward, which moves to new features through its kernel."
        )
    if any(m in methods for m in ("deepmaxent", "deepmaxent_long")):
        parts.append(
            "Deep MaxEnt's likelihood has no maximum for a flexible reward on stochastic dynamics, so its long "
            "run is a long run, not a converged one."
        )
    elif "deepmaxent_converged" in methods:
        parts.append(
            "Deep MaxEnt's likelihood has no maximum for a flexible reward on stochastic dynamics, so its "
            "converging default usually ends at its step cap, not at a converged fit."
        )
    return [
        " ".join(parts),
        "**EVD aggregate.** `EVD mean` is Levine's definition (mean over states of V* - V^pi under the true "
        "reward, design.md section 9), `EVD sum` the sum over states, `EVD L2` the Euclidean norm. The paper "
        "reports 48.9 / 31.1 / 33.7 / 11.3 (MaxEnt / DeepMaxEnt / SIRL / DSIRL) without naming its aggregate; "
        "their scale fits `EVD L2`. They come from other worlds and other code, so they are printed beside "
        "ours for orientation only: no number here is a reproduction of them.",
    ]


def evd_table(summary: dict, methods, *, caption: str, paper: bool = True) -> dict:
    """A report table: per method, EVD mean / sum / L2 as mean ± s.e. and the 95% interval of EVD mean,
    reward correlation, misprediction, and (``paper``) the paper's reported figure."""
    columns = ["method", "EVD mean", "95% CI", "EVD sum", "EVD L2", "reward corr.", "mispredicted", "n"]
    if paper:
        columns.append("paper")
        caption += "; paper: the paper's reported EVD (aggregate unstated, not comparable)"
    rows = []
    for m in methods:
        if m not in summary:
            continue
        s = summary[m]
        row = [
            METHOD_LABELS.get(m, m),
            format_mean_se(s["evd_mean"], 4),
            format_interval(s["evd_mean"], 4),
            format_mean_se(s["evd_sum"], 2),
            format_mean_se(s["evd_l2"], 3),
            format_mean_se(s["reward_correlation"]),
            format_mean_se(s["misprediction"]),
            str(s["evd_mean"]["n"]),
        ]
        if paper:
            row.append(str(PAPER_EVD[m]) if m in PAPER_EVD else "")
        rows.append(row)
    return table(caption, columns, rows)


def paired_table(paired: dict, methods, *, baseline: str = PAIRED_BASELINE) -> dict:
    """A report table of :func:`psirl.analysis.stats.paired_differences` (EVD mean): per method, mean ± s.e. of
    the per-world difference to the baseline, its 95% t-interval and wins / worlds."""
    label = METHOD_LABELS.get(baseline, baseline)
    rows = [
        [
            METHOD_LABELS.get(m, m),
            format_mean_se(paired[m], 4),
            format_interval(paired[m], 4),
            f"{paired[m]['wins']}/{paired[m]['n']}",
        ]
        for m in methods
        if m in paired
    ]
    return table(
        f"Paired differences in EVD mean against {label}, world by world: mean ± s.e. of (method − "
        f"{label}), its 95% t-interval, and the worlds where the method's EVD is lower (wins / worlds). Negative "
        "means better than the baseline.",
        ["method", f"EVD mean − {label}", "95% CI", "wins / worlds"],
        rows,
    )


def runtime_table(summary: dict, methods) -> dict:
    """A report table of the wall time per fit of each method (mean ± s.e. and 95% interval)."""
    rows = [
        [
            METHOD_LABELS.get(m, m),
            format_mean_se(summary[m]["wall_time"], 2),
            format_interval(summary[m]["wall_time"], 2),
        ]
        for m in methods
        if m in summary
    ]
    return table("Wall time per fit, seconds (compilation included; mean ± s.e.)", ["method", "wall s", "95% CI"], rows)


def diagnostics_tables(rows: list[dict], *, key: str = "trial", per_fit: bool = True) -> list[dict]:
    """BIRL's R-hat / ESS / divergences (SVI: its ELBO), SIRL/DSIRL's MCEM convergence and GPIRL's L-BFGS
    convergence and restart agreement, one line per fit (``per_fit``) or one line per method, plus the
    diagnostics' warning codes per method."""
    blocks = []
    birl = [r for r in rows if r["method"] == "birl" and "rhat_max" in r]
    if birl:
        blocks.append(_birl_table(birl, key))
    svi = [r for r in rows if r["method"] == "birl" and "elbo_converged" in r]
    if svi:
        blocks.append(_svi_table(svi, key) if per_fit else _svi_table_per_method(svi))
    gpirl = [r for r in rows if r["method"] == "gpirl" and "restarts_agreeing" in r]
    if gpirl:
        blocks.append(_gpirl_table(gpirl, key) if per_fit else _gpirl_table_per_method(gpirl))
    mcem = [r for r in rows if "iterations" in r]
    if mcem:
        blocks.append(_mcem_table(mcem, key) if per_fit else _mcem_table_per_method(mcem))
    blocks.append(_warnings_table(rows))
    return blocks


def _number(x, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _birl_table(birl: list[dict], key: str) -> dict:
    return table(
        "BIRL MCMC diagnostics (R-hat: rank-normalised split; ESS: worst weight)",
        [key, "R-hat max", "bulk ESS min", "tail ESS min", "divergences", "accept rate"],
        [
            [
                str(r[key]),
                _number(r["rhat_max"]),
                _number(r["ess_bulk_min"], 0),
                _number(r["ess_tail_min"], 0),
                str(r["divergences"]),
                _number(r["acceptance_rate"]),
            ]
            for r in birl
        ],
    )


def _svi_table(svi: list[dict], key: str) -> dict:
    return table(
        "BIRL SVI diagnostics (ELBO over its last window; restarts agreeing with the kept one)",
        [key, "ELBO final", "relative change", "converged", "restarts agreeing"],
        [
            [
                str(r[key]),
                _number(r["elbo_final"], 1),
                "–" if r["elbo_rel_change"] is None else f"{r['elbo_rel_change']:.3g}",
                "yes" if r["elbo_converged"] else "no",
                f"{r['restarts_agreeing']}/{r['restarts']}",
            ]
            for r in svi
        ],
    )


def _svi_table_per_method(svi: list[dict]) -> dict:
    return table(
        "BIRL SVI diagnostics over all fits",
        ["method", "ELBO converged / fits", "restarts agreeing (median)"],
        [
            [
                METHOD_LABELS["birl"],
                f"{sum(bool(r['elbo_converged']) for r in svi)}/{len(svi)}",
                f"{np.median([r['restarts_agreeing'] for r in svi]):g}/{svi[0]['restarts']}",
            ]
        ],
    )


def _gpirl_table(gpirl: list[dict], key: str) -> dict:
    return table(
        "GPIRL L-BFGS diagnostics (converged: the kept start stopped on its gradient or relative-change rule; "
        "restarts agreeing: final objectives within 1e-3 of the best)",
        [key, "converged", "restarts agreeing", "objective spread", "inducing points"],
        [
            [
                str(r[key]),
                "yes" if r["converged"] else "no",
                str(r["restarts_agreeing"]),
                f"{r['objective_spread']:.3g}",
                str(r["n_inducing"]),
            ]
            for r in gpirl
        ],
    )


def _gpirl_table_per_method(gpirl: list[dict]) -> dict:
    spread = np.asarray([r["objective_spread"] for r in gpirl], dtype=float)
    return table(
        "GPIRL L-BFGS diagnostics over all fits (restarts agreeing: final objectives within 1e-3 of the best)",
        ["method", "converged / fits", "restarts agreeing (median)", "objective spread (median)", "inducing (max)"],
        [
            [
                METHOD_LABELS["gpirl"],
                f"{sum(bool(r['converged']) for r in gpirl)}/{len(gpirl)}",
                f"{np.median([r['restarts_agreeing'] for r in gpirl]):g}",
                f"{np.nanmedian(spread):.3g}" if np.isfinite(spread).any() else "–",
                str(max(r["n_inducing"] for r in gpirl)),
            ]
        ],
    )


def _mcem_table(mcem: list[dict], key: str) -> dict:
    return table(
        f"MCEM convergence ({MCEM_RULE})",
        [key, "method", "converged", "iterations", "final N_t", "last relative change"],
        [
            [
                str(r[key]),
                METHOD_LABELS.get(r["method"], r["method"]),
                "yes" if r["converged"] else "no",
                str(r["iterations"]),
                str(r["final_n"]),
                f"{r['last_relative_change']:.3g}",
            ]
            for r in mcem
        ],
    )


def _mcem_table_per_method(mcem: list[dict]) -> dict:
    grouped: dict[str, list[dict]] = {}
    for r in mcem:
        grouped.setdefault(r["method"], []).append(r)
    return table(
        f"MCEM convergence per method ({MCEM_RULE})",
        ["method", "converged / fits", "iterations (median)", "final N_t (max)"],
        [
            [
                METHOD_LABELS.get(m, m),
                f"{sum(r['converged'] for r in g)}/{len(g)}",
                f"{np.median([r['iterations'] for r in g]):g}",
                str(max(r["final_n"] for r in g)),
            ]
            for m, g in grouped.items()
        ],
    )


def _warnings_table(rows: list[dict]) -> dict:
    counts = []
    for m in dict.fromkeys(r["method"] for r in rows):
        codes: dict[str, int] = {}
        for r in rows:
            if r["method"] == m:
                for c in r.get("warnings", []):
                    codes[c] = codes.get(c, 0) + 1
        n = sum(r["method"] == m for r in rows)
        counts.append(
            [METHOD_LABELS.get(m, m), ", ".join(f"{c} ({k}/{n})" for c, k in sorted(codes.items())) or "none"]
        )
    return table("psirl.checks warnings (code, fits raising it / fits)", ["method", "warnings"], counts)
