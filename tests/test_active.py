"""Active IRL's query score (psirl.active, psirl query) against an independent NumPy / SciPy computation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from psirl.active import histogram_entropy, query_scores, top_states
from psirl.cli import main
from psirl.mdp import dense_transitions


def _numpy_scores(t: np.ndarray, gamma: float, draws: np.ndarray, beta: float) -> np.ndarray:
    """Value iteration per draw, softmax(beta Q), numpy.histogram(10 bins on [0, 1]) and scipy's entropy."""
    pis = []
    for r in draws:
        v = np.zeros(len(r))
        for _ in range(3000):
            q = r[:, None] + gamma * t @ v
            v = q.max(axis=1)
        z = beta * q - (beta * q).max(axis=1, keepdims=True)
        pis.append(np.exp(z) / np.exp(z).sum(axis=1, keepdims=True))
    pis = np.array(pis)  # [D, S, A]
    n_states, n_actions = pis.shape[1:]
    scores = np.zeros(n_states)
    for s in range(n_states):
        scores[s] = np.mean(
            [stats.entropy(np.histogram(pis[:, s, a], bins=10, range=(0, 1))[0]) for a in range(n_actions)]
        )
    return scores


def test_histogram_entropy_matches_numpy_and_scipy():
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(200, 7))
    x[:5, 0] = 1.0  # the last bin holds 1.0
    x[5:9, 1] = 0.1  # an edge: bin 1
    want = [stats.entropy(np.histogram(x[:, j], bins=10, range=(0, 1))[0]) for j in range(7)]
    np.testing.assert_allclose(histogram_entropy(x), want, rtol=1e-12)
    assert histogram_entropy(np.full((30, 2), 0.37)).tolist() == [0.0, 0.0]


def test_draws_that_agree_score_zero_and_a_planted_disagreement_ranks_first(lake):
    from psirl.io import load_world

    world = load_world(lake / "lake.nc")
    base = np.asarray(world.true_reward, dtype=np.float64) * 10
    same = np.repeat(base[None], 20, axis=0)
    assert np.all(query_scores(world.mdp, same, beta=5.0) == 0.0)
    # half the draws put a large reward on state 2, half a large penalty: the draws disagree most around it
    planted = same.copy()
    planted[::2, 2] += 5.0
    planted[1::2, 2] -= 5.0
    scores = query_scores(world.mdp, planted, beta=5.0)
    states, _ = top_states(scores, 3)
    assert set(states) & {1, 2, 3, 6}
    with pytest.raises(ValueError, match=r"k must be in \[1, 16\]"):
        top_states(scores, 17)


def test_query_command_agrees_with_numpy(lake, capsys):
    from psirl.cli.decide import model_beta
    from psirl.io import load_world
    from psirl.results import load_result, reward_draws_array

    world = load_world(lake / "lake.nc")
    for name in ("birl.nc", "birl_beta3.nc"):
        tree = load_result(lake / name)
        draws = reward_draws_array(tree).reshape(-1, world.mdp.n_states).astype(np.float64)
        beta = model_beta(tree)
        assert beta == (3.0 if "beta3" in name else 1.0)
        want = _numpy_scores(dense_transitions(world.mdp), float(world.mdp.discount), draws, beta)
        np.testing.assert_allclose(query_scores(world.mdp, draws, beta=beta), want, rtol=1e-3, atol=1e-3)
        assert main(["-q", "query", str(lake / "lake.nc"), str(lake / name), "--k", "4", "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert list(out) == ["states", "scores"] and len(out["states"]) == 4
        np.testing.assert_allclose(out["scores"], want[out["states"]], rtol=1e-3, atol=1e-3)
        assert out["scores"] == sorted(out["scores"], reverse=True)
        # no state outside the answer scores higher than its last
        assert np.sort(want)[-5] <= out["scores"][-1] + 1e-3


def test_query_refuses_bad_input_in_one_line(lake, capsys):
    for argv, match in (
        (["--k", "17"], "--k 17 is more than the world's 16 states"),
        (["--k", "0"], "--k"),
    ):
        assert main(["-q", "query", str(lake / "lake.nc"), str(lake / "birl.nc"), *argv]) != 0
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err
    assert main(["-q", "query", str(lake / "lake.nc"), str(lake / "maxent.nc")]) != 0
    assert "no reward draws" in capsys.readouterr().err
