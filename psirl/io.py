"""Files: worlds, demos and results as netCDF (h5netcdf engine); results are ``xarray.DataTree`` s.

No pickle anywhere: everything is arrays plus JSON-encoded attributes. Writes are atomic (a temporary file in
the same folder, then ``os.replace``), so an interrupted write never leaves a file that looks complete; the
temporary file of a writer killed outright (``kill -9``) is removed by the next write of the same target.

Every file is validated as a whole when it is loaded (:func:`load_world`, :func:`load_demos`,
:func:`load_result`, :func:`load_checkpoint`), with the checks the builders apply, and errors name the file.

Result layout (design.md section 11), readable by ArviZ 1.x:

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
- ``observed_data``: the demos; root attrs: ``method``, ``config`` (JSON), ``seed``, ``psirl_version``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import xarray as xr

from psirl.mdp import Demos, World, check_demo_dynamics, check_world, make_demos, make_mdp

__all__ = [
    "psirl_version",
    "atomic_write",
    "save_world",
    "load_world",
    "save_demos",
    "load_demos",
    "demos_dataset",
    "point_fit_datatree",
    "posterior_groups",
    "reward_draws",
    "save_result",
    "load_result",
    "fingerprint",
    "save_checkpoint",
    "load_checkpoint",
    "resume_checkpoint",
    "checkpoint_lock",
    "RESULT_GROUPS",
    "check_result",
    "nonfinite_parameters",
    "remove_stale_temporaries",
]

ENGINE = "h5netcdf"


def psirl_version() -> str:
    try:
        return version("psirl")
    except PackageNotFoundError:  # running from a source tree without installation
        return "0+unknown"


def _temp_pattern(name: str) -> re.Pattern:
    """Temporary files of target ``name``: ``.NAME.PID.RANDOM.tmp`` (see :func:`atomic_write`)."""
    return re.compile(rf"^\.{re.escape(name)}\.(\d+)\.[^.]+\.tmp$")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temporaries(path) -> list[Path]:
    """Remove temporary files left beside ``path`` by writers that no longer run (e.g. killed by ``kill -9``).

    A temporary file is ``.NAME.PID.RANDOM.tmp`` beside ``NAME``; it is stale when process ``PID`` is gone. A
    live writer's temporary file (another process writing the same target right now) is left alone.
    Returns the files removed.
    """
    path = Path(path)
    pattern = _temp_pattern(path.name)
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = pattern.match(entry.name)
        if match and not _pid_alive(int(match.group(1))):
            try:
                entry.unlink()
                removed.append(entry)
            except OSError:  # removed meanwhile by another writer: fine
                pass
    return removed


def atomic_write(path, write) -> Path:
    """Call ``write(tmp_path)`` then move the temporary file onto ``path`` (same folder, atomic).

    Stale temporary files of the same target (from writers killed outright) are removed first. Errors name
    ``path``, never the hidden temporary file.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {path}: it is a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except Exception as err:
        _remove(tmp)
        text = str(err)
        if tmp in text or Path(tmp).name in text:
            message = text.replace(tmp, str(path)).replace(Path(tmp).name, path.name)
            try:
                renamed = type(err)(f"cannot write {path}: {message}")
            except Exception:
                renamed = OSError(f"cannot write {path}: {message}")
            raise renamed from None
        raise
    except BaseException:  # KeyboardInterrupt, SystemExit: no partial file is left, and nothing to rename
        _remove(tmp)
        raise
    return path


def _remove(tmp: str) -> None:
    if os.path.exists(tmp):
        os.remove(tmp)


