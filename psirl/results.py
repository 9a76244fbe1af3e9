"""The result layout every method shares: results are ``xarray.DataTree`` s saved as netCDF (h5netcdf engine).

Layout (design.md section 11), readable by ArviZ 1.x:

- ``posterior``: ``W[chain, draw, weight]`` with integer ``chain`` / ``draw`` / ``weight`` coordinates: BIRL has
  its MCMC chains, SIRL/DSIRL one chain of draws from the fitted mixture, point fits one chain of one draw, so
  ``az.summary``, ``az.plot_trace(tree, var_names=["W"])`` and ``az.plot_forest`` work on every result;
- ``rewards``: ``reward[chain, draw, state]``, the per-state reward of every posterior draw (kept out of
  ``posterior`` so that ArviZ's default plots do not draw one panel per state; read it with
  :func:`reward_draws`);
- ``log_likelihood``: ``demos[chain, draw, demo]``, each demo's log-likelihood under each draw with the
  likelihood the method fitted (:mod:`psirl.heldout`), written when the builder is given the world's MDP;
  :func:`arviz.loo` runs on it;
- ``sample_stats``: per-draw statistics where the method has them;
- method groups: ``optimization`` (MaxEnt-style fits), ``mixture`` / ``mcem`` (SIRL), ...;
- ``observed_data``: the demos; root attrs (:func:`result_root_attrs`): ``kind``, ``method``, ``config``
  (JSON), ``seed``, ``psirl_version``.

The builders live beside their methods: :func:`psirl.irl.point_io.point_fit_datatree` (MaxEnt, Deep MaxEnt),
:func:`psirl.irl.sirl_io.sirl_datatree` (SIRL, DSIRL), :func:`psirl.irl.birl_io.birl_datatree` (BIRL),
:func:`psirl.irl.gpirl_io.gpirl_datatree` (GPIRL, whose ``inducing`` group carries its reward to new features).
:func:`load_result` validates a file as a whole (:func:`check_result`), with errors that name it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from psirl.files import ENGINE, atomic_write, psirl_version
from psirl.likelihood import scale_description
from psirl.mdp import make_demos

__all__ = [
    "result_root_attrs",
    "posterior_groups",
    "reward_draws",
    "likelihood_scale",
    "save_result",
    "load_result",
    "RESULT_GROUPS",
    "HEADLINE_VARIABLES",
    "check_result",
    "nonfinite_parameters",
    "SAMPLE_DIMS",
    "result_config",
    "result_method",
    "result_group",
    "per_draw",
    "posterior_group",
    "weight_draws",
    "reward_draws_array",
    "mean_reward",
    "headline_reward",
    "is_mcmc",
]


def result_root_attrs(method: str, config: dict, seed, extra: dict | None = None) -> dict:
    """The root attrs of a result: ``kind="psirl.result"``, ``method``, ``config`` (JSON), ``seed`` (-1 for
    none), ``psirl_version``, then ``extra``."""
    return {
        "kind": "psirl.result",
        "method": method,
        "config": json.dumps(config),
        "seed": -1 if seed is None else int(seed),
        "psirl_version": psirl_version(),
        **(extra or {}),
    }


def posterior_groups(w, rewards) -> dict[str, xr.Dataset]:
    """The ``posterior`` (``W[chain, draw, weight]``) and ``rewards`` (``reward[chain, draw, state]``) groups,
    with integer coordinates for ``chain``, ``draw``, ``weight`` (ArviZ's trace plots need them)."""
    w = np.asarray(w)
    rewards = np.asarray(rewards)
    if w.ndim != 3 or rewards.ndim != 3 or w.shape[:2] != rewards.shape[:2]:
        raise ValueError(f"W must be [chain, draw, weight] and reward [chain, draw, state]: {w.shape}, {rewards.shape}")
    coords = {"chain": np.arange(w.shape[0]), "draw": np.arange(w.shape[1])}
    posterior = xr.Dataset({"W": (("chain", "draw", "weight"), w)}, coords={**coords, "weight": np.arange(w.shape[2])})
    reward = xr.Dataset({"reward": (("chain", "draw", "state"), rewards)}, coords=coords)
    return {"posterior": posterior, "rewards": reward}


def reward_draws(tree: xr.DataTree) -> xr.DataArray:
    """``reward[chain, draw, state]`` of a result: the ``rewards`` group, or ``posterior/reward`` in files
    written before that group existed.

    Raises
    ------
    ValueError
        If the result has neither.
    """
    if "rewards" in tree.children and "reward" in tree["rewards"].data_vars:
        return tree["rewards"]["reward"]
    if "posterior" in tree.children and "reward" in tree["posterior"].data_vars:
        return tree["posterior"]["reward"]
    raise ValueError("result has no per-draw rewards (variable rewards/reward)")


def likelihood_scale(config: dict) -> str:
    """The scale a fit's reported log g is on (``gradient_scale`` of its config; older fits: the sum), stored as
    the ``scale`` attr of the reported log-likelihoods."""
    return scale_description(config.get("gradient_scale", "sum"))


def save_result(tree: xr.DataTree, path) -> Path:
    """Save a result DataTree as netCDF (atomic)."""
    return atomic_write(path, lambda tmp: tree.to_netcdf(tmp, engine=ENGINE))


def load_result(path) -> xr.DataTree:
    """Load a result DataTree written by :func:`save_result` (fully into memory) and check it
    (:func:`check_result`); errors name the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"result file not found: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"result file {path} is a directory, not a netCDF file")
    try:
        with xr.open_datatree(path, engine=ENGINE) as tree:
            tree = tree.load()
    except Exception as err:
        raise ValueError(f"cannot read result file {path}: not a valid netCDF file ({err})") from err
    if tree.attrs.get("kind") != "psirl.result" or "posterior" not in tree.children:
        raise ValueError(f"{path} is not a psirl result file (no posterior group / kind attribute)")
    try:
        check_result(tree)
    except ValueError as err:
        raise ValueError(f"result file {path}: {err}") from None
    return tree


#: Groups a result of each built-in method must have besides ``posterior`` (checked by :func:`check_result`).
RESULT_GROUPS = {
    "maxent": ("optimization",),
    "deepmaxent": ("optimization",),
    "sirl": ("mixture", "mcem"),
    "dsirl": ("mixture", "mcem"),
    "birl": ("sample_stats",),
    "emirl": ("components", "responsibilities"),
    "gpirl": ("optimization", "inducing"),
}


#: The headline parameters of a result: ``(group, variable)`` pairs checked by :func:`nonfinite_parameters`.
HEADLINE_VARIABLES = (
    ("posterior", "W"),
    ("mixture", "weights"),
    ("mixture", "means"),
    ("mixture", "covariances"),
)


def nonfinite_parameters(tree: xr.DataTree) -> str | None:
    """``None`` if the headline parameters of a result (:data:`HEADLINE_VARIABLES` present in it) are all
    finite, else a description of the NaN / inf values found, e.g. ``"posterior/W: 4 of 4 values"``."""
    found = []
    for group, name in HEADLINE_VARIABLES:
        if group in tree.children and name in tree[group].data_vars:
            values = np.asarray(tree[group][name].values)
            if np.issubdtype(values.dtype, np.number):
                bad = int(np.sum(~np.isfinite(values)))
                if bad:
                    found.append(f"{group}/{name}: {bad} of {values.size} values")
    return "; ".join(found) if found else None


def check_result(tree: xr.DataTree) -> xr.DataTree:
    """Validate a result DataTree as a whole: a JSON ``config`` attribute, ``posterior/W`` (when present) with
    dims ``(chain, draw, weight)`` and ``posterior/reward`` with ``(chain, draw, state)``, the groups its
    ``method`` requires (:data:`RESULT_GROUPS`, e.g. a ``sirl`` result has ``mixture``) and valid
    ``observed_data`` demos. Returns the tree."""
    method = tree.attrs.get("method")
    if "config" in tree.attrs:
        try:
            json.loads(tree.attrs["config"])
        except (TypeError, json.JSONDecodeError) as err:
            raise ValueError(f"attribute 'config' is not valid JSON ({err})") from None
    posterior = tree["posterior"]
    for name, last in (("W", "weight"), ("reward", "state")):
        if name in posterior.data_vars:
            dims = tuple(posterior[name].dims)
            if dims != ("chain", "draw", last):
                raise ValueError(f"posterior/{name} must have dims (chain, draw, {last}), got {dims}")
    missing = [g for g in RESULT_GROUPS.get(method, ()) if g not in tree.children]
    if missing:
        groups = ", ".join(missing)
        raise ValueError(f"method is {method!r} but the file has no {groups} group: not a {method} result")
    if "observed_data" in tree.children:
        obs = tree["observed_data"]
        try:
            make_demos(obs["states"].values, obs["actions"].values, obs["mask"].values.astype(bool))
        except KeyError as err:
            raise ValueError(f"observed_data lacks {err}") from None
        except ValueError as err:
            raise ValueError(f"observed_data: {err}") from None
    return tree


# ------------------------------------------------------------------------------------ reading results

#: The sample dimensions of every result group with draws.
SAMPLE_DIMS = ("chain", "draw")


def result_config(tree: xr.DataTree) -> dict:
    """The settings a result was fitted with (its ``config`` attribute, JSON), or ``{}`` when absent or unreadable."""
    text = tree.attrs.get("config")
    if not text:
        return {}
    try:
        config = json.loads(text) if isinstance(text, str) else dict(text)
    except (ValueError, TypeError):
        return {}
    return config if isinstance(config, dict) else {}


def result_method(tree: xr.DataTree) -> str:
    """The method that wrote a result (root attr ``method``), ``"unknown"`` when absent."""
    return str(tree.attrs.get("method", "unknown"))


def result_group(tree: xr.DataTree, name: str) -> xr.Dataset | None:
    """Group ``name`` of a result as a Dataset, or ``None`` when the result has none."""
    return tree[name].to_dataset() if name in tree.children else None


def per_draw(da: xr.DataArray, what: str) -> np.ndarray:
    """``da`` as ``[chain, draw, n]``: the sample dims first, every other dim flattened into the last."""
    missing = [d for d in SAMPLE_DIMS if d not in da.dims]
    if missing:
        raise ValueError(f"{what} lacks the sample dimension(s) {missing}; dims are {da.dims}")
    other = [d for d in da.dims if d not in SAMPLE_DIMS]
    values = da.transpose(*SAMPLE_DIMS, *other).values
    return values.reshape(values.shape[0], values.shape[1], -1)


def posterior_group(tree: xr.DataTree) -> xr.Dataset:
    """The ``posterior`` group of a result (``ValueError`` when it has none)."""
    post = result_group(tree, "posterior")
    if post is None:
        raise ValueError("result has no posterior group")
    return post


def weight_draws(tree: xr.DataTree) -> np.ndarray:
    """The reward-weight draws ``posterior/W`` as ``[chain, draw, weight]``."""
    post = posterior_group(tree)
    if "W" not in post.data_vars:
        raise ValueError("result has no posterior weights (variable posterior/W)")
    return per_draw(post["W"], "posterior/W")


def reward_draws_array(tree: xr.DataTree) -> np.ndarray:
    """The reward-map draws ``rewards/reward`` (:func:`reward_draws`) as a NumPy array
    ``[chain, draw, state]``."""
    posterior_group(tree)
    return per_draw(reward_draws(tree), "rewards/reward")


def headline_reward(tree: xr.DataTree) -> tuple[np.ndarray, str]:
    """The reward a result stands for, and its label: the one rule that ``psirl evaluate``, held-out scores,
    bounds and figures all use.

    - SIRL / DSIRL: the reward of the mixture mean (``mixture/mean_reward``, the paper's headline);
    - EM-MLIRL: the weight-averaged reward of its components (``components/mean_reward``);
    - a bootstrapped point fit: the point fit's own reward (``point/reward``; its ``rewards`` are the
      bootstrap refits);
    - otherwise the mean of ``rewards/reward`` over chains and draws (a point fit's single draw, BIRL's
      posterior mean).
    """
    if "mixture" in tree.children and "mean_reward" in tree["mixture"].data_vars:
        return np.asarray(tree["mixture"]["mean_reward"].values), "reward of the mixture mean"
    if "components" in tree.children and "mean_reward" in tree["components"].data_vars:
        return np.asarray(tree["components"]["mean_reward"].values), "weighted mean of the components' rewards"
    if "point" in tree.children and "reward" in tree["point"].data_vars:
        return np.asarray(tree["point"]["reward"].values), "point fit's reward (its draws: bootstrap refits)"
    draws = reward_draws(tree)
    return np.asarray(draws.mean(("chain", "draw")).values).reshape(-1), "posterior mean reward"


def mean_reward(tree: xr.DataTree) -> np.ndarray:
    """``E[r]``: the mean of the reward-map draws over all chains and draws (``[state]``).

    (For SIRL this is the mean of the saved draws' rewards, not the reward of the mixture mean that
    ``psirl evaluate`` reports; for linear rewards they agree up to Monte Carlo error.)
    """
    draws = reward_draws_array(tree)
    return draws.reshape(-1, draws.shape[-1]).mean(axis=0)


def is_mcmc(tree: xr.DataTree) -> bool:
    """Whether the posterior holds MCMC chains: several draws and ``sample_stats/diverging``, or method
    ``"birl"`` (not an SVI fit, root attr ``inference="svi"``, whose draws come from its guide)."""
    post = posterior_group(tree)
    n_draws = int(post.sizes.get("chain", 1)) * int(post.sizes.get("draw", 1))
    stats = result_group(tree, "sample_stats")
    has_diverging = stats is not None and "diverging" in stats.data_vars
    if tree.attrs.get("inference") == "svi":  # draws from a variational guide, not chains
        return False
    return n_draws > 1 and (has_diverging or result_method(tree) == "birl")
