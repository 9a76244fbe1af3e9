"""A BIRL fit as an ``xarray.DataTree`` (:mod:`psirl.results` layout, built by ArviZ) and its diagnostics.

:func:`birl_datatree` converts a :class:`psirl.irl.birl.BIRLResult`; :func:`mcmc_diagnostics` and
:func:`evaluate_tree` read such a tree back (R-hat, ESS, divergences; EVD over the posterior draws);
:func:`config_from_tree` recovers the :class:`psirl.irl.birl.BIRLConfig` it was run with.
"""

from __future__ import annotations

import json

import numpy as np
import xarray as xr

from psirl.io import demos_dataset
from psirl.irl.birl import BIRLConfig
from psirl.irl.birl_svi import (
    ELBO_REL_TOL,
    ELBO_WINDOW,
    RESTART_AGREEMENT_NATS,
    SVIResult,
    elbo_change,
    elbo_converged,
)
from psirl.jsonsafe import jsonsafe
from psirl.mdp import Demos, TabularMDP
from psirl.metrics import draws_summary, evd_function, evd_of_rewards
from psirl.results import result_root_attrs, reward_draws

__all__ = [
    "birl_datatree",
    "svi_datatree",
    "is_svi",
    "svi_diagnostics",
    "draws_evd",
    "mcmc_diagnostics",
    "evaluate_tree",
    "config_from_tree",
]


def _bind_numpyro_initialization() -> None:
    """Work around an import-order bug: arviz-base 1.3 reads ``numpyro.infer.initialization`` as an attribute,
    which is unbound when arviz was imported before numpyro (arviz's lazy loader stands in for numpyro while
    numpyro.infer loads its submodules)."""
    import numpyro.infer
    import numpyro.infer.initialization as initialization

    if not hasattr(numpyro.infer, "initialization"):
        numpyro.infer.initialization = initialization


