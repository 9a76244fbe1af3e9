"""Tests for psirl.diagnostics, psirl.plots and ``psirl diagnose``.

Each diagnostic must fire on a planted problem of its kind and stay quiet on a healthy result; the trees
are built directly with xarray in the psirl.results layouts (MCMC / BIRL, SIRL, MaxEnt), plus two real small
fits. Energy distances are checked against scipy (1-D) and hand-computed values (multi-D).
"""

from __future__ import annotations

import json

import jax
import matplotlib
import numpy as np
import pytest
import scipy.stats
import xarray as xr

matplotlib.use("Agg")

from psirl import (
    checks,  # noqa: E402
    plots,  # noqa: E402
    results,  # noqa: E402
)
from psirl import diagnostics as dg  # noqa: E402
from psirl.cli import main  # noqa: E402
from psirl.io import save_world  # noqa: E402
from psirl.irl.point_io import point_fit_datatree  # noqa: E402
from psirl.irl.sirl_io import sirl_datatree  # noqa: E402
from psirl.mixture import EMPTY_COMPONENT_THRESHOLD  # noqa: E402
from psirl.results import save_result  # noqa: E402

N_STATES, N_WEIGHTS = 25, 3
FEATURES = np.random.default_rng(99).normal(size=(N_STATES, N_WEIGHTS))


def codes(tree) -> set[str]:
    return {w.code for w in checks.check(tree)}


def root(method: str, config: dict | None = None, **extra) -> xr.Dataset:
    return xr.Dataset(attrs={"kind": "psirl.result", "method": method, "config": json.dumps(config or {}), **extra})


# ----------------------------------------------------------------------------------------- MCMC trees


def mcmc_tree(w: np.ndarray, *, diverging=None, method: str = "birl") -> xr.DataTree:
    """A BIRL-like result: ``W[chain, draw, weight]``, ``reward = features @ W``, ``sample_stats``."""
    n_chains, n_draws, _ = w.shape
    if diverging is None:
        diverging = np.zeros((n_chains, n_draws), bool)
    posterior = xr.Dataset(
        {
            "W": (("chain", "draw", "weight"), w),
            "reward": (("chain", "draw", "state"), np.einsum("cdw,sw->cds", w, FEATURES)),
        }
    )
    stats = xr.Dataset({"diverging": (("chain", "draw"), diverging), "lp": (("chain", "draw"), -np.ones(w.shape[:2]))})
    return xr.DataTree.from_dict({"/": root(method), "posterior": posterior, "sample_stats": stats})


def iid_draws(n_chains=4, n_draws=1000, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n_chains, n_draws, N_WEIGHTS))


def test_healthy_mcmc_has_no_warnings():
    tree = mcmc_tree(iid_draws())
    assert results.is_mcmc(tree)
    assert checks.check(tree) == []


def test_stuck_chain_is_flagged():
    w = iid_draws()
    w[0] = w[0, 0]  # chain 0 never leaves its start value
    found = codes(mcmc_tree(w))
    assert "rhat" in found
    assert found & {"ess_bulk", "ess_tail"}
    assert "few_chains" not in found and "divergences" not in found


def test_all_chains_constant_rhat_undefined_is_flagged():
    # every chain constant: R-hat is 0/0 = NaN (ArviZ then reports ESS = number of draws, so only R-hat fires)
    w = np.broadcast_to(np.arange(N_WEIGHTS, dtype=float), (4, 200, N_WEIGHTS)).copy()
    found = checks.check(mcmc_tree(w))
    assert [x.code for x in found] == ["rhat"] and "undefined" in found[0].message


def test_two_chains_flagged_fewer_chains_only():
    found = checks.check(mcmc_tree(iid_draws(n_chains=2)))
    assert [w.code for w in found] == ["few_chains"]
    assert found[0].threshold == checks.MIN_CHAINS


def test_one_chain_skips_rhat_but_checks_ess():
    found = codes(mcmc_tree(iid_draws(n_chains=1, n_draws=50)))
    assert found == {"few_chains", "ess_bulk", "ess_tail"}  # 50 draws < 100 per chain; R-hat undefined


