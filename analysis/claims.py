"""The claims table: each claim of the paper, what the full-scale runs measured, and a verdict by a stated rule.

``python -m psirl.analysis.claims [RESULTS]`` reads the committed full-scale summaries under ``RESULTS``
(default ``docs/results``: ``recovery/``, ``recovery_sum/``, ``robustness/``, ``hyperparameter/``,
``restarts/``) and writes ``RESULTS/README.md``. Every figure in the table is computed here from those
``summary.json`` files, never typed in; a claim whose experiment has not run says so.

Verdict rules (a paired difference is "our method minus the other", so negative favours ours):

- a paired EVD difference **holds** when its 95% t-interval lies below zero, **does not hold** when it lies
  above zero, and is **no difference** when it contains zero;
- a trend **holds** when the 95% interval of the per-world slope lies below zero;
- a bound holds when the largest value over worlds is within the paper's;
- a solution set holds "rewards of different patterns" when the 95% interval of its members' mean pairwise
  reward correlation lies below :data:`DIFFERENT_PATTERNS` (0.9).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from psirl.analysis.methods import METHOD_LABELS
from psirl.analysis.staging import read_provenance
from psirl.analysis.stats import mean_se, paired_differences

#: The hyperparameter sweeps (claim C4 needs all three).
SWEEPS = ("n_demos", "demo_length", "eps")
#: The baselines whose trend C4 prints beside SIRL's and DSIRL's (not judged).
BASELINE_TRENDS = ("maxent_long", "deepmaxent_long", "maxent", "deepmaxent")
#: The paper's Fig. 1 EVDs and covariance bounds (claims C1, C2).
PAPER_FIG1 = "MaxEnt 48.9, Deep MaxEnt 31.1, SIRL 33.7, DSIRL 11.3"
PAPER_COV = {"sirl": 5.53, "dsirl": 1.36}
#: C3's "rewards of different patterns": the members' mean pairwise reward correlation below this (its interval).
DIFFERENT_PATTERNS = 0.9
#: The command that reproduces each experiment's folder.
COMMANDS = {
    "recovery": "psirl compare --full --trials 20 --executor process --workers 2",
    "recovery_sum": "psirl compare --full --trials 20 --gradient-scale sum "
    "--methods maxent,maxent_long,deepmaxent,deepmaxent_long,sirl,dsirl --executor process --workers 2",
    "robustness": "psirl experiment robustness --full --executor process --workers 2",
    "hyperparameter": "psirl experiment hyperparameter --full --sweeps SWEEP --executor process --workers 2 "
    "--out results/hyperparameter_SWEEP (SWEEP: n_demos, demo_length, eps; one run each)",
    "restarts": "psirl experiment restarts --full --executor process --workers 2",
    "transfer": "psirl experiment transfer --full --executor process --workers 2",
    "gym": "psirl experiment gym --full --executor process --workers 2",
    "gym_before": "psirl experiment gym --full --executor process --workers 2 (at commit 61b1dff, before terminal "
    "states were kept)",
    "gym_frozenlake": "psirl experiment gym --full --envs frozenlake8x8 --executor process --workers 2",
    "gym_taxi": "psirl experiment gym --full --envs taxi --executor process --workers 2",
    "bounds": "psirl experiment bounds --full --executor process --workers 2",
    "bounds_quick": "psirl experiment bounds",
    "active": "psirl experiment active --full --executor process --workers 2",
    "active_quick": "psirl experiment active",
    "robust": "psirl experiment robust --full --executor process --workers 2",
    "robust_quick": "psirl experiment robust",
}


def _load(results: Path, name: str) -> dict | None:
    path = results / name / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _ci(d: dict, digits: int = 3) -> str:
    return f"{d['mean']:+.{digits}f} ± {d['se']:.{digits}f} [{d['lo']:+.{digits}f}, {d['hi']:+.{digits}f}]"


def _pair(d: dict, digits: int = 3) -> str:
    return f"{_ci(d, digits)}, {d['wins']}/{d['n']}"


def pair_verdict(d: dict) -> str:
    """The rule for a paired difference (see the module docstring)."""
    if d["hi"] < 0:
        return "holds"
    if d["lo"] > 0:
        return "does not hold (the other method is better)"
    return "no difference (the interval contains 0)"


def _missing(name: str) -> str:
    return f"not run at full scale yet (`{COMMANDS[name]}`)"


def claim_c1(results: Path) -> list[str]:
    lines = []
    for name, scale in (("recovery", "mean"), ("recovery_sum", "sum")):
        s = _load(results, name)
        if s is None:
            lines.append(f"{scale} scale: {_missing(name)}")
            continue
        for ours, base in (
            ("sirl", "maxent"),
            ("sirl", "maxent_long"),
            ("dsirl", "deepmaxent"),
            ("dsirl", "deepmaxent_long"),
        ):
            d = paired_differences(s["rows"], baseline=base).get(ours)
            if d:
                lines.append(f"{scale} scale, {ours.upper()} − {base}: {_pair(d)} → **{pair_verdict(d)}**")
        panel = s.get("budget_panel")
        if panel:
            for family, ours in (("maxent", "sirl"), ("deepmaxent", "dsirl")):
                for p in panel["paired"].get(family, {}).get("default", []):
                    lines.append(
                        f"{scale} scale, {ours.upper()} − {family} (converged default): {_pair(p)} → "
                        f"**{pair_verdict(p)}**"
                    )
                paper_update = {p["epochs"]: p for p in panel["paired"].get(family, {}).get("paper", [])}
                wins = [e for e, p in sorted(paper_update.items()) if p["hi"] < 0]
                if paper_update:
                    where = (
                        f"its interval lies below 0 at {', '.join(map(str, wins))} steps of {sorted(paper_update)}"
                        if wins
                        else f"its interval lies below 0 at none of {sorted(paper_update)} steps"
                    )
                    lines.append(
                        f"{scale} scale, budget panel ({ours.upper()} − {family}, the paper's update): {where}"
                    )
    return lines


def claim_c2(results: Path) -> list[str]:
    s = _load(results, "recovery")
    if s is None:
        return [_missing("recovery")]
    lines = []
    for m in ("sirl", "dsirl"):
        values = [r["cov_diag_max"] for r in s["rows"] if r["method"] == m]
        if not values:
            continue
        d = mean_se(values)
        verdict = "holds" if max(values) <= PAPER_COV[m] else "does not hold as stated (larger than the paper's)"
        lines.append(
            f"{m.upper()}: largest diagonal entry {d['mean']:.2f} ± {d['se']:.2f} [{d['lo']:.2f}, {d['hi']:.2f}], "
            f"max over {d['n']} worlds {max(values):.2f} (paper ≤ {PAPER_COV[m]}) → **{verdict}**"
        )
    return lines


def claim_c3(results: Path) -> list[str]:
    s = _load(results, "robustness")
    if s is None or "sets" not in s:
        return [_missing("robustness")]
    lines = []
    for m, stats in s["sets"].items():
        corr = stats.get("member_reward_corr_mean")
        if corr:
            verdict = "holds" if corr["hi"] < DIFFERENT_PATTERNS else "does not hold (the members' rewards are alike)"
            lines.append(
                f"{m.upper()} different patterns: members' pairwise reward correlation {corr['mean']:.3f} ± "
                f"{corr['se']:.3f} [{corr['lo']:.3f}, {corr['hi']:.3f}] (weight distance "
                f"{stats['member_distance_mean']['mean']:.3f}; members' EVD mean "
                f"{stats['member_evd_mean']['mean']:.3f}, max {stats['member_evd_max']['mean']:.3f}) → **{verdict}**"
            )
        for base in ("maxent", "maxent_long"):
            d = s["paired"].get(f"{m}:member_evd_max-{base}")
            if d:
                lines.append(f"{m.upper()} members' max EVD − {base}: {_pair(d)} → **{pair_verdict(d)}**")
    return lines


def load_hyperparameter(results: Path) -> dict | None:
    """The hyperparameter sweeps' ``trends`` and ``paired`` by sweep, from ``hyperparameter/`` and from one-sweep
    runs ``hyperparameter_SWEEP/`` (``--sweeps SWEEP``: a full run split to fit a session), the latter winning."""
    found = [results / "hyperparameter"] + sorted(results.glob("hyperparameter_*"))
    merged: dict = {"trends": {}, "paired": {}}
    for folder in found:
        s = _load(results, folder.name)
        if s is None or "trends" not in s:
            continue
        merged["trends"].update(s["trends"])
        merged["paired"].update(s["paired"])
    return merged if merged["trends"] else None


def claim_c4(results: Path) -> list[str]:
    s = load_hyperparameter(results)
    if s is None or "trends" not in s:
        return [_missing("hyperparameter")]
    lines = [f"{sweep}: {_missing('hyperparameter')}" for sweep in SWEEPS if sweep not in s["trends"]]
    for sweep, per in s["trends"].items():
        for m in ("sirl", "dsirl"):
            t = per.get(m)
            if not t:
                continue
            verdict = (
                "holds"
                if t["slope"]["hi"] < 0
                else ("does not hold (rises)" if t["slope"]["lo"] > 0 else "no trend (the interval contains 0)")
            )
            unit = "per doubling" if t["log_x"] else "per unit"
            lines.append(
                f"{sweep}, {m.upper()}: slope {unit} {_ci(t['slope'], 4)}, falls in {t['falls']}/{t['worlds']} "
                f"worlds, Spearman ρ {t['spearman_rho']:+.2f} → **{verdict}**"
            )
        # the baselines' slopes on the same worlds (absent where they do not use the swept value, as for eps):
        # a fall that every method shows is the data's, not SIRL's
        refs = [(m, per[m]) for m in BASELINE_TRENDS if per.get(m)]
        if refs:
            unit = "per doubling" if refs[0][1]["log_x"] else "per unit"
            lines.append(
                f"{sweep}, the baselines for comparison (no verdict): "
                + "; ".join(
                    f"{METHOD_LABELS[m]} {_ci(t['slope'], 4)} {unit}, falls in {t['falls']}/{t['worlds']}"
                    for m, t in refs
                )
            )
    return lines


def claim_c5(results: Path) -> list[str]:
    s = load_hyperparameter(results)
    if s is None or "n_demos" not in s["paired"]:
        return [_missing("hyperparameter")]
    lines = []
    for pair, points in s["paired"].get("n_demos", {}).items():
        for p in points:
            if p["value"] < 200:
                ours, base = pair.split("-")
                lines.append(f"{p['value']} demos, {ours.upper()} − {base}: {_pair(p)} → **{pair_verdict(p)}**")
    return lines


def claim_c6(results: Path) -> list[str]:
    s = _load(results, "restarts")
    if s is None:
        return [_missing("restarts")]
    m = s["summary"]["maxent"]
    lines = [
        f"MaxEnt from {s['config']['maxent_starts']} starts: log-likelihood range {m['ll_range']['mean']:.2e} ± "
        f"{m['ll_range']['se']:.1e}, weight spread {m['w_max_distance_rel']['mean']:.3f} (relative), EVD range "
        f"{m['evd_range']['mean']:.4f}; {s['summary']['maxent_converged']}/{s['summary']['maxent_fits']} fits "
        "converged"
    ]
    dsirl_wall = s["summary"]["dsirl"]["wall_time"]["mean"]
    best = s["summary"]["best_of"]
    r_equal = min(best, key=lambda r: abs(best[r]["wall_time"]["mean"] / dsirl_wall - 1.0))
    for r in (min(best, key=int), r_equal):
        d = best[r]["dsirl_minus"]
        ratio = best[r]["wall_time"]["mean"] / dsirl_wall
        lines.append(
            f"DSIRL − Deep MaxEnt best of {r} (wall-time ratio {ratio:.2f}): {_pair(d)} → **{pair_verdict(d)}**"
        )
    return lines


#: One row per claim: (id, the paper's words and figure, measure function, experiments).
CLAIMS = (
    (
        "C1",
        f"SIRL's and DSIRL's EVD below MaxEnt's and Deep MaxEnt's (Fig. 1: {PAPER_FIG1})",
        claim_c1,
        ("recovery", "recovery_sum"),
    ),
    (
        "C2",
        "The mixture's covariances stay bounded (up to 5.53 SIRL, 1.36 DSIRL per coordinate)",
        claim_c2,
        ("recovery",),
    ),
    (
        "C3",
        "The robust solution set holds rewards of different patterns, all with small EVD (Fig. 2)",
        claim_c3,
        ("robustness",),
    ),
    (
        "C4",
        "SIRL's and DSIRL's EVD falls as the number of demos, their length and eps grow (Figs. 3-5)",
        claim_c4,
        ("hyperparameter",),
    ),
    (
        "C5",
        "Fewer than 200 demos already give small EVDs, against the baselines at the same counts (Fig. 3)",
        claim_c5,
        ("hyperparameter",),
    ),
    ("C6", "The Monte Carlo mechanism helps by escaping local minima", claim_c6, ("restarts",)),
)


def overall_verdict(lines: list[str]) -> str:
    """A claim's verdict from its measurements' verdicts (``"LABEL: ... → **VERDICT**"``): holds when all hold,
    does not hold when none does, otherwise "holds only for" the ones that hold; "not measured" without any."""
    judged = [(line.split(":")[0], line.rsplit("**", 2)[-2]) for line in lines if "→ **" in line]
    if not judged:
        return "not measured yet"
    holding = [label for label, verdict in judged if verdict == "holds"]
    if len(holding) == len(judged):
        return "holds"
    if not holding:
        return "does not hold"
    return "holds only for " + "; ".join(holding)


#: The experiments' folders under the results folder, in the order they are listed, with what they are.
EXPERIMENTS = {
    "recovery": "recovery (paper Fig. 1), 20 worlds, with the budget panel",
    "recovery_sum": "recovery on the sum scale, 20 worlds (no BIRL: it has no gradient scale)",
    "robustness": "robustness (paper Fig. 2), 10 worlds",
    "hyperparameter": "hyperparameter sweeps (paper Figs. 3-5), 3 sweeps x 7 points x 10 worlds",
    "hyperparameter_n_demos": "hyperparameter: the number of demos (paper Fig. 3), 7 points x 10 worlds",
    "hyperparameter_demo_length": "hyperparameter: the demo length (paper Fig. 4), 7 points x 10 worlds",
    "hyperparameter_eps": "hyperparameter: eps (paper Fig. 5), 7 points x 10 worlds",
    "transfer": "transfer (5 worlds x 5 new layouts)",
    "gym": "gym: FrozenLake 8x8 and Taxi, 200 demos, 3 trials",
    "gym_before": "gym before terminal states were kept (a terminal state was never a visit), 3 trials",
    "gym_frozenlake": "gym, the FrozenLake 8x8 part (--envs frozenlake8x8), terminal states kept, 3 trials",
    "gym_taxi": "gym, the Taxi part (--envs taxi), terminal states kept, 3 trials",
    "restarts": "restarts (claim C6), 20 worlds",
    "intentions": "several experts (K = 1, 2, 3 true intents), 20 worlds",
    "intentions_K1": "several experts, the K_true = 1 part (--intents 1), 20 worlds",
    "intentions_K2": "several experts, the K_true = 2 part (--intents 2), 20 worlds",
    "intentions_K3": "several experts, the K_true = 3 part (--intents 3), 20 worlds",
    "levine": "the GPIRL paper's benchmark (levine objectworld)",
    "bounds": "bounds: calibration of each method's loss bound, 50 worlds",
    "bounds_quick": "bounds, quick run (2 worlds, reduced budgets: a first look)",
    "active": "active IRL: query by disagreement vs at random, 20 worlds",
    "active_quick": "active IRL, quick run (2 worlds, 4 queries: a first look)",
    "robust": "robust policies (BROIL) vs the mean policy, 50 worlds",
    "robust_quick": "robust policies, quick run (3 worlds: a first look)",
}


#: The experiments the full-scale results must hold (the hyperparameter sweeps whole or one folder per sweep);
#: one not yet run is listed under the runs table with its command (:data:`COMMANDS`).
FULL_SCALE = (
    "recovery",
    "robustness",
    "hyperparameter",
    "transfer",
    "gym_frozenlake",
    "gym_taxi",
    "bounds",
    "active",
    "robust",
)

#: The gym parts run after terminal states were kept, by environment, and the run from before (the comparison).
GYM_PARTS = {"frozenlake8x8": "gym_frozenlake", "taxi": "gym_taxi"}


def missing_experiments(results: Path) -> list[str]:
    """The :data:`FULL_SCALE` experiments without a report under ``results`` (for the hyperparameter sweeps:
    those whose trend no summary holds, by sweep)."""
    missing = []
    for name in FULL_SCALE:
        if name == "hyperparameter":
            trends = (load_hyperparameter(results) or {}).get("trends", {})
            missing += [f"hyperparameter_{sweep}" for sweep in SWEEPS if sweep not in trends]
        elif not (results / name / "report.md").is_file():
            missing.append(name)
    return missing


def experiments_markdown(results: Path) -> str:
    """The committed experiments: folder, what it is, the command that made it and its wall time, read from
    each report's Provenance section."""
    lines = ["| experiment | folder | command | wall time (2 CPU cores) |", "|---|---|---|---|"]
    for name, what in EXPERIMENTS.items():
        report = results / name / "report.md"
        if not report.is_file():
            continue
        p = read_provenance(report)
        command = p.get("command", "–").strip("`").split(" --out ")[0]  # the output folder was a local one
        lines.append(f"| {what} | [`{name}/`]({name}/report.md) | `{command}` | {p.get('wall time', '–')} |")
    missing = missing_experiments(results)
    if missing:
        # a missing sweep (hyperparameter_SWEEP) is run by the hyperparameter command
        commands = {m: COMMANDS["hyperparameter" if m.startswith("hyperparameter_") else m] for m in missing}
        lines += [
            "",
            "Not run at full scale yet: " + "; ".join(f"**{m}** (`{c} --resume`)" for m, c in commands.items()),
        ]
    return "\n".join(lines)


