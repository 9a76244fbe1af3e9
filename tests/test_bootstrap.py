"""The bootstrap of a point fit (psirl.irl.bootstrap, psirl fit maxent|deepmaxent --bootstrap B): each batched
refit equals the point fit on the resampled demos written out, and the result reads as a distribution."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from psirl.cli import main
from psirl.demos import expert_policy, sample_demos
from psirl.envs.objectworld import objectworld
from psirl.irl.bootstrap import bootstrap_counts, bootstrap_point, check_n_boot
from psirl.irl.maxent import PointFitConfig, deep_maxent_model, fit_point, maxent_model
from psirl.mdp import make_demos


@pytest.fixture(scope="module")
def problem():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=4)
    policy = expert_policy(world.mdp, world.true_reward, "optimal")
    demos = sample_demos(jax.random.key(1), world.mdp, policy, n=6, length=5)
    return world, demos


def test_counts_are_resamples_with_replacement():
    a = bootstrap_counts(jax.random.key(3), 7, 50)
    assert a.shape == (7, 50) and np.all(a.sum(axis=0) == 7) and a.min() >= 0
    np.testing.assert_array_equal(a, bootstrap_counts(jax.random.key(3), 7, 50))
    assert not np.array_equal(a, bootstrap_counts(jax.random.key(4), 7, 50))
    # each demo is drawn with probability 1/n per pick: mean copies 1
    assert abs(bootstrap_counts(jax.random.key(5), 7, 4000).mean() - 1.0) < 0.05
    for bad in (1, 0, -3, 2.5, 10**6):
        with pytest.raises(ValueError, match="bootstrap must be an integer"):
            check_n_boot(bad)


@pytest.mark.parametrize("deep", [False, True])
def test_each_refit_is_the_point_fit_on_its_resample(problem, deep):
    world, demos = problem
    config = PointFitConfig(epochs=150, stop_at_grad_tol=deep)  # both stopping rules
    model = deep_maxent_model(world.features, config, hidden=(4,)) if deep else maxent_model(world.features, config)
    key = jax.random.key(9)
    boot = bootstrap_point(
        jax.random.key(2), world.mdp, world.features, demos, model, config=config, n_boot=3, init_key=key
    )
    states, actions = np.asarray(demos.states), np.asarray(demos.actions)
    for b in range(3):
        index = np.repeat(np.arange(demos.n_demos), boot.counts[:, b])  # the resample, written out
        resampled = make_demos(states[index], actions[index])
        ref = fit_point(key, world.mdp, world.features, resampled, model, config=config)
        # up to a constant: the maxent likelihood ignores a shift of the reward, and Adam's normalised steps
        # turn the round-off difference of weighted counts and written-out copies into a drift along it
        got, want = boot.reward[b], np.asarray(ref.reward)
        np.testing.assert_allclose(got - got.mean(), want - want.mean(), rtol=1e-3, atol=1e-3 * np.ptp(want))


def test_bootstrap_result_through_the_command_line(problem, tmp_path, capsys):
    import json

    from psirl.io import save_demos, save_world
    from psirl.results import headline_reward, load_result, reward_draws_array

    world, demos = problem
    save_world(world, tmp_path / "w.nc")
    save_demos(demos, tmp_path / "d.nc")
    fit = ["-q", "fit", "maxent", str(tmp_path / "w.nc"), str(tmp_path / "d.nc"), "--epochs", "300"]
    assert main([*fit, "--out", str(tmp_path / "m.nc")]) == 0
    assert main([*fit, "--bootstrap", "60", "--out", str(tmp_path / "b.nc")]) == 0
    point, boot = load_result(tmp_path / "m.nc"), load_result(tmp_path / "b.nc")
    assert reward_draws_array(boot).shape == (1, 60, world.mdp.n_states)
    assert boot["bootstrap"].attrs["n_boot"] == 60 and boot["log_likelihood"]["demos"].shape == (1, 60, 6)
    # the headline is the point fit's, bit for bit
    np.testing.assert_array_equal(headline_reward(boot)[0], reward_draws_array(point)[0, 0])
    capsys.readouterr()
    for path in ("m.nc", "b.nc"):
        assert main(["-q", "evaluate", str(tmp_path / "w.nc"), str(tmp_path / path), "--json"]) == 0
    a, b = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert a["evd_mean"] == b["evd_mean"]
    # a bootstrapped point method has draws to bound; the plain one is refused
    assert main(["-q", "bound", str(tmp_path / "w.nc"), str(tmp_path / "b.nc"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_draws"] == 60 and out["upper"] >= out["var"] >= 0
    assert main(["-q", "bound", str(tmp_path / "w.nc"), str(tmp_path / "m.nc")]) != 0
    assert "no reward draws" in capsys.readouterr().err
    assert main([*fit, "--bootstrap", "1", "--out", str(tmp_path / "x.nc")]) == 2
    assert not (tmp_path / "x.nc").exists()