def test_divergences_are_flagged():
    diverging = np.zeros((4, 1000), bool)
    diverging[2, 17] = True
    found = checks.check(mcmc_tree(iid_draws(), diverging=diverging))
    assert [w.code for w in found] == ["divergences"]
    assert "1 divergent" in found[0].message


def test_mcmc_detected_by_method_without_diverging():
    tree = mcmc_tree(iid_draws(n_chains=2))
    del tree["sample_stats"]["diverging"]
    assert results.is_mcmc(tree) and codes(tree) == {"few_chains"}
    tree.attrs["method"] = "sirl"  # i.i.d. draws of a fitted distribution: no MCMC checks
    assert not results.is_mcmc(tree) and checks.check(tree) == []


def test_from_dict_layout_with_arviz_dims():
    """``arviz.from_dict`` / ``from_numpyro`` name the weight dim ``W_dim_0`` and add coords."""
    from arviz_base import from_dict

    w = iid_draws()
    tree = from_dict({"posterior": {"W": w}, "sample_stats": {"diverging": np.zeros((4, 1000), bool)}})
    tree.attrs["method"] = "birl"
    assert results.weight_draws(tree).shape == (4, 1000, N_WEIGHTS)
    assert checks.check(tree) == []
    np.testing.assert_allclose(checks.summary(tree)["mean"].to_numpy(), w.mean(axis=(0, 1)))


def test_summary_columns_and_values():
    w = iid_draws()
    table = checks.summary(mcmc_tree(w))
    assert list(table.index) == ["W[0]", "W[1]", "W[2]"]
    for column in ("mean", "sd", "ess_bulk", "ess_tail", "r_hat"):
        assert column in table.columns
    assert any(c.endswith("_lb") for c in table.columns) and any(c.endswith("_ub") for c in table.columns)
    np.testing.assert_allclose(table["mean"].to_numpy(), w.mean(axis=(0, 1)), rtol=1e-12)
    np.testing.assert_allclose(table["sd"].to_numpy(), w.reshape(-1, N_WEIGHTS).std(axis=0, ddof=0), rtol=1e-3)
    assert np.all(table["r_hat"].to_numpy() < checks.RHAT_MAX)


# ----------------------------------------------------------------------------------------- SIRL trees


def sirl_tree(
    *,
    weights=(0.5, 0.3, 0.2),
    covariances=None,
    converged=1,
    n_empty=(0, 0),
    n_nonfinite=(0, 0),
    em_converged=(1, 1),
    reg_covar=1e-6,
) -> xr.DataTree:
    """A SIRL-like result (psirl.irl.sirl_io.sirl_datatree layout), healthy by default."""
    rng = np.random.default_rng(1)
    weights = np.asarray(weights, float)
    k = len(weights)
    means = rng.normal(size=(k, N_WEIGHTS))
    if covariances is None:
        covariances = np.stack([np.diag([0.5, 1.0, 2.0])] * k)
    draws = rng.normal(size=(1, 500, N_WEIGHTS))
    n_iter = len(n_empty)
    mcem = xr.Dataset(
        {
            "n_samples": (("iteration",), 10 * 2 ** np.arange(n_iter)),
            "relative_change": (("iteration",), np.geomspace(1.0, 0.05, n_iter)),
            "mean_log_likelihood": (("iteration",), np.linspace(-9, -7, n_iter)),
            "em_iterations": (("iteration",), np.full(n_iter, 12)),
            "em_converged": (("iteration",), np.asarray(em_converged, int)),
            "n_empty": (("iteration",), np.asarray(n_empty)),
            "n_nonfinite": (("iteration",), np.asarray(n_nonfinite)),
            "wall_time": (("iteration",), np.full(n_iter, 0.1)),
            "evd_mixture_mean": (("iteration",), np.linspace(2.0, 0.5, n_iter)),
            "stable_count": (("iteration",), np.zeros(n_iter, int)),
        },
        attrs={"converged": int(converged), "n_iterations": n_iter},
    )
    mixture = xr.Dataset(
        {
            "weights": (("component",), weights),
            "means": (("component", "weight"), means),
            "covariances": (("component", "weight", "weight_bis"), np.asarray(covariances, float)),
            "mean_W": (("weight",), weights @ means),
            "mean_reward": (("state",), FEATURES @ (weights @ means)),
            "component_reward": (("component", "state"), means @ FEATURES.T),
        }
    )
    posterior = xr.Dataset(
        {
            "W": (("chain", "draw", "weight"), draws),
            "reward": (("chain", "draw", "state"), np.einsum("cdw,sw->cds", draws, FEATURES)),
        }
    )
    config = {"eps_mcem": 1e-2, "n_consecutive": 3, "reg_covar": reg_covar, "max_em_iter": 1000, "em_tol": 1e-6}
    return xr.DataTree.from_dict(
        {
            "/": root("sirl", config, converged=int(converged)),
            "posterior": posterior,
            "sample_stats": xr.Dataset({"lp": (("chain", "draw"), np.zeros((1, 500)))}),
            "mixture": mixture,
            "mcem": mcem,
        }
    )


