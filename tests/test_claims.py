"""The claims table: verdict rules and the table computed from summaries (never typed in)."""

import json

from psirl.analysis import claims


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
    assert claims.provenance(tmp_path / "robustness" / "report.md")["wall time"] == "109 s"
    table = claims.experiments_markdown(tmp_path)
    assert "`psirl experiment robustness --full` | 109 s |" in table and "not this" not in table
