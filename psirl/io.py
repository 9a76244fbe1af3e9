"""Worlds and demonstrations as netCDF files (h5netcdf engine): save, load, validate.

No pickle anywhere: everything is arrays plus JSON-encoded attributes. Writes are atomic
(:func:`psirl.files.atomic_write`), so an interrupted write never leaves a file that looks complete.

Every file is validated as a whole when it is loaded (:func:`load_world`, :func:`load_demos`), with the checks
the builders apply, and errors name the file. Results: :mod:`psirl.results`; MCEM checkpoints:
:mod:`psirl.irl.sirl_io`; the file utilities: :mod:`psirl.files`.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import xarray as xr

from psirl.files import ENGINE, atomic_write, open_dataset, psirl_version
from psirl.mdp import Demos, World, check_demo_dynamics, check_world, make_demos, make_mdp

__all__ = [
    "save_world",
    "load_world",
    "demos_dataset",
    "save_demos",
    "load_demos",
    "check_intent_labels",
    "load_demo_intents",
]


# --- worlds -------------------------------------------------------------------------------------------


def save_world(world: World, path) -> Path:
    """Save a world: ``features[state, feature]``, ``true_reward[state]``, ``successors`` / ``probs``
    ``[state, action, successor]``, ``init_dist[state]``, ``objects[object, field]`` and the settings; a world with
    several intents also ``true_rewards[intent, state]`` (a one-intent world's file has no such variable)."""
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
    if world.true_rewards is not None:
        ds["true_rewards"] = (("intent", "state"), np.asarray(world.true_rewards))
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def load_world(path) -> World:
    """Load and re-validate a world written by :func:`save_world` (the MDP as :func:`~psirl.mdp.make_mdp`
    checks it, then the whole world as :func:`~psirl.mdp.check_world` does); errors name the file."""
    ds = open_dataset(path, "world")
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
            true_rewards=jnp.asarray(ds["true_rewards"].values) if "true_rewards" in ds else None,
        )
        return check_world(world)
    except KeyError as err:
        raise ValueError(f"world file {path} lacks {err}") from err
    except ValueError as err:
        raise ValueError(f"world file {path}: {err}") from None


# --- demos --------------------------------------------------------------------------------------------


def demos_dataset(demos: Demos) -> xr.Dataset:
    """Demos as a Dataset with dims ``(demo, step)`` (also the ``observed_data`` group of results), with
    ``terminated[demo]`` (int8 0/1: the demo's episode ended in a terminal state, kept as padding; docs/design.md
    section 14) when the demos record it."""
    ds = xr.Dataset(
        {
            "states": (("demo", "step"), np.asarray(demos.states, dtype=np.int32)),
            "actions": (("demo", "step"), np.asarray(demos.actions, dtype=np.int32)),
            "mask": (("demo", "step"), np.asarray(demos.mask, dtype=np.int8)),
        }
    )
    if demos.terminated is not None:
        ds["terminated"] = (("demo",), np.asarray(demos.terminated, dtype=np.int8))
    return ds


def save_demos(demos: Demos, path, *, attrs: dict | None = None, intent=None) -> Path:
    """Save demos (:func:`demos_dataset`) with ``kind``, ``psirl_version`` and ``attrs`` as root attrs;
    ``intent[demo]`` (int32), the intent each demo was drawn from (:mod:`psirl.intents`), when given."""
    ds = demos_dataset(demos)
    if intent is not None:
        ds["intent"] = (("demo",), check_intent_labels(intent, demos.n_demos))
    ds.attrs.update({"kind": "psirl.demos", "psirl_version": psirl_version(), **(attrs or {})})
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def load_demos(path, *, world: World | None = None) -> Demos:
    """Load and validate demos: integer states and actions, a 0/1 prefix mask, and ``terminated`` flags (a file
    written before psirl recorded them has none: ``demos.terminated`` is ``None``,
    :func:`psirl.episodes.termination_note`); with ``world`` given, indices are checked against its MDP, every
    step must be possible under its dynamics and a terminated demo must end in an absorbing state
    (:func:`~psirl.mdp.check_demo_dynamics`). Errors name the file."""
    ds = open_dataset(path, "demos")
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
        terminated = ds["terminated"].values if "terminated" in ds else None
        demos = make_demos(states, actions, mask.astype(bool), terminated=terminated)
        if world is not None:
            demos = check_demo_dynamics(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"demos file {path}: {err}") from None
    return demos


def check_intent_labels(intent, n_demos: int) -> np.ndarray:
    """``intent[demo]`` as int32, one non-negative integer per demo (``ValueError`` naming what is wrong)."""
    labels = np.asarray(intent)
    if labels.shape != (int(n_demos),):
        raise ValueError(f"intent must have one entry per demo, shape ({n_demos},), got {labels.shape}")
    if labels.size and (not np.all(np.isfinite(labels)) or not np.array_equal(labels, np.round(labels))):
        raise ValueError("intent labels must be integers")
    if labels.size and labels.min() < 0:
        raise ValueError(f"intent labels must be >= 0, got {int(labels.min())}")
    return labels.astype(np.int32)


def load_demo_intents(path) -> np.ndarray | None:
    """The ``intent[demo]`` of a demos file (int32), or ``None`` when its demos carry no intent (one expert).

    Fits never read it; evaluation does (:func:`psirl.metrics.clustering_agreement`)."""
    ds = open_dataset(path, "demos")
    if "intent" not in ds:
        return None
    try:
        return check_intent_labels(ds["intent"].values, int(ds.sizes["demo"]))
    except ValueError as err:
        raise ValueError(f"demos file {path}: {err}") from None