def _open(path, kind: str) -> xr.Dataset:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{kind} file not found: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"{kind} file {path} is a directory, not a netCDF file")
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
    """Load and re-validate a world written by :func:`save_world` (the MDP as :func:`~psirl.mdp.make_mdp`
    checks it, then the whole world as :func:`~psirl.mdp.check_world` does); errors name the file."""
    ds = _open(path, "world")
    if ds.attrs.get("kind") != "psirl.world":
        raise ValueError(f"{path} is not a psirl world file (attribute kind={ds.attrs.get('kind')!r})")
    try:
        settings_text = ds.attrs["settings"]
        try:
            settings = json.loads(settings_text)
        except (TypeError, json.JSONDecodeError) as err:
            raise ValueError(f"attribute 'settings' is not valid JSON ({err})") from None
        if not isinstance(settings, dict):
            raise ValueError(f"attribute 'settings' must be a JSON object, got {type(settings).__name__}")
        try:
            grid_size = int(ds.attrs["grid_size"])
        except (TypeError, ValueError):
            raise ValueError(f"attribute 'grid_size' must be an integer, got {ds.attrs['grid_size']!r}") from None
        mdp = make_mdp(ds["successors"].values, ds["probs"].values, ds.attrs["discount"], ds["init_dist"].values)
        objects = ds["objects"].values
        if not np.all(np.isfinite(objects)) or not np.array_equal(objects, np.round(objects)):
            raise ValueError("objects must hold integers (x, y, inner, outer)")
        world = World(
            mdp=mdp,
            features=jnp.asarray(ds["features"].values),
            true_reward=jnp.asarray(ds["true_reward"].values),
            grid_size=grid_size,
            objects=objects.astype(np.int32),
            settings=settings,
        )
        return check_world(world)
    except KeyError as err:
        raise ValueError(f"world file {path} lacks {err}") from err
    except ValueError as err:
        raise ValueError(f"world file {path}: {err}") from None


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
    """Load and validate demos: integer states and actions, a 0/1 prefix mask; with ``world`` given, indices
    are checked against its MDP and every step must be possible under its dynamics
    (:func:`~psirl.mdp.check_demo_dynamics`). Errors name the file."""
    ds = _open(path, "demos")
    if ds.attrs.get("kind") != "psirl.demos":
        raise ValueError(f"{path} is not a psirl demos file (attribute kind={ds.attrs.get('kind')!r})")
    try:
        states, actions, mask = ds["states"].values, ds["actions"].values, ds["mask"].values
    except KeyError as err:
        raise ValueError(f"demos file {path} lacks {err}") from err
    try:
        if mask.size and not np.all(np.isin(mask, (0, 1))):
            bad = np.unique(mask[~np.isin(mask, (0, 1))])
            raise ValueError(f"mask values must be 0 or 1, got {bad[:5].tolist()}")
        demos = make_demos(states, actions, mask.astype(bool))
        if world is not None:
            demos = check_demo_dynamics(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"demos file {path}: {err}") from None
    return demos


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
    """``reward[chain, draw, state]`` of a result: the ``rewards`` group (files written before it existed kept
    the variable in ``posterior``; those still load)."""
    from psirl.heldout import reward_draws as _reward_draws

    return _reward_draws(tree)


def _with_log_likelihood(tree: xr.DataTree, mdp) -> xr.DataTree:
    if mdp is None:
        return tree
    from psirl.heldout import attach_log_likelihood

    return attach_log_likelihood(tree, mdp)


def point_fit_datatree(result, demos: Demos, *, seed=None, mdp=None) -> xr.DataTree:
    """A MaxEnt / Deep MaxEnt :class:`~psirl.irl.maxent.PointFitResult` as a DataTree (one chain of one draw).

    With ``mdp`` (the world's) the ``log_likelihood`` group is added (one draw: usable by held-out scores,
    not by LOO).
    """
    groups = posterior_groups(np.asarray(result.params)[None, None], np.asarray(result.reward)[None, None])
    optimization = xr.Dataset(
        {
            "log_likelihood": (("epoch",), np.asarray(result.log_likelihood)),
            "grad_norm": (("epoch",), np.asarray(result.grad_norm)),
        },
        attrs={"converged": int(result.converged), "wall_time": float(result.wall_time)},
    )
    optimization["log_likelihood"].attrs["scale"] = _likelihood_scale(result.config)
    attrs = _root_attrs(result.method, result.config, seed, {"reward_model": result.reward_model})
    tree = xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs=attrs),
            **groups,
            "optimization": optimization,
            "observed_data": demos_dataset(demos),
        }
    )
    return _with_log_likelihood(tree, mdp)


def _likelihood_scale(config: dict) -> str:
    """The scale a fit's reported log g is on (``gradient_scale`` of its config; older fits: the sum)."""
    from psirl.likelihood import scale_description

    return scale_description(config.get("gradient_scale", "sum"))


def save_result(tree: xr.DataTree, path) -> Path:
    """Save a result DataTree as netCDF (atomic)."""
    return atomic_write(path, lambda tmp: tree.to_netcdf(tmp, engine=ENGINE))


def load_result(path) -> xr.DataTree:
    """Load a result DataTree written by :func:`save_result` (fully into memory)."""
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


