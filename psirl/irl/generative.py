"""The generative algorithm (paper Algorithm 2): robust solution sets drawn from the reward distribution.

A candidate ``W ~ D(W | zeta, Theta*)`` joins the solution set ``G`` if ``EVD(W) < eps_evd`` **and**
``||W - W'||_F > delta_sep`` for **every** ``W'`` already in ``G``. (The paper's pseudo-code tests a single
member; design.md section 7 corrects it.) Candidates are drawn and their EVDs evaluated in batches; the
separation test runs over the batch in order, so members accepted earlier in a batch count too.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from psirl import mixture as gmm

__all__ = ["SolutionSet", "solution_set"]


class SolutionSet(NamedTuple):
    """Members ``W[m, P]`` with their EVDs, and acceptance statistics."""

    members: np.ndarray
    evds: np.ndarray
    n_drawn: int
    n_below_threshold: int  # candidates with EVD < eps_evd
    n_rejected_separation: int  # of those, rejected for being too close to a member
    complete: bool  # reached the requested size within the draw budget


def solution_set(
    key: jax.Array,
    mixture: gmm.GaussianMixture,
    evd_fn,
    *,
    size: int,
    evd_below: float,
    min_distance: float,
    max_draws: int = 10_000,
    batch_size: int = 256,
) -> SolutionSet:
    """Draw up to ``max_draws`` candidates in batches until ``size`` members are accepted.

    ``evd_fn(W[B, P]) -> EVD[B]`` evaluates a batch of candidates.
    """
    if size < 1 or max_draws < 1 or batch_size < 1:
        raise ValueError(f"size, max_draws and batch_size must be >= 1, got {size}, {max_draws}, {batch_size}")
    if not evd_below > 0 or min_distance < 0:
        raise ValueError(f"need evd_below > 0 and min_distance >= 0, got {evd_below}, {min_distance}")
    members: list[np.ndarray] = []
    evds: list[float] = []
    n_drawn = n_below = n_close = 0
    while len(members) < size and n_drawn < max_draws:
        key, k = jax.random.split(key)
        n = min(batch_size, max_draws - n_drawn)
        candidates = gmm.sample(k, mixture, batch_size)[:n]
        values = np.asarray(evd_fn(candidates))
        candidates = np.asarray(candidates)
        n_drawn += n
        for w, e in zip(candidates, values, strict=True):
            if not e < evd_below:
                continue
            n_below += 1
            if members and np.min(np.linalg.norm(np.stack(members) - w, axis=1)) <= min_distance:
                n_close += 1
                continue
            members.append(w)
            evds.append(float(e))
            if len(members) == size:
                break
    p = mixture.means.shape[1]
    return SolutionSet(
        members=np.stack(members) if members else np.zeros((0, p)),
        evds=np.asarray(evds),
        n_drawn=n_drawn,
        n_below_threshold=n_below,
        n_rejected_separation=n_close,
        complete=len(members) == size,
    )
