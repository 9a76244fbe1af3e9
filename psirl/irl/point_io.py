"""A MaxEnt / Deep MaxEnt point fit as an ``xarray.DataTree`` (:mod:`psirl.results` layout).

:func:`point_fit_datatree` converts a :class:`psirl.irl.maxent.PointFitResult`: one chain of one draw, so
the trees of every method read alike.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from psirl.heldout import attach_log_likelihood
from psirl.io import demos_dataset
from psirl.mdp import Demos
from psirl.results import likelihood_scale, posterior_groups, result_root_attrs

__all__ = ["point_fit_datatree", "bootstrap_datatree"]


def point_fit_datatree(result, demos: Demos, *, seed=None, mdp=None) -> xr.DataTree:
    """A MaxEnt / Deep MaxEnt :class:`~psirl.irl.maxent.PointFitResult` as a DataTree (one chain of one draw).

    ``posterior`` / ``rewards``: the fitted parameters and reward (:func:`psirl.results.posterior_groups`);
    ``optimization``: the per-epoch log-likelihood (with its ``scale``) and gradient norm, attrs
    ``converged`` and ``wall_time``; ``observed_data``: the demos. With ``mdp`` (the world's) the
    ``log_likelihood`` group is added (one draw: usable by held-out scores, not by LOO).
    """
    groups = posterior_groups(np.asarray(result.params)[None, None], np.asarray(result.reward)[None, None])
    optimization = xr.Dataset(
        {
            "log_likelihood": (("epoch",), np.asarray(result.log_likelihood)),
            "grad_norm": (("epoch",), np.asarray(result.grad_norm)),
        },
        attrs={"converged": int(result.converged), "wall_time": float(result.wall_time)},
    )
    optimization["log_likelihood"].attrs["scale"] = likelihood_scale(result.config)
    attrs = result_root_attrs(result.method, result.config, seed, {"reward_model": result.reward_model})
    tree = xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs=attrs),
            **groups,
            "optimization": optimization,
            "observed_data": demos_dataset(demos),
        }
    )
    return tree if mdp is None else attach_log_likelihood(tree, mdp)


def bootstrap_datatree(point: xr.DataTree, boot, *, mdp=None) -> xr.DataTree:
    """A point fit's tree (:func:`point_fit_datatree`) with its bootstrap (:class:`psirl.irl.bootstrap.
    BootstrapResult`): ``posterior`` / ``rewards`` hold the B refits as one chain of B draws, so bounds, EVD
    over draws and held-out scores read them as any distribution's; ``point`` keeps the point fit's ``W`` and
    ``reward`` (the headline, :func:`psirl.results.headline_reward`); ``bootstrap``: each refit's copies of each
    demo (``counts[demo, draw]``), ``converged[draw]`` and ``steps[draw]``, attrs ``n_boot`` and ``wall_time``.
    With ``mdp`` the ``log_likelihood`` group is recomputed over the B draws."""
    tree = point.copy()
    w = point["posterior"]["W"].values[0, 0]
    r = point["rewards"]["reward"].values[0, 0]
    groups = posterior_groups(np.asarray(boot.params)[None], np.asarray(boot.reward)[None])
    tree["posterior"] = xr.DataTree(groups["posterior"])
    tree["rewards"] = xr.DataTree(groups["rewards"])
    tree["point"] = xr.DataTree(xr.Dataset({"W": (("weight",), w), "reward": (("state",), r)}))
    n_boot = int(np.asarray(boot.reward).shape[0])
    tree["bootstrap"] = xr.DataTree(
        xr.Dataset(
            {
                "counts": (("demo", "draw"), np.asarray(boot.counts, dtype=np.int32)),
                "converged": (("draw",), np.asarray(boot.converged, dtype=np.int8)),
                "steps": (("draw",), np.asarray(boot.steps, dtype=np.int32)),
            },
            attrs={"n_boot": n_boot, "wall_time": float(boot.wall_time)},
        )
    )
    if "log_likelihood" in tree.children:
        del tree["log_likelihood"]
    return tree if mdp is None else attach_log_likelihood(tree, mdp)
