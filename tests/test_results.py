"""Tests for psirl.results: a result file is checked as a whole at load; non-finite headline parameters are named."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.irl.maxent import PointFitConfig, fit_maxent
from psirl.irl.point_io import point_fit_datatree
from psirl.results import load_result, nonfinite_parameters, save_result


@pytest.fixture(scope="module")
def problem():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    return world, demos


def test_result_labelled_with_another_method_is_refused(problem, tmp_path):
    world, demos = problem
    result = fit_maxent(jax.random.key(0), world.mdp, world.features, demos, config=PointFitConfig(epochs=2))
    tree = point_fit_datatree(result, demos)
    tree.attrs["method"] = "sirl"
    path = tmp_path / "labelled.nc"
    save_result(tree, path)
    with pytest.raises(ValueError, match=r"method is 'sirl' but the file has no mixture, mcem group"):
        load_result(path)


def test_nonfinite_parameters_names_the_variables(problem):
    world, demos = problem
    result = fit_maxent(jax.random.key(0), world.mdp, world.features, demos, config=PointFitConfig(epochs=2))
    tree = point_fit_datatree(result, demos)
    assert nonfinite_parameters(tree) is None
    tree["posterior"]["W"] = tree["posterior"]["W"].copy(data=np.full((1, 1, 4), np.nan))
    assert nonfinite_parameters(tree) == "posterior/W: 4 of 4 values"