def test_healthy_sirl_has_no_warnings():
    tree = sirl_tree()
    assert not results.is_mcmc(tree)
    assert checks.check(tree) == []


def test_mcem_not_converged():
    found = checks.check(sirl_tree(converged=0))
    assert [w.code for w in found] == ["mcem_not_converged"]
    assert found[0].threshold == 1e-2


def test_tiny_weight_is_empty_and_collapsed():
    found = codes(sirl_tree(weights=(0.6, 0.4 - 1e-10, 1e-10)))
    assert found == {"empty_component", "collapsed_component"}


def test_small_weight_collapsed_but_not_empty():
    # alpha * N_last = 5e-4 * 20 = 0.01 effective samples >= EMPTY_COMPONENT_THRESHOLD, weight < 1e-3
    assert 5e-4 * 20 >= EMPTY_COMPONENT_THRESHOLD
    assert codes(sirl_tree(weights=(0.6, 0.4 - 5e-4, 5e-4))) == {"collapsed_component"}


def test_n_empty_in_last_iteration_is_flagged():
    assert codes(sirl_tree(n_empty=(0, 1))) == {"empty_component"}
    assert checks.check(sirl_tree(n_empty=(1, 0))) == []  # only the final mixture matters


def rotated_cov(eigenvalues) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(5).normal(size=(N_WEIGHTS, N_WEIGHTS)))
    return q @ np.diag(eigenvalues) @ q.T


def test_near_singular_covariance():
    cov = np.stack([np.eye(N_WEIGHTS), rotated_cov([1e4, 1.0, 1e-4]), np.eye(N_WEIGHTS)])  # cond 1e8
    found = checks.check(sirl_tree(covariances=cov))
    assert [w.code for w in found] == ["near_singular_covariance"]
    assert "component(s) [1]" in found[0].message


def test_collapsed_covariance_eigenvalue():
    cov = np.stack([np.eye(N_WEIGHTS), np.eye(N_WEIGHTS), rotated_cov([1.0, 1.0, 3e-6])])  # < 10 * 1e-6
    found = checks.check(sirl_tree(covariances=cov))
    assert [w.code for w in found] == ["collapsed_component"]
    assert "component(s) [2]" in found[0].message
    assert checks.check(sirl_tree(covariances=cov, reg_covar=1e-7)) == []  # the floor follows reg_covar


def test_not_positive_definite_covariance():
    cov = np.stack([np.eye(N_WEIGHTS), np.diag([1.0, 1.0, -0.1]), np.eye(N_WEIGHTS)])
    found = checks.check(sirl_tree(covariances=cov))
    assert {"collapsed_component", "near_singular_covariance"} == {w.code for w in found}
    assert "not positive definite" in next(w.message for w in found if w.code == "near_singular_covariance")


