"""High-confidence bounds on a policy's loss (psirl.bounds, psirl bound): the order statistic against the
regularised incomplete beta function, coverage by Monte Carlo with a negative control, and the command's
figures against an independent NumPy computation."""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest
from scipy import special

from psirl.bounds import normalise_ranges, order_statistic_index, policy_losses, var_bound
from psirl.cli import main
from psirl.mdp import dense_transitions


def _rank_by_beta(n: int, alpha: float, delta: float) -> int:
    """The smallest k with P(Binomial(n, alpha) <= k - 1) >= 1 - delta, by P(Bin(n, p) <= k - 1) =
    I_{1 - p}(n - k + 1, k) (the regularised incomplete beta; independent of scipy.stats.binom)."""
    for k in range(1, n + 1):
        if k == n or special.betainc(n - k + 1, k, 1 - alpha) >= 1 - delta:
            if k == n and special.betainc(1, n, 1 - alpha) < 1 - delta:
                return -1
            return k
    return -1


@pytest.mark.parametrize("n, alpha, delta", [(100, 0.95, 0.05), (200, 0.9, 0.01), (59, 0.95, 0.05), (1000, 0.5, 0.1)])
def test_order_statistic_matches_the_incomplete_beta(n, alpha, delta):
    assert order_statistic_index(n, alpha, delta) == _rank_by_beta(n, alpha, delta)


def test_too_few_draws_name_how_many_are_needed():
    # alpha^D <= delta needs D >= log(0.05) / log(0.95) = 58.4: 59 draws
    assert order_statistic_index(59, 0.95, 0.05) == 59
    with pytest.raises(ValueError, match="58 reward draws are too few .* at least 59 draws"):
        order_statistic_index(58, 0.95, 0.05)
    for bad in (0.0, 1.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="alpha must be in \\(0, 1\\)"):
            var_bound(np.arange(100.0), bad, 0.05)
        with pytest.raises(ValueError, match="delta must be in \\(0, 1\\)"):
            var_bound(np.arange(100.0), 0.95, bad)


def test_var_is_the_ceil_alpha_d_th_smallest():
    losses = np.random.default_rng(0).permutation(np.arange(1.0, 101.0))
    b = var_bound(losses, 0.95, 0.05)
    assert b.var == 95.0 and b.k == 95  # not 96: 0.95 * 100 is above 95 in floating point
    assert b.upper == float(b.k_upper) and b.k_upper == _rank_by_beta(100, 0.95, 0.05)


def test_bound_covers_the_quantile_at_the_promised_rate():
    """Losses i.i.d. Exponential(1): the 0.9-quantile is -log(0.1). Over 4000 replicates of 100 draws the bound
    holds in >= 1 - delta of them, within 4 Monte Carlo standard errors (a declared failure rate ~3e-5); the
    plain estimate ``var`` (the negative control) covers only about half the time and must fail the same test."""
    rng = np.random.default_rng(1)
    alpha, delta, reps, n = 0.9, 0.05, 4000, 100
    q = -math.log(1 - alpha)
    upper = var = 0
    for _ in range(reps):
        b = var_bound(rng.exponential(size=n), alpha, delta)
        upper += b.upper >= q
        var += b.var >= q
    se = math.sqrt(delta * (1 - delta) / reps)
    assert upper / reps >= 1 - delta - 4 * se
    assert var / reps < 1 - delta - 4 * se


def test_normalised_losses_ignore_shift_and_scale(lake_world):
    world = lake_world
    rng = np.random.default_rng(2)
    r = rng.normal(size=(5, world.mdp.n_states))
    pi = np.full((world.mdp.n_states, world.mdp.n_actions), 1.0 / world.mdp.n_actions)
    a = policy_losses(world.mdp, r, pi)
    b = policy_losses(world.mdp, 3.0 * r + 7.0, pi)
    np.testing.assert_allclose(a.loss, b.loss, rtol=1e-4, atol=1e-6)
    assert np.all(a.loss >= -1e-5) and a.zero_range_draws == 0
    flat = policy_losses(world.mdp, np.vstack([r[:1], np.full((1, world.mdp.n_states), 2.0)]), pi)
    assert flat.zero_range_draws == 1 and flat.loss[1] == 0.0
    scaled, zero = normalise_ranges(r)
    np.testing.assert_allclose(scaled.max(axis=1) - scaled.min(axis=1), 1.0)
    assert not zero.any()


@pytest.fixture(scope="module")
def lake_world(lake):
    from psirl.io import load_world

    return load_world(lake / "lake.nc")


