"""Diagnostics for every method's result DataTree (design.md sections 8 and 11): summaries, the warnings
of :mod:`psirl.checks` as JSON, and a comparison of two reward distributions on the same world.

- :func:`psirl.checks.summary`: an ArviZ summary (``arviz_stats.summary``) of the reward weights ``posterior/W``: mean,
  sd, credible interval, bulk/tail ESS, R-hat (and MCSE). For a point fit (one draw) sd, ESS and R-hat are
  undefined and come out NaN; for one chain R-hat is NaN.
- :func:`psirl.checks.check` (re-run by :func:`diagnose`): the warnings, with their thresholds.
- :func:`diagnose`: ``{"method", "summary", "warnings"}`` as plain JSON (NaN becomes ``None``).
- :func:`energy_distance` and :func:`compare_distributions`: distances between two reward distributions.

Layouts read (:mod:`psirl.results`): ``posterior/W[chain, draw, ...]`` (any name for the weight dimension, e.g.
``W_dim_0`` from ``arviz.from_numpyro``; extra dimensions are flattened), ``rewards/reward[chain, draw,
state]``, ``sample_stats/diverging``, ``mixture`` and ``mcem`` groups, ``optimization`` group, root attrs
``method`` and ``config`` (JSON).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import xarray as xr

from psirl.checks import check, json_number, summary
from psirl.results import mean_reward, result_method, reward_draws_array, weight_draws

__all__ = ["diagnose", "energy_distance", "compare_distributions"]

# -------------------------------------------------------------------------------------------- diagnose


#: The summary statistics :func:`diagnose` reports per weight (plus the credible interval's bounds).
DIAGNOSE_STATS = ("mean", "sd", "ess_bulk", "ess_tail", "r_hat")


def diagnose(tree: xr.DataTree) -> dict:
    """``{"method", "summary", "warnings"}`` as plain JSON (``json.dumps(..., allow_nan=False)`` works).

    ``summary`` maps each weight label (``"W[0]"``, ...) to its ``mean, sd, ess_bulk, ess_tail, r_hat`` and
    the credible interval bounds ``ci_lb, ci_ub`` (``None`` where undefined); ``warnings`` is
    ``[{"code", "message", "threshold"}, ...]``.
    """
    table = summary(tree)
    lb = next((c for c in table.columns if c.endswith("_lb")), None)
    ub = next((c for c in table.columns if c.endswith("_ub")), None)
    rows = {}
    for label, row in table.iterrows():
        entry = {stat: json_number(row[stat]) for stat in DIAGNOSE_STATS if stat in row}
        if lb and ub:
            entry["ci_lb"], entry["ci_ub"] = json_number(row[lb]), json_number(row[ub])
        rows[str(label)] = entry
    out = {"method": result_method(tree)}
    if tree.attrs.get("approximation"):
        out["approximation"] = str(tree.attrs["approximation"])
    return {
        **out,
        "summary": rows,
        "warnings": [w.as_dict() for w in check(tree)],
    }


# ------------------------------------------------------------------------------------- distributions


def _mean_pairwise_distance(x: np.ndarray, y: np.ndarray, block: int = 1024) -> float:
    """``mean_{i,j} ||x_i - y_j||_2`` in float64, in row blocks (memory ``block * len(y)``)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    y_sq = np.sum(y * y, axis=1)
    total = 0.0
    for start in range(0, len(x), block):
        xb = x[start : start + block]
        d2 = np.sum(xb * xb, axis=1)[:, None] + y_sq[None, :] - 2.0 * (xb @ y.T)
        total += float(np.sum(np.sqrt(np.maximum(d2, 0.0))))
    return total / (len(x) * len(y))