def test_nonfinite_samples_and_values():
    assert codes(sirl_tree(n_nonfinite=(3, 0))) == {"nonfinite_samples"}
    tree = sirl_tree()
    tree["posterior"]["W"][0, 4, 1] = np.nan
    found = checks.check(tree)
    assert [w.code for w in found] == ["nonfinite_values"] and "posterior/W (1 of" in found[0].message


def test_em_not_converged_in_last_iteration():
    assert codes(sirl_tree(em_converged=(1, 0))) == {"em_not_converged"}


# --------------------------------------------------------------------------------------- MaxEnt trees


def maxent_tree(converged: int, epochs: int = 20) -> xr.DataTree:
    w = np.array([0.5, -1.0, 2.0])
    optimization = xr.Dataset(
        {
            "log_likelihood": (("epoch",), np.linspace(-20, -10, epochs)),
            "grad_norm": (("epoch",), np.geomspace(1.0, 1e-4 if converged else 1e-2, epochs)),
        },
        attrs={"converged": converged, "wall_time": 0.1},
    )
    posterior = xr.Dataset(
        {
            "W": (("chain", "draw", "weight"), w[None, None]),
            "reward": (("chain", "draw", "state"), (FEATURES @ w)[None, None]),
        }
    )
    return xr.DataTree.from_dict(
        {
            "/": root("maxent", {"grad_tol": 1e-3, "epochs": epochs}),
            "posterior": posterior,
            "optimization": optimization,
        }
    )


def test_maxent_optimizer_warning():
    assert checks.check(maxent_tree(converged=1)) == []
    found = checks.check(maxent_tree(converged=0))
    assert [w.code for w in found] == ["optimizer_not_converged"] and found[0].threshold == 1e-3


def test_point_fit_summary_has_undefined_spread():
    table = checks.summary(maxent_tree(1))
    np.testing.assert_allclose(table["mean"].to_numpy(), [0.5, -1.0, 2.0])
    assert table[["sd", "ess_bulk", "ess_tail", "r_hat"]].isna().all().all()


@pytest.mark.parametrize(
    "make", [lambda: maxent_tree(0), lambda: mcmc_tree(iid_draws(n_chains=2)), lambda: sirl_tree(converged=0)]
)
def test_diagnose_is_strict_json(make):
    report = dg.diagnose(make())
    text = json.dumps(report, allow_nan=False)
    back = json.loads(text)
    assert set(back) == {"method", "summary", "warnings"}
    assert set(back["summary"]) == {"W[0]", "W[1]", "W[2]"}
    for entry in back["summary"].values():
        assert {"mean", "sd", "ess_bulk", "ess_tail", "r_hat"} <= set(entry)
    for warning in back["warnings"]:
        assert set(warning) == {"code", "message", "threshold"}
    assert back["warnings"]


def test_diagnose_point_fit_nan_becomes_none():
    report = dg.diagnose(maxent_tree(1))
    assert report["method"] == "maxent" and report["warnings"] == []
    assert report["summary"]["W[2]"]["mean"] == 2.0 and report["summary"]["W[2]"]["sd"] is None


# ---------------------------------------------------------------------------------------- real fits


@pytest.fixture(scope="module")
def small_world():
    from psirl.demos import optimal_policy, sample_demos
    from psirl.envs import objectworld

    k_world, k_demos = jax.random.split(jax.random.key(0))
    world = objectworld(k_world, grid_size=5, n_objects=6, n_colours=2)
    demos = sample_demos(k_demos, world.mdp, optimal_policy(world.mdp, world.true_reward), n=20, length=5)
    return world, demos


@pytest.fixture(scope="module")
def maxent_fit(small_world):
    from psirl.irl.maxent import fit_maxent

    world, demos = small_world
    result = fit_maxent(jax.random.key(1), world.mdp, world.features, demos)
    return result, point_fit_datatree(result, demos, seed=1)


