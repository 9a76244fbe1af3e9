"""MCEM checkpoints: an interrupted run resumed from its checkpoint equals the uninterrupted run."""

import numpy as np
import pytest

import psirl.models.sirl as linear_sirl
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.io import load_checkpoint
from psirl.irl import sirl


class _Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def problem():
    import jax

    world = objectworld(jax.random.key(0), grid_size=6, n_objects=8)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=8, length=4)
    return world, demos


def test_resume_gives_the_uninterrupted_result(problem, tmp_path):
    import jax

    world, demos = problem
    config = sirl.SIRLConfig(max_iterations=5, n_max=80)

    def fit(**kwargs):
        return linear_sirl.fit(jax.random.key(7), world.mdp, world.features, demos, config=config, **kwargs)

    full = fit()
    path = tmp_path / "run.ckpt.nc"

    def stop_at_3(state, info):
        if state.iteration == 3:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        fit(checkpoint=path, callback=stop_at_3)
    state, rows, saved = load_checkpoint(path)
    assert state.iteration == 3 and len(rows) == 3 and saved["max_iterations"] == 5
    resumed = fit(checkpoint=path)
    assert resumed.state.iteration == 5
    np.testing.assert_array_equal(np.asarray(resumed.mixture.means), np.asarray(full.mixture.means))
    np.testing.assert_array_equal(np.asarray(resumed.mixture.covariances), np.asarray(full.mixture.covariances))
    np.testing.assert_array_equal(np.asarray(resumed.draws), np.asarray(full.draws))
    for name in ("n_samples", "relative_change", "mean_log_likelihood", "stable_count"):
        np.testing.assert_array_equal(resumed.history[name], full.history[name])


def test_checkpoint_with_another_config_is_refused(problem, tmp_path):
    import jax

    world, demos = problem
    path = tmp_path / "run.ckpt.nc"
    linear_sirl.fit(
        jax.random.key(7), world.mdp, world.features, demos, config=sirl.SIRLConfig(max_iterations=1), checkpoint=path
    )
    with pytest.raises(ValueError, match="different config"):
        linear_sirl.fit(
            jax.random.key(7),
            world.mdp,
            world.features,
            demos,
            config=sirl.SIRLConfig(max_iterations=2, eps=0.5),
            checkpoint=path,
        )


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.nc"
    path.write_bytes(b"not netcdf at all")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        load_checkpoint(path)
