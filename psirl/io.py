"""Files: worlds, demos and results as netCDF (h5netcdf engine); results are ``xarray.DataTree`` s.

No pickle anywhere: everything is arrays plus JSON-encoded attributes. Writes are atomic (a temporary file in
the same folder, then ``os.replace``), so an interrupted write never leaves a file that looks complete.

Result layout (design.md section 11), readable by ArviZ 1.x:

- ``posterior``: ``W[chain, draw, weight]`` (one draw for point estimates) and ``reward[chain, draw, state]``;
- ``sample_stats``: per-draw statistics where the method has them;
- method groups: ``optimization`` (MaxEnt-style fits), ``mixture`` / ``mcem`` (SIRL), ...;
- ``observed_data``: the demos; root attrs: ``method``, ``config`` (JSON), ``seed``, ``psirl_version``.
"""

from __future__ import annotations

import json
import os
import tempfile
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import xarray as xr

from psirl.mdp import Demos, World, make_demos, make_mdp

__all__ = [
    "psirl_version",
    "atomic_write",
    "save_world",
    "load_world",
    "save_demos",
    "load_demos",
    "demos_dataset",
    "point_fit_datatree",
    "save_result",
    "load_result",
]

ENGINE = "h5netcdf"


def psirl_version() -> str:
    try:
        return version("psirl")
    except PackageNotFoundError:  # running from a source tree without installation
        return "0+unknown"


def atomic_write(path, write) -> Path:
    """Call ``write(tmp_path)`` then move the temporary file onto ``path`` (same folder, atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def _open(path, kind: str) -> xr.Dataset:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{kind} file not found: {path}")
    try:
        with xr.open_dataset(path, engine=ENGINE) as ds:
            return ds.load()
    except Exception as err:  # h5py/xarray raise many types for corrupt files
        raise ValueError(f"cannot read {kind} file {path}: not a valid netCDF file ({err})") from err


# --- worlds -------------------------------------------------------------------------------------------


def save_world(world: World, path) -> Path:
    """Save a world: ``features[state, feature]``, ``true_reward[state]``, ``successors`` / ``probs``
    ``[state, action, successor]``, ``init_dist[state]``, ``objects[object, field]`` and the settings."""
    ds = xr.Dataset(
        {
            "features": (("state", "feature"), np.asarray(world.features)),
            "true_reward": (("state",), np.asarray(world.true_reward)),
            "successors": (("state", "action", "successor"), np.asarray(world.mdp.successors)),
            "probs": (("state", "action", "successor"), np.asarray(world.mdp.probs)),
            "init_dist": (("state",), np.asarray(world.mdp.init_dist)),
            "objects": (("object", "field"), np.asarray(world.objects, dtype=np.int32).reshape(-1, 4)),
        },
        coords={"field": ["x", "y", "inner", "outer"]},
        attrs={
            "kind": "psirl.world",
            "discount": float(world.mdp.discount),
            "grid_size": int(world.grid_size),
            "settings": json.dumps(world.settings),
            "psirl_version": psirl_version(),
        },
    )
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def load_world(path) -> World:
    """Load and re-validate a world written by :func:`save_world`."""
    ds = _open(path, "world")
    if ds.attrs.get("kind") != "psirl.world":
        raise ValueError(f"{path} is not a psirl world file (attribute kind={ds.attrs.get('kind')!r})")
    try:
        mdp = make_mdp(ds["successors"].values, ds["probs"].values, ds.attrs["discount"], ds["init_dist"].values)
        features = ds["features"].values
        if not np.all(np.isfinite(features)):
            raise ValueError("features contain NaN or inf")
        return World(
            mdp=mdp,
            features=jnp.asarray(features),
            true_reward=jnp.asarray(ds["true_reward"].values),
            grid_size=int(ds.attrs["grid_size"]),
            objects=ds["objects"].values.astype(np.int32),
            settings=json.loads(ds.attrs["settings"]),
        )
    except KeyError as err:
        raise ValueError(f"world file {path} lacks {err}") from err


# --- demos --------------------------------------------------------------------------------------------


def demos_dataset(demos: Demos) -> xr.Dataset:
    """Demos as a Dataset with dims ``(demo, step)`` (also the ``observed_data`` group of results)."""
    return xr.Dataset(
        {
            "states": (("demo", "step"), np.asarray(demos.states, dtype=np.int32)),
            "actions": (("demo", "step"), np.asarray(demos.actions, dtype=np.int32)),
            "mask": (("demo", "step"), np.asarray(demos.mask, dtype=np.int8)),
        }
    )


def save_demos(demos: Demos, path, *, attrs: dict | None = None) -> Path:
    ds = demos_dataset(demos)
    ds.attrs.update({"kind": "psirl.demos", "psirl_version": psirl_version(), **(attrs or {})})
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def load_demos(path, *, world: World | None = None) -> Demos:
    """Load demos; with ``world`` given, state and action indices are checked against its MDP."""
    ds = _open(path, "demos")
    if ds.attrs.get("kind") != "psirl.demos":
        raise ValueError(f"{path} is not a psirl demos file (attribute kind={ds.attrs.get('kind')!r})")
    try:
        states, actions, mask = ds["states"].values, ds["actions"].values, ds["mask"].values.astype(bool)
    except KeyError as err:
        raise ValueError(f"demos file {path} lacks {err}") from err
    n_states = world.mdp.n_states if world is not None else None
    n_actions = world.mdp.n_actions if world is not None else None
    return make_demos(states, actions, mask, n_states=n_states, n_actions=n_actions)


# --- results ------------------------------------------------------------------------------------------


def _root_attrs(method: str, config: dict, seed, extra: dict | None = None) -> dict:
    return {
        "kind": "psirl.result",
        "method": method,
        "config": json.dumps(config),
        "seed": -1 if seed is None else int(seed),
        "psirl_version": psirl_version(),
        **(extra or {}),
    }


def point_fit_datatree(result, demos: Demos, *, seed=None) -> xr.DataTree:
    """A MaxEnt / Deep MaxEnt :class:`~psirl.irl.maxent.PointFitResult` as a DataTree (one posterior draw)."""
    posterior = xr.Dataset(
        {
            "W": (("chain", "draw", "weight"), np.asarray(result.params)[None, None]),
            "reward": (("chain", "draw", "state"), np.asarray(result.reward)[None, None]),
        }
    )
    optimization = xr.Dataset(
        {
            "log_likelihood": (("epoch",), np.asarray(result.log_likelihood)),
            "grad_norm": (("epoch",), np.asarray(result.grad_norm)),
        },
        attrs={"converged": int(result.converged), "wall_time": float(result.wall_time)},
    )
    attrs = _root_attrs(result.method, result.config, seed, {"reward_model": result.reward_model})
    return xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs=attrs),
            "posterior": posterior,
            "optimization": optimization,
            "observed_data": demos_dataset(demos),
        }
    )


def save_result(tree: xr.DataTree, path) -> Path:
    """Save a result DataTree as netCDF (atomic)."""
    return atomic_write(path, lambda tmp: tree.to_netcdf(tmp, engine=ENGINE))


def load_result(path) -> xr.DataTree:
    """Load a result DataTree written by :func:`save_result` (fully into memory)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"result file not found: {path}")
    try:
        with xr.open_datatree(path, engine=ENGINE) as tree:
            tree = tree.load()
    except Exception as err:
        raise ValueError(f"cannot read result file {path}: not a valid netCDF file ({err})") from err
    if tree.attrs.get("kind") != "psirl.result" or "posterior" not in tree.children:
        raise ValueError(f"{path} is not a psirl result file (no posterior group / kind attribute)")
    return tree


