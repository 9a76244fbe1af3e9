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

__all__ = ["point_fit_datatree"]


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
