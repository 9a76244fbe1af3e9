"""Worlds with several intents, demos from several experts, responsibilities and the multiple-intention metrics.

References: hand-derived responsibilities on a two-state MDP; the planning core's EVD called directly for the
matched-EVD cost; scikit-learn's ``adjusted_rand_score`` / ``normalized_mutual_info_score`` (skipped without it);
digests of the one-intent files recorded before intents existed (the default path must not change a bit).
"""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest
import xarray as xr

from psirl.cli import main
from psirl.demos import intent_policies, sample_intent_demos
from psirl.envs import gridworld, objectworld
from psirl.envs.objectworld import rule_reward, true_reward
from psirl.files import digest
from psirl.intents import MIN_POLICY_GAP, check_intent_weights, n_intents, policy_gaps, require_intents, with_intents
from psirl.io import load_demo_intents, load_world, save_world
from psirl.mdp import from_dense, make_demos
from psirl.metrics import (
    adjusted_rand_index,
    clustering_agreement,
    evd,
    matched_evd,
    normalized_mutual_information,
)
from psirl.mixture import GaussianMixture
from psirl.responsibilities import (
    component_draws,
    mixture_responsibilities,
    point_responsibilities,
    responsibilities,
)


@pytest.fixture(scope="module")
def world2():
    """A 6x6 objectworld with two rule intents (the preset's and another with a different optimal policy)."""
    return with_intents(jax.random.key(9), objectworld(jax.random.key(0), grid_size=6, n_objects=8), 2)


# ------------------------------------------------------------------------------------------- one intent


#: Digests of the files of ``psirl world --grid-size 6 --n-objects 8 --seed 3`` and two ``psirl demos`` runs,
#: recorded with psirl before intents were added (arrays, variable names and attrs but psirl_version and paths).
ONE_INTENT_DIGESTS = {
    "w": "6ac150e1b65e0e9ff52169f50a2f4cde941064d0f53b8cbb7dd7b877e62404d7",
    "d": "0567d97292104d689e7615ec4863087f56bcb81d34ed8cc1908e571942e08429",
    "b": "755710f9d782709cdbff58645440c0c680b967634eaa9746043aa987e5279ed3",
}


#: Demos files gained ``terminated[demo]`` (docs/design.md section 14, episodes that end): sampled demos record
#: all zeros. The digests above are of the files without it; the test checks that it is the only change.
NEW_DEMO_VARIABLES = ("terminated",)


def _file_digest(path) -> str:
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    for name in NEW_DEMO_VARIABLES:
        if name in ds.data_vars:
            assert ds.attrs.get("kind") == "psirl.demos" and not ds[name].values.any()  # sampled: none ended
            ds = ds.drop_vars(name)
    attrs = {k: v for k, v in ds.attrs.items() if k not in ("psirl_version", "world_file")}
    arrays = {k: ds[k].values for k in sorted(ds.data_vars)}
    return digest(
        {"vars": sorted(ds.data_vars), "arrays": arrays, "attrs": json.dumps(attrs, sort_keys=True, default=str)}
    )


def test_one_intent_files_unchanged(tmp_path):
    assert main(["world", "--grid-size", "6", "--n-objects", "8", "--seed", "3", "--out", str(tmp_path / "w.nc")]) == 0
    demos = ["demos", str(tmp_path / "w.nc")]
    assert main([*demos, "--n", "7", "--length", "4", "--seed", "2", "--out", str(tmp_path / "d.nc")]) == 0
    boltzmann = ["--n", "5", "--length", "3", "--expert", "boltzmann", "--seed", "4"]
    assert main([*demos, *boltzmann, "--out", str(tmp_path / "b.nc")]) == 0
    assert {name: _file_digest(tmp_path / f"{name}.nc") for name in ONE_INTENT_DIGESTS} == ONE_INTENT_DIGESTS
    assert load_world(tmp_path / "w.nc").true_rewards is None
    assert load_demo_intents(tmp_path / "d.nc") is None
    # negative control: the digest sees a one-ulp change of one array entry
    with xr.open_dataset(tmp_path / "w.nc", engine="h5netcdf") as ds:
        ds = ds.load()
    ds["features"].values[0, 0] = np.nextafter(ds["features"].values[0, 0], np.float32(np.inf))
    ds.to_netcdf(tmp_path / "w2.nc", engine="h5netcdf")
    assert _file_digest(tmp_path / "w2.nc") != ONE_INTENT_DIGESTS["w"]


