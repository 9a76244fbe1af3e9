"""The gym experiment driver (psirl experiment gym) end to end at a tiny size."""

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from psirl.analysis import gym  # noqa: E402
from psirl.analysis.cli import EXPERIMENTS  # noqa: E402
from psirl.analysis.methods import Budget  # noqa: E402
from psirl.heldout import evaluate_heldout  # noqa: E402
from psirl.io import load_demos, load_world  # noqa: E402
from psirl.irl.birl import BIRLConfig  # noqa: E402
from psirl.irl.mcem import SIRLConfig  # noqa: E402
from psirl.results import load_result  # noqa: E402

TINY_LAKE = gym.EnvSpec(
    "lake4", "FrozenLake-v1", (("map_name", "4x4"), ("is_slippery", True)), n_demos=12, max_steps=20
)
TINY_BUDGET = Budget(
    sirl=SIRLConfig(max_iterations=2, n_max=40),
    birl=BIRLConfig(num_chains=2, num_warmup=30, num_samples=30),
    evd_draws=50,
)


def test_gym_tiny(tmp_path):
    config = gym.GymConfig(envs=(TINY_LAKE,), budget=TINY_BUDGET, methods=("maxent", "sirl", "birl"), n_trials=1)
    payload = gym.run(config, tmp_path)
    rows = payload["rows"]
    assert [r["method"] for r in rows] == ["maxent", "sirl", "birl", gym.CONSTANT]
    for r in rows:
        assert r["n_test"] == 3 and r["n_train"] == 9
        assert r["evd_mean"] >= -1e-5 and np.isfinite(r["lpd_per_step"]) and 0 <= r["action_agreement"] <= 1
    # the constant reward's policy is uniform: lpd log(1/4), agreement 1/4
    assert rows[-1]["lpd_per_step"] == pytest.approx(np.log(0.25), rel=1e-5)
    assert rows[-1]["action_agreement"] == pytest.approx(0.25)
    # the saved files reproduce the rows: the held-out score of a fit file on the saved test demos
    world = load_world(tmp_path / "worlds" / "lake4.nc")
    test = load_demos(tmp_path / "demos" / "lake4_trial0_test.nc", world=world)
    again = evaluate_heldout(world.mdp, load_result(tmp_path / "fits" / "lake4_trial0_sirl.nc"), test)
    assert again["lpd_per_step"] == pytest.approx(rows[1]["lpd_per_step"], rel=1e-6)
    ranking = payload["rankings"][0]
    assert set(ranking) >= {"env", "trial", *gym.HELDOUT}
    md = (tmp_path / "report.md").read_text()
    assert "Kendall" in md and "lake4" in md
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert len(saved["rows"]) == 4
    assert "gym" in EXPERIMENTS


def test_taxi_features_reproduce_the_reward_on_reachable_states():
    import gymnasium

    env = gymnasium.make("Taxi-v4")
    world = gym.make_env_world(gym.TAXI, env)
    f = np.asarray(world.features)
    assert f.shape == (500, 21)
    r = np.asarray(world.true_reward)
    reachable = r != 0  # unreachable states ("delivered", taxi elsewhere) keep reward 0
    w, *_ = np.linalg.lstsq(f[reachable], r[reachable], rcond=None)
    np.testing.assert_allclose(f[reachable] @ w, r[reachable], atol=1e-4)


def _comparable(value):
    """A summary without what differs between runs: timings."""
    if isinstance(value, dict):
        return {k: _comparable(v) for k, v in value.items() if "time" not in k}
    if isinstance(value, list):
        return [_comparable(v) for v in value]
    return value


def test_process_pool_runs_fit_by_fit_with_the_same_numbers(tmp_path):
    from psirl.analysis.executor import ProcessPool

    config = gym.GymConfig(envs=(TINY_LAKE,), budget=TINY_BUDGET, methods=("maxent", "deepmaxent"), n_trials=2)
    serial = gym.run(config, tmp_path / "serial")
    pooled = gym.run(config, tmp_path / "pooled", executor=ProcessPool(2))
    assert _comparable(pooled["rows"]) == _comparable(serial["rows"])
    # (as JSON, where a NaN tau, two methods tied, equals itself)
    assert json.dumps(_comparable(pooled["rankings"])) == json.dumps(_comparable(serial["rankings"]))
    # the units of a parallel run: every (environment, trial, method), the slow methods first
    units = gym.fit_tasks(
        gym.GymConfig(envs=(TINY_LAKE, gym.TAXI), methods=("maxent", "birl", "sirl"), n_trials=2),
        [gym.Task(config, e, t, False) for e in (TINY_LAKE, gym.TAXI) for t in range(2)],
    )
    assert [(u.method, u.trial.env.name, u.trial.trial) for u in units[:4]] == [
        ("birl", "taxi", 0),
        ("birl", "taxi", 1),
        ("birl", "lake4", 0),
        ("birl", "lake4", 1),
    ]
    assert len(units) == 12 and [u.method for u in units[-4:]] == ["maxent"] * 4


def test_envs_option_runs_a_part_of_the_environments():
    import argparse

    args = argparse.Namespace(envs="taxi")
    part = gym._apply_options(args, gym.FULL)
    assert [spec.name for spec in part.envs] == ["taxi"] and part.envs[0] == gym.FULL.envs[1]
    assert gym._apply_options(argparse.Namespace(envs=None), gym.FULL) == gym.FULL
    for bad in ("lake", "taxi,taxi", ","):
        with pytest.raises(ValueError, match="--envs must name distinct environments of frozenlake8x8, taxi"):
            gym._apply_options(argparse.Namespace(envs=bad), gym.FULL)