def _env_evd(summary: dict, env: str) -> dict:
    """``{method: mean_se of EVD mean over trials}`` of one environment of a gym summary."""
    rows = [r for r in summary["rows"] if r["env"] == env]
    return {
        m: mean_se([r["evd_mean"] for r in rows if r["method"] == m]) for m in dict.fromkeys(r["method"] for r in rows)
    }


def gym_markdown(results: Path) -> list[str]:
    """The gym experiment before and after terminal states were kept: EVD mean per method and environment (mean ±
    s.e. over trials), from ``gym_before/`` and the parts ``gym_frozenlake/``, ``gym_taxi/``."""
    before = _load(results, "gym_before")
    if before is None:
        return []
    lines = [
        "## Episodes that end: the gym experiment before and after",
        "",
        "A recorded episode that ends in a terminal state keeps it (padded to the demos' horizon); before, the "
        "terminal state was never a visit. EVD mean per method, mean ± s.e. over trials (lower is better), from "
        "[`gym_before/`](gym_before/report.md) and the parts run after.",
        "",
        "| environment | method | before | after |",
        "|---|---|---|---|",
    ]
    for env, name in GYM_PARTS.items():
        after = _load(results, name)
        b = _env_evd(before, env)
        a = _env_evd(after, env) if after is not None else {}
        for method, stat in b.items():
            label = METHOD_LABELS.get(method, "constant reward (reference)")
            now = (
                f"{a[method]['mean']:.4f} ± {a[method]['se']:.4f}"
                if method in a
                else f"not run yet (`{COMMANDS[name]}`)"
            )
            lines.append(f"| {env} | {label} | {stat['mean']:.4f} ± {stat['se']:.4f} | {now} |")
    return [*lines, ""]