@pytest.fixture(scope="module")
def sirl_fit(small_world):
    import psirl.models.sirl as model
    from psirl.irl.sirl import SIRLConfig

    world, demos = small_world
    config = SIRLConfig(n0=32, growth=1, n_max=32, max_iterations=2, n_draws=200)
    result = model.fit(jax.random.key(2), world.mdp, world.features, demos, config=config)
    stage = model.first_stage(world.mdp, world.features, demos)
    return result, sirl_datatree(result, stage, demos, seed=2)


def test_real_maxent_fit(maxent_fit, tmp_path):
    result, tree = maxent_fit
    expected = set() if result.converged else {"optimizer_not_converged"}
    assert codes(tree) == expected
    json.dumps(dg.diagnose(tree), allow_nan=False)


def test_real_sirl_fit(sirl_fit):
    result, tree = sirl_fit
    found = codes(tree)
    assert not result.converged and "mcem_not_converged" in found  # 2 iterations < 3 stable in a row
    # what else may legitimately fire on such a short, small run
    assert found <= {"mcem_not_converged", "em_not_converged", "empty_component", "collapsed_component"}
    report = dg.diagnose(tree)
    assert report["method"] == "sirl" and len(report["summary"]) == tree["posterior"].sizes["weight"]
    json.dumps(report, allow_nan=False)


# ------------------------------------------------------------------------------------------ energy


def test_energy_distance_matches_scipy_1d():
    rng = np.random.default_rng(3)
    for n, m, shift in [(50, 70, 0.0), (200, 30, 0.7), (1, 1, 2.0), (13, 400, -1.5)]:
        x, y = rng.normal(size=n), rng.normal(shift, 1.5, size=m)
        assert dg.energy_distance(x, y) == pytest.approx(scipy.stats.energy_distance(x, y), rel=1e-9, abs=1e-12)


def test_energy_distance_hand_values_multid():
    # one point each: sqrt(2 |a - b|)
    assert dg.energy_distance([[0.0, 0.0]], [[3.0, 4.0]]) == pytest.approx(np.sqrt(10.0))
    # {(0,0), (1,0)} vs {(0,0)}: 2 * 1/2 - (0 + 1 + 1 + 0)/4 - 0 = 1/2
    assert dg.energy_distance([[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0]]) == pytest.approx(np.sqrt(0.5))
    # {(0,0,0), (0,0,2)} vs {(1,0,0)}: 2 * (1 + sqrt 5)/2 - (2 + 2)/4 = sqrt(5)
    assert dg.energy_distance([[0, 0, 0], [0, 0, 2]], [[1, 0, 0]]) == pytest.approx(np.sqrt(np.sqrt(5.0)))


def test_energy_distance_rotation_invariant_equals_1d():
    """1-D samples placed on a line in 4-D (any direction, any offset) keep their 1-D energy distance."""
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=40), rng.normal(0.5, 1.0, size=60)
    direction = rng.normal(size=4)
    direction /= np.linalg.norm(direction)
    offset = rng.normal(size=4)
    embed = lambda v: offset + v[:, None] * direction  # noqa: E731
    assert dg.energy_distance(embed(x), embed(y)) == pytest.approx(scipy.stats.energy_distance(x, y), rel=1e-7)


def test_energy_distance_zero_identical_positive_shifted():
    x = np.random.default_rng(6).normal(size=(300, 5))
    assert dg.energy_distance(x, x) == 0.0
    assert dg.energy_distance(x, x[::-1]) == pytest.approx(0.0, abs=1e-6)  # same set, other order
    distances = [dg.energy_distance(x, x + s) for s in (0.1, 0.5, 2.0)]
    assert 0 < distances[0] < distances[1] < distances[2]
    assert dg.energy_distance(x, x + 0.5) == pytest.approx(dg.energy_distance(x + 0.5, x))


def test_energy_distance_rejects_bad_shapes():
    with pytest.raises(ValueError, match="same d"):
        dg.energy_distance(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="at least one"):
        dg.energy_distance(np.zeros((0, 2)), np.zeros((3, 2)))


