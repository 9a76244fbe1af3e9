"""One compilation per run: MCEM's fixed-capacity iterations and the reuse of a compiled first stage across
worlds by the driver (``sirl.fit(..., ascent=)``, :func:`psirl.irl.ascent.share_ascent`).

Compilations are counted by JAX's own trace events (``_stages.traces``). The first stage's own sharing and
block tests are in test_first_stage.py; the draws' block structure in test_mcem.py.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from _stages import ascent_inputs, small_world, trace_count

import psirl.models.sirl as linear_sirl
from psirl.irl import sirl
from psirl.irl.ascent import Ascent

CONFIG = sirl.SIRLConfig(n0=100, n_max=640, max_iterations=5, m_steps=3, eps_mcem=1e-12)


def test_mcem_iterations_after_the_first_trace_nothing():
    """N_t grows 100 -> 640 over the run (256 to 768 rows in whole blocks), but every iteration's arrays have
    the run's capacity: after the first iteration nothing is traced (draws, ascent, bookkeeping and EM reuse
    their compilations)."""
    world, demos = small_world(0)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    counts = []

    def record(state, info):
        counts.append(trace_count())

    sirl.fit(jax.random.key(0), stage, config=CONFIG, progress=False, callback=record)
    assert len(counts) == 5
    assert counts[1:] == [counts[0]] * 4, f"traces after each iteration: {counts}"


def test_fit_with_a_shared_ascent_matches_a_fresh_fit():
    (world_a, demos_a), (world_b, demos_b) = small_world(0), small_world(7)
    stage_a = linear_sirl.first_stage(world_a.mdp, world_a.features, demos_a)
    stage_b = linear_sirl.first_stage(world_b.mdp, world_b.features, demos_b)
    config = dataclasses.replace(CONFIG, max_iterations=2)
    fresh = sirl.fit(jax.random.key(3), stage_b, config=config, progress=False)
    ascent = Ascent(stage_a, m_steps=config.m_steps, learning_rate=config.learning_rate)
    shared = sirl.fit(jax.random.key(3), stage_b, config=config, progress=False, ascent=ascent)
    ascent(*ascent_inputs(stage_a, 32))  # the caller's Ascent still serves its own stage after the fit
    wrong = dataclasses.replace(config, m_steps=4)
    with pytest.raises(ValueError, match="m_steps"):
        sirl.fit(jax.random.key(3), stage_b, config=wrong, progress=False, ascent=ascent)
    for a, b in zip(fresh.mixture, shared.mixture, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fresh.draws, shared.draws)
