"""The intentions experiment's summaries, figures and report, from its rows (:mod:`psirl.analysis.intentions`
runs the fits and writes these with :func:`write_outputs`; :func:`psirl.analysis.intentions.merge` writes them
for a run joined from parts)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from psirl.analysis.intentions_config import BASELINE, WITH_COMPONENTS, IntentionsConfig, method_labels
from psirl.analysis.staging import save_figure, write_json
from psirl.analysis.stats import mean_se, paired_differences
from psirl.analysis.tables import config_block, diagnostics_tables, fairness_text, format_interval, format_mean_se
from psirl.analysis.tables import table as table_block

#: The metrics summarised per (K_true, method) and their report labels.
METRICS = {
    "matched_evd_mean": "matched EVD (mean over intents)",
    "evd_headline": "EVD of the headline reward (mean over intents)",
    "nmi": "NMI (train)",
    "ari": "ARI (train)",
    "nmi_heldout": "NMI (held-out)",
    "ari_heldout": "ARI (held-out)",
    "lpd_per_step": "held-out lpd / step",
    "action_agreement": "held-out action agreement",
    "wall_time": "wall s",
}


def summarise_rows(config: IntentionsConfig, rows: list[dict]) -> dict:
    """``{K_true: {method: {metric: mean_se over worlds}}}`` (metrics a row lacks are skipped), with the per-intent
    matched EVDs under ``matched_evd``."""
    out: dict = {}
    for k in config.intents:
        out[k] = {}
        for m in config.methods:
            sub = [r for r in rows if r["k_true"] == k and r["method"] == m]
            if not sub:
                continue
            stats = {key: mean_se([r[key] for r in sub]) for key in METRICS if all(r.get(key) is not None for r in sub)}
            stats["matched_evd"] = [mean_se([r["matched_evd"][i] for r in sub]) for i in range(k)]
            out[k][m] = stats
    return out


def paired(config: IntentionsConfig, rows: list[dict]) -> dict:
    """``{K_true: {"matched_evd_mean": {...}, "lpd_per_step": {...}}}``: each method minus MaxEnt (converging
    default), world by world (:func:`psirl.analysis.stats.paired_differences`). For the lpd, larger is better:
    its ``wins`` count the worlds where the method's lpd is *higher*."""
    out: dict = {}
    for k in config.intents:
        sub = [r for r in rows if r["k_true"] == k]
        evd = paired_differences(sub, baseline=BASELINE, metric="matched_evd_mean")
        loss = [{**r, "lpd_loss": -r["lpd_per_step"]} for r in sub]
        lpd = {}
        for m, d in paired_differences(loss, baseline=BASELINE, metric="lpd_loss").items():
            lpd[m] = {
                "mean": -d["mean"],
                "se": d["se"],
                "lo": -d["hi"],
                "hi": -d["lo"],
                "n": d["n"],
                "wins": d["wins"],
                "differences": {t: -v for t, v in d["differences"].items()},
            }
        out[k] = {"matched_evd_mean": evd, "lpd_per_step": lpd}
    return out


def selection_summary(config: IntentionsConfig, rows: list[dict]) -> dict:
    """``{K_true: {method: {"picked": worlds where K_true was kept, "n", "chosen": {K: count},
    "lpd": [mean_se per candidate]}}}``."""
    out: dict = {}
    for k in config.intents:
        out[k] = {}
        for m in config.select_methods:
            sub = [r for r in rows if r["k_true"] == k and r["method"] == m]
            if not sub:
                continue
            cands = list(config.select_components)
            out[k][m] = {
                "picked": int(sum(r["picked_k_true"] for r in sub)),
                "n": len(sub),
                "chosen": {c: int(sum(r["chosen"] == c for r in sub)) for c in cands},
                "lpd": [mean_se([r["lpd_per_step"][i] for r in sub]) for i in range(len(cands))],
            }
    return out


