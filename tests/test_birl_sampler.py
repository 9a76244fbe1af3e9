"""Tests for :class:`psirl.irl.birl.BIRLSampler`: one compiled MCMC program reused across ``fit_birl`` calls.

(a) Fits through one sampler on two *different* worlds of the same shapes give exactly the draws of fresh
    fits (a new sampler each) with the same keys, for NUTS and PolicyWalk and the chain methods mapped,
    sequential and vectorized.
(b) The second fit compiles nothing: XLA backend compilations are counted with a ``jax.monitoring`` listener
    on ``/jax/core/compile/backend_compile_duration``; the first fit's count is > 0, the second's is 0.
(c) A sampler refuses (``ValueError``) a model or config it was not built for, and a fit of other shapes or
    another discount.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools

import jax
import numpy as np
import pytest

from psirl.demos import optimal_policy, sample_demos
from psirl.envs import gridworld
from psirl.irl import birl
from psirl.irl.birl_io import birl_datatree
from psirl.models import birl as model_birl

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def counting_compilations():
    """Count XLA backend compilations inside the block: yields a list whose length is the count."""
    events: list[float] = []

    def listener(name, duration, **_):
        if name == COMPILE_EVENT:
            events.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def _problem(goal, seed, *, n_demos=6, length=4, discount=0.5):
    world = gridworld(3, goal=goal, features="coords", discount=discount)
    policy = optimal_policy(world.mdp, world.true_reward)
    return world, sample_demos(jax.random.key(seed), world.mdp, policy, n=n_demos, length=length)


@pytest.fixture(scope="module")
def worlds():
    """Two 3x3 gridworlds of the same shapes with different goals (so different rewards and demos)."""
    return _problem((2, 2), 1), _problem((0, 0), 2)


CASES = {
    "nuts-mapped": dict(inference="nuts", chain_method="mapped"),
    "policywalk-sequential": dict(inference="policywalk", chain_method="sequential", step_size=0.8),
    "policywalk-vectorized": dict(inference="policywalk", chain_method="vectorized", step_size=0.8),
}


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def reused(request, worlds):
    """Fits through one sampler on both worlds (compilations counted per fit) and fresh fits of each."""
    config = birl.BIRLConfig(num_chains=2, num_warmup=30, num_samples=30, **CASES[request.param])
    sampler = birl.BIRLSampler(model_birl.model, config)
    fits, counts = [], []
    for i, (world, demos) in enumerate(worlds):
        with counting_compilations() as events:
            fits.append(birl.fit_birl(jax.random.key(10 + i), world.mdp, world.features, demos, sampler=sampler))
        counts.append(len(events))
    fresh = [
        birl.fit_birl(jax.random.key(10 + i), w.mdp, w.features, d, model=model_birl.model, config=config)
        for i, (w, d) in enumerate(worlds)
    ]
    return config, sampler, fits, counts, fresh


def test_reused_sampler_gives_the_draws_of_fresh_fits(reused):
    config, _, fits, _, fresh = reused
    for fit, new in zip(fits, fresh, strict=True):
        assert fit.W.shape == (2, 30, 2) and np.all(np.isfinite(fit.W))
        np.testing.assert_array_equal(fit.W, new.W)
        assert fit.config == new.config == dict(fit.config, chain_method=config.chain_method)
    # the two worlds are different problems: their draws differ (the program's inputs really changed)
    assert not np.array_equal(fits[0].W, fits[1].W)


def test_second_fit_compiles_nothing(reused):
    _, _, fits, counts, _ = reused
    assert counts[0] > 0  # the listener sees compilations at all
    assert counts[1] == 0
    assert fits[1].wall_time < fits[0].wall_time


def test_each_result_keeps_its_own_draws(reused, worlds):
    """A later fit through the sampler does not overwrite an earlier result's MCMC object."""
    _, _, fits, _, _ = reused
    for fit, (world, demos) in zip(fits, worlds, strict=True):
        np.testing.assert_array_equal(np.asarray(fit.mcmc.get_samples(group_by_chain=True)["W"]), fit.W)
        tree = birl_datatree(fit, demos, world.features)
        np.testing.assert_array_equal(tree["posterior"]["W"].values, fit.W)
        assert tree["log_likelihood"]["demos"].shape == (2, 30, demos.states.shape[0])


