"""The first-stage check's score: the mixture mean's log-likelihood and gradient norm on all demos."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psirl.analysis.first_stage_check import score
from psirl.analysis.methods import Setting, make_trial
from psirl.irl.maxent import PointFitConfig, fit_maxent
from psirl.likelihood import maxent_log_likelihood


@pytest.mark.filterwarnings("ignore::psirl.irl.maxent.ConvergenceWarning")
def test_score_is_maxent_likelihood_and_its_gradient_norm():
    world, demos = make_trial(jax.random.key(0), Setting(grid_size=5, n_objects=6, n_demos=6, demo_length=4))
    w = np.linspace(-1.0, 1.0, world.features.shape[1])
    found = score(world, demos, w)
    reward = jnp.asarray(world.features) @ jnp.asarray(w, jnp.float32)
    total = float(jnp.sum(maxent_log_likelihood(world.mdp, reward, demos)))
    assert found["log_g_per_demo"] == pytest.approx(total / demos.n_demos, rel=1e-5)
    # at a MaxEnt fit the score's gradient norm is the fit's last recorded one (one step later: near it)
    fit = fit_maxent(jax.random.key(1), world.mdp, world.features, demos, config=PointFitConfig(epochs=50))
    at_fit = score(world, demos, fit.params)["grad_norm_per_step"]
    assert at_fit == pytest.approx(float(fit.grad_norm[-1]), rel=0.2)