def write_outputs(config: IntentionsConfig, out, payload: dict, provenance: list | None = None) -> dict:
    """The summary, paired tables, K selection, figures, ``summary.json`` and report of a run's ``payload``
    (its ``rows``, ``selection``, ``all_fits``, ``world_attempts`` and ``intents``), in ``out``; ``provenance``
    (report blocks) ends the report. Returns the payload with the summaries."""
    from psirl.report import save_manifest, write_report

    out = Path(out)
    rows, selection = payload["rows"], payload["selection"]
    summary = summarise_rows(config, rows)
    pairs = paired(config, rows)
    chosen = selection_summary(config, selection)
    figures = {
        "matched_evd": "figures/matched_evd.png",
        "clustering": "figures/clustering.png",
        "heldout": "figures/heldout_lpd.png",
        "selection": "figures/k_selection.png",
    }
    save_figure(
        plot_metric(config, summary, "matched_evd_mean", "matched EVD, mean over intents"), out / figures["matched_evd"]
    )
    save_figure(plot_clustering(config, summary), out / figures["clustering"])
    save_figure(
        plot_metric(config, summary, "lpd_per_step", "held-out log predictive density per step"),
        out / figures["heldout"],
    )
    save_figure(plot_selection(config, chosen), out / figures["selection"])
    payload = {
        **payload,
        "config": dataclasses.asdict(config),
        "summary": {str(k): v for k, v in summary.items()},
        "paired": {str(k): v for k, v in pairs.items()},
        "k_selection": {str(k): v for k, v in chosen.items()},
    }
    write_json(out / "summary.json", payload)
    labelled = [
        {**r, "method": r["method"] if r["method"] == "birl" else method_labels(config)[r["method"]]} for r in rows
    ]
    blocks = _report_blocks(config, rows, labelled, summary, pairs, chosen, figures, payload["intents"])
    save_manifest(out, "Intentions: demos from several experts (no paper counterpart)", blocks + (provenance or []))
    write_report(out)
    return payload


# ------------------------------------------------------------------------------------------- figures

_NO_PAPER = "no counterpart in the paper"


def _errorbar(ax, x, stats, label, offset):
    mean = [s["mean"] for s in stats]
    se = [0.0 if math.isnan(s["se"]) else s["se"] for s in stats]
    ax.errorbar(np.asarray(x, dtype=float) + offset, mean, yerr=se, fmt="-o", capsize=3, label=label)


def plot_metric(config: IntentionsConfig, summary: dict, metric: str, ylabel: str, methods=None):
    """``metric`` (mean ± 1 s.e. over worlds) against K_true, one line per method."""
    from matplotlib.figure import Figure

    labels = method_labels(config)
    fig = Figure(figsize=(7.2, 4.4), layout="constrained")
    ax = fig.subplots()
    methods = [m for m in (methods or config.methods)]
    for j, m in enumerate(methods):
        ks = [k for k in config.intents if m in summary[k] and metric in summary[k][m]]
        if ks:
            offset = 0.04 * (j - (len(methods) - 1) / 2)
            _errorbar(ax, ks, [summary[k][m][metric] for k in ks], labels[m], offset)
    ax.set_xticks(list(config.intents))
    ax.set_xlabel("true intents K_true (experts)")
    ax.set_ylabel(f"{ylabel}\n(mean ± s.e. over worlds)")
    ax.set_title(f"{ylabel} ({config.n_trials} worlds; {_NO_PAPER})", fontsize=10)
    ax.legend(fontsize=7)
    return fig


def plot_clustering(config: IntentionsConfig, summary: dict):
    """NMI and ARI of the training demos (mean ± 1 s.e. over worlds) against K_true >= 2."""
    from matplotlib.figure import Figure

    labels = method_labels(config)
    fig = Figure(figsize=(9.6, 4.2), layout="constrained")
    axes = fig.subplots(1, 2)
    methods = [m for m in config.methods if m in WITH_COMPONENTS]
    ks = [k for k in config.intents if k >= 2]
    for ax, metric in zip(axes, ("nmi", "ari"), strict=True):
        for j, m in enumerate(methods):
            have = [k for k in ks if m in summary[k] and metric in summary[k][m]]
            if have:
                _errorbar(ax, have, [summary[k][m][metric] for k in have], labels[m], 0.04 * (j - len(methods) / 2))
        ax.set_xticks(ks or list(config.intents))
        ax.set_xlabel("true intents K_true")
        ax.set_ylabel(f"{metric.upper()} of most responsible component vs intent\n(mean ± s.e. over worlds)")
        if not ks:
            ax.text(0.5, 0.5, "needs K_true >= 2", ha="center", va="center", transform=ax.transAxes)
    if ks:
        axes[0].legend(fontsize=7)
    fig.suptitle(
        f"Which demo follows which reward: training demos ({config.n_trials} worlds; {_NO_PAPER})", fontsize=10
    )
    return fig


