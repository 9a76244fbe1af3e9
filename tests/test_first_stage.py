"""Tests for psirl.irl.first_stage: the first stages a user builds (:func:`numpyro_first_stage`,
:func:`maxent_first_stage`: its :class:`StageData` and cached functions). The ascent over them is tested in
``test_ascent.py``."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from _stages import C_NP, CURVATURE, K_SUB, N_DEMOS, STAGE, D, small_world

import psirl.models.sirl as linear_sirl
from psirl.irl import mcem
from psirl.irl.ascent import Ascent
from psirl.irl.first_stage import StageData, maxent_first_stage, maxent_functions
from psirl.likelihood import DemoCounts


@pytest.fixture(scope="module")
def world_stage():
    world, demos = small_world(0)
    return world, demos, linear_sirl.first_stage(world.mdp, world.features, demos)


def test_numpyro_first_stage_one_step_is_the_analytic_gradient():
    """One ascent step is ``W + lam * grad`` with ``grad = -a (W - c_O)``; log_g is evaluated at W."""
    w = jax.random.normal(jax.random.key(0), (7, D)) * 3.0
    subsets = mcem.draw_subsets(jax.random.key(1), N_DEMOS, 7, K_SUB)
    w_1, log_g, n_bad, _ = Ascent(STAGE, m_steps=1, learning_rate=0.5, gradient_scale="sum")(w, subsets)
    c_o = np.asarray(subsets, np.float64).T @ C_NP / K_SUB
    diff = np.asarray(w, np.float64) - c_o
    np.testing.assert_allclose((np.asarray(w_1) - np.asarray(w)) / 0.5, -CURVATURE * diff, atol=1e-5)
    np.testing.assert_allclose(log_g, -0.5 * CURVATURE * np.sum(diff**2, axis=1), rtol=1e-5)
    assert int(n_bad) == 0
    assert STAGE.n_params == D and STAGE.n_demos == N_DEMOS


def test_maxent_stage_data_and_shared_functions(world_stage):
    """The maxent stage reads a :class:`StageData`; its functions are cached per (model, discount), so the same
    model on another world computes the same functions (one compiled ascent serves both)."""
    world, demos, stage = world_stage
    assert isinstance(stage.data, StageData) and isinstance(stage.data.counts, DemoCounts)
    assert stage.data.features.shape == (world.mdp.n_states, stage.n_params)
    model = linear_sirl.reward_model(stage.n_params)
    assert (stage.gradient, stage.prepare, stage.reward_fn) == maxent_functions(model, 1.0)
    assert maxent_functions(model, 1.0) is maxent_functions(model, 1.0)
    assert stage.signature == ("maxent", model, 1.0)
    other_world, other_demos = small_world(7)
    other = maxent_first_stage(other_world.mdp, other_world.features, other_demos, model)
    assert stage.shares_functions_with(other) and other.gradient is stage.gradient
    discounted = maxent_first_stage(world.mdp, world.features, demos, model, discount=0.9)
    assert not stage.shares_functions_with(discounted)
