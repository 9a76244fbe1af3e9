"""Where to ask the expert next: active IRL's query score (Lopes, Melo & Montesano 2009; docs/design.md
section 9, "Queries").

Each reward draw ``r_d`` gives a Boltzmann policy ``pi_d(a | s) = softmax_a(beta Q*_{r_d}(s, a))``. At a state
where the draws agree about the expert's action, asking there teaches little; where they disagree, much. The
score of state ``s`` is ``mean_a H(hist_d pi_d(a | s))``: for each action, the entropy (natural log) of the
10-bin histogram on [0, 1] of that action's probability over the draws, averaged over the actions.
"""

from __future__ import annotations

import jax
import numpy as np

from psirl.mdp import TabularMDP
from psirl.planning import value_iteration

__all__ = ["QUERY_BINS", "QUERY_BLOCK", "draw_policies", "histogram_entropy", "query_scores", "top_states"]

#: Bins of the histogram on [0, 1] (Lopes et al. 2009).
QUERY_BINS = 10
#: Reward draws per compiled value iteration.
QUERY_BLOCK = 256


@jax.jit
def _policies_block(mdp: TabularMDP, rewards, beta):
    _, q = value_iteration(mdp, rewards)  # Q*[S, A, B]
    return jax.nn.softmax(beta * q, axis=1)


def draw_policies(mdp: TabularMDP, rewards, *, beta: float) -> np.ndarray:
    """``pi[d, s, a]``: the Boltzmann policy ``softmax(beta Q*_{r_d}(s, .))`` of each draw ``rewards[D, S]``."""
    from psirl.bounds import check_reward_draws, map_reward_blocks

    r = check_reward_draws(rewards, mdp.n_states)
    if not (np.isfinite(beta) and beta > 0):
        raise ValueError(f"beta must be a positive finite number, got {beta!r}")
    pis = map_reward_blocks(lambda block: _policies_block(mdp, block, beta), mdp, r, QUERY_BLOCK)
    return pis.astype(np.float64)


def histogram_entropy(values, *, bins: int = QUERY_BINS) -> np.ndarray:
    """Entropy (nats) of the ``bins``-bin histogram on [0, 1] of ``values[D, ...]`` over its first axis."""
    x = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    # bin j holds [j/bins, (j+1)/bins); the last bin also holds 1.0 (as numpy.histogram)
    index = np.minimum((x * bins).astype(np.int64), bins - 1)
    counts = np.stack([(index == j).sum(axis=0) for j in range(bins)])  # [bins, ...]
    p = counts / x.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return -np.sum(np.where(p > 0, p * np.log(p), 0.0), axis=0)


def query_scores(mdp: TabularMDP, rewards, *, beta: float = 1.0) -> np.ndarray:
    """``score[s] = mean_a H(hist_d pi_d(a | s))`` over the draws ``rewards[D, S]`` (module docstring)."""
    return histogram_entropy(draw_policies(mdp, rewards, beta=beta)).mean(axis=-1)


def top_states(scores, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` highest-scoring states and their scores, best first (ties: lower state first)."""
    s = np.asarray(scores)
    k = int(k)
    if not 1 <= k <= s.size:
        raise ValueError(f"k must be in [1, {s.size}] (the number of states), got {k}")
    order = np.lexsort((np.arange(s.size), -s))[:k]
    return order, s[order]