def test_compare_distributions():
    key = jax.random.key(0)
    a = mcmc_tree(iid_draws(n_chains=2, n_draws=150, seed=1))
    same = dg.compare_distributions(a, a, key=key, n=None)
    assert same["energy_W"] == 0.0 and same["energy_reward"] == 0.0 and same["mean_reward_l2"] == 0.0
    b = mcmc_tree(iid_draws(n_chains=2, n_draws=150, seed=2) + np.array([1.0, 0.0, 0.0]))
    diff = dg.compare_distributions(a, b, key=key, n=None)
    wa, wb = results.weight_draws(a).reshape(-1, 3), results.weight_draws(b).reshape(-1, 3)
    assert diff["energy_W"] == pytest.approx(dg.energy_distance(wa, wb))
    ra, rb = results.reward_draws_array(a).reshape(-1, N_STATES), results.reward_draws_array(b).reshape(-1, N_STATES)
    assert diff["energy_reward"] == pytest.approx(dg.energy_distance(ra, rb))
    assert diff["mean_reward_l2"] == pytest.approx(np.linalg.norm(ra.mean(0) - rb.mean(0)))
    assert diff["energy_W"] > 0.3 and diff["n_a"] == diff["n_b"] == 300
    # subsampled: deterministic given the key, at most n draws
    sub = dg.compare_distributions(a, b, key=key, n=100)
    assert sub == dg.compare_distributions(a, b, key=key, n=100) and sub["n_a"] == 100
    assert sub["energy_W"] == pytest.approx(diff["energy_W"], rel=0.5)
    # SIRL mixture vs a point fit: same weight space; a 4-weight result has no W comparison
    assert dg.compare_distributions(sirl_tree(), maxent_tree(1), key=key)["energy_W"] > 0
    w4 = np.random.default_rng(0).normal(size=(1, 10, 4))
    other = xr.DataTree.from_dict(
        {
            "posterior": xr.Dataset(
                {
                    "W": (("chain", "draw", "weight"), w4),
                    "reward": (("chain", "draw", "state"), np.zeros((1, 10, N_STATES))),
                }
            )
        }
    )
    mixed = dg.compare_distributions(a, other, key=key)
    assert mixed["energy_W"] is None and mixed["energy_reward"] > 0
    with pytest.raises(ValueError, match="not the same world"):
        dg.compare_distributions(a, _with_states(other, 16), key=key)


def _with_states(tree, n_states):
    post = tree["posterior"].to_dataset().drop_vars("reward")
    post["reward"] = (("chain", "draw", "state"), np.zeros((1, 10, n_states)))
    return xr.DataTree.from_dict({"posterior": post})


# -------------------------------------------------------------------------------------------- plots


def test_reward_heat_map_cells():
    reward = np.zeros(25)
    reward[3 + 5 * 1] = 1.0  # the state at x=3, y=1
    fig = plots.plot_reward(reward, grid_size=5)
    image = fig.axes[0].images[0]
    data = np.asarray(image.get_array())
    assert data.shape == (5, 5)
    assert np.unravel_index(np.argmax(data), data.shape) == (1, 3)  # row y=1, column x=3
    assert image.origin == "lower"
    assert len(fig.axes) == 2  # the map and its colourbar


def test_reward_heat_map_with_true_reward():
    reward, true = np.arange(16.0), np.zeros(16)
    true[2 + 4 * 3] = 5.0
    fig = plots.plot_reward(reward, true_reward=true)
    maps = [ax for ax in fig.axes if ax.images]
    assert len(maps) == 2 and maps[1].get_title() == "true reward"
    np.testing.assert_array_equal(np.asarray(maps[0].images[0].get_array()), np.arange(16.0).reshape(4, 4))
    assert np.asarray(maps[1].images[0].get_array())[3, 2] == 5.0
    with pytest.raises(ValueError, match="grid"):
        plots.plot_reward(np.zeros(10))


