"""The statistics every experiment reports: mean, standard error and 95% t-interval, per group and paired.

- :func:`mean_se`: mean, standard error and a 95% t-interval of some values.
- :func:`summarise`: :func:`mean_se` of each metric per method (or any other grouping of the rows).
- :func:`paired_differences`: per method, the world-by-world differences to a baseline method.
- :func:`trend`: whether a metric falls or rises along a grid: the per-world least-squares slope (mean, s.e.,
  95% interval over worlds) and Spearman's rank correlation over all (grid value, metric) pairs.
"""

from __future__ import annotations

import math

import numpy as np

from psirl.analysis.methods import METRICS

#: The baseline of the paired comparisons: MaxEnt at the paper's budget.
PAIRED_BASELINE = "maxent"


def mean_se(values) -> dict:
    """Mean, standard error (sd / sqrt(n), ddof=1) and a 95% t-interval; s.e. and interval are NaN for one
    value. Non-finite inputs raise (a NaN must not vanish into an average)."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    if x.size == 0:
        raise ValueError("mean_se of no values")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"mean_se got non-finite values: {x.tolist()}")
    n = len(x)
    mean = float(x.mean())
    if n < 2:
        return {"mean": mean, "se": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": n}
    se = float(x.std(ddof=1) / math.sqrt(n))
    half = float(stats.t.ppf(0.975, n - 1)) * se
    return {"mean": mean, "se": se, "lo": mean - half, "hi": mean + half, "n": n}


def summarise(rows: list[dict], keys=METRICS, by: str = "method") -> dict:
    """``{group: {key: mean_se}}`` over rows grouped by ``by`` (first-seen order); keys a group lacks are
    skipped."""
    groups = list(dict.fromkeys(r[by] for r in rows))
    out = {}
    for g in groups:
        sub = [r for r in rows if r[by] == g]
        out[g] = {k: mean_se([r[k] for r in sub]) for k in keys if all(k in r for r in sub)}
    return out


def paired_differences(rows: list[dict], *, baseline: str = PAIRED_BASELINE, metric: str = "evd_mean", by="trial"):
    """Per method, the paired differences ``metric(method) - metric(baseline)`` over the worlds both were fitted
    on (rows matched by ``by``): :func:`mean_se` of them (mean, s.e., 95% t-interval, n), ``wins`` (worlds where
    the method's value is lower, i.e. better for an EVD) and ``differences`` themselves. Every method sees the
    same worlds, so the pairs remove the between-world spread that unpaired intervals carry. ``{}`` when the
    baseline was not run."""
    base = {r[by]: r[metric] for r in rows if r["method"] == baseline}
    if not base:
        return {}
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        if method == baseline:
            continue
        pairs = [(r[by], r[metric] - base[r[by]]) for r in rows if r["method"] == method and r[by] in base]
        if not pairs:
            continue
        diffs = [d for _, d in pairs]
        out[method] = {
            **mean_se(diffs),
            "wins": int(sum(d < 0 for d in diffs)),
            "differences": {str(k): float(d) for k, d in pairs},
        }
    return out


def trend(rows: list[dict], *, x: str = "value", metric: str = "evd_mean", by: str = "trial", log_x: bool = False):
    """Does ``metric`` fall along ``x``? Per world (rows grouped by ``by``), the least-squares slope of ``metric``
    against ``x`` (``log2 x`` with ``log_x``): :func:`mean_se` of the slopes over worlds (a slope whose 95%
    interval lies below zero falls), ``falls`` (worlds whose slope is negative) and Spearman's rho over every
    (x, metric) pair with its two-sided p-value (``scipy.stats.spearmanr``). Worlds with fewer than two distinct
    grid values give no slope; ``{}`` when no world has two."""
    from scipy import stats

    slopes = []
    xs, ys = [], []
    for world in dict.fromkeys(r[by] for r in rows):
        sub = [r for r in rows if r[by] == world]
        u = np.asarray([r[x] for r in sub], dtype=float)
        v = np.asarray([r[metric] for r in sub], dtype=float)
        if log_x:
            u = np.log2(u)
        xs += u.tolist()
        ys += v.tolist()
        if len(np.unique(u)) >= 2:
            slopes.append(float(np.polyfit(u, v, 1)[0]))
    if not slopes:
        return {}
    rho = stats.spearmanr(xs, ys)
    return {
        "slope": mean_se(slopes),
        "falls": int(sum(s < 0 for s in slopes)),
        "worlds": len(slopes),
        "spearman_rho": float(rho.statistic),
        "spearman_p": float(rho.pvalue),
        "log_x": bool(log_x),
    }
