"""A BIRL fit as an ``xarray.DataTree`` (:mod:`psirl.io` layout, built by ArviZ) and its diagnostics.

:func:`birl_datatree` converts a :class:`psirl.irl.birl.BIRLResult`; :func:`mcmc_diagnostics` and
:func:`evaluate_tree` read such a tree back (R-hat, ESS, divergences; EVD over the posterior draws);
:func:`config_from_tree` recovers the :class:`psirl.irl.birl.BIRLConfig` it was run with.
"""

from __future__ import annotations

import json

import numpy as np
import xarray as xr

from psirl.irl.birl import BIRLConfig, BIRLResult
from psirl.jsonsafe import jsonsafe
from psirl.mdp import Demos, TabularMDP
from psirl.metrics import draws_summary

__all__ = ["birl_datatree", "draws_evd", "mcmc_diagnostics", "evaluate_tree", "config_from_tree"]


def _bind_numpyro_initialization() -> None:
    """Work around an import-order bug: arviz-base 1.3 reads ``numpyro.infer.initialization`` as an attribute,
    which is unbound when arviz was imported before numpyro (arviz's lazy loader stands in for numpyro while
    numpyro.infer loads its submodules)."""
    import numpyro.infer
    import numpyro.infer.initialization as initialization

    if not hasattr(numpyro.infer, "initialization"):
        numpyro.infer.initialization = initialization


def birl_datatree(
    result: BIRLResult, demos: Demos, features, *, seed=None, log_likelihood: bool = True, extra_attrs=None
) -> xr.DataTree:
    """A :class:`BIRLResult` as a DataTree (psirl.io layout), built by :func:`arviz.from_numpyro`.

    ``posterior``: ``W[chain, draw, weight]``; ``rewards``: ``reward[chain, draw, state] = features @ W``;
    ``sample_stats``: NumPyro's per-draw statistics in ArviZ names (``lp``, ``acceptance_rate``,
    ``diverging``; NUTS: ``n_steps``, ``tree_depth``; PolicyWalk: ``accepted``); ``log_likelihood`` (default;
    ``log_likelihood=False`` leaves it out): ``demos[chain, draw, demo]``, each demo's log-likelihood under
    each draw, NumPyro's pointwise log-likelihood of the model's observed ``actions`` summed over the demo's
    valid steps (so ``az.loo`` / ``az.compare`` apply);
    ``observed_data``: the demos; root attrs: method ``"birl"``, the sampler, config JSON, seed, version,
    ``n_iter``, ``wall_time``, ``n_divergent``, ``rhat_max``, ``ess_bulk_min`` (over the weights) and
    ``converged`` (1 when R-hat < 1.01 and bulk ESS >= 400 for every weight, the thresholds of Vehtari et
    al. 2021; a chain stuck in a minor mode of the posterior shows up here).
    """
    import arviz as az

    from psirl.io import _root_attrs, demos_dataset

    _bind_numpyro_initialization()
    tree = az.from_numpyro(
        result.mcmc, log_likelihood=log_likelihood, dims={"W": ["weight"], "actions": ["demo", "step"]}
    )
    posterior = tree["posterior"].to_dataset()
    features = np.asarray(features)
    w = posterior["W"].values
    coords = {"chain": posterior["chain"].values, "draw": posterior["draw"].values}
    rewards = xr.Dataset(
        {"reward": (("chain", "draw", "state"), np.einsum("cdw,sw->cds", w, features).astype(w.dtype))},
        coords=coords,
    )
    sample_stats = tree["sample_stats"].to_dataset()
    n_divergent = int(sample_stats["diverging"].values.sum()) if "diverging" in sample_stats else 0
    extra = {
        "sampler": result.config["sampler"],
        "chain_method": result.config["chain_method"],
        "n_iter": int(result.n_iter),
        "wall_time": float(result.wall_time),
        "n_divergent": n_divergent,
        "reward_model": "linear",
        **(extra_attrs or {}),
    }
    groups = {
        "/": xr.Dataset(attrs=_root_attrs("birl", result.config, seed, extra)),
        "posterior": posterior,
        "rewards": rewards,
        "sample_stats": sample_stats,
        "observed_data": demos_dataset(demos),
    }
    if log_likelihood and "actions" in tree["log_likelihood"].data_vars:
        steps = tree["log_likelihood"]["actions"]
        # NumPyro's log_likelihood ignores the mask handler: zero the padded steps explicitly
        per_demo = steps.where(np.asarray(demos.mask)[None, None], 0.0).sum("step")
        groups["log_likelihood"] = xr.Dataset(
            {"demos": per_demo.assign_coords(demo=np.arange(per_demo.sizes["demo"]))},
            attrs={"likelihood": "boltzmann", "beta": float(result.config["beta"]), "n_iter": int(result.n_iter)},
        )
    out = xr.DataTree.from_dict(groups)
    diagnostics = mcmc_diagnostics(out)
    rhat, ess = diagnostics["rhat_max"], diagnostics["ess_bulk_min"]
    out.attrs.update(
        rhat_max=np.nan if rhat is None else rhat,
        ess_bulk_min=np.nan if ess is None else ess,
        converged=int(rhat is not None and ess is not None and rhat < 1.01 and ess >= 400),
    )
    return out


# ------------------------------------------------------------------------------------------- evaluation


def draws_evd(mdp: TabularMDP, true_reward, rewards, *, chunk_size: int = 256) -> np.ndarray:
    """``EVD.mean`` of each reward ``rewards[n, S]`` (:func:`psirl.metrics.evd_of_rewards`)."""
    from psirl.metrics import evd_function, evd_of_rewards

    return evd_of_rewards(evd_function(mdp, true_reward), rewards, chunk_size=chunk_size).mean


def _finite_or_none(x) -> float | None:
    return jsonsafe(float(x))


def mcmc_diagnostics(tree: xr.DataTree) -> dict:
    """R-hat (rank-normalised split), bulk and tail ESS of ``W`` (worst over weights), divergences and mean
    acceptance rate of a BIRL result. Non-finite values (e.g. R-hat of a single chain) become ``None``."""
    import arviz as az

    rhat = az.rhat(tree, var_names=["W"])["W"].values
    ess_bulk = az.ess(tree, var_names=["W"], method="bulk")["W"].values
    ess_tail = az.ess(tree, var_names=["W"], method="tail")["W"].values
    stats = tree["sample_stats"]
    return {
        "rhat_max": _finite_or_none(np.max(rhat)),
        "ess_bulk_min": _finite_or_none(np.min(ess_bulk)),
        "ess_tail_min": _finite_or_none(np.min(ess_tail)),
        "divergences": int(stats["diverging"].values.sum()) if "diverging" in stats else 0,
        "acceptance_rate": _finite_or_none(stats["acceptance_rate"].values.mean())
        if "acceptance_rate" in stats
        else None,
    }


def evaluate_tree(mdp: TabularMDP, true_reward, tree: xr.DataTree) -> dict:
    """``evd_draws`` (mean, q05, q50, q95 of EVD over all posterior draws) and :func:`mcmc_diagnostics`."""
    from psirl.io import reward_draws

    rewards = reward_draws(tree).values
    evd = draws_evd(mdp, true_reward, rewards.reshape(-1, rewards.shape[-1]))
    return {"evd_draws": draws_summary(evd), "mcmc": mcmc_diagnostics(tree)}


def config_from_tree(tree: xr.DataTree) -> BIRLConfig:
    """The :class:`BIRLConfig` recorded in a BIRL result's attrs."""
    return BIRLConfig(**json.loads(tree.attrs["config"]))