def birl_datatree(
    result, demos: Demos, features, *, seed=None, log_likelihood: bool = True, extra_attrs=None
) -> xr.DataTree:
    """A BIRL fit as a DataTree (:mod:`psirl.results` layout): an MCMC :class:`BIRLResult` is built by
    :func:`arviz.from_numpyro`; an SVI fit (:class:`psirl.irl.birl_svi.SVIResult`) by :func:`svi_datatree`.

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

    if isinstance(result, SVIResult):
        return svi_datatree(result, demos, features, seed=seed, log_likelihood=log_likelihood, extra_attrs=extra_attrs)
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
        "inference": result.config["inference"],
        "sampler": result.config["inference"],
        "chain_method": result.config["chain_method"],
        "n_iter": int(result.n_iter),
        "wall_time": float(result.wall_time),
        "n_divergent": n_divergent,
        "reward_model": "linear",
        **(extra_attrs or {}),
    }
    groups = {
        "/": xr.Dataset(attrs=result_root_attrs("birl", result.config, seed, extra)),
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


def svi_datatree(
    result, demos: Demos, features, *, seed=None, log_likelihood: bool = True, extra_attrs=None
) -> xr.DataTree:
    """An SVI fit (:class:`psirl.irl.birl_svi.SVIResult`) as a DataTree laid out as NUTS's.

    ``posterior``: ``W[chain=1, draw, weight]``, draws from the guide; ``rewards``: ``reward[chain, draw,
    state]``; ``sample_stats``: ``lp`` (the model's log density at each draw); ``log_likelihood``: ``demos[chain,
    draw, demo]`` as for NUTS (so ``az.loo`` applies, with the caveat that the draws are the guide's);
    ``elbo``: ``elbo[step]`` (the kept restart), ``restart_elbo[restart]`` and ``elbo_screen[restart,
    screen_step]``, attrs ``kept``, ``rel_change`` and ``converged``; ``observed_data``: the demos. Root attrs:
    method ``"birl"``, inference ``"svi"``, the guide, ``approximation`` (what the posterior is),
    ``restarts_agreeing``, ``elbo_converged`` and ``converged`` (1 when the ELBO converged,
    :data:`psirl.irl.birl_svi.ELBO_REL_TOL`); R-hat and ESS do not apply (NaN).
    """
    w = np.asarray(result.W)
    n_chain, n_draw = w.shape[:2]
    coords = {"chain": np.arange(n_chain), "draw": np.arange(n_draw)}
    features = np.asarray(features)
    posterior = xr.Dataset({"W": (("chain", "draw", "weight"), w)}, coords={**coords, "weight": np.arange(w.shape[2])})
    rewards = xr.Dataset(
        {"reward": (("chain", "draw", "state"), np.einsum("cdw,sw->cds", w, features).astype(w.dtype))},
        coords=coords,
    )
    sample_stats = xr.Dataset({"lp": (("chain", "draw"), np.asarray(result.lp))}, coords=coords)
    change, noise = elbo_change(result.elbo)
    converged = int(elbo_converged(result.elbo))
    restart_elbo = np.asarray(result.restart_elbo)
    agreeing = int(np.sum(restart_elbo >= np.nanmax(restart_elbo) - RESTART_AGREEMENT_NATS))
    elbo = xr.Dataset(
        {
            "elbo": (("step",), np.asarray(result.elbo)),
            "restart_elbo": (("restart",), restart_elbo),
            "elbo_screen": (("restart", "screen_step"), np.asarray(result.elbo_screen)),
        },
        attrs={
            "kept": int(result.kept),
            "rel_change": np.nan if change is None else change,
            "rel_noise": np.nan if noise is None else noise,
            "rel_tol": ELBO_REL_TOL,
            "agreement_nats": RESTART_AGREEMENT_NATS,
            "converged": converged,
        },
    )
    guide = result.config["guide"]
    extra = {
        "inference": "svi",
        "guide": guide,
        "approximation": f"variational (SVI, {guide} guide): draws from the fitted guide, not MCMC",
        "n_iter": int(result.n_iter),
        "wall_time": float(result.wall_time),
        "n_divergent": 0,
        "reward_model": "linear",
        "restarts_agreeing": agreeing,
        "elbo_converged": converged,
        **(extra_attrs or {}),
    }
    groups = {
        "/": xr.Dataset(attrs=result_root_attrs("birl", result.config, seed, extra)),
        "posterior": posterior,
        "rewards": rewards,
        "sample_stats": sample_stats,
        "elbo": elbo,
        "observed_data": demos_dataset(demos),
    }
    if log_likelihood:
        per_demo = xr.DataArray(
            np.asarray(result.log_likelihood),
            dims=("chain", "draw", "demo"),
            coords={**coords, "demo": np.arange(result.log_likelihood.shape[-1])},
        )
        groups["log_likelihood"] = xr.Dataset(
            {"demos": per_demo},
            attrs={"likelihood": "boltzmann", "beta": float(result.config["beta"]), "n_iter": int(result.n_iter)},
        )
    out = xr.DataTree.from_dict(groups)
    out.attrs.update(rhat_max=np.nan, ess_bulk_min=np.nan, converged=converged)
    return out


# ------------------------------------------------------------------------------------------- evaluation


def draws_evd(mdp: TabularMDP, true_reward, rewards, *, block_size: int = 256) -> np.ndarray:
    """``EVD.mean`` of each reward ``rewards[n, S]`` (:func:`psirl.metrics.evd_of_rewards`)."""
    return evd_of_rewards(evd_function(mdp, true_reward), rewards, block_size=block_size).mean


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
    rewards = reward_draws(tree).values
    evd = draws_evd(mdp, true_reward, rewards.reshape(-1, rewards.shape[-1]))
    if is_svi(tree):
        return {"evd_draws": draws_summary(evd), "svi": svi_diagnostics(tree)}
    return {"evd_draws": draws_summary(evd), "mcmc": mcmc_diagnostics(tree)}


def is_svi(tree: xr.DataTree) -> bool:
    """Whether ``tree`` is a BIRL fit by SVI (root attr ``inference == "svi"``)."""
    return tree.attrs.get("inference") == "svi"


def svi_diagnostics(tree: xr.DataTree) -> dict:
    """The ELBO of an SVI fit: its final window mean, relative change over the last window (and the threshold),
    whether it converged, and how many restarts agreed with the kept one."""
    elbo = tree["elbo"]
    attrs = elbo.attrs
    trace = np.asarray(elbo["elbo"].values)
    return {
        "approximation": tree.attrs.get("approximation"),
        "elbo_final": _finite_or_none(trace[-ELBO_WINDOW:].mean()),
        "elbo_rel_change": _finite_or_none(attrs.get("rel_change", np.nan)),
        "elbo_rel_noise": _finite_or_none(attrs.get("rel_noise", np.nan)),
        "elbo_rel_tol": float(attrs.get("rel_tol", np.nan)),
        "elbo_converged": bool(attrs.get("converged", 0)),
        "restarts": int(elbo.sizes["restart"]),
        "restarts_agreeing": int(tree.attrs.get("restarts_agreeing", 0)),
    }


def config_from_tree(tree: xr.DataTree) -> BIRLConfig:
    """The :class:`BIRLConfig` recorded in a BIRL result's attrs (a result written before ``inference``
    replaced ``sampler`` reads as that sampler)."""
    config = json.loads(tree.attrs["config"])
    if "sampler" in config:
        config.setdefault("inference", config.pop("sampler"))
    return BIRLConfig(**config)
