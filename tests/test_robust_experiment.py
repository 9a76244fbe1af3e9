"""The robust experiment (psirl experiment robust) end to end at a tiny size, and its true EVD."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from psirl.analysis import robust
from psirl.analysis.cli import EXPERIMENTS
from psirl.analysis.methods import Setting
from psirl.irl.birl import BIRLConfig

TINY = robust.RobustConfig(
    setting=Setting(grid_size=5, n_objects=4),
    birl=BIRLConfig(inference="svi", svi_steps=60, svi_restarts=1, num_samples=60),
    demo_counts=(1,),
    lams=(0.0, 1.0),
    n_boot=200,
    n_trials=2,
)


def test_true_evd_is_psirl_evd_of_the_policy():
    from psirl.demos import boltzmann_policy, optimal_policy
    from psirl.envs import objectworld
    from psirl.metrics import evd

    world = objectworld(jax.random.key(0), grid_size=5, n_objects=4)
    assert robust.true_evd(world.mdp, world.true_reward, np.asarray(optimal_policy(world.mdp, world.true_reward))) == (
        pytest.approx(0.0, abs=1e-5)
    )
    # a greedy policy of another reward: the same figure as psirl.metrics.evd
    other = np.asarray(world.features) @ np.array([1.0, -1.0, 0.5, 0.2])
    pi = np.asarray(optimal_policy(world.mdp, other))
    assert robust.true_evd(world.mdp, world.true_reward, pi) == pytest.approx(
        float(evd(world.mdp, world.true_reward, other).mean), rel=1e-4, abs=1e-5
    )
    assert robust.true_evd(world.mdp, world.true_reward, np.asarray(boltzmann_policy(world.mdp, other))) >= 0


def test_robust_tiny(tmp_path):
    payload = robust.run(TINY, tmp_path)
    rows = payload["rows"]
    assert len(rows) == 2
    names = robust.policy_names(TINY)
    assert names == ["mean", "broil_robust_lam0", "broil_robust_lam1", "broil_regret_lam0", "broil_regret_lam1"]
    for r in rows:
        p = r["policies"]
        assert set(p) == set(names) and all(v["true_evd"] >= -1e-5 for v in p.values())
        # lam = 1 is the mean reward's optimal policy: the same expected return under the draws
        assert p["broil_robust_lam1"]["expected_return"] == pytest.approx(p["mean"]["expected_return"], rel=1e-4)
        # lam = 0 maximises the CVaR: no policy here has a higher one
        assert p["broil_robust_lam0"]["cvar"] >= max(v["cvar"] for v in p.values()) - 1e-6
    cells = payload["summary"]["cells"]
    assert len(cells) == len(names) and "paired_tail" in cells[1] and "paired" not in cells[0]
    assert "BROIL - mean" in (tmp_path / "report.md").read_text()
    assert len(json.loads((tmp_path / "summary.json").read_text())["rows"]) == 2
    assert "robust" in EXPERIMENTS