def _numpy_loss(t: np.ndarray, gamma: float, reward: np.ndarray, pi: np.ndarray) -> float:
    """Loss by NumPy alone: the range-normalised reward, V* by 2000 value-iteration sweeps, V^pi by a dense
    solve of (I - gamma P_pi) V = r."""
    span = reward.max() - reward.min()
    if span == 0:
        return 0.0
    r = (reward - reward.min()) / span
    v = np.zeros(len(r))
    for _ in range(2000):
        v = (r[:, None] + gamma * t @ v).max(axis=1)
    p_pi = np.einsum("sa,sat->st", pi, t)
    v_pi = np.linalg.solve(np.eye(len(r)) - gamma * p_pi, r)
    return float(np.mean(v - v_pi))


def _numpy_greedy(t: np.ndarray, gamma: float, reward: np.ndarray) -> np.ndarray:
    v = np.zeros(len(reward))
    for _ in range(2000):
        q = reward[:, None] + gamma * t @ v
        v = q.max(axis=1)
    return np.eye(t.shape[1])[np.argmax(q, axis=1)]


def _bound_json(capsys, *argv) -> dict:
    assert main(["-q", "bound", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _independent(world, draws: np.ndarray, pi: np.ndarray, alpha=0.95, delta=0.05) -> dict:
    t = dense_transitions(world.mdp)
    gamma = float(world.mdp.discount)
    losses = np.sort([_numpy_loss(t, gamma, d, pi) for d in draws])
    k = math.ceil(round(alpha * len(losses), 9))
    k_up = _rank_by_beta(len(losses), alpha, delta)
    true = _numpy_loss(t, gamma, np.asarray(world.true_reward, np.float64), pi)
    return {"var": losses[k - 1], "upper": losses[k_up - 1], "loss_mean": losses.mean(), "true_loss": true}


@pytest.fixture(scope="module")
def sirl_fit(lake, tmp_path_factory):
    out = tmp_path_factory.mktemp("bound") / "sirl.nc"
    small = ["--max-iterations", "2", "--n-max", "20", "--draws", "100", "--components", "2"]
    assert main(["-q", "fit", "sirl", str(lake / "lake.nc"), str(lake / "train.nc"), *small, "--out", str(out)]) == 0
    return out


def test_bound_command_agrees_with_numpy_on_birl_sirl_and_an_npz_policy(lake, lake_world, sirl_fit, capsys, tmp_path):
    from psirl.heldout import representative_reward
    from psirl.results import load_result, reward_draws_array

    world = lake_world
    t = dense_transitions(world.mdp)
    gamma = float(world.mdp.discount)
    uniform = np.full((world.mdp.n_states, world.mdp.n_actions), 1.0 / world.mdp.n_actions)
    np.savez(tmp_path / "uniform.npz", policy=uniform)
    cases = [
        (lake / "birl.nc", None),  # BIRL's posterior, its own headline policy
        (sirl_fit, None),  # SIRL's mixture draws, the mixture mean's policy
        (lake / "birl.nc", tmp_path / "uniform.npz"),  # an NPZ policy
        (lake / "birl.nc", lake / "maxent.nc"),  # another result's policy: BIRL's draws bound MaxEnt's policy
    ]
    for result, policy in cases:
        tree = load_result(result)
        draws = reward_draws_array(tree).reshape(-1, world.mdp.n_states).astype(np.float64)
        if policy is None:
            pi = _numpy_greedy(t, gamma, representative_reward(tree).astype(np.float64))
            got = _bound_json(capsys, lake / "lake.nc", result)
        elif policy.suffix == ".npz":
            pi = uniform
            got = _bound_json(capsys, lake / "lake.nc", result, "--policy", policy)
        else:
            pi = _numpy_greedy(t, gamma, representative_reward(load_result(policy)).astype(np.float64))
            got = _bound_json(capsys, lake / "lake.nc", result, "--policy", policy)
        assert list(got) == [
            "n_draws",
            "loss_mean",
            "var",
            "upper",
            "true_loss",
            "within_bound",
            "alpha",
            "delta",
            "zero_range_draws",
        ]
        assert got["n_draws"] == len(draws) and got["alpha"] == 0.95 and got["delta"] == 0.05
        ref = _independent(world, draws, pi)
        for key in ("var", "upper", "loss_mean", "true_loss"):
            assert got[key] == pytest.approx(ref[key], rel=1e-3, abs=1e-5), (result, policy, key)
        assert got["within_bound"] == (got["true_loss"] <= got["upper"])


def test_bound_refuses_bad_input_in_one_line(lake, capsys, tmp_path):
    world = lake / "lake.nc"

    def refused(*argv, match):
        assert main(["-q", "bound", *map(str, argv)]) != 0
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err

    refused(world, lake / "maxent.nc", match="no reward draws (a point estimate")
    np.savez(tmp_path / "shape.npz", policy=np.ones((3, 4)) / 4)
    refused(world, lake / "birl.nc", "--policy", tmp_path / "shape.npz", match="policy must have shape [16, 4]")
    neg = np.full((16, 4), 0.25)
    neg[3] = [1.5, -0.5, 0.0, 0.0]
    np.savez(tmp_path / "neg.npz", policy=neg)
    refused(world, lake / "birl.nc", "--policy", tmp_path / "neg.npz", match="negative entries (first in state 3)")
    rows = np.full((16, 4), 0.3)
    np.savez(tmp_path / "rows.npz", policy=rows)
    refused(world, lake / "birl.nc", "--policy", tmp_path / "rows.npz", match="row 0 sums to 1.2")
    np.savez(tmp_path / "none.npz", other=rows)
    refused(world, lake / "birl.nc", "--policy", tmp_path / "none.npz", match="has no array 'policy'")
    for bad in ("0", "1", "nan", "x"):
        refused(world, lake / "birl.nc", "--alpha", bad, match="alpha must be")
        refused(world, lake / "birl.nc", "--delta", bad, match="delta must be")
    # BIRL's 2 x 60 draws are too few at alpha 0.99, delta 0.01
    refused(world, lake / "birl.nc", "--alpha", "0.99", "--delta", "0.01", match="at least 459 draws")


def test_a_world_without_true_reward_gets_the_bound_and_says_so(lake, capsys, tmp_path, lake_world_args):
    assert main(["-q", "world", *lake_world_args, "--gym-reward", "none", "--out", str(tmp_path / "w.nc")]) == 0
    out = _bound_json(capsys, tmp_path / "w.nc", lake / "birl.nc")
    assert out["true_loss"] is None and out["within_bound"] is None and out["upper"] >= out["var"]
    assert main(["-q", "bound", str(tmp_path / "w.nc"), str(lake / "birl.nc")]) == 0
    assert "true loss: none" in capsys.readouterr().out


def test_same_key_same_bound(lake_world):
    world = lake_world
    draws = np.asarray(jax.random.normal(jax.random.key(0), (80, world.mdp.n_states)))
    pi = np.full((world.mdp.n_states, world.mdp.n_actions), 1.0 / world.mdp.n_actions)
    a = var_bound(policy_losses(world.mdp, draws, pi).loss, 0.9, 0.05)
    b = var_bound(policy_losses(world.mdp, draws, pi).loss, 0.9, 0.05)
    assert a == b


def test_weighted_quantile_is_the_discrete_distributions_quantile():
    from psirl.bounds import weighted_quantile

    losses, weights = np.array([0.3, 0.1, 0.2]), np.array([0.2, 0.5, 0.3])
    # sorted: 0.1 (0.5), 0.2 (0.8 cumulative), 0.3 (1.0)
    assert weighted_quantile(losses, weights, 0.5) == 0.1
    assert weighted_quantile(losses, weights, 0.51) == 0.2
    assert weighted_quantile(losses, weights, 0.95) == 0.3
    # equal weights of repeated values agree with the order statistic of the repeated sample
    rng = np.random.default_rng(3)
    x = rng.normal(size=40)
    for alpha in (0.5, 0.8, 0.95):
        assert weighted_quantile(x, np.ones(40), alpha) == var_bound(x, alpha, 0.5).var


def test_emirl_components_are_bounded_as_weighted_point_masses(lake, lake_world, capsys, tmp_path):
    from psirl.results import load_result

    out = tmp_path / "em.nc"
    assert (
        main(
            [
                "-q",
                "fit",
                "emirl",
                str(lake / "lake.nc"),
                str(lake / "train.nc"),
                "--components",
                "2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    got = _bound_json(capsys, lake / "lake.nc", out)
    comp = load_result(out)["components"]
    rewards, weights = comp["component_reward"].values, comp["weights"].values
    t = dense_transitions(lake_world.mdp)
    gamma = float(lake_world.mdp.discount)
    from psirl.heldout import representative_reward

    pi = _numpy_greedy(t, gamma, representative_reward(load_result(out)).astype(np.float64))
    losses = np.array([_numpy_loss(t, gamma, r.astype(np.float64), pi) for r in rewards])
    order = np.argsort(losses)
    want = losses[order][np.searchsorted(np.cumsum(weights[order]) / weights.sum(), 0.95 - 1e-12)]
    assert got["n_draws"] == 2 and got["var"] == got["upper"] == pytest.approx(want, rel=1e-3, abs=1e-5)
    assert main(["-q", "bound", str(lake / "lake.nc"), str(out)]) == 0
    assert "alpha-weighted point masses" in capsys.readouterr().out