def plot_selection(config: IntentionsConfig, chosen: dict):
    """Per selectable method: held-out lpd per step (mean ± 1 s.e. over worlds) against the fitted K, one line per
    K_true (the K kept in each world is the largest)."""
    from matplotlib.figure import Figure

    methods = list(config.select_methods) or ["sirl"]
    fig = Figure(figsize=(4.8 * len(methods), 4.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(methods)))
    cands = list(config.select_components)
    for ax, m in zip(axes, methods, strict=True):
        for j, k in enumerate(config.intents):
            s = chosen.get(k, {}).get(m)
            if s:
                label = f"K_true = {k} (kept K_true in {s['picked']}/{s['n']})"
                _errorbar(ax, cands, s["lpd"], label, 0.04 * (j - len(config.intents) / 2))
        ax.set_xticks(cands)
        ax.set_xlabel("fitted components K")
        ax.set_ylabel("held-out lpd / step (mean ± s.e. over worlds)")
        ax.set_title({"sirl": f"SIRL, ε = {config.budget.sirl.eps:g}", "emirl": "EM-MLIRL"}.get(m, m), fontsize=10)
        ax.legend(fontsize=7)
    fig.suptitle(f"Choosing K by held-out likelihood ({config.n_trials} worlds; {_NO_PAPER})", fontsize=10)
    return fig


# ------------------------------------------------------------------------------------------- report


def _mean_of(rows: list[dict], k: int, method: str, key: str) -> float:
    return float(np.mean([r[key] for r in rows if r["k_true"] == k and r["method"] == method]))


def _cell(stat, digits=3) -> str:
    return "–" if stat is None else format_mean_se(stat, digits)


def _intents_text(config: IntentionsConfig, intents: dict) -> str:
    if config.intent_kind != "rule":
        return "Linear intents: K_true weight vectors per world, in summary.json (intents)."
    parts, negated = [], False
    for t, record in intents.items():
        rules = record.get("rules")
        if isinstance(rules, list):
            cells = [
                f"{i}: colours ({int(a)}, {int(b)}), {both:+g} / {first:+g}"
                for i, (a, b, both, first) in enumerate(rules)
            ]
            parts.append(f"world {t}: " + "; ".join(cells))
            keyed = {(int(a), int(b), float(both), float(first)) for a, b, both, first in rules}
            negated |= any((a, b, -both, -first) in keyed for a, b, both, first in keyed)
        else:
            parts.append(f"world {t}: {rules}")
    text = (
        "The intents of each world (rule: reward near both outer colours / near only the first; intent 0 is the "
        "preset's rule): " + " | ".join(parts) + "."
    )
    if negated:
        text += (
            " Where one intent is the negation of another (same colours, both rewards negated), every single reward "
            "has the same mean EVD over the two (the sum of their values does not depend on the policy), so there a "
            "one-reward method's mean matched EVD is a property of the world, not of the method."
        )
    return text