def sirl_datatree(result, stage, demos: Demos, *, method: str = "sirl", seed=None, extra_attrs=None) -> xr.DataTree:
    """An MCEM :class:`~psirl.irl.sirl.SIRLResult` as a DataTree.

    ``posterior``: draws of ``W`` from the final mixture and their rewards; ``sample_stats``: each draw's
    mixture log density; ``mixture``: alpha, mu, Sigma, and the rewards of the mixture mean and of each
    component mean; ``mcem``: the per-iteration history; ``observed_data``: the demos.
    """
    from psirl.irl.sirl import mixture_mean
    from psirl.mixture import log_prob

    mix = result.mixture
    draws = np.asarray(result.draws)
    rewards = np.asarray(stage.reward(jnp.asarray(draws))).T  # [draw, state]
    mean_w = mixture_mean(mix)
    posterior = xr.Dataset(
        {
            "W": (("chain", "draw", "weight"), draws[None]),
            "reward": (("chain", "draw", "state"), rewards[None]),
        }
    )
    sample_stats = xr.Dataset({"lp": (("chain", "draw"), np.asarray(log_prob(mix, jnp.asarray(draws)))[None])})
    mixture = xr.Dataset(
        {
            "weights": (("component",), np.asarray(mix.weights)),
            "means": (("component", "weight"), np.asarray(mix.means)),
            "covariances": (("component", "weight", "weight_bis"), np.asarray(mix.covariances)),
            "mean_W": (("weight",), np.asarray(mean_w)),
            "mean_reward": (("state",), np.asarray(stage.reward(mean_w[None]))[:, 0]),
            "component_reward": (("component", "state"), np.asarray(stage.reward(mix.means)).T),
        }
    )
    mcem = xr.Dataset({k: (("iteration",), np.asarray(v)) for k, v in result.history.items()})
    mcem.attrs.update({"converged": int(result.converged), "n_iterations": int(result.state.iteration)})
    attrs = _root_attrs(method, result.config, seed, extra_attrs)
    attrs["converged"] = int(result.converged)
    return xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs=attrs),
            "posterior": posterior,
            "sample_stats": sample_stats,
            "mixture": mixture,
            "mcem": mcem,
            "observed_data": demos_dataset(demos),
        }
    )


def save_checkpoint(path, state, rows: list[dict], config: dict) -> Path:
    """Write an MCEM state (its key included) and the history so far, atomically."""
    import jax

    mix = state.mixture
    ds = xr.Dataset(
        {
            "key_data": (("key_word",), np.asarray(jax.random.key_data(state.key))),
            "weights": (("component",), np.asarray(mix.weights)),
            "means": (("component", "weight"), np.asarray(mix.means)),
            "covariances": (("component", "weight", "weight_bis"), np.asarray(mix.covariances)),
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
            "psirl_version": psirl_version(),
        },
    )
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def load_checkpoint(path):
    """Read a checkpoint: ``(MCEMState, history rows, config dict)``."""
    import jax

    from psirl.irl.sirl import MCEMInfo, MCEMState
    from psirl.mixture import GaussianMixture

    ds = _open(path, "checkpoint")
    if ds.attrs.get("kind") != "psirl.mcem_checkpoint":
        raise ValueError(f"{path} is not a psirl MCEM checkpoint")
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
    names = [*MCEMInfo._fields, "evd_mixture_mean", "stable_count"]
    columns = {k: ds[k].values for k in names if k in ds}
    n_rows = int(ds.sizes.get("iteration", 0))
    rows = [{k: v[i].item() for k, v in columns.items()} for i in range(n_rows)]
    return state, rows, json.loads(ds.attrs["config"])