def test_one_rule_intent_is_the_world_itself():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    assert with_intents(jax.random.key(1), world, 1) is world
    assert n_intents(world) == 1 and world.true_rewards is None
    assert np.array_equal(rule_reward(world.objects, 5), true_reward(world.objects, 5))  # the same bits


# ------------------------------------------------------------------------------------------ several intents


def test_rule_intents_differ_and_round_trip(world2, tmp_path):
    rewards = np.asarray(world2.true_rewards)
    assert rewards.shape == (2, 36) and np.array_equal(rewards[0], np.asarray(world2.true_reward))
    assert np.array_equal(rewards[0], true_reward(world2.objects, 6).astype(np.float32))  # intent 0: the preset
    gaps = policy_gaps(world2.mdp, rewards)
    assert gaps[0, 1] >= MIN_POLICY_GAP and gaps[1, 0] >= MIN_POLICY_GAP
    assert world2.settings["intents"]["kind"] == "rule" and len(world2.settings["intents"]["rules"]) == 2
    save_world(world2, tmp_path / "w.nc")
    back = load_world(tmp_path / "w.nc")
    assert np.array_equal(np.asarray(back.true_rewards), rewards) and back.settings == world2.settings


def test_linear_intents_are_linear_and_differ():
    world = objectworld(jax.random.key(1), grid_size=5, n_objects=6)
    three = with_intents(jax.random.key(2), world, 3, kind="linear")
    w = np.asarray(three.settings["intents"]["weights"])
    f = np.asarray(world.features, dtype=np.float64)
    np.testing.assert_allclose(np.asarray(three.true_rewards), (f @ w.T).T, atol=1e-5)
    gaps = policy_gaps(world.mdp, np.asarray(three.true_rewards))
    assert np.all(gaps + np.eye(3) >= MIN_POLICY_GAP)


def test_intent_errors_name_the_problem():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    with pytest.raises(ValueError, match="K must be an integer >= 1"):
        with_intents(jax.random.key(0), world, 0)
    with pytest.raises(ValueError, match="objectworld"):
        with_intents(jax.random.key(0), gridworld(3, goal=(2, 2)), 2)
    with pytest.raises(ValueError, match=r"must sum to 1, got 0.5 \+ 0.6 = 1.1"):
        check_intent_weights([0.5, 0.6], 2)
    with pytest.raises(ValueError, match="2 intent"):
        check_intent_weights([1.0], 2)
    with pytest.raises(ValueError, match="one true reward"):
        require_intents(world, "matched EVD")
    with pytest.raises(ValueError, match="several intents"):
        matched_evd(world.mdp, np.asarray(world.true_reward)[None], np.asarray(world.true_reward)[None])
    with pytest.raises(ValueError, match="one expert"):
        clustering_agreement(None, np.ones((3, 2)) / 2)


def test_intent_demos_follow_their_experts(world2):
    policies = intent_policies(world2.mdp, world2.true_rewards)
    demos, intent = sample_intent_demos(jax.random.key(3), world2.mdp, policies, [0.25, 0.75], n=400, length=6)
    # intents ~ Categorical(0.25, 0.75): within 5 binomial standard errors
    assert abs(np.mean(intent == 1) - 0.75) < 5 * math.sqrt(0.75 * 0.25 / 400)
    best = np.argmax(np.asarray(policies), axis=2)  # optimal experts are deterministic
    states, actions = np.asarray(demos.states), np.asarray(demos.actions)
    assert np.array_equal(actions, best[intent[:, None], states])
    assert not np.array_equal(actions, best[(1 - intent)[:, None], states])  # the other expert acts otherwise