def assert_png(path):
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_functions_write_png(tmp_path):
    diverging = np.zeros((4, 200), bool)
    diverging[1, 5] = True
    birl = mcmc_tree(iid_draws(n_draws=200), diverging=diverging)
    sirl = sirl_tree(converged=0)
    figures = {
        "trace.png": lambda p: plots.plot_trace(birl, p),
        "mcem.png": lambda p: plots.plot_mcem(sirl, p),
        "mixture.png": lambda p: plots.plot_mixture(sirl, p),
        "optimization.png": lambda p: plots.plot_optimization(maxent_tree(0), p),
        "reward.png": lambda p: plots.plot_reward(np.arange(25.0), p),
    }
    for name, draw in figures.items():
        fig = draw(tmp_path / name)
        assert isinstance(fig, matplotlib.figure.Figure)
        assert_png(tmp_path / name)
    mcem_axes = plots.plot_mcem(sirl).axes
    assert mcem_axes[0].get_yscale() == "log"
    assert any(np.allclose(line.get_ydata(), 1e-2) for line in mcem_axes[0].lines)  # the eps_mcem line
    with pytest.raises(ValueError, match="more than one draw"):
        plots.plot_trace(maxent_tree(1))


def test_write_plots_per_method(tmp_path):
    names = lambda paths: sorted(p.name for p in paths)  # noqa: E731
    assert names(plots.write_plots(mcmc_tree(iid_draws(n_draws=100)), tmp_path / "b")) == ["reward.png", "trace.png"]
    assert names(plots.write_plots(sirl_tree(), tmp_path / "s")) == ["mcem.png", "mixture.png", "reward.png"]
    assert names(plots.write_plots(maxent_tree(1), tmp_path / "m")) == ["optimization.png", "reward.png"]
    for path in (tmp_path / "s").iterdir():
        assert_png(path)


# ---------------------------------------------------------------------------------------------- CLI


def test_cli_diagnose(maxent_fit, small_world, tmp_path, capsys):
    world, _ = small_world
    result, tree = maxent_fit
    save_result(tree, tmp_path / "maxent.nc")
    save_world(world, tmp_path / "world.nc")

    assert main(["diagnose", str(tmp_path / "maxent.nc"), "--json"]) == 0
    out, _ = capsys.readouterr()
    assert out.count("\n") == 1
    report = json.loads(out, parse_constant=lambda token: pytest.fail(f"invalid JSON token {token}"))
    assert set(report) == {"method", "summary", "warnings"} and report["method"] == "maxent"
    assert len(report["summary"]) == world.features.shape[1]
    assert [w["code"] for w in report["warnings"]] == ([] if result.converged else ["optimizer_not_converged"])

    figures = tmp_path / "figures"
    args = ["diagnose", str(tmp_path / "maxent.nc"), "--plots", str(figures), "--world", str(tmp_path / "world.nc")]
    assert main(args) == 0
    out, _ = capsys.readouterr()
    assert out.startswith("method: maxent") and "ess_bulk" in out and "warnings:" in out
    assert sorted(p.name for p in figures.iterdir()) == ["optimization.png", "reward.png"]
    for path in figures.iterdir():
        assert_png(path)


def test_cli_diagnose_sirl_and_missing_file(sirl_fit, tmp_path, capsys):
    _, tree = sirl_fit
    save_result(tree, tmp_path / "sirl.nc")
    assert main(["diagnose", str(tmp_path / "sirl.nc")]) == 0
    out, _ = capsys.readouterr()
    assert "[mcem_not_converged]" in out
    assert main(["diagnose", str(tmp_path / "nope.nc")]) == 1
    _, err = capsys.readouterr()
    assert err.startswith("psirl: error:")


def test_thresholds_are_the_documented_values():
    assert (checks.RHAT_MAX, checks.ESS_MIN_PER_CHAIN, checks.MIN_CHAINS, checks.MAX_DIVERGENCES) == (1.01, 100, 4, 0)
    assert checks.Finding._fields == ("code", "message", "threshold")
