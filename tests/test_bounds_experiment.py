"""The bounds experiment (psirl experiment bounds) end to end at a tiny size, and its statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from psirl.analysis import bounds
from psirl.analysis.cli import EXPERIMENTS
from psirl.analysis.methods import Budget, Setting
from psirl.irl.birl import BIRLConfig
from psirl.irl.mcem import SIRLConfig

TINY = bounds.BoundsConfig(
    setting=Setting(grid_size=5, n_objects=4, demo_length=4),
    budget=Budget(
        sirl=SIRLConfig(max_iterations=2, n_max=40, n_draws=80),
        birl=BIRLConfig(num_chains=2, num_warmup=40, num_samples=40),
    ),
    svi=BIRLConfig(inference="svi", svi_steps=60, svi_restarts=1, num_samples=80),
    methods=("maxent_boot", "emirl", "sirl", "birl_svi", "birl"),
    experts=("boltzmann",),
    demo_counts=(1, 3),
    alphas=(0.5, 0.95, 0.99),
    n_boot=60,
    n_trials=1,
)


def test_clopper_pearson_matches_scipy():
    for k, n in ((0, 10), (3, 10), (10, 10), (47, 50)):
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
        assert bounds.clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)


def test_coverage_counts_hits_and_diagnostics_split_birl():
    rows = [{"true_loss": t, "upper": {"0.95": u}} for t, u in ((0.1, 0.2), (0.3, 0.2), (0.2, 0.2))]
    c = bounds.coverage(rows, 0.95)
    assert (c["k"], c["n"]) == (2, 3) and c["lo"] < 2 / 3 < c["hi"]
    assert bounds.passes_diagnostics({"method": "sirl"})
    assert not bounds.passes_diagnostics({"method": "birl", "rhat_max": 1.2, "ess_bulk_min": 500})
    assert not bounds.passes_diagnostics({"method": "birl", "rhat_max": None, "ess_bulk_min": None})
    assert bounds.passes_diagnostics({"method": "birl", "rhat_max": 1.0, "ess_bulk_min": 500})


def test_bounds_tiny(tmp_path):
    payload = bounds.run(TINY, tmp_path)
    rows = payload["rows"]
    assert len(rows) == 2 * 5
    for r in rows:
        assert r["true_loss"] >= -1e-5 and r["upper"]["0.95"] >= r["upper"]["0.5"] - 1e-9
        # 0.99 needs 299 draws: fewer have no bound there (the bootstrap's 60); EM-MLIRL's exact quantile has one
        assert (r["upper"]["0.99"] is None) == (r["method"] != "emirl" and r["n_draws"] < 299)
        assert len(r["actions"]) == 25
    em = [r for r in rows if r["method"] == "emirl"]
    assert [r["n_draws"] for r in em] == [1, 2]  # K = min(2, demos): point masses
    birl = [r for r in rows if r["method"] == "birl"]
    assert all(set(r["ranking"]["upper"]) == {"birl", "uniform", "maxent_boot", "sirl"} for r in birl)
    # the ranking's own policy is the row's: the same true loss
    assert all(r["ranking"]["true_loss"]["birl"] == pytest.approx(r["true_loss"]) for r in birl)
    cells = payload["summary"]["cells"]
    assert all(c["coverage"]["0.99"] is None for c in cells if c["method"] == "maxent_boot")
    assert {(c["method"], c["n_demos"]) for c in cells} == {(m, n) for m in TINY.methods for n in (1, 3)}
    md = (tmp_path / "report.md").read_text()
    assert "Calibration at alpha 0.95" in md and "Brown & Niekum" in md and "Reduced budgets" in md
    assert (tmp_path / "figures" / "reliability.png").stat().st_size > 0
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert len(saved["rows"]) == len(rows)
    # a resumed run reuses every task: the same rows
    again = bounds.run(TINY, tmp_path, resume=True)
    assert [r["upper"] for r in again["rows"]] == [r["upper"] for r in rows]
    assert "bounds" in EXPERIMENTS
    np.testing.assert_allclose([r["true_loss"] for r in again["rows"]], [r["true_loss"] for r in rows])