def test_cli_intent_demos_and_split_keep_intents(tmp_path, capsys):
    w, d = tmp_path / "w.nc", tmp_path / "d.nc"
    assert main(["world", "--grid-size", "5", "--n-objects", "6", "--intents", "2", "--out", str(w)]) == 0
    assert main(["demos", str(w), "--n", "12", "--length", "3", "--intent-weights", "0.5,0.5", "--out", str(d)]) == 0
    intent = load_demo_intents(d)
    assert intent.shape == (12,) and set(intent) <= {0, 1}
    train, test = tmp_path / "tr.nc", tmp_path / "te.nc"
    assert main(["split", str(d), "--out-train", str(train), "--out-test", str(test)]) == 0
    for part in (train, test):
        with xr.open_dataset(part, engine="h5netcdf") as ds:
            index = json.loads(ds.attrs["index"])
        assert np.array_equal(load_demo_intents(part), intent[index])
    capsys.readouterr()
    assert main(["demos", str(w), "--intent-weights", "0.5,0.6", "--out", str(tmp_path / "x.nc")]) == 1
    assert "must sum to 1" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- responsibilities


def _two_state_world():
    """States 0, 1; action 0 stays, action 1 switches (deterministic). One-hot features."""
    t = np.zeros((2, 2, 2))
    t[0, 0, 0] = t[0, 1, 1] = t[1, 0, 1] = t[1, 1, 0] = 1.0
    return from_dense(t, 0.9), np.eye(2, dtype=np.float32)


def test_responsibilities_hand_computed_two_demos_two_components():
    """Demos of two steps from state 0: demo 0 stays, demo 1 switches. With H = 2 the first step's soft policy is
    ``pi_0(a | 0) = softmax_a r(next(a))`` (``V_1 = logsumexp_a r``, the same for both actions' successors' rows)
    and the second step's is uniform, so under ``r_A = (1, 0)`` ``g(stay) = e / (1 + e) / 2`` and under
    ``r_B = (0, 1)`` ``g(stay) = 1 / (1 + e) / 2``: ``p(A | stay) = a e / (a e + (1 - a))`` for ``alpha_A = a``."""
    mdp, features = _two_state_world()
    demos = make_demos(np.array([[0, 0], [0, 1]]), np.array([[0, 0], [1, 0]]))
    rewards = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    a, e = 0.25, math.e
    expected = np.array([[a * e / (a * e + 1 - a), 0], [a / (a + (1 - a) * e), 0]])
    expected[:, 1] = 1 - expected[:, 0]
    np.testing.assert_allclose(point_responsibilities(mdp, [a, 1 - a], rewards, demos), expected, rtol=1e-5)
    # the formula alone, and components of (almost) no spread: over draws = at the means = the hand values
    log_g = np.log([[e / (1 + e) / 2, 1 / (1 + e) / 2], [1 / (1 + e) / 2, e / (1 + e) / 2]])
    np.testing.assert_allclose(responsibilities(np.log([a, 1 - a]), log_g), expected, rtol=1e-12)
    mix = GaussianMixture(np.array([a, 1 - a]), rewards, np.tile(1e-10 * np.eye(2), (2, 1, 1)))
    resp = mixture_responsibilities(mdp, mix, lambda w: features @ w.T, demos, component_draws(jax.random.key(0), mix))
    np.testing.assert_allclose(resp.at_means, expected, rtol=1e-5)
    np.testing.assert_allclose(resp.over_draws, expected, rtol=1e-4)
    # a wide component: its draws' average likelihood differs from the likelihood at its mean
    wide = mix._replace(covariances=np.tile(4.0 * np.eye(2), (2, 1, 1)))
    spread = mixture_responsibilities(
        mdp, wide, lambda w: features @ w.T, demos, component_draws(jax.random.key(0), wide)
    )
    np.testing.assert_allclose(spread.over_draws.sum(axis=1), 1.0)
    assert np.abs(spread.over_draws - spread.at_means).max() > 0.02


# ---------------------------------------------------------------------------------------- metrics


