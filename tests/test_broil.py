"""BROIL (psirl.broil, psirl policy): the LP against brute force over policies on a 3-state MDP, its CVaR against
the Rockafellar-Uryasev formula, the lam = 1 end against the mean reward's optimal policy, the frontier's
monotonicity, and the command line."""

from __future__ import annotations

import itertools
import json

import jax.numpy as jnp
import numpy as np
import pytest

from psirl.broil import broil_policy, cvar, demo_occupancy, occupancy_of_policy
from psirl.cli import main
from psirl.mdp import from_dense, make_demos


def _mdp(seed: int = 0, n_states: int = 3, n_actions: int = 2):
    rng = np.random.default_rng(seed)
    t = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    return t, from_dense(t, 0.9, dtype=jnp.float64)


def _numpy_occupancy(t: np.ndarray, gamma: float, pi: np.ndarray) -> np.ndarray:
    """u[s, a] = d[s] pi[s, a], d = (I - gamma P_pi^T)^-1 p0, p0 uniform."""
    p_pi = np.einsum("sa,sat->st", pi, t)
    d = np.linalg.solve(np.eye(len(p_pi)) - gamma * p_pi.T, np.full(len(p_pi), 1.0 / len(p_pi)))
    return d[:, None] * pi


def _ru_cvar(x: np.ndarray, alpha: float) -> float:
    """max_sigma sigma - mean((sigma - x)_+) / (1 - alpha): piecewise linear and concave, so a sample attains it."""
    return max(s - np.mean(np.maximum(s - x, 0.0)) / (1 - alpha) for s in x)


def test_cvar_matches_rockafellar_uryasev():
    rng = np.random.default_rng(1)
    for n, alpha in ((20, 0.95), (37, 0.9), (100, 0.5), (7, 0.8)):
        x = rng.normal(size=n)
        assert cvar(x, alpha) == pytest.approx(_ru_cvar(x, alpha), rel=1e-12, abs=1e-12)


def test_occupancy_of_a_policy_matches_a_dense_solve(x64):
    t, mdp = _mdp(2, 4, 3)
    pi = np.random.default_rng(3).dirichlet(np.ones(3), size=4)
    np.testing.assert_allclose(occupancy_of_policy(mdp, pi), _numpy_occupancy(t, 0.9, pi), rtol=1e-10)
    assert occupancy_of_policy(mdp, pi).sum() == pytest.approx(1 / (1 - 0.9))


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.9, 1.0])
def test_lp_equals_brute_force_over_policies(x64, lam):
    t, mdp = _mdp(0)
    draws = np.random.default_rng(4).normal(size=(20, 3))
    alpha = 0.9
    res = broil_policy(mdp, draws, lam=lam, alpha=alpha)

    def objective(pi):
        psi = draws @ _numpy_occupancy(t, 0.9, pi).sum(axis=1)
        return lam * psi.mean() + (1 - lam) * _ru_cvar(psi, alpha)

    deterministic = max(objective(np.eye(2)[list(a)]) for a in itertools.product(range(2), repeat=3))
    grid = np.linspace(0, 1, 21)
    stochastic = max(objective(np.stack([[p, 1 - p] for p in ps])) for ps in itertools.product(grid, repeat=3))
    assert res.objective >= max(deterministic, stochastic) - 1e-8
    assert res.objective - stochastic <= 2e-3 * np.abs(draws).max()
    # the solution's own policy gives its objective (the LP's occupancy is the policy's)
    assert objective(res.policy) == pytest.approx(res.objective, rel=1e-6, abs=1e-9)
    if lam == 1.0:  # the mean reward's optimal value
        assert res.objective == pytest.approx(deterministic, rel=1e-9)


