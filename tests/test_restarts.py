"""The restarts experiment (claim C6) at a tiny size: the spread of MaxEnt's optima and best-of-R restarts."""

import numpy as np
import pytest

from psirl.analysis import restarts
from psirl.analysis.methods import Budget, Setting
from psirl.irl.mcem import SIRLConfig

TINY = Setting(grid_size=5, n_objects=6, n_demos=6, demo_length=4)


def test_best_of_picks_the_highest_likelihood_among_the_first_r():
    starts = [
        {"log_likelihood": -3.0, "evd_mean": 1.0, "wall_time": 1.0},
        {"log_likelihood": -1.0, "evd_mean": 2.0, "wall_time": 2.0},
        {"log_likelihood": -0.5, "evd_mean": 0.1, "wall_time": 4.0},
    ]
    assert restarts.best_of(starts, 1)["evd_mean"] == 1.0
    two = restarts.best_of(starts, 2)
    assert two["evd_mean"] == 2.0 and two["total_wall_time"] == 3.0  # the higher likelihood, not the lower EVD
    assert restarts.best_of(starts, 3)["evd_mean"] == 0.1


def test_maxent_spread_hand_values():
    starts = [
        {"params": [1.0, 0.0], "log_likelihood": -2.0, "evd_mean": 0.5, "converged": True},
        {"params": [0.0, 1.0], "log_likelihood": -2.5, "evd_mean": 0.25, "converged": False},
    ]
    spread = restarts.maxent_spread(starts)
    assert spread["ll_range"] == pytest.approx(0.5) and spread["evd_range"] == pytest.approx(0.25)
    assert spread["w_max_distance_rel"] == pytest.approx(np.sqrt(2.0))  # distance sqrt 2, mean norm 1
    assert spread["converged"] == 1 and spread["starts"] == 2


def test_restarts_tiny(tmp_path):
    config = restarts.RestartsConfig(
        setting=TINY,
        budget=Budget(sirl=SIRLConfig(max_iterations=2, n_max=40)),
        maxent_starts=3,
        deep_restarts=2,
        best_of=(1, 2),
        n_trials=2,
    )
    payload = restarts.run(config, tmp_path)
    rows = payload["rows"]
    assert {r["method"] for r in rows} == {"dsirl", "deepmaxent_best_of_1", "deepmaxent_best_of_2"}
    # more restarts cost more and never pick a worse training likelihood (the EVD may go either way)
    for t in (0, 1):
        one, two = (
            next(r for r in rows if r["trial"] == t and r["method"] == f"deepmaxent_best_of_{r_}") for r_ in (1, 2)
        )
        assert two["wall_time"] > one["wall_time"]
    d = payload["summary"]["best_of"][2]["dsirl_minus"]
    dsirl = {r["trial"]: r["evd_mean"] for r in rows if r["method"] == "dsirl"}
    best2 = {r["trial"]: r["evd_mean"] for r in rows if r["method"] == "deepmaxent_best_of_2"}
    assert d["mean"] == pytest.approx(np.mean([dsirl[t] - best2[t] for t in (0, 1)])) and d["n"] == 2
    # the spread over worlds is the mean of the per-world spreads (whether the starts agree is the experiment's
    # finding, not a property of the code: on a world where MaxEnt does not converge they need not)
    spreads = payload["maxent_spread"]
    assert all(s["starts"] == 3 for s in spreads)
    assert payload["summary"]["maxent"]["ll_range"]["mean"] == pytest.approx(np.mean([s["ll_range"] for s in spreads]))
    assert (tmp_path / "figures" / "restarts.png").read_bytes()[:4] == b"\x89PNG"
    md = (tmp_path / "report.md").read_text()
    assert "Linear MaxEnt: one optimum" in md and "DSIRL − best of R" in md
    with pytest.raises(ValueError, match="best_of"):
        restarts.run(restarts.RestartsConfig(setting=TINY, deep_restarts=2, best_of=(4,)), tmp_path / "bad")