def _report_blocks(config, rows, labelled, summary, pairs, chosen, figures, intents=None) -> list[dict]:
    s = config.setting
    labels = method_labels(config)
    n = config.n_trials
    blocks: list[dict] = [
        {
            "type": "text",
            "text": f"No counterpart in the paper: its demos come from one expert. {n} world(s) of the paper's "
            f"setting ({s.grid_size}x{s.grid_size} objectworld, {s.n_objects} objects, {s.n_colours} colours, "
            f"{s.features} features), each with K_true in {{{', '.join(map(str, config.intents))}}} true rewards "
            f"({config.intent_kind} intents, psirl.intents) on the same layout; {s.n_demos} optimal demos of length "
            f"{s.demo_length} per intent, intents drawn with equal weights, {config.test_fraction:.0%} held out. "
            "Every method is fitted on the train part. Matched EVD: each intent's EVD (mean over states) under the "
            "component assigned to it by minimum total EVD (Hungarian); a one-reward method's reward is judged "
            "against every intent. NMI / ARI: each demo's most responsible component against its true intent "
            "(SIRL/DSIRL: responsibilities over draws). Held-out lpd per step: the action predictive on the "
            "held-out demos (SIRL/DSIRL: over draws of the mixture, i.e. the alpha-weighted mixture predictive; "
            "EM-MLIRL: log sum_k alpha_k p(actions | W_k); BIRL: its Boltzmann predictive over posterior draws).",
        },
        {
            "type": "text",
            "text": f"Small eps = {config.small_eps:g}: SIRL's subsets are drawn without regard to intent, so at "
            f"eps {config.budget.sirl.eps:g} every subset is nearly the pooled demos and every first-stage W lands "
            "near the pooled solution; a subset of a third of the demos varies in its intents' shares several times "
            "as much while still holding several demos of each intent (module docstring).",
        },
        *([{"type": "text", "text": _intents_text(config, intents)}] if intents else []),
        *[{"type": "text", "text": t} for t in fairness_text(config.budget, ("sirl", "dsirl", "birl"))],
        {
            "type": "text",
            "text": "MaxEnt runs the library's converging default (Adam at 0.05 until the per-demo-step gradient "
            f"norm is below 1e-3, at most 2000 steps) and is the paired baseline. EM-MLIRL runs at most "
            f"{config.emirl.max_iterations} EM iterations of {config.emirl.m_steps} Adam steps (rate "
            f"{config.emirl.learning_rate:g}), its E-step on the causal form (design.md section 9).",
        },
        {"type": "heading", "text": "Matched EVD", "level": 2},
        {
            "type": "figure",
            "path": figures["matched_evd"],
            "caption": "Matched EVD (mean over intents) against the number of experts; error bars ±1 s.e. over "
            f"worlds; {_NO_PAPER}.",
        },
    ]
    for k in config.intents:
        present = [m for m in config.methods if m in summary[k]]
        blocks.append(
            table_block(
                f"K_true = {k}: matched EVD per intent and its mean, and the EVD of the headline reward (mixture mean, "
                f"posterior mean; mean over intents), mean ± s.e. over {n} world(s)"
                + (
                    f"; at K_true = {config.paper_components} the K = {config.paper_components} rows are the K = "
                    "K_true fits"
                    if k == config.paper_components
                    else ""
                ),
                ["method", *(f"intent {i}" for i in range(k)), "mean", "headline EVD", "weights ≥ 5%", "n"],
                [
                    [
                        labels[m],
                        *(format_mean_se(summary[k][m]["matched_evd"][i], 4) for i in range(k)),
                        format_mean_se(summary[k][m]["matched_evd_mean"], 4),
                        format_mean_se(summary[k][m]["evd_headline"], 4),
                        f"{_mean_of(rows, k, m, 'components_above_5pct'):.2f}",
                        str(summary[k][m]["matched_evd_mean"]["n"]),
                    ]
                    for m in present
                ],
            )
        )
    blocks.append({"type": "heading", "text": "Paired differences against MaxEnt", "level": 2})
    for k in config.intents:
        evd, lpd = pairs[k]["matched_evd_mean"], pairs[k]["lpd_per_step"]
        blocks.append(
            table_block(
                f"K_true = {k}: each method minus {labels[BASELINE]}, world by world: mean ± s.e., 95% t-interval and "
                "the worlds where the method is better (matched EVD lower; held-out lpd higher)",
                ["method", "matched EVD − MaxEnt", "95% CI", "lower in", "lpd/step − MaxEnt", "95% CI", "higher in"],
                [
                    [
                        labels[m],
                        format_mean_se(evd[m], 4),
                        format_interval(evd[m], 4),
                        f"{evd[m]['wins']}/{evd[m]['n']}",
                        format_mean_se(lpd[m], 4),
                        format_interval(lpd[m], 4),
                        f"{lpd[m]['wins']}/{lpd[m]['n']}",
                    ]
                    for m in config.methods
                    if m in evd and m in lpd
                ],
            )
        )
    multi = [k for k in config.intents if k >= 2]
    blocks += [
        {"type": "heading", "text": "Which demo follows which reward", "level": 2},
        {
            "type": "figure",
            "path": figures["clustering"],
            "caption": "NMI and ARI of each training demo's most responsible component against its true intent "
            f"(1: the intents recovered exactly; about 0: unrelated); error bars ±1 s.e. over worlds; {_NO_PAPER}.",
        },
    ]
    for k in multi:
        present = [m for m in config.methods if m in WITH_COMPONENTS and m in summary[k]]
        blocks.append(
            table_block(
                f"K_true = {k}: clustering agreement with the true intents (mean ± s.e. over {n} world(s)) and how "
                "many components the training demos use (their most responsible components)",
                ["method", "NMI train", "ARI train", "NMI held-out", "ARI held-out", "components used"],
                [
                    [
                        labels[m],
                        _cell(summary[k][m].get("nmi")),
                        _cell(summary[k][m].get("ari")),
                        _cell(summary[k][m].get("nmi_heldout")),
                        _cell(summary[k][m].get("ari_heldout")),
                        f"{_mean_of(rows, k, m, 'components_used'):.2f}",
                    ]
                    for m in present
                ],
            )
        )
    if not multi:
        blocks.append(
            {"type": "text", "text": "No K_true >= 2 in this run: clustering agreement needs several intents."}
        )
    blocks += [
        {"type": "heading", "text": "Held-out log predictive density", "level": 2},
        {
            "type": "figure",
            "path": figures["heldout"],
            "caption": "Held-out log predictive density per step (higher is better; a uniform policy scores "
            f"log(1/5) = {math.log(1 / 5):.3f}); error bars ±1 s.e. over worlds; {_NO_PAPER}.",
        },
        table_block(
            f"Held-out lpd per step and action agreement (mean ± s.e. over {n} world(s))",
            [
                "method",
                *(f"lpd/step K_true = {k}" for k in config.intents),
                *(f"agreement K_true = {k}" for k in config.intents),
            ],
            [
                [
                    labels[m],
                    *(_cell(summary[k].get(m, {}).get("lpd_per_step"), 4) for k in config.intents),
                    *(_cell(summary[k].get(m, {}).get("action_agreement"), 3) for k in config.intents),
                ]
                for m in config.methods
            ],
        ),
    ]
    if config.select_methods:
        cands = list(config.select_components)
        sel_rows = []
        for k in config.intents:
            for m, s in chosen[k].items():
                sel_rows.append(
                    [
                        str(k),
                        {"sirl": f"SIRL, ε = {config.budget.sirl.eps:g}", "emirl": "EM-MLIRL"}[m],
                        f"{s['picked']}/{s['n']}",
                        ", ".join(f"K={c}: {s['chosen'][c]}" for c in cands),
                        *(format_mean_se(v, 4) for v in s["lpd"]),
                    ]
                )
        blocks += [
            {"type": "heading", "text": "Choosing K by held-out likelihood", "level": 2},
            {
                "type": "figure",
                "path": figures["selection"],
                "caption": "Held-out lpd per step against the fitted K, per K_true; error bars ±1 s.e. over worlds; "
                f"{_NO_PAPER}.",
            },
            table_block(
                f"K kept by the largest held-out lpd per step among K in {{{', '.join(map(str, cands))}}} (the rule of "
                "psirl fit sirl --select heldout), per world: how often it is K_true, the Ks kept, and the mean "
                "held-out lpd per step of each candidate (mean ± s.e. over worlds)",
                ["K_true", "method", "kept K_true", "K kept (worlds)", *(f"lpd K={c}" for c in cands)],
                sel_rows,
            ),
        ]
    blocks += [
        {"type": "heading", "text": "Runtimes and diagnostics", "level": 2},
        table_block(
            "Wall time per fit, seconds (mean ± s.e. over worlds; compilation included)",
            ["method", *(f"K_true = {k}" for k in config.intents)],
            [
                [labels[m], *(_cell(summary[k].get(m, {}).get("wall_time"), 2) for k in config.intents)]
                for m in config.methods
            ],
        ),
        *_point_convergence(config, rows),
        *diagnostics_tables(labelled, key="fit", per_fit=False),
        {"type": "heading", "text": "Configuration", "level": 2},
        config_block(config),
    ]
    return blocks


def _point_convergence(config: IntentionsConfig, rows: list[dict]) -> list[dict]:
    labels = method_labels(config)
    out = []
    for m in ("emirl", BASELINE):
        sub = [r for r in rows if r["method"] == m]
        if not sub:
            continue
        count = "em_iterations" if m == "emirl" else "steps"
        out.append(
            [
                labels[m],
                f"{sum(r['converged'] for r in sub)}/{len(sub)}",
                f"{np.median([r[count] for r in sub]):g}",
                "EM iterations" if m == "emirl" else "Adam steps",
            ]
        )
    if not out:
        return []
    return [
        table_block(
            "Convergence of EM-MLIRL (responsibilities moved < 1e-4 and gradient norm < 1e-3) and MaxEnt (gradient "
            "norm < 1e-3)",
            ["method", "converged / fits", "median length", "unit"],
            out,
        )
    ]
