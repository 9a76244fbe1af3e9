"""Tests for psirl.irl.sirl_io's MCEM checkpoints: an interrupted run resumed from its checkpoint equals the
uninterrupted run; a checkpoint of another run (world, demos, seed, model, config) is refused, naming what
differs; a raised max_iterations extends a run; two runs cannot share one checkpoint. (The SIRL result
DataTree is tested in test_sirl.py, beside the fit it converts.)"""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest
import xarray as xr

import psirl.models.dsirl as deep_sirl
import psirl.models.sirl as linear_sirl
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.irl import sirl
from psirl.irl.sirl_io import checkpoint_lock, load_checkpoint

CONFIG = sirl.SIRLConfig(max_iterations=2, n_max=40)


@pytest.fixture(scope="module")
def problem():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    return world, demos


def _fit(world, demos, *, seed=7, config=CONFIG, module=linear_sirl, progress=False, **kwargs):
    return module.fit(
        jax.random.key(seed), world.mdp, world.features, demos, config=config, progress=progress, **kwargs
    )


@pytest.fixture()
def checkpoint(problem, tmp_path):
    world, demos = problem
    path = tmp_path / "ck.nc"
    _fit(world, demos, checkpoint=path)
    return path


def test_checkpoint_of_another_world_is_refused(problem, checkpoint):
    _, demos = problem
    other = objectworld(jax.random.key(3), grid_size=5, n_objects=6)  # same shapes, other arrays
    with pytest.raises(ValueError, match=r"belongs to another run: its .*world.* differ"):
        _fit(other, demos, checkpoint=checkpoint)


def test_checkpoint_of_other_demos_is_refused(problem, checkpoint):
    world, demos = problem
    other = sample_demos(jax.random.key(9), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    assert not np.array_equal(np.asarray(other.states), np.asarray(demos.states))
    with pytest.raises(ValueError, match=r"its .*demos.* differ") as err:
        _fit(world, other, checkpoint=checkpoint)
    assert "world" not in str(err.value).split("its ")[1].split(" differ")[0]


def test_checkpoint_of_another_seed_is_refused(problem, checkpoint):
    world, demos = problem
    with pytest.raises(ValueError, match=r"its seed differs from"):
        _fit(world, demos, seed=8, checkpoint=checkpoint)


def test_checkpoint_of_another_model_is_refused(problem, checkpoint):
    world, demos = problem
    dsirl_config = sirl.SIRLConfig(max_iterations=2, n_max=40)  # the same config: only the model differs
    with pytest.raises(ValueError, match=r"its .*model.* differ"):
        _fit(world, demos, module=deep_sirl, config=dsirl_config, checkpoint=checkpoint)


def test_checkpoint_with_another_config_names_the_key(problem, checkpoint):
    world, demos = problem
    with pytest.raises(ValueError, match=r"different config: eps \(checkpoint 0.95, this run 0.5\)"):
        _fit(world, demos, config=sirl.SIRLConfig(max_iterations=2, n_max=40, eps=0.5), checkpoint=checkpoint)


def test_extending_max_iterations_resumes_and_equals_the_longer_run(problem, checkpoint):
    world, demos = problem
    longer = sirl.SIRLConfig(max_iterations=4, n_max=40)
    resumed = _fit(world, demos, config=longer, checkpoint=checkpoint)
    fresh = _fit(world, demos, config=longer)
    assert resumed.state.iteration == fresh.state.iteration == 4
    for a, b in zip(resumed.mixture, fresh.mixture, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(resumed.draws), np.asarray(fresh.draws))
    np.testing.assert_array_equal(resumed.history["relative_change"], fresh.history["relative_change"])


def test_extension_notice_is_printed(problem, checkpoint, capsys):
    world, demos = problem
    _fit(world, demos, config=sirl.SIRLConfig(max_iterations=3, n_max=40), checkpoint=checkpoint, progress=True)
    assert "max_iterations changed from 2 to 3: run extended" in capsys.readouterr().err


def test_lowering_max_iterations_below_the_checkpoint_is_refused(problem, checkpoint):
    world, demos = problem
    with pytest.raises(ValueError, match="past this run's max_iterations 1"):
        _fit(world, demos, config=sirl.SIRLConfig(max_iterations=1, n_max=40), checkpoint=checkpoint)


def test_checkpoint_without_fingerprint_is_refused(problem, checkpoint):
    world, demos = problem
    with xr.open_dataset(checkpoint, engine="h5netcdf") as ds:
        ds = ds.load()
    del ds.attrs["fingerprint"]
    ds.to_netcdf(checkpoint, engine="h5netcdf")
    with pytest.raises(ValueError, match="no run fingerprint"):
        _fit(world, demos, checkpoint=checkpoint)


def test_directory_as_checkpoint_is_a_clear_error(problem, tmp_path):
    world, demos = problem
    with pytest.raises(IsADirectoryError, match="is a directory"):
        _fit(world, demos, checkpoint=tmp_path)
    with pytest.raises(IsADirectoryError, match="is a directory"):
        load_checkpoint(tmp_path)


def test_two_runs_cannot_share_one_checkpoint(problem, tmp_path):
    world, demos = problem
    path = tmp_path / "shared.nc"
    with checkpoint_lock(path):  # another run holds it (flock: per open file, so this process counts)
        with pytest.raises(
            ValueError, match=rf"checkpoint {path} is in use by another running fit \(pid {os.getpid()}"
        ):
            _fit(world, demos, checkpoint=path)
        assert not path.exists()
    _fit(world, demos, checkpoint=path)  # released: the run goes ahead, and leaves no lock file behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.nc"]


# -------------------------------------------------------------------------------------- resume


class _Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def problem_6x6():
    world = objectworld(jax.random.key(0), grid_size=6, n_objects=8)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=8, length=4)
    return world, demos


def test_resume_gives_the_uninterrupted_result(problem_6x6, tmp_path):
    world, demos = problem_6x6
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


def test_checkpoint_with_another_config_is_refused(problem_6x6, tmp_path):
    world, demos = problem_6x6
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