def test_sampler_refuses_what_it_was_not_built_for(reused, worlds):
    config, sampler, _, _, _ = reused
    world, demos = worlds[0]
    key = jax.random.key(0)

    def other_model(*args, **kwargs):
        return model_birl.model(*args, **kwargs)

    with pytest.raises(ValueError, match="built for model"):
        birl.fit_birl(key, world.mdp, world.features, demos, model=other_model, sampler=sampler)
    with pytest.raises(ValueError, match=r"another BIRLConfig: num_warmup=31 \(sampler: 30\)"):
        other = dataclasses.replace(config, num_warmup=31)
        birl.fit_birl(key, world.mdp, world.features, demos, config=other, sampler=sampler)
    # the same model and config, given explicitly, are accepted by the check
    sampler.check(model_birl.model, config)
    longer = _problem((2, 2), 3, length=5)  # demo length 5 instead of 4
    with pytest.raises(ValueError, match="compiled for .* build a sampler for these shapes"):
        birl.fit_birl(key, longer[0].mdp, longer[0].features, longer[1], sampler=sampler)
    bigger = gridworld(4, goal=(3, 3), features="coords", discount=0.5)  # 16 states instead of 9
    more = sample_demos(key, bigger.mdp, optimal_policy(bigger.mdp, bigger.true_reward), n=6, length=4)
    with pytest.raises(ValueError, match="compiled for"):
        birl.fit_birl(key, bigger.mdp, bigger.features, more, sampler=sampler)
    other_gamma = _problem((2, 2), 1, discount=0.8)  # same shapes, but another discount (K = 62 backups, not 20)
    with pytest.raises(ValueError, match=r"discount 0.5 \(K = 20 .* discount 0.8 \(K = 62"):
        birl.fit_birl(key, other_gamma[0].mdp, other_gamma[0].features, other_gamma[1], sampler=sampler)


def test_sampler_arguments():
    with pytest.raises(TypeError, match="config must be a BIRLConfig"):
        birl.BIRLSampler(model_birl.model, {"sampler": "nuts"})
    with pytest.raises(TypeError, match="model must be callable"):
        birl.BIRLSampler(None)
    with pytest.raises(TypeError, match="needs a model"):
        birl.fit_birl(jax.random.key(0), None, None, None)
    with pytest.raises(TypeError, match="sampler must be a BIRLSampler"):
        birl.fit_birl(jax.random.key(0), None, None, None, sampler=object())
    assert birl.BIRLSampler(functools.partial(model_birl.model)).signature is None


def test_progress_lines_say_whether_the_program_compiles(worlds, capsys):
    config = birl.BIRLConfig(num_chains=2, num_warmup=5, num_samples=5, inference="policywalk", step_size=0.8)
    sampler = birl.BIRLSampler(model_birl.model, config)
    quiet = []
    for progress in (True, True, False):
        (world, demos) = worlds[len(quiet) % 2]
        quiet.append(
            birl.fit_birl(jax.random.key(0), world.mdp, world.features, demos, sampler=sampler, progress=progress)
        )
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("[birl] policywalk: 2 chain(s) x (5 warm-up + 5) steps") and "compiling" in err[0]
    assert err[1:3] == [line for line in err[1:3] if line.startswith("[birl] chain ")]  # mapped: a line per chain
    assert [e.startswith("[birl] chain ") for e in err].count(True) == 4  # two progress fits x two chains
    assert any("compiled program reused" in e for e in err[4:])
    assert err[-1].startswith("[birl] sampled 2 chain(s) in")
    assert len(err) == 8  # the third fit (progress=False) printed nothing
    np.testing.assert_array_equal(quiet[0].W, quiet[2].W)  # progress does not change the draws (same world, key)
