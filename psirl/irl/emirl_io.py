"""An EM-MLIRL fit as an ``xarray.DataTree`` (:mod:`psirl.results` layout).

:func:`emirl_datatree` converts a :class:`psirl.irl.emirl.EMIRLResult`:

- ``posterior``: ``W[chain, draw, weight]`` with one chain and one draw per component (``draw`` k is component
  k), so that ``az.summary`` and ``az.plot_trace(tree, var_names=["W"])`` read it like every other result;
  ``rewards``: ``reward[chain, draw, state]`` of each component;
- ``components``: ``weights[component]`` (alpha), ``W[component, weight]``, ``component_reward[component, state]``
  and ``mean_reward[state]``, the alpha-weighted mean reward (the result's headline reward);
- ``responsibilities``: ``responsibilities[demo, component]`` of the training demos (:mod:`psirl.responsibilities`;
  point components, so at the means and over draws agree);
- ``optimization``: per EM iteration (dim ``epoch``, as every optimization group) the mixture log-likelihood
  (with its ``scale``), the largest responsibility change, the largest per-demo-step gradient norm and the number
  of empty components; attrs ``converged``, ``wall_time``;
- ``observed_data``: the demos; ``log_likelihood`` (with ``mdp``): each demo's maxent-form log g under each
  component.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from psirl.heldout import attach_log_likelihood
from psirl.io import demos_dataset
from psirl.mdp import Demos
from psirl.responsibilities import responsibilities_dataset
from psirl.results import likelihood_scale, posterior_groups, result_root_attrs

__all__ = ["emirl_datatree"]


def emirl_datatree(result, demos: Demos, *, seed=None, mdp=None) -> xr.DataTree:
    """An :class:`~psirl.irl.emirl.EMIRLResult` as a DataTree (see the module docstring)."""
    params = np.asarray(result.params)
    rewards = np.asarray(result.rewards)
    weights = np.asarray(result.weights)
    groups = posterior_groups(params[None], rewards[None])
    components = xr.Dataset(
        {
            "weights": (("component",), weights),
            "W": (("component", "weight"), params),
            "component_reward": (("component", "state"), rewards),
            "mean_reward": (("state",), weights @ rewards),
        },
        coords={"component": np.arange(len(weights))},
    )
    optimization = xr.Dataset(
        # dim "epoch" as every optimization group (psirl.checks, psirl.plots read it): one entry per EM iteration
        {name: (("epoch",), np.asarray(values)) for name, values in result.history.items()},
        attrs={"converged": int(result.converged), "wall_time": float(result.wall_time)},
    )
    optimization["log_likelihood"].attrs["scale"] = likelihood_scale(result.config)
    attrs = result_root_attrs("emirl", result.config, seed, {"reward_model": result.reward_model})
    attrs["converged"] = int(result.converged)
    tree = xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs=attrs),
            **groups,
            "components": components,
            "responsibilities": responsibilities_dataset(result.responsibilities),
            "optimization": optimization,
            "observed_data": demos_dataset(demos),
        }
    )
    return tree if mdp is None else attach_log_likelihood(tree, mdp)