def sirl_datatree(
    result, stage, demos: Demos, *, method: str = "sirl", seed=None, extra_attrs=None, mdp=None
) -> xr.DataTree:
    """An MCEM :class:`~psirl.irl.sirl.SIRLResult` as a DataTree.

    ``posterior``: draws of ``W`` from the final mixture (one chain); ``rewards``: their rewards;
    ``sample_stats``: each draw's mixture log density; ``mixture``: alpha, mu, Sigma, and the rewards of the
    mixture mean and of each component mean; ``mcem``: the per-iteration history; ``observed_data``: the demos;
    ``log_likelihood`` (with ``mdp``): each demo's maxent-form log-likelihood under each draw.
    """
    from psirl.irl.mcem import mixture_mean
    from psirl.mixture import log_prob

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
            "covariances": (("component", "weight", "weight_bis"), np.asarray(mix.covariances)),
            "mean_W": (("weight",), np.asarray(mean_w)),
            "mean_reward": (("state",), np.asarray(stage.reward(mean_w[None]))[:, 0]),
            "component_reward": (("component", "state"), np.asarray(stage.reward(mix.means)).T),
        }
    )
    mcem = xr.Dataset({k: (("iteration",), np.asarray(v)) for k, v in result.history.items()})
    if "mean_log_likelihood" in mcem.data_vars:
        mcem["mean_log_likelihood"].attrs["scale"] = _likelihood_scale(result.config)
    mcem.attrs.update({"converged": int(result.converged), "n_iterations": int(result.state.iteration)})
    attrs = _root_attrs(method, result.config, seed, extra_attrs)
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
    return _with_log_likelihood(tree, mdp)


# --- MCEM checkpoints ---------------------------------------------------------------------------------

#: Config fields a resumed run may change: raising ``max_iterations`` extends a run.
EXTENDABLE = ("max_iterations",)


def _digest(value) -> str:
    """sha256 of a value: a pytree of arrays (JAX keys by their key data), numbers, strings, JSON-able dicts."""
    import jax

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(value):
        if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            h.update(f"key:{jax.random.key_impl(leaf)}".encode())
            leaf = jax.random.key_data(leaf)
        if isinstance(leaf, np.ndarray | np.generic | jax.Array):
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"array:{a.dtype.str}:{a.shape}:".encode())
            h.update(a.tobytes())
        else:
            h.update(f"json:{json.dumps(leaf, sort_keys=True, default=str)};".encode())
    return h.hexdigest()


def fingerprint(**parts) -> dict[str, str]:
    """``{name: sha256 hex digest}`` of each named part of what determines a run (world arrays, demos,
    model, config, seed key, ...): :func:`resume_checkpoint` compares them part by part and names the ones
    that differ."""
    return {name: _digest(value) for name, value in parts.items()}


@contextlib.contextmanager
def checkpoint_lock(path):
    """Hold an exclusive lock on checkpoint ``path`` for the duration of a run (``None``: no lock).

    The lock is ``flock`` on a hidden ``.NAME.lock`` beside the checkpoint (released by the system if the
    process dies, so ``kill -9`` leaves no stale lock; the file is removed on release).

    Raises
    ------
    ValueError
        If another running process holds it: two runs sharing one checkpoint would overwrite each other's state.
    """
    if path is None:
        yield
        return
    try:
        import fcntl
    except ImportError:  # no flock on this platform: run unlocked
        yield
        return
    path = Path(path)
    lock = path.parent / f".{path.name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ValueError(
                f"checkpoint {path} is in use by another running fit (pid {holder}): two runs must not share a "
                "checkpoint file"
            ) from None
        try:  # the lock file may have been removed (released) between open and flock: lock the current one
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        try:
            os.unlink(lock)
        except FileNotFoundError:
            pass
        os.close(fd)


def save_checkpoint(path, state, rows: list[dict], config: dict, *, fingerprint: dict | None = None) -> Path:
    """Write an MCEM state (its key included), the history so far, the config and the run's
    :func:`fingerprint`, atomically."""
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
            "fingerprint": json.dumps(fingerprint or {}),
            "psirl_version": psirl_version(),
        },
    )
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def _read_checkpoint(path):
    import jax

    from psirl.irl.mcem import MCEMInfo, MCEMState
    from psirl.mixture import GaussianMixture

    ds = _open(path, "checkpoint")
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
    """Read checkpoint ``path`` for a run with ``config`` and :func:`fingerprint` ``fingerprint``.

    The checkpoint must come from the same run: every fingerprint part equal and every config field equal
    except :data:`EXTENDABLE` ones (``max_iterations`` may be raised to extend a run, or lowered down to the
    checkpoint's iteration). Returns ``(state, rows, notes)``, ``notes`` saying what was extended.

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