def energy_distance(x, y) -> float:
    """Energy distance between the empirical distributions of ``x[n, d]`` and ``y[m, d]`` (1-D arrays are
    one feature): ``sqrt(2 E||X - Y|| - E||X - X'|| - E||Y - Y'||)`` with Euclidean norms and all pairs
    (the V-statistic, i = j included) — Szekely & Rizzo (2013), "Energy statistics: a class of statistics
    based on distances", J. Stat. Plan. Inference 143(8). In 1-D it equals ``scipy.stats.energy_distance``
    (``sqrt(2) * ||F_x - F_y||_2``). It is 0 exactly when the two empirical distributions are equal and
    is a metric on distributions; it is not scale-free (same units as the samples).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    x = x[:, None] if x.ndim == 1 else x
    y = y[:, None] if y.ndim == 1 else y
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"samples must be [n, d] with the same d, got {x.shape} and {y.shape}")
    if len(x) == 0 or len(y) == 0:
        raise ValueError("energy distance needs at least one sample on each side")
    value = 2.0 * _mean_pairwise_distance(x, y) - _mean_pairwise_distance(x, x) - _mean_pairwise_distance(y, y)
    return math.sqrt(max(value, 0.0))


def _flat_draws(draws: np.ndarray, index: np.ndarray | None) -> np.ndarray:
    flat = draws.reshape(-1, draws.shape[-1])
    return flat if index is None else flat[index]


def _subsample_index(key, total: int, n: int | None) -> np.ndarray | None:
    """Sorted indices of ``n`` of ``total`` draws without replacement (``None``: keep all)."""
    if n is None or total <= n:
        return None
    import jax

    return np.sort(np.asarray(jax.random.choice(key, total, (int(n),), replace=False)))


def compare_distributions(tree_a: xr.DataTree, tree_b: xr.DataTree, *, key: Any, n: int | None = 1000) -> dict:
    """Compare two reward distributions on the same world (e.g. a SIRL mixture and a BIRL posterior).

    Parameters
    ----------
    tree_a, tree_b : DataTree
        Results with ``posterior/W`` and ``rewards/reward``.
    key : jax.Array
        Picks the random subsample of draws when a result has more than ``n``.
    n : int or None
        At most this many draws per result enter the energy distances (cost ``O(n^2 d)``); ``None``: all.

    Returns
    -------
    dict
        ``energy_W``: :func:`energy_distance` between the ``W`` draws in weight space (``None`` when the
        two have different numbers of weights, e.g. linear vs MLP rewards); ``energy_reward``: between the
        reward-map draws (in reward units, Euclidean over states); ``mean_reward_l2``: ``||E_a[r] -
        E_b[r]||_2`` over all draws (:func:`mean_reward`); ``n_a``, ``n_b``: draws used for the energy
        distances; ``statistic``: a description.
    """
    import jax

    k_a, k_b = jax.random.split(key)
    w_a, w_b = weight_draws(tree_a), weight_draws(tree_b)
    r_a, r_b = reward_draws_array(tree_a), reward_draws_array(tree_b)
    if r_a.shape[-1] != r_b.shape[-1]:
        raise ValueError(f"reward maps have {r_a.shape[-1]} and {r_b.shape[-1]} states: not the same world")
    # the same draws (chain, draw) enter the weight-space and the reward-space distances
    idx_a = _subsample_index(k_a, r_a.shape[0] * r_a.shape[1], n)
    idx_b = _subsample_index(k_b, r_b.shape[0] * r_b.shape[1], n)
    sub_ra, sub_rb = _flat_draws(r_a, idx_a), _flat_draws(r_b, idx_b)
    energy_w = None
    if w_a.shape[-1] == w_b.shape[-1]:
        energy_w = energy_distance(_flat_draws(w_a, idx_a), _flat_draws(w_b, idx_b))
    return {
        "energy_W": energy_w,
        "energy_reward": energy_distance(sub_ra, sub_rb),
        "mean_reward_l2": float(np.linalg.norm(mean_reward(tree_a) - mean_reward(tree_b))),
        "n_a": int(len(sub_ra)),
        "n_b": int(len(sub_rb)),
        "statistic": "energy distance sqrt(2E|X-Y| - E|X-X'| - E|Y-Y'|), Euclidean, V-statistic",
    }