def distribution_markdown(results: Path) -> list[str]:
    """ "What the distribution buys": each method's bound accuracy at alpha 0.95 per expert and demo count (with
    its Clopper-Pearson interval), from the bounds study (its quick run, labelled, until the full one exists)."""
    name = "bounds" if (results / "bounds" / "summary.json").is_file() else "bounds_quick"
    s = _load(results, name)
    head = ["## What the distribution buys", ""]
    if s is None:
        return [*head, f"The bounds study has not run yet (`{COMMANDS['bounds']}`).", ""]
    alpha = str(s["config"]["headline_alpha"])
    note = (
        "the full study"
        if name == "bounds"
        else f"**its quick run only** (`{COMMANDS['bounds_quick']}`: {s['config']['n_trials']} worlds, reduced "
        f"budgets), not the full study (`{COMMANDS['bounds']}`): with so few worlds the intervals are wide"
    )
    lines = [
        *head,
        f"Does each method's {alpha}-VaR bound on its own policy's loss hold as often as promised "
        f"(>= {1 - s['config']['delta']:g})? From [`{name}/`]({name}/report.md), {note}. Accuracy: the fraction of "
        "worlds whose true loss is within the bound [Clopper-Pearson 95% interval] (k/n).",
        "",
        "| method | expert | demos | accuracy | mean true loss |",
        "|---|---|---|---|---|",
    ]
    from psirl.analysis.bounds import LABELS

    for c in s["summary"]["cells"]:
        cov = c["coverage"][alpha]
        acc = (
            "no bound (too few draws)"
            if cov is None
            else (f"{cov['rate']:.2f} [{cov['lo']:.2f}, {cov['hi']:.2f}] ({cov['k']}/{cov['n']})")
        )
        t = c["true_loss"]
        lines.append(
            f"| {LABELS[c['method']]} | {c['expert']} | {c['n_demos']} | {acc} | {t['mean']:.3f} ± {t['se']:.3f} |"
        )
    return [*lines, ""]


