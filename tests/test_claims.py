"""The claims table: verdict rules and the table computed from summaries (never typed in)."""

import json

from psirl.analysis import claims
from psirl.analysis.staging import read_provenance


def _d(mean, lo, hi, wins=3, n=4):
    return {"mean": mean, "se": (hi - lo) / 4, "lo": lo, "hi": hi, "n": n, "wins": wins}


def test_pair_verdicts():
    assert claims.pair_verdict(_d(-1.0, -2.0, -0.1)) == "holds"
    assert claims.pair_verdict(_d(1.0, 0.1, 2.0)).startswith("does not hold")
    assert claims.pair_verdict(_d(0.0, -1.0, 1.0)).startswith("no difference")


def test_overall_verdict():
    assert claims.overall_verdict(["a: x → **holds**", "b: y → **holds**"]) == "holds"
    assert claims.overall_verdict(["a: x → **no difference (the interval contains 0)**"]) == "does not hold"
    assert claims.overall_verdict(["a: x → **holds**", "b: y → **does not hold (rises)**"]) == "holds only for a"
    assert claims.overall_verdict(["nothing judged"]) == "not measured yet"


def test_table_from_a_recovery_summary(tmp_path):
    """Two worlds where SIRL beats MaxEnt by 1 and 2: the C1 line is the paired difference of the rows; the other
    claims say their experiment has not run."""
    rows = [
        {"trial": 0, "method": "maxent", "evd_mean": 3.0},
        {"trial": 1, "method": "maxent", "evd_mean": 4.0},
        {"trial": 0, "method": "sirl", "evd_mean": 2.0, "cov_diag_max": 0.5},
        {"trial": 1, "method": "sirl", "evd_mean": 2.0, "cov_diag_max": 9.0},
    ]
    (tmp_path / "recovery").mkdir()
    (tmp_path / "recovery" / "summary.json").write_text(json.dumps({"rows": rows}))
    md = claims.claims_markdown(tmp_path)
    assert "mean scale, SIRL − maxent: -1.500 ± 0.500" in md and "0/2" not in md and "2/2" in md
    assert "max over 2 worlds 9.00 (paper ≤ 5.53) → **does not hold as stated" in md
    assert md.count("not run at full scale yet") == 5  # the sum scale, C3, C4, C5, C6


def test_experiments_table_reads_the_provenance(tmp_path):
    (tmp_path / "robustness").mkdir()
    (tmp_path / "robustness" / "report.md").write_text(
        "# R\n\n## Provenance\n\n*How*\n\n|  |  |\n|---|---|\n| command | `psirl experiment robustness --full "
        "--out /tmp/x` |\n| wall time | 109 s |\n\n## After\n\n| command | not this |\n"
    )
    assert read_provenance(tmp_path / "robustness" / "report.md")["wall time"] == "109 s"
    table = claims.experiments_markdown(tmp_path)
    assert "`psirl experiment robustness --full` | 109 s |" in table and "not this" not in table
    # the full-scale experiments not run are named with their commands, the one run is not
    assert claims.missing_experiments(tmp_path) == [
        "recovery",
        "hyperparameter_n_demos",
        "hyperparameter_demo_length",
        "hyperparameter_eps",
        "transfer",
        "gym_frozenlake",
        "gym_taxi",
        "bounds",
        "active",
        "robust",
    ]
    assert "**gym_taxi** (`psirl experiment gym --full --envs taxi --executor process --workers 2 --resume`)" in table
    assert "**robustness**" not in table


def test_hyperparameter_claims_merge_one_sweep_runs(tmp_path):
    """C4 reads the trends of one-sweep runs (hyperparameter_SWEEP/), C5 the n_demos paired points below 200."""
    slope = {"mean": -0.5, "se": 0.1, "lo": -0.7, "hi": -0.3, "n": 10}
    trend = {"slope": slope, "falls": 9, "worlds": 10, "spearman_rho": -0.6, "spearman_p": 0.001, "log_x": True}
    point = {"value": 40, "mean": -0.2, "se": 0.05, "lo": -0.3, "hi": -0.1, "n": 10, "wins": 8}
    for sweep, paired in (("n_demos", {"sirl-maxent_long": [point, {**point, "value": 320}]}), ("eps", {})):
        (tmp_path / f"hyperparameter_{sweep}").mkdir()
        rising = {**trend, "slope": {**slope, "mean": 0.5, "lo": 0.3, "hi": 0.7}, "falls": 1}
        trends = {"sirl": trend, "maxent_long": rising} if sweep == "n_demos" else {"sirl": trend}
        summary = {"trends": {sweep: trends}, "paired": {sweep: paired} if paired else {}}
        (tmp_path / f"hyperparameter_{sweep}" / "summary.json").write_text(json.dumps(summary))
    c4 = claims.claim_c4(tmp_path)
    judged = [line for line in c4 if "→" in line]
    assert len(judged) == 2 and all("→ **holds**" in line for line in judged)
    unjudged = [line for line in c4 if "→" not in line]
    assert [line.split(":")[0] for line in unjudged] == [
        "demo_length",
        "n_demos, the baselines for comparison (no verdict)",
    ]
    # the baseline's slope is printed (not judged: its rise leaves the verdict "holds")
    assert "MaxEnt (long run) +0.5000 ± 0.1000 [+0.3000, +0.7000] per doubling, falls in 1/10" in unjudged[1]
    assert "does not hold" not in claims.overall_verdict(c4)
    c5 = claims.claim_c5(tmp_path)
    assert c5 == ["40 demos, SIRL − maxent_long: -0.200 ± 0.050 [-0.300, -0.100], 8/10 → **holds**"]


def test_distribution_table_reads_the_bounds_study_and_says_which(tmp_path):
    import json

    assert "has not run yet" in "\n".join(claims.distribution_markdown(tmp_path))
    cell = {
        "method": "birl",
        "expert": "optimal",
        "n_demos": 5,
        "coverage": {"0.95": {"rate": 0.9, "k": 9, "n": 10, "lo": 0.555, "hi": 0.997}},
        "true_loss": {"mean": 0.05, "se": 0.01},
    }
    summary = {"config": {"headline_alpha": 0.95, "delta": 0.05, "n_trials": 10}, "summary": {"cells": [cell]}}
    (tmp_path / "bounds_quick").mkdir()
    (tmp_path / "bounds_quick" / "summary.json").write_text(json.dumps(summary))
    text = "\n".join(claims.distribution_markdown(tmp_path))
    assert "**its quick run only**" in text and "| BIRL (NUTS) | optimal | 5 | 0.90 [0.56, 1.00] (9/10) |" in text
    (tmp_path / "bounds").mkdir()
    (tmp_path / "bounds" / "summary.json").write_text(json.dumps(summary))
    assert "the full study" in "\n".join(claims.distribution_markdown(tmp_path))
