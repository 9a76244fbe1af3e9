"""The main job (analysis.compare) end to end at a tiny size, and its statistics against hand values."""

import json
import math

import numpy as np
import pytest
import xarray as xr

from analysis.compare import CompareConfig, mean_se, run


def test_mean_se_hand_values():
    # values 1, 2, 3, 6: mean 3, sample sd sqrt(((4 + 1 + 0 + 9) / 3)) = sqrt(14/3), se = sd / 2
    stat = mean_se([1.0, 2.0, 3.0, 6.0])
    assert stat["mean"] == pytest.approx(3.0)
    assert stat["se"] == pytest.approx(math.sqrt(14 / 3) / 2)
    # 95% t-interval with 3 degrees of freedom: t = 3.182446305284263
    assert stat["hi"] - stat["mean"] == pytest.approx(3.182446305284263 * stat["se"])
    assert stat["mean"] - stat["lo"] == pytest.approx(stat["hi"] - stat["mean"])
    single = mean_se([2.5])
    assert single["mean"] == 2.5 and math.isnan(single["se"])


def test_compare_tiny_run_writes_every_output(tmp_path):
    config = CompareConfig(
        seeds=(0,), grid_size=5, n_objects=6, n_demos=6, demo_length=4, converged_epochs=30, sirl_max_iterations=2
    )
    payload = run(config, tmp_path, progress=False)
    methods = [r["method"] for r in payload["rows"]]
    assert methods == [
        "maxent (paper budget)",
        "maxent (long run)",
        "deepmaxent (paper budget)",
        "deepmaxent (long run)",
        "sirl",
        "dsirl",
    ]
    for row in payload["rows"]:
        assert row["evd_mean"] >= -1e-5 and np.isfinite(row["evd_l2"])
        assert row["evd_sum"] == pytest.approx(25 * row["evd_mean"], rel=1e-4, abs=1e-4)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["grid_size"] == 5
    report = (tmp_path / "report.md").read_text()
    for text in ("Fairness", "48.9", "| sirl |", "heaviest", "MCEM convergence"):
        assert text in report
    files = sorted(p.name for p in tmp_path.glob("*.nc"))
    assert len(files) == 6
    tree = xr.open_datatree(tmp_path / "world0_sirl.nc")
    assert tree.attrs["method"] == "sirl" and "mixture" in tree.children