def claims_markdown(results: Path) -> str:
    """The claims table as Markdown (one row per claim; the measurements as lines within their cell)."""
    rows = []
    for cid, words, measure, names in CLAIMS:
        found = measure(results) or ["no rows"]
        commands = "<br>".join(f"`{COMMANDS[n]}`" for n in names)
        verdict = overall_verdict(found)
        if any("not run at full scale yet" in line for line in found) and verdict != "not measured yet":
            verdict += " (so far: some of its runs have not run at full scale)"
        rows.append(f"| {cid} | {words} | {'<br>'.join(found)} | **{verdict}** | {commands} |")
    return "\n".join(
        [
            "# Does SIRL do what the paper says?",
            "",
            "Generated by `python -m psirl.analysis.claims` from the full-scale `summary.json` files in this folder "
            "(2 CPU cores; each report ends with its command, commit, machine and wall time). EVD is `EVD mean`; "
            "values are mean ± s.e. over worlds [95% t-interval], then wins / worlds for paired differences "
            "(ours − theirs: negative favours SIRL / DSIRL).",
            "",
            "Verdict rules: a paired difference holds when its 95% interval lies below 0 and is no difference when "
            "it contains 0; a trend holds when the interval of the per-world slope lies below 0; a bound holds when "
            "the largest value over worlds is within the paper's; a solution set has rewards of different patterns "
            f"when the interval of its members' mean pairwise reward correlation lies below {DIFFERENT_PATTERNS}.",
            "",
            "| claim | the paper | what we measure at full scale | verdict | reproduce |",
            "|---|---|---|---|---|",
            *rows,
            "",
            *distribution_markdown(results),
            *gym_markdown(results),
            "## The runs",
            "",
            "Each folder holds `report.md`, `report.html`, `summary.json` and the figures (the netCDF fits are "
            "left out); the command, commit, machine and wall time are at the end of each report.",
            "",
            experiments_markdown(results),
            "",
        ]
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="?", type=Path, default=Path("docs/results"))
    args = parser.parse_args(argv)
    (args.results / "README.md").write_text(claims_markdown(args.results))
    print(f"wrote {args.results / 'README.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