def test_matched_evd_invariant_to_relabelling(world2):
    truth = np.asarray(world2.true_rewards)
    rng = np.random.default_rng(0)
    comps = np.stack([truth[1] + 0.3 * rng.standard_normal(36), truth[0], -truth[0]]).astype(np.float32)
    m = matched_evd(world2.mdp, truth, comps)
    direct = np.array([[float(evd(world2.mdp, t, c).mean) for c in comps] for t in truth])
    np.testing.assert_allclose(m.cost, direct, rtol=1e-5, atol=1e-6)
    assert list(m.assignment) == [1, 0] and not m.shared.any() and m.evd[0] == pytest.approx(0.0, abs=1e-6)
    perm = np.array([2, 0, 1])  # component j of the relabelled set is component perm[j]
    relabelled = matched_evd(world2.mdp, truth, comps[perm])
    np.testing.assert_array_equal(relabelled.evd, m.evd)
    np.testing.assert_array_equal(perm[relabelled.assignment], m.assignment)
    one = matched_evd(world2.mdp, truth, comps[1:2])  # fewer components than intents: shared
    assert list(one.assignment) == [0, 0] and one.shared.sum() == 1


def test_clustering_scores_match_sklearn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(1)
    for trial in range(200):
        n = int(rng.integers(1, 25))
        a = rng.integers(0, rng.integers(1, 5), n)
        b = a.copy() if trial % 4 == 0 else rng.integers(0, rng.integers(1, 5), n)
        assert adjusted_rand_index(a, b) == pytest.approx(metrics.adjusted_rand_score(a, b), abs=1e-12)
        assert normalized_mutual_information(a, b) == pytest.approx(
            metrics.normalized_mutual_info_score(a, b), abs=1e-12
        )


def test_clustering_agreement_invariant_to_relabelling():
    intent = np.array([0, 0, 0, 1, 1, 1, 1, 0])
    resp = np.eye(3)[[2, 2, 0, 1, 1, 1, 0, 2]] * 0.8 + 0.2 / 3
    score = clustering_agreement(intent, resp)
    assert clustering_agreement(intent, resp[:, [1, 2, 0]]) == score
    assert clustering_agreement(1 - intent, resp) == score
    perfect = clustering_agreement(intent, np.eye(2)[1 - intent])
    assert perfect["nmi"] == pytest.approx(1.0) and perfect["ari"] == pytest.approx(1.0)
    assert score["ari"] < 1.0


def test_sirl_result_has_responsibilities(tmp_path, capsys):
    import arviz as az

    from psirl.results import load_result

    w, d = tmp_path / "w.nc", tmp_path / "d.nc"
    assert main(["world", "--grid-size", "5", "--n-objects", "6", "--intents", "2", "--out", str(w)]) == 0
    assert main(["demos", str(w), "--n", "16", "--length", "4", "--intent-weights", "0.5,0.5", "--out", str(d)]) == 0
    fit = ["--components", "2", "--max-iterations", "2", "--n-max", "40", "--draws", "50"]
    assert main(["fit", "sirl", str(w), str(d), *fit, "--out", str(tmp_path / "s.nc")]) == 0
    tree = load_result(tmp_path / "s.nc")
    group = tree["responsibilities"]
    assert group["responsibilities"].dims == ("demo", "component") and group.attrs["headline"] == "over_draws"
    np.testing.assert_allclose(group["responsibilities"].values.sum(axis=1), 1.0)
    np.testing.assert_array_equal(group["responsibilities"].values, group["over_draws"].values)
    az.summary(tree)
    capsys.readouterr()
    assert main(["evaluate", str(w), str(tmp_path / "s.nc"), "--demos", str(d), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # held-out responsibilities on the training demos themselves reproduce the stored ones (same draws)
    np.testing.assert_allclose(out["heldout_responsibilities"], group["responsibilities"].values, rtol=1e-6, atol=1e-9)
    assert {"matched_evd_mean", "heldout_nmi", "heldout_ari"} <= set(out) and len(out["matched_evd"]) == 2
