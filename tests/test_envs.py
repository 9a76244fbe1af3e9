"""Tests for psirl.envs: grid dynamics, objectworld presets, gridworld."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from psirl.envs import PRESETS, grid_transitions, gridworld, objectworld, objectworld_from_objects
from psirl.mdp import dense_transitions

R2 = np.sqrt(2.0)
RIGHT, UP, LEFT, DOWN, STAY = range(5)

# Hand-built 5x5 layout: A at (0, 0) inner 1 / outer 0, B at (2, 2) inner 1 / outer 1 (no inner colour 0).
LAYOUT = [(0, 0, 1, 0), (2, 2, 1, 1)]


def s(x, y, n=5):
    return x + n * y


# --------------------------------------------------------------------------------------------- dynamics


@pytest.mark.parametrize("preset", ["sirl", "levine"])
def test_rows_sum_to_one(preset):
    world = objectworld(jax.random.key(0), preset=preset, grid_size=6, n_objects=5)
    t = dense_transitions(world.mdp)
    np.testing.assert_allclose(t.sum(axis=2), 1.0, atol=1e-6)
    assert (t >= 0).all()
    _, probs = grid_transitions(6, wind=0.3, wind_mode=PRESETS[preset]["wind_mode"])
    np.testing.assert_allclose(probs.sum(axis=2), 1.0, rtol=0, atol=1e-12)


def test_grid_transitions_successors():
    succ, probs = grid_transitions(3)
    assert succ.shape == probs.shape == (9, 5, 5)
    assert probs.dtype == np.float64
    # from the corner (0, 0): right -> 1, up -> 3, left/down/stay stay in 0, for every action taken
    for a in range(5):
        np.testing.assert_array_equal(succ[0, a], [1, 3, 0, 0, 0])
    # from the edge cell (1, 0): right -> 2, up -> 4, left -> 0, down stays, stay stays
    np.testing.assert_array_equal(succ[1, 0], [2, 4, 0, 1, 1])
    # from the centre (1, 1): all moves succeed
    np.testing.assert_array_equal(succ[4, 0], [5, 7, 3, 1, 4])
    # from the far corner (2, 2): right and up stay
    np.testing.assert_array_equal(succ[8, 0], [8, 8, 7, 5, 8])


# Hand-computed dense rows T[s, a, :] on the 3x3 grid, wind 0.3.
# sirl: intended 0.7 + 0.06, each outcome 0.06; levine: intended 0.7, each other action 0.075.
HAND_ROWS = {
    "sirl": {
        (0, LEFT): {0: 0.76 + 0.06 + 0.06, 1: 0.06, 3: 0.06},
        (0, DOWN): {0: 0.76 + 0.06 + 0.06, 1: 0.06, 3: 0.06},
        (0, RIGHT): {1: 0.76, 3: 0.06, 0: 0.18},
        (1, UP): {4: 0.76, 2: 0.06, 0: 0.06, 1: 0.12},
        (1, DOWN): {1: 0.76 + 0.06, 2: 0.06, 4: 0.06, 0: 0.06},
    },
    "levine": {
        (0, LEFT): {0: 0.7 + 0.075 + 0.075, 1: 0.075, 3: 0.075},
        (0, DOWN): {0: 0.7 + 0.075 + 0.075, 1: 0.075, 3: 0.075},
        (0, RIGHT): {1: 0.7, 3: 0.075, 0: 0.225},
        (1, UP): {4: 0.7, 2: 0.075, 0: 0.075, 1: 0.15},
        (1, DOWN): {1: 0.7 + 0.075, 2: 0.075, 4: 0.075, 0: 0.075},
    },
}


@pytest.mark.parametrize("preset", ["sirl", "levine"])
def test_hand_checked_transitions(preset):
    world = objectworld_from_objects([], preset=preset, grid_size=3)
    t = dense_transitions(world.mdp)
    for (state, action), row in HAND_ROWS[preset].items():
        expected = np.zeros(9)
        for nxt, p in row.items():
            expected[nxt] = p
        msg = f"{preset} s={state} a={action}"
        np.testing.assert_allclose(t[state, action], expected, atol=1e-6, err_msg=msg)
    assert world.settings["wind"] == 0.3
    assert world.settings["wind_mode"] == PRESETS[preset]["wind_mode"]


def test_wind_extremes():
    _, probs = grid_transitions(3, wind=0.0)
    np.testing.assert_array_equal(probs[0], np.eye(5))
    _, probs = grid_transitions(3, wind=1.0)
    np.testing.assert_allclose(probs, 0.2)
    _, probs = grid_transitions(3, wind=1.0, wind_mode="others")
    np.testing.assert_allclose(probs[4], (1 - np.eye(5)) / 4)


# ------------------------------------------------------------------------------------------ objectworld

# Hand-computed rewards on LAYOUT (5x5). sirl: Manhattan <= 3 to A and <= 2 to B.
# levine: Euclidean < 3 to A and < 2 to B.
HAND_REWARDS = {
    "sirl": {(0, 0): -1, (1, 1): 1, (2, 1): 1, (3, 0): -1, (0, 2): 1, (2, 2): 0, (4, 4): 0, (4, 0): 0},
    "levine": {(0, 0): -10, (1, 1): 5, (2, 1): 5, (3, 0): 0, (0, 2): -10, (2, 2): 5, (4, 4): 0, (4, 0): 0},
}


@pytest.mark.parametrize("preset", ["sirl", "levine"])
def test_reward_rule_by_hand(preset):
    world = objectworld_from_objects(LAYOUT, preset=preset, grid_size=5)
    r = np.asarray(world.true_reward)
    assert r.shape == (25,) and r.dtype == np.float32
    for (x, y), expected in HAND_REWARDS[preset].items():
        assert r[s(x, y)] == expected, f"{preset} reward at ({x}, {y})"


def test_reward_without_outer_colour_zero_is_zero():
    world = objectworld_from_objects([(1, 1, 0, 1)], grid_size=4)
    np.testing.assert_array_equal(np.asarray(world.true_reward), 0.0)


@pytest.mark.parametrize("preset", ["sirl", "levine"])
def test_continuous_features_by_hand(preset):
    world = objectworld_from_objects(LAYOUT, preset=preset, grid_size=5)
    f = np.asarray(world.features)
    assert f.shape == (25, 4) and f.dtype == np.float32
    # order inner_0, outer_0, inner_1, outer_1; inner colour 0 is absent -> sqrt(2) * N
    np.testing.assert_allclose(f[s(0, 0)], [5 * R2, 0.0, 0.0, 2 * R2], rtol=1e-6)  # corner on A
    np.testing.assert_allclose(f[s(4, 0)], [5 * R2, 4.0, 2 * R2, 2 * R2], rtol=1e-6)  # corner
    np.testing.assert_allclose(f[s(2, 0)], [5 * R2, 2.0, 2.0, 2.0], rtol=1e-6)  # edge
    np.testing.assert_allclose(f[s(3, 3)], [5 * R2, np.hypot(3, 3), R2, R2], rtol=1e-6)


def test_discrete_features_by_hand():
    sirl = np.asarray(objectworld_from_objects(LAYOUT, grid_size=5, features="discrete").features)
    levine = objectworld_from_objects(LAYOUT, preset="levine", grid_size=5, features="discrete")
    levine = np.asarray(levine.features)
    assert sirl.shape == (25, 4 * 5)  # d = 1..N
    assert levine.shape == (25, 4 * 4)  # d = 1..N-1
    # corner (4, 0): distances [5 sqrt2, 4, 2 sqrt2, 2 sqrt2]; distance-major blocks of 1[dist < d]
    np.testing.assert_array_equal(sirl[s(4, 0)], [0, 0, 0, 0, 0] + [0, 0, 0, 0, 1] + [0, 0, 1, 1, 1] + [0, 0, 1, 1, 1])
    np.testing.assert_array_equal(levine[s(4, 0)], [0, 0, 0, 0] + [0, 0, 0, 0] + [0, 0, 1, 1] + [0, 0, 1, 1])
    # (0, 0) on A: distances [5 sqrt2, 0, 0, 2 sqrt2]
    np.testing.assert_array_equal(sirl[s(0, 0)], [0, 0, 0, 0, 0] + [1, 1, 1, 1, 1] + [1, 1, 1, 1, 1] + [0, 0, 1, 1, 1])
    # edge (2, 0): distances [5 sqrt2, 2, 2, 2]: strict, so d = 2 is not set
    np.testing.assert_array_equal(levine[s(2, 0)], [0, 0, 0, 0] + [0, 0, 1, 1] * 3)


def test_more_colours_feature_shape():
    world = objectworld_from_objects([(0, 0, 2, 0), (1, 1, 0, 1)], grid_size=3, n_colours=3)
    f = np.asarray(world.features)
    assert f.shape == (9, 6)
    # inner colour 1 and outer colour 2 are absent -> sqrt(2) * N
    np.testing.assert_allclose(f[0], [R2, 0.0, 3 * R2, R2, 0.0, 3 * R2], rtol=1e-6)


def test_objects_as_dicts_and_array():
    dicts = [dict(x=0, y=0, inner=1, outer=0), dict(x=2, y=2, inner=1, outer=1)]
    a = objectworld_from_objects(dicts, grid_size=5)
    b = objectworld_from_objects(np.array(LAYOUT), grid_size=5)
    for w in (a, b):
        assert w.objects.dtype == np.int32 and w.objects.shape == (2, 4)
        np.testing.assert_array_equal(w.objects, LAYOUT)
        expected = objectworld_from_objects(LAYOUT, grid_size=5).true_reward
        np.testing.assert_array_equal(w.true_reward, expected)


@pytest.mark.parametrize("preset", ["sirl", "levine"])
def test_same_key_same_world_different_key_different_layout(preset):
    a = objectworld(jax.random.key(3), preset=preset)
    b = objectworld(jax.random.key(3), preset=preset)
    c = objectworld(jax.random.key(4), preset=preset)
    np.testing.assert_array_equal(a.objects, b.objects)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.true_reward, b.true_reward)
    assert a.objects.shape != c.objects.shape or not np.array_equal(a.objects, c.objects)


@pytest.mark.parametrize("seed,n_objects", [(0, 25), (1, 1), (2, 0), (3, 16)])
def test_sirl_places_exactly_n_objects_at_distinct_cells(seed, n_objects):
    n = 4 if n_objects == 16 else 10
    world = objectworld(jax.random.key(seed), grid_size=n, n_objects=n_objects)
    obj = world.objects
    assert obj.shape == (n_objects, 4) and obj.dtype == np.int32
    assert len(np.unique(obj[:, 0] + n * obj[:, 1])) == n_objects
    assert ((obj[:, :2] >= 0) & (obj[:, :2] < n)).all()
    assert ((obj[:, 2:] >= 0) & (obj[:, 2:] < 2)).all()
    assert world.settings["n_objects"] == n_objects


def test_levine_object_density_and_colours():
    counts = [objectworld(jax.random.key(k), preset="levine", n_colours=3).objects for k in range(20)]
    n_total = sum(len(o) for o in counts)
    assert 50 < n_total < 150  # 20 worlds x 100 cells x 0.05 = 100 expected
    colours = np.concatenate(counts)[:, 2:]
    assert set(np.unique(colours)) == {0, 1, 2}


def test_settings_rebuild_world():
    world = objectworld(jax.random.key(7), preset="levine", grid_size=8, features="discrete", wind=0.2)
    st = world.settings
    assert st["preset"] == "levine" and st["grid_size"] == 8 and st["wind"] == 0.2
    assert st["n_objects"] == len(world.objects) and st["n_colours"] == 2 and st["discount"] == 0.9
    rebuilt = objectworld_from_objects(
        st["objects"],
        preset=st["preset"],
        grid_size=st["grid_size"],
        n_colours=st["n_colours"],
        discount=st["discount"],
        features=st["features"],
        wind=st["wind"],
    )
    np.testing.assert_array_equal(rebuilt.features, world.features)
    np.testing.assert_array_equal(rebuilt.true_reward, world.true_reward)
    np.testing.assert_array_equal(rebuilt.mdp.probs, world.mdp.probs)
    np.testing.assert_allclose(np.asarray(world.mdp.init_dist), 1 / 64)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(preset="gpirl"), "valid presets"),
        (dict(n_objects=101), "exceeds"),
        (dict(n_objects=-1), "n_objects"),
        (dict(n_colours=1), "n_colours"),
        (dict(wind=1.5), "wind"),
        (dict(wind=-0.1), "wind"),
        (dict(features="raw"), "features"),
        (dict(grid_size=1), "grid_size"),
        (dict(discount=1.0), "discount"),
    ],
)
def test_objectworld_bad_inputs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        objectworld(jax.random.key(0), **kwargs)


@pytest.mark.parametrize(
    "objects,match",
    [
        ([(5, 0, 0, 0)], "outside"),
        ([(0, -1, 0, 0)], "outside"),
        ([(1, 1, 0, 0), (1, 1, 1, 1)], "duplicate cells"),
        ([(0, 0, 2, 0)], "inner colour 2"),
        ([(0, 0, 0, -1)], "outer colour -1"),
        ([(0, 0, 0)], r"\(x, y, inner, outer\)"),
        ([(0.5, 0, 0, 0)], "integers"),
        ([dict(x=0, y=0, inner=0)], "lacks key"),
    ],
)
def test_objectworld_from_objects_bad_inputs(objects, match):
    with pytest.raises(ValueError, match=match):
        objectworld_from_objects(objects, grid_size=5)


# -------------------------------------------------------------------------------------------- gridworld


def test_gridworld_goal_reward_and_features():
    world = gridworld(4, goal=(3, 1))
    r = np.asarray(world.true_reward)
    assert r.shape == (16,) and r[3 + 4 * 1] == 1 and r.sum() == 1
    assert world.features.shape == (16, 16)
    np.testing.assert_array_equal(world.features, np.eye(16))
    assert world.objects.shape == (0, 4)
    np.testing.assert_allclose(dense_transitions(world.mdp).sum(axis=2), 1.0, atol=1e-6)

    coords = gridworld(3, goal=(0, 0), features="coords").features
    assert coords.shape == (9, 2)
    np.testing.assert_allclose(coords[s(2, 1, n=3)], [1.0, 0.5])


def test_gridworld_user_reward():
    reward = np.arange(9.0)
    world = gridworld(3, reward=reward, wind=0.1, discount=0.5)
    np.testing.assert_array_equal(world.true_reward, reward)
    assert world.mdp.discount == 0.5 and world.settings["wind"] == 0.1


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(), "exactly one"),
        (dict(goal=(0, 0), reward=np.zeros(9)), "exactly one"),
        (dict(goal=(3, 0)), "outside"),
        (dict(reward=np.zeros(8)), "shape"),
        (dict(reward=np.full(9, np.nan)), "NaN"),
        (dict(goal=(0, 0), wind=2.0), "wind"),
        (dict(goal=(0, 0), wind_mode="gusty"), "wind_mode"),
        (dict(goal=(0, 0), features="pixels"), "features"),
    ],
)
def test_gridworld_bad_inputs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gridworld(3, **kwargs)


def test_grid_size_validation():
    with pytest.raises(ValueError, match="grid_size"):
        grid_transitions(1)
    with pytest.raises(ValueError, match="grid_size"):
        gridworld(2.5, goal=(0, 0))
