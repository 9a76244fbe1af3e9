"""A GPIRL fit as an ``xarray.DataTree`` (:mod:`psirl.results` layout), and its reward on new features.

:func:`gpirl_datatree` converts a :class:`psirl.irl.gpirl.GPIRLResult`: one chain of one draw, as the other
point fits, with the inducing points stored so that :func:`reward_on_features` (the GP mean
``K_{new,u} K_uu^{-1} u``) moves the reward to any world with the same features from the file alone.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from psirl.heldout import attach_log_likelihood
from psirl.io import demos_dataset
from psirl.irl.gpirl import (
    RESTART_AGREEMENT_RTOL,
    STOP_REASONS,
    GPIRLConfig,
    flatten_params,
    gp_reward,
    restarts_agreeing,
    unflatten_params,
)
from psirl.likelihood import scale_description
from psirl.mdp import Demos
from psirl.results import posterior_groups, result_config, result_root_attrs

__all__ = ["gpirl_datatree", "is_gpirl", "reward_on_features", "result_on_features", "result_on_world"]


def gpirl_datatree(result, demos: Demos, *, seed=None, mdp=None) -> xr.DataTree:
    """A :class:`~psirl.irl.gpirl.GPIRLResult` as a DataTree (one chain of one draw).

    - ``posterior``: ``W[chain, draw, weight]``, the flat parameters ``[log lambda (D), log beta, u (m)]``
      (:func:`psirl.irl.gpirl.flatten_params`), and the same as ``lambda[chain, draw, feature]``,
      ``beta[chain, draw]``, ``u[chain, draw, inducing]``; ``rewards``: the reward on the training world;
    - ``inducing``: ``states[inducing]`` (of the training world) and ``features[inducing, feature]``, ``X_u``;
    - ``optimization``: per restart and iteration the objective ``J`` and its gradient norm (NaN past each
      restart's ``n_iterations``), per restart ``final_objective``, ``n_iterations``, ``n_evaluations`` and
      ``stop_reason`` (codes of :data:`psirl.irl.gpirl.STOP_REASONS`, also in the attrs); attrs ``converged``
      (the kept restart), ``best_restart``, ``restarts_agreeing`` (within
      :data:`psirl.irl.gpirl.RESTART_AGREEMENT_RTOL`), ``objective_spread`` (best minus worst finite final
      objective), ``wall_time`` and the objective's terms at the kept parameters;
    - ``observed_data``: the demos; with ``mdp`` (the world's) also ``log_likelihood``.
    """
    params = result.params
    flat = np.asarray(flatten_params(params))
    groups = posterior_groups(flat[None, None], np.asarray(result.reward)[None, None])
    lam = np.exp(np.asarray(params.log_lambda))
    posterior = groups["posterior"].assign(
        {
            "lambda": (("chain", "draw", "feature"), lam[None, None]),
            "beta": (("chain", "draw"), np.exp(np.asarray(params.log_beta))[None, None]),
            "u": (("chain", "draw", "inducing"), np.asarray(params.u)[None, None]),
        }
    )
    posterior = posterior.assign_coords(feature=np.arange(lam.size), inducing=np.arange(np.asarray(params.u).size))
    x_u = np.asarray(result.inducing_features)
    inducing = xr.Dataset(
        {
            "states": (("inducing",), np.asarray(result.inducing, np.int64)),
            "features": (("inducing", "feature"), x_u),
        },
        coords={"inducing": np.arange(x_u.shape[0]), "feature": np.arange(x_u.shape[1])},
    )
    finals = np.asarray(result.final_objective, dtype=float)
    finite = finals[np.isfinite(finals)]
    terms = {f"objective_{name}": float(value) for name, value in result.terms._asdict().items()}
    optimization = xr.Dataset(
        {
            "objective": (("restart", "iteration"), np.asarray(result.objective)),
            "grad_norm": (("restart", "iteration"), np.asarray(result.grad_norm)),
            "final_objective": (("restart",), finals),
            "n_iterations": (("restart",), np.asarray(result.n_iterations, np.int64)),
            "n_evaluations": (("restart",), np.asarray(result.n_evaluations, np.int64)),
            "stop_reason": (("restart",), np.asarray(result.stop_reason, np.int64)),
        },
        coords={"restart": np.arange(len(finals)), "iteration": np.arange(np.asarray(result.objective).shape[1])},
        attrs={
            "converged": int(result.converged),
            "best_restart": int(result.best),
            "restarts_agreeing": restarts_agreeing(finals),
            "agreement_rtol": RESTART_AGREEMENT_RTOL,
            "objective_spread": float(finite.max() - finite.min()) if finite.size else float("nan"),
            "stop_reasons": ", ".join(f"{code}: {name}" for code, name in STOP_REASONS.items()),
            "wall_time": float(result.wall_time),
            "likelihood_scale": scale_description(result.config["gradient_scale"]),
            **terms,
        },
    )
    attrs = result_root_attrs(result.method, result.config, seed, {"reward_model": "gp"})
    tree = xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs=attrs),
            "posterior": posterior,
            "rewards": groups["rewards"],
            "inducing": inducing,
            "optimization": optimization,
            "observed_data": demos_dataset(demos),
        }
    )
    return tree if mdp is None else attach_log_likelihood(tree, mdp)


def is_gpirl(tree: xr.DataTree) -> bool:
    """Whether ``tree`` is a GPIRL result (method ``gpirl`` with its ``inducing`` group)."""
    return tree.attrs.get("method") == "gpirl" and "inducing" in tree.children


def reward_on_features(tree: xr.DataTree, features) -> np.ndarray:
    """A GPIRL result's reward ``r[s] = K_{new,u} K_uu^{-1} u`` on ``features[S, D]`` (another world's with the
    same feature definition, or the training world's), from the file alone.

    Raises
    ------
    ValueError
        If ``tree`` is not a GPIRL result, or ``features`` do not have the inducing points' ``D`` columns.
    """
    import jax.numpy as jnp

    if not is_gpirl(tree):
        raise ValueError("not a GPIRL result (no method 'gpirl' with an inducing group)")
    x_u = np.asarray(tree["inducing"]["features"].values)
    f = np.asarray(features)
    if f.ndim != 2 or f.shape[1] != x_u.shape[1]:
        raise ValueError(
            f"features have shape {f.shape} but the GPIRL result's inducing points have {x_u.shape[1]} features: "
            "the world's features are not the ones the reward was fitted on"
        )
    if not np.all(np.isfinite(f)):
        raise ValueError("features contain NaN or inf")
    config = {**_config_defaults(), **result_config(tree)}
    flat = np.asarray(tree["posterior"]["W"].values).reshape(-1, x_u.shape[1] + 1 + x_u.shape[0])[0]
    dtype = jnp.asarray(f).dtype if np.issubdtype(f.dtype, np.floating) else jnp.float32
    params = unflatten_params(jnp.asarray(flat, dtype), x_u.shape[1])
    reward = gp_reward(
        params, jnp.asarray(f, dtype), jnp.asarray(x_u, dtype), noise=config["noise"], jitter=config["jitter"]
    )
    return np.asarray(reward)


def result_on_features(tree: xr.DataTree, features) -> xr.DataTree:
    """A copy of a GPIRL result whose ``rewards`` are :func:`reward_on_features` of ``features`` (a new
    world's), without the training demos' ``log_likelihood`` group, so that the commands that read a result's
    reward (``psirl evaluate``, ``psirl compare-fits``) score it on that world."""
    reward = reward_on_features(tree, features)
    out = tree.copy(deep=True)
    if "log_likelihood" in out.children:
        del out["log_likelihood"]
    out["rewards"] = xr.DataTree(
        xr.Dataset({"reward": (("chain", "draw", "state"), reward[None, None])}, coords={"chain": [0], "draw": [0]})
    )
    out.attrs["reward_on"] = "features of the world evaluated (GP mean K_new,u K_uu^-1 u)"
    return out


def result_on_world(tree: xr.DataTree, world) -> xr.DataTree:
    """``tree`` with its reward on ``world``: a GPIRL result's reward moved onto ``world.features``
    (:func:`result_on_features`; any world with the training world's feature definition, so ``psirl evaluate``
    scores it on new layouts), any other result unchanged."""
    return result_on_features(tree, world.features) if is_gpirl(tree) else tree


def _config_defaults() -> dict:
    config = GPIRLConfig()
    return {"noise": config.noise, "jitter": config.jitter}