def test_frontier_is_monotone_in_lam():
    _, mdp = _mdp(5, 6, 3)
    draws = np.random.default_rng(6).normal(size=(50, 6)) + np.linspace(-1, 1, 6)
    out = [broil_policy(mdp, draws, lam=lam, alpha=0.95) for lam in (1.0, 0.9, 0.5, 0.2, 0.0)]
    returns, tails = [r.expected_return for r in out], [r.cvar for r in out]
    assert all(a >= b - 1e-6 for a, b in zip(returns, returns[1:], strict=False))
    assert all(a <= b + 1e-6 for a, b in zip(tails, tails[1:], strict=False))
    assert tails[-1] > tails[0] + 1e-3  # robustness buys something on this problem (else the test is empty)


def test_regret_uses_the_demos_occupancy(x64):
    t, mdp = _mdp(7)
    demos = make_demos(np.array([[0, 1, 2], [2, 2, 1]]), np.array([[1, 0, 1], [0, 0, 1]]))
    u_e = demo_occupancy(demos, 3, 2, 0.9)
    want = np.zeros((3, 2))
    for s, a in zip(np.asarray(demos.states), np.asarray(demos.actions), strict=True):
        for k in range(3):
            want[s[k], a[k]] += 0.9**k / 2
    np.testing.assert_allclose(u_e, want)
    draws = np.random.default_rng(8).normal(size=(30, 3))
    plain = broil_policy(mdp, draws, lam=0.0, alpha=0.9)
    regret = broil_policy(mdp, draws, lam=0.0, alpha=0.9, regret_occupancy=u_e)
    psi = draws @ regret.occupancy.sum(axis=1) - draws @ u_e.sum(axis=1)
    assert regret.cvar == pytest.approx(cvar(psi, 0.9), rel=1e-9)
    assert plain.cvar == pytest.approx(cvar(draws @ plain.occupancy.sum(axis=1), 0.9), rel=1e-9)


def test_policy_command_writes_what_bound_reads(lake, capsys, tmp_path):
    world, birl = lake / "lake.nc", lake / "birl.nc"
    outs = {}
    for name, extra in (("mean", ["--objective", "mean"]), ("broil", ["--lam", "0"]), ("regret", ["--regret"])):
        out = tmp_path / f"{name}.npz"
        assert main(["-q", "policy", str(world), str(birl), *extra, "--json", "--out", str(out)]) == 0
        outs[name] = json.loads(capsys.readouterr().out)
        with np.load(out, allow_pickle=False) as data:
            pi = data["policy"]
            assert pi.shape == (16, 4) and np.allclose(pi.sum(axis=1), 1) and pi.min() >= 0
            assert float(data["cvar"]) == pytest.approx(outs[name]["cvar"])
        assert main(["-q", "bound", str(world), str(birl), "--policy", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["n_draws"] == 120
    assert outs["broil"]["cvar"] >= outs["mean"]["cvar"] - 1e-6
    # --max-draws: evenly spaced draws, said on stderr
    assert (
        main(["-q", "policy", str(world), str(birl), "--max-draws", "30", "--json", "--out", str(tmp_path / "s.npz")])
        == 0
    )
    captured = capsys.readouterr()
    assert json.loads(captured.out)["n_draws"] == 30 and "uses 30 of the result's 120 draws" in captured.err
    assert outs["mean"]["expected_return"] >= outs["broil"]["expected_return"] - 1e-6


def test_policy_command_refuses_bad_input_and_writes_nothing(lake, capsys, tmp_path):
    world, birl = str(lake / "lake.nc"), str(lake / "birl.nc")
    out = tmp_path / "p.npz"
    for argv, match in (
        ([birl, "--lam", "1.5"], "lam must be in [0, 1]"),
        ([birl, "--lam", "nan"], "lam must be in [0, 1]"),
        ([birl, "--alpha", "1"], "alpha must be in (0, 1)"),
        ([str(lake / "maxent.nc")], "no reward draws"),
    ):
        assert main(["-q", "policy", world, *argv, "--out", str(out)]) != 0
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err
        assert not out.exists()
    assert main(["-q", "policy", world, birl, "--out", str(tmp_path / "p.txt")]) != 0
    assert "must be an .npz file" in capsys.readouterr().err
