"""The active experiment (psirl experiment active) end to end at a tiny size."""

from __future__ import annotations

import json

import numpy as np

from psirl.analysis import active
from psirl.analysis.cli import EXPERIMENTS
from psirl.analysis.methods import Setting
from psirl.irl.birl import BIRLConfig
from psirl.mdp import make_demos

TINY = active.ActiveConfig(
    setting=Setting(grid_size=5, n_objects=4),
    birl=BIRLConfig(inference="svi", svi_steps=60, svi_restarts=1, num_samples=60),
    n_start=2,
    demo_length=3,
    rounds=2,
    n_trials=2,
)


def test_a_query_is_a_one_step_demo():
    demos = make_demos(np.array([[0, 1, 2]]), np.array([[1, 1, 4]]))
    more = active._with_query(demos, 7, 3)
    np.testing.assert_array_equal(np.asarray(more.states), [[0, 1, 2], [7, 0, 0]])
    np.testing.assert_array_equal(np.asarray(more.actions), [[1, 1, 4], [3, 0, 0]])
    np.testing.assert_array_equal(np.asarray(more.mask), [[1, 1, 1], [1, 0, 0]])


def test_active_tiny(tmp_path):
    payload = active.run(TINY, tmp_path)
    rows = payload["rows"]
    assert sorted((r["trial"], r["strategy"]) for r in rows) == [(t, s) for t in (0, 1) for s in ("active", "random")]
    for r in rows:
        assert len(r["evd"]) == 3 and len(r["queries"]) == 2 and all(e >= -1e-5 for e in r["evd"])
    # both strategies start from the same world, demos and key: the same first fit
    by = {(r["trial"], r["strategy"]): r for r in rows}
    for t in (0, 1):
        assert by[(t, "active")]["evd"][0] == by[(t, "random")]["evd"][0]
    paired = payload["summary"]["paired"]
    assert len(paired) == 3 and paired[1]["n"] == 2 and paired[0]["mean"] == 0.0
    diffs = [by[(t, "active")]["evd"][1] - by[(t, "random")]["evd"][1] for t in (0, 1)]
    assert paired[1]["mean"] == np.mean(diffs)
    assert "active - random" in (tmp_path / "report.md").read_text()
    assert len(json.loads((tmp_path / "summary.json").read_text())["rows"]) == 4
    assert "active" in EXPERIMENTS
