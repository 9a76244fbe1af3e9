"""Tests for psirl.irl.generative.solution_set (paper Algorithm 2 with design.md section 7's correction).

A candidate joins the solution set only if its EVD is below the threshold AND it is farther than
``min_distance`` from EVERY member already accepted. Checked with a cheap stand-in EVD (the norm of W) on
known mixtures, and with the real EVD (:func:`psirl.metrics.evd_function`) on a small objectworld.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psirl import mixture as gmm
from psirl.envs.objectworld import objectworld
from psirl.irl.generative import SolutionSet, solution_set
from psirl.metrics import evd_function


def norm_evd(w):
    """Stand-in EVD: ``||W||`` (non-negative, cheap, batched)."""
    return jnp.linalg.norm(w, axis=1)


def make_mixture(weights, means, scale: float) -> gmm.GaussianMixture:
    means = jnp.asarray(means, jnp.float32)
    k, d = means.shape
    return gmm.GaussianMixture(
        jnp.asarray(weights, jnp.float32), means, jnp.broadcast_to(scale**2 * jnp.eye(d), (k, d, d))
    )


KNOWN = make_mixture([0.6, 0.4], [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]], 1.0)


def pairwise_min_distance(members: np.ndarray) -> float:
    if len(members) < 2:
        return np.inf
    d = np.linalg.norm(members[:, None, :] - members[None, :, :], axis=-1)
    return float(d[np.triu_indices(len(members), 1)].min())


def check_invariants(result: SolutionSet, *, size, evd_below, min_distance, max_draws, n_params):
    assert result.members.shape == (len(result.evds), n_params)
    assert len(result.members) <= size
    assert np.all(result.evds < evd_below)
    assert pairwise_min_distance(result.members) > min_distance
    assert result.n_drawn <= max_draws
    # every below-threshold candidate that was examined is either rejected for separation or accepted
    assert len(result.members) == result.n_below_threshold - result.n_rejected_separation
    assert 0 <= result.n_rejected_separation <= result.n_below_threshold <= result.n_drawn
    assert result.complete == (len(result.members) == size)


def reference_solution_set(key, mixture, evd_fn, *, size, evd_below, min_distance, max_draws, batch_size):
    """Algorithm 2 written out plainly over the same candidate stream (one key split per batch, batches of
    ``batch_size`` draws truncated to the remaining budget) -- the bookkeeping the library must match."""
    members, evds = [], []
    n_drawn = n_below = n_close = 0
    while len(members) < size and n_drawn < max_draws:
        key, k = jax.random.split(key)
        n = min(batch_size, max_draws - n_drawn)
        candidates = np.asarray(gmm.sample(k, mixture, batch_size))[:n]
        values = np.asarray(evd_fn(jnp.asarray(candidates)))
        n_drawn += n
        for w, e in zip(candidates, values, strict=True):
            if len(members) == size:
                break
            if not e < evd_below:
                continue
            n_below += 1
            if any(np.linalg.norm(w - m) <= min_distance for m in members):
                n_close += 1
                continue
            members.append(w)
            evds.append(e)
    return members, evds, n_drawn, n_below, n_close


@pytest.mark.parametrize("batch_size", [1, 16, 64])
def test_known_mixture_invariants_and_bookkeeping(batch_size):
    kwargs = dict(size=8, evd_below=1.5, min_distance=0.8, max_draws=400, batch_size=batch_size)
    result = solution_set(jax.random.key(0), KNOWN, norm_evd, **kwargs)
    check_invariants(result, size=8, evd_below=1.5, min_distance=0.8, max_draws=400, n_params=KNOWN.n_features)
    assert result.complete  # the ball ||W|| < 1.5 holds 8 points 0.8 apart easily
    np.testing.assert_allclose(result.evds, np.linalg.norm(result.members, axis=1), rtol=1e-6)
    members, evds, n_drawn, n_below, n_close = reference_solution_set(jax.random.key(0), KNOWN, norm_evd, **kwargs)
    np.testing.assert_array_equal(result.members, np.stack(members))
    np.testing.assert_allclose(result.evds, evds, rtol=1e-6)
    assert (result.n_drawn, result.n_below_threshold, result.n_rejected_separation) == (n_drawn, n_below, n_close)
    # draws come in whole batches: the last batch's unexamined candidates still count as drawn
    assert result.n_drawn % batch_size == 0
    assert result.n_rejected_separation > 0  # the separation test was exercised


def test_budget_runs_out_with_impossible_threshold():
    # ||W|| < 1e-6 has probability ~1e-19 in 3 dimensions: nothing is ever accepted
    result = solution_set(
        jax.random.key(1), KNOWN, norm_evd, size=3, evd_below=1e-6, min_distance=0.1, max_draws=300, batch_size=128
    )
    assert not result.complete
    assert result.members.shape == (0, 3) and result.evds.shape == (0,)
    assert result.n_drawn == 300  # 128 + 128 + 44: the last batch is cut to the budget
    assert result.n_below_threshold == 0 and result.n_rejected_separation == 0


def test_budget_runs_out_with_too_many_members():
    # a tiny ball cannot hold 50 points 0.5 apart: the budget ends the search, flagged incomplete
    result = solution_set(
        jax.random.key(2), KNOWN, norm_evd, size=50, evd_below=1.0, min_distance=0.5, max_draws=500, batch_size=100
    )
    check_invariants(result, size=50, evd_below=1.0, min_distance=0.5, max_draws=500, n_params=3)
    assert not result.complete and result.n_drawn == 500
    assert 0 < len(result.members) < 50


def test_separation_is_checked_against_every_member():
    """Point-like components A = (0, 0), B = (10, 0), C = (10.5, 0): B and C are both far from A but 0.5
    from each other. Once A and then B are members, C (far from the first member, close to the second)
    must be rejected, so the set never exceeds 2 members; a test against only the first member would
    accept A, B and C."""
    a, b, c = [0.0, 0.0], [10.0, 0.0], [10.5, 0.0]
    mixture = make_mixture([0.9, 0.05, 0.05], [a, b, c], 1e-3)
    result = solution_set(
        jax.random.key(3),
        mixture,
        lambda w: jnp.zeros(w.shape[0]),  # every candidate passes the EVD test
        size=3,
        evd_below=1.0,
        min_distance=1.0,
        max_draws=2000,
        batch_size=64,
    )
    members = result.members
    assert np.linalg.norm(members[0] - a) < 0.01  # A came first (weight 0.9): the case the bug would miss
    assert len(members) == 2 and not result.complete
    near_b = np.linalg.norm(members[1] - b) < 0.01
    near_c = np.linalg.norm(members[1] - c) < 0.01
    assert near_b or near_c
    assert result.n_drawn == 2000 and result.n_below_threshold == 2000
    assert result.n_rejected_separation == 2000 - 2
    check_invariants(result, size=3, evd_below=1.0, min_distance=1.0, max_draws=2000, n_params=2)


def test_zero_min_distance_accepts_distinct_draws():
    result = solution_set(
        jax.random.key(4), KNOWN, norm_evd, size=10, evd_below=np.inf, min_distance=0.0, max_draws=10, batch_size=4
    )
    assert result.complete and len(result.members) == 10 and result.n_drawn == 10
    assert result.n_below_threshold == 10 and result.n_rejected_separation == 0


def test_nan_evd_never_accepted():
    def evd_fn(w):
        return jnp.where(w[:, 0] > 0, jnp.nan, 0.1)

    result = solution_set(
        jax.random.key(5), KNOWN, evd_fn, size=5, evd_below=1.0, min_distance=0.1, max_draws=200, batch_size=50
    )
    assert result.complete
    assert np.all(result.members[:, 0] <= 0)
    np.testing.assert_allclose(result.evds, 0.1, rtol=1e-6)


def test_deterministic_for_a_fixed_key():
    kwargs = dict(size=6, evd_below=2.0, min_distance=0.7, max_draws=300, batch_size=32)
    r1 = solution_set(jax.random.key(7), KNOWN, norm_evd, **kwargs)
    r2 = solution_set(jax.random.key(7), KNOWN, norm_evd, **kwargs)
    np.testing.assert_array_equal(r1.members, r2.members)
    np.testing.assert_array_equal(r1.evds, r2.evds)
    assert r1[2:] == r2[2:]
    r3 = solution_set(jax.random.key(8), KNOWN, norm_evd, **kwargs)
    assert not np.array_equal(r1.members, r3.members)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(size=0),
        dict(max_draws=0),
        dict(batch_size=0),
        dict(evd_below=0.0),
        dict(evd_below=-1.0),
        dict(evd_below=float("nan")),
        dict(min_distance=-0.1),
    ],
)
def test_bad_arguments(kwargs):
    base = dict(size=3, evd_below=1.0, min_distance=0.1, max_draws=100, batch_size=10)
    base.update(kwargs)
    with pytest.raises(ValueError):
        solution_set(jax.random.key(0), KNOWN, norm_evd, **base)


# ------------------------------------------------------------------------------------ real EVD


@pytest.fixture(scope="module")
def small_world():
    world = objectworld(jax.random.key(11), grid_size=6, n_objects=8)
    evd = evd_function(world.mdp, world.true_reward)
    features = world.features

    def evd_of_w(w):
        return evd(features @ jnp.asarray(w).T).mean  # r[S, B] = phi W

    return world, evd_of_w


def test_real_evd_on_small_objectworld(small_world):
    world, evd_of_w = small_world
    n_params = world.features.shape[1]
    # a hand-made two-component mixture over the 4 linear weights
    key_means = jax.random.key(12)
    means = 1.5 * jax.random.normal(key_means, (2, n_params))
    mixture = make_mixture([0.5, 0.5], means, 0.7)
    # a threshold at the median EVD of the distribution: about half the candidates pass
    probe = gmm.sample(jax.random.key(13), mixture, 256)
    threshold = float(np.median(np.asarray(evd_of_w(probe))))
    assert threshold > 0
    kwargs = dict(size=10, evd_below=threshold, min_distance=0.5, max_draws=1024, batch_size=128)
    result = solution_set(jax.random.key(14), mixture, evd_of_w, **kwargs)
    check_invariants(result, size=10, evd_below=threshold, min_distance=0.5, max_draws=1024, n_params=n_params)
    assert result.complete
    # the reported EVDs are those of the members (recomputed in one batch)
    np.testing.assert_allclose(result.evds, np.asarray(evd_of_w(result.members)), atol=1e-5)
    assert np.all(np.asarray(evd_of_w(result.members)) < threshold + 1e-5)
    again = solution_set(jax.random.key(14), mixture, evd_of_w, **kwargs)
    np.testing.assert_array_equal(result.members, again.members)
