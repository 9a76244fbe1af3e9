"""A SIRL / DSIRL fit as an ``xarray.DataTree`` (:mod:`psirl.results` layout), and MCEM checkpoints.

:func:`sirl_datatree` converts a :class:`psirl.irl.sirl.SIRLResult`. A checkpoint (:func:`save_checkpoint`)
is a netCDF file holding an :class:`~psirl.irl.mcem.MCEMState` (its key included), the history so far, the
config and the run's :func:`psirl.files.fingerprint`; :func:`resume_checkpoint` reads one back for a run and
refuses a checkpoint of another run, naming what differs. :func:`checkpoint_lock` keeps two running fits off
one checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from psirl.files import ENGINE, atomic_write, file_lock, open_dataset, psirl_version
from psirl.heldout import attach_log_likelihood
from psirl.io import demos_dataset
from psirl.irl.mcem import MCEMInfo, MCEMState, mixture_mean
from psirl.mdp import Demos
from psirl.mixture import GaussianMixture, log_prob
from psirl.responsibilities import (
    RESPONSIBILITY_STREAM,
    component_draws,
    mixture_responsibilities,
    responsibilities_dataset,
)
from psirl.results import likelihood_scale, posterior_groups, result_root_attrs

__all__ = [
    "COVARIANCE_DIMS",
    "EXTENDABLE",
    "sirl_datatree",
    "attach_responsibilities",
    "checkpoint_lock",
    "save_checkpoint",
    "load_checkpoint",
    "resume_checkpoint",
]

#: Dims of a mixture's ``covariances`` in results and checkpoints: ``weight_bis`` is the second weight axis of
#: each ``[weight, weight]`` covariance matrix (a dim name cannot repeat; the file format keeps this one).
COVARIANCE_DIMS = ("component", "weight", "weight_bis")

#: Config fields a resumed run may change: raising ``max_iterations`` extends a run.
EXTENDABLE = ("max_iterations",)


def sirl_datatree(
    result, stage, demos: Demos, *, method: str = "sirl", seed=None, extra_attrs=None, mdp=None
) -> xr.DataTree:
    """An MCEM :class:`~psirl.irl.sirl.SIRLResult` as a DataTree.

    ``posterior``: draws of ``W`` from the final mixture (one chain); ``rewards``: their rewards;
    ``sample_stats``: each draw's mixture log density; ``mixture``: alpha, mu, Sigma, and the rewards of the
    mixture mean and of each component mean; ``mcem``: the per-iteration history; ``observed_data``: the demos;
    ``log_likelihood`` (with ``mdp``): each demo's maxent-form log-likelihood under each draw;
    ``responsibilities`` (with ``mdp``): :func:`attach_responsibilities`.
    """
    mix = result.mixture
    draws = np.asarray(result.draws)
    rewards = np.asarray(stage.reward(jnp.asarray(draws))).T  # [draw, state]
    mean_w = mixture_mean(mix)
    groups = posterior_groups(draws[None], rewards[None])
    sample_stats = xr.Dataset(
        {"lp": (("chain", "draw"), np.asarray(log_prob(mix, jnp.asarray(draws)))[None])},
        coords={"chain": [0], "draw": np.arange(draws.shape[0])},
    )
    mixture = xr.Dataset(
        {
            "weights": (("component",), np.asarray(mix.weights)),
            "means": (("component", "weight"), np.asarray(mix.means)),
            "covariances": (COVARIANCE_DIMS, np.asarray(mix.covariances)),
            "mean_W": (("weight",), np.asarray(mean_w)),
            "mean_reward": (("state",), np.asarray(stage.reward(mean_w[None]))[:, 0]),
            "component_reward": (("component", "state"), np.asarray(stage.reward(mix.means)).T),
        }
    )
    mcem = xr.Dataset({k: (("iteration",), np.asarray(v)) for k, v in result.history.items()})
    if "mean_log_likelihood" in mcem.data_vars:
        mcem["mean_log_likelihood"].attrs["scale"] = likelihood_scale(result.config)
    mcem.attrs.update({"converged": int(result.converged), "n_iterations": int(result.state.iteration)})
    attrs = result_root_attrs(method, result.config, seed, extra_attrs)
    attrs["converged"] = int(result.converged)
    tree = xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs=attrs),
            **groups,
            "sample_stats": sample_stats,
            "mixture": mixture,
            "mcem": mcem,
            "observed_data": demos_dataset(demos),
        }
    )
    if mdp is None:
        return tree
    return attach_responsibilities(attach_log_likelihood(tree, mdp), result, stage, demos, mdp)


def attach_responsibilities(tree: xr.DataTree, result, stage, demos: Demos, mdp) -> xr.DataTree:
    """Add the ``responsibilities`` group (:mod:`psirl.responsibilities`): ``responsibilities[demo, component]``
    of the training demos, at the component means and over :data:`~psirl.responsibilities.RESPONSIBILITY_DRAWS`
    draws of each component (drawn from the fit's final key), and those draws. A non-finite mixture gets none."""
    mix = result.mixture
    if not all(np.all(np.isfinite(np.asarray(leaf))) for leaf in mix):
        return tree
    key = jax.random.fold_in(result.state.key, RESPONSIBILITY_STREAM)
    draws = component_draws(key, mix)
    resp = mixture_responsibilities(mdp, mix, stage.reward, demos, draws)
    tree["responsibilities"] = xr.DataTree(responsibilities_dataset(resp, draws=draws))
    return tree


# ------------------------------------------------------------------------------------------ checkpoints


def checkpoint_lock(path):
    """Hold an exclusive lock on checkpoint ``path`` for the duration of a run (``None``: no lock), a
    :func:`psirl.files.file_lock`.

    Raises
    ------
    ValueError
        If another running fit holds it: two runs sharing one checkpoint would overwrite each other's state.
    """
    return file_lock(path, kind="checkpoint", holder="fit")


def save_checkpoint(path, state, rows: list[dict], config: dict, *, fingerprint: dict | None = None) -> Path:
    """Write an MCEM state (its key included), the history so far, the config and the run's
    :func:`psirl.files.fingerprint`, atomically."""
    mix = state.mixture
    ds = xr.Dataset(
        {
            "key_data": (("key_word",), np.asarray(jax.random.key_data(state.key))),
            "weights": (("component",), np.asarray(mix.weights)),
            "means": (("component", "weight"), np.asarray(mix.means)),
            "covariances": (COVARIANCE_DIMS, np.asarray(mix.covariances)),
            **{k: (("iteration",), np.asarray([r[k] for r in rows])) for k in (rows[0] if rows else {})},
        },
        attrs={
            "kind": "psirl.mcem_checkpoint",
            "n_samples": int(state.n_samples),
            "iteration": int(state.iteration),
            "stable_count": int(state.stable_count),
            "converged": int(state.converged),
            "key_impl": str(jax.random.key_impl(state.key)),
            "config": json.dumps(config),
            "fingerprint": json.dumps(fingerprint or {}),
            "psirl_version": psirl_version(),
        },
    )
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def _read_checkpoint(path):
    ds = open_dataset(path, "checkpoint")
    if ds.attrs.get("kind") != "psirl.mcem_checkpoint":
        raise ValueError(f"{path} is not a psirl MCEM checkpoint (attribute kind={ds.attrs.get('kind')!r})")
    try:
        key = jax.random.wrap_key_data(jnp.asarray(ds["key_data"].values), impl=ds.attrs["key_impl"])
        mixture = GaussianMixture(*(jnp.asarray(ds[k].values) for k in ("weights", "means", "covariances")))
        state = MCEMState(
            key,
            mixture,
            int(ds.attrs["n_samples"]),
            int(ds.attrs["iteration"]),
            int(ds.attrs["stable_count"]),
            bool(ds.attrs["converged"]),
        )
        config = json.loads(ds.attrs["config"])
        saved_fingerprint = json.loads(ds.attrs.get("fingerprint", "{}"))
    except KeyError as err:
        raise ValueError(f"checkpoint {path} lacks {err}") from None
    except (TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"checkpoint {path}: an attribute is not valid JSON ({err})") from None
    names = [*MCEMInfo._fields, "evd_mixture_mean", "stable_count"]
    columns = {k: ds[k].values for k in names if k in ds}
    n_rows = int(ds.sizes.get("iteration", 0))
    rows = [{k: v[i].item() for k, v in columns.items()} for i in range(n_rows)]
    return state, rows, config, saved_fingerprint


def load_checkpoint(path):
    """Read a checkpoint: ``(MCEMState, history rows, config dict)`` (no check that it fits a run: see
    :func:`resume_checkpoint`)."""
    state, rows, config, _ = _read_checkpoint(path)
    return state, rows, config


def resume_checkpoint(path, *, config: dict, fingerprint: dict) -> tuple[Any, list[dict], list[str]]:
    """Read checkpoint ``path`` for a run with ``config`` and :func:`psirl.files.fingerprint` ``fingerprint``.

    The checkpoint must come from the same run: every fingerprint part equal and every config field equal
    except :data:`EXTENDABLE` ones (``max_iterations`` may be raised to extend a run, or lowered down to the
    checkpoint's iteration).

    Returns
    -------
    tuple
        ``(state, rows, notes)``, ``notes`` saying what was extended.

    Raises
    ------
    ValueError
        Naming what differs (the fingerprint parts, the config keys with both values), or when the checkpoint
        has no fingerprint (written by an older psirl: it cannot be matched to a run).
    """
    state, rows, saved_config, saved_fingerprint = _read_checkpoint(path)
    problems = []
    if not saved_fingerprint:
        problems.append("it has no run fingerprint (written by an older psirl), so it cannot be matched to this run")
    else:
        parts = sorted(set(saved_fingerprint) | set(fingerprint))
        differ = [p for p in parts if saved_fingerprint.get(p) != fingerprint.get(p)]
        differ = [p for p in differ if p != "config"]  # config differences are named key by key below
        if differ:
            verb = "differs" if len(differ) == 1 else "differ"
            problems.append(f"its {', '.join(differ)} {verb} from this run's")
    keys = sorted((set(saved_config) | set(config)) - set(EXTENDABLE))
    changed = [k for k in keys if saved_config.get(k) != config.get(k)]
    if changed:
        listed = ", ".join(f"{k} (checkpoint {saved_config.get(k)!r}, this run {config.get(k)!r})" for k in changed)
        problems.append(f"it was written with a different config: {listed}")
    notes = []
    old_max, new_max = saved_config.get("max_iterations"), config.get("max_iterations")
    if old_max != new_max:
        if new_max is not None and state.iteration > new_max:
            problems.append(
                f"it is at iteration {state.iteration}, past this run's max_iterations {new_max} (checkpoint "
                f"{old_max!r})"
            )
        else:
            notes.append(f"max_iterations changed from {old_max} to {new_max}: run extended")
    if problems:
        raise ValueError(
            f"checkpoint {path} belongs to another run: {'; '.join(problems)}. Delete it or give another "
            "checkpoint file"
        )
    return state, rows, notes
