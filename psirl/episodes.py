"""Recorded episodes as demonstrations: psirl's own JSON / NPZ files, imitation's trajectories and Minari
datasets, each checked whole against the world (every observation's range, the final one included, and
every step possible under its dynamics).

A recorded episode is ``L`` steps: observations ``obs[0..L]`` (``L + 1`` of them, the last one seen after the
last action) and actions ``acts[0..L-1]``. A demo keeps the ``L`` (observation, action) pairs; the final
observation is checked and dropped (psirl's demos score state-action pairs). :mod:`psirl.demos` re-exports
every public name here.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from psirl.mdp import Demos, check_demo_dynamics, make_demos

__all__ = [
    "from_episodes",
    "load_episodes",
    "Trajectory",
    "from_trajectories",
    "final_observations",
    "to_trajectories",
    "from_minari",
    "require_minari",
]


def _as_int_sequence(values, what: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{what} must be a flat sequence of integers, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not (np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))):
            raise ValueError(f"{what} must be integers, got {arr.dtype} values")
        arr = arr.astype(np.int64)
    return arr.astype(np.int64)


def from_episodes(episodes, *, n_states: int | None = None, n_actions: int | None = None, world=None) -> Demos:
    """Padded, masked :class:`~psirl.mdp.Demos` from recorded episodes of unequal length.

    ``episodes`` is a sequence of ``(states, actions)`` pairs (or of mappings with keys ``"states"`` and
    ``"actions"``), as recorded from ``env.reset`` / ``env.step``: ``states[t]`` is the observation in which
    ``actions[t]`` was taken. A ``states`` list one longer than ``actions`` (the final observation recorded
    too) is accepted; its last entry, in which no action was taken, is checked like every other (its range, and
    with ``world`` that the last step can reach it) and then dropped. Indices are checked against ``world`` (or
    ``n_states`` / ``n_actions``).

    Raises
    ------
    ValueError
        No episodes, an empty episode, lengths that do not match, non-integer or out-of-range indices; the
        message names the episode (and step).
    """
    if world is not None:
        n_states, n_actions = world.mdp.n_states, world.mdp.n_actions
    if isinstance(episodes, dict):
        raise ValueError("episodes must be a list of (states, actions) pairs, got a mapping")
    episodes = list(episodes)
    if not episodes:
        raise ValueError("no episodes given (need at least one (states, actions) episode)")
    rows = []
    for i, episode in enumerate(episodes):
        if isinstance(episode, dict):
            if "states" not in episode or "actions" not in episode:
                raise ValueError(f"episode {i} must have keys 'states' and 'actions', got {sorted(episode)}")
            states, actions = episode["states"], episode["actions"]
        else:
            try:
                states, actions = episode
            except (TypeError, ValueError):
                raise ValueError(f"episode {i} must be a (states, actions) pair") from None
        states = _as_int_sequence(states, f"episode {i} states")
        actions = _as_int_sequence(actions, f"episode {i} actions")
        final = None
        if len(states) == len(actions) + 1:
            states, final = states[:-1], int(states[-1])
        if len(actions) == 0:
            raise ValueError(f"episode {i} is empty (no action taken)")
        if len(states) != len(actions):
            raise ValueError(
                f"episode {i} has {len(states)} states and {len(actions)} actions (need equal, or one more state)"
            )
        for values, bound, what in ((states, n_states, "state"), (actions, n_actions, "action")):
            bad = np.flatnonzero((values < 0) | (values >= (bound if bound is not None else np.inf)))
            if bad.size:
                t = int(bad[0])
                limit = f"[0, {bound})" if bound is not None else ">= 0"
                raise ValueError(f"episode {i} step {t}: {what} {int(values[t])} is out of range (must be {limit})")
        if final is not None:
            _check_final(i, states[-1], actions[-1], final, n_states, None if world is None else world.mdp)
        rows.append((states, actions))
    horizon = max(len(a) for _, a in rows)
    st = np.zeros((len(rows), horizon), dtype=np.int64)
    ac = np.zeros_like(st)
    mask = np.zeros(st.shape, dtype=bool)
    for i, (states, actions) in enumerate(rows):
        st[i, : len(states)] = states
        ac[i, : len(actions)] = actions
        mask[i, : len(actions)] = True
    return make_demos(st, ac, mask, n_states=n_states, n_actions=n_actions)


def _check_final(i: int, state: int, action: int, final: int, n_states: int | None, mdp) -> None:
    """The final observation of episode ``i`` (recorded after its last action) is checked like every other:
    its range, and, given the world's dynamics, that the last step can reach it."""
    t = None if n_states is None else int(n_states)
    if final < 0 or (t is not None and final >= t):
        limit = f"[0, {t})" if t is not None else ">= 0"
        raise ValueError(f"episode {i}: final observation {final} is out of range (must be {limit})")
    if mdp is None:
        return
    succ = np.asarray(mdp.successors)[state, action]
    prob = float(np.sum(np.where(succ == final, np.asarray(mdp.probs)[state, action], 0.0)))
    if not prob > 0:
        raise ValueError(
            f"episode {i}: state {state} with action {action} cannot lead to the final observation {final} under "
            "the world's dynamics"
        )


def _episodes_from_npz(data, path) -> list:
    keys = set(data.files)
    if {"states", "actions"} <= keys:
        states, actions = data["states"], data["actions"]
        if "lengths" in keys:  # flat concatenation
            lengths = _as_int_sequence(data["lengths"], f"{path}: lengths")
            if states.ndim != 1 or actions.ndim != 1 or len(states) != len(actions) or lengths.sum() != len(actions):
                raise ValueError(f"{path}: with 'lengths', 'states' and 'actions' must be flat and sum(lengths) long")
            if np.any(lengths < 0):
                raise ValueError(f"{path}: lengths must be >= 0")
            cuts = np.cumsum(lengths)[:-1]
            return list(zip(np.split(states, cuts), np.split(actions, cuts), strict=True))
        if states.ndim == 2 and actions.ndim == 2:  # padded
            mask = data["mask"].astype(bool) if "mask" in keys else np.ones(actions.shape, dtype=bool)
            if mask.shape != actions.shape or states.shape != actions.shape:
                raise ValueError(f"{path}: padded 'states', 'actions' and 'mask' must have one shape")
            lengths = mask.sum(axis=1)
            not_prefix = np.flatnonzero(np.any(mask != (np.arange(mask.shape[1]) < lengths[:, None]), axis=1))
            if not_prefix.size:
                raise ValueError(
                    f"{path}: 'mask' row {int(not_prefix[0])} is not a prefix (valid steps first, then padding): "
                    f"{mask[not_prefix[0]].astype(int).tolist()}"
                )
            return [(s[m], a[m]) for s, a, m in zip(states, actions, mask, strict=True)]
        raise ValueError(f"{path}: 'states' and 'actions' must be padded [n, T] arrays or flat with 'lengths'")
    numbered = sorted(int(k.split("_", 1)[1]) for k in keys if k.startswith("states_") and k[7:].isdigit())
    if numbered:
        missing = [i for i in numbered if f"actions_{i}" not in keys]
        if missing:
            raise ValueError(f"{path}: states_{missing[0]} has no actions_{missing[0]}")
        return [(data[f"states_{i}"], data[f"actions_{i}"]) for i in numbered]
    raise ValueError(
        f"{path}: expected arrays 'states' and 'actions' (padded with 'mask', or flat with 'lengths'), or "
        f"states_0, actions_0, ...; found {sorted(keys) or 'no arrays'}"
    )


def load_episodes(path, *, world=None) -> Demos:
    """Demos from a recorded-episodes file, validated by :func:`from_episodes`.

    JSON: a list of ``[states, actions]`` pairs or of ``{"states": [...], "actions": [...]}`` objects (or an
    object with such a list under ``"episodes"``). NPZ (read without pickle): ``states`` and ``actions``
    padded ``[n, T]`` with an optional boolean ``mask``, or flat with ``lengths``; or ``states_0``,
    ``actions_0``, ``states_1``, ...
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"episodes file {path} is a directory")
    if not path.is_file():
        raise FileNotFoundError(f"episodes file not found: {path}")
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                episodes = _episodes_from_npz(data, path)
        except ValueError as err:
            if str(err).startswith(str(path)):
                raise
            raise ValueError(f"cannot read episodes file {path}: {err}") from None
        except (OSError, EOFError, zipfile.BadZipFile) as err:  # a truncated archive is a BadZipFile
            raise ValueError(f"cannot read episodes file {path}: not a valid .npz file ({err})") from None
    else:
        try:
            episodes = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"episodes file {path} is not valid JSON (or .npz) ({err})") from None
        if isinstance(episodes, dict) and "episodes" in episodes:
            episodes = episodes["episodes"]
        if not isinstance(episodes, list):
            raise ValueError(f"episodes file {path} must hold a JSON list of episodes, got {type(episodes).__name__}")
    try:
        return from_episodes(episodes, world=world)
    except ValueError as err:
        raise ValueError(f"episodes file {path}: {err}") from None


# ------------------------------------------------------------------------------------ imitation's trajectories


class Trajectory(NamedTuple):
    """One recorded episode in imitation's shape: ``obs[L + 1]`` (the last one seen after the last action) and
    ``acts[L]``; imitation's ``Trajectory`` and ``TrajectoryWithRew`` have these fields too."""

    obs: np.ndarray
    acts: np.ndarray


def _obs_acts(trajectory, i: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        obs, acts = trajectory.obs, trajectory.acts
    except AttributeError:
        raise ValueError(
            f"trajectory {i} has no 'obs' and 'acts' (got {type(trajectory).__name__}): expected imitation's "
            "Trajectory or an object with those fields"
        ) from None
    obs, acts = np.asarray(obs), np.asarray(acts)
    if obs.ndim != 1 or acts.ndim != 1:
        raise ValueError(
            f"trajectory {i}: obs and acts must be flat sequences of Discrete indices, got shapes {obs.shape} and "
            f"{acts.shape}"
        )
    if len(obs) != len(acts) + 1:
        raise ValueError(f"trajectory {i} has {len(obs)} obs and {len(acts)} acts (need len(obs) == len(acts) + 1)")
    return obs, acts


def from_trajectories(trajectories: Iterable[Any], *, world=None, n_states=None, n_actions=None) -> Demos:
    """Demos from a sequence of trajectories with ``obs`` (``L + 1``) and ``acts`` (``L``), such as imitation's
    ``Trajectory`` / ``TrajectoryWithRew`` (by their fields: imitation itself is not imported).

    Every observation is checked, the final one included (:func:`from_episodes`); with ``world`` every step,
    the last one into the final observation included, must be possible under its dynamics.
    """
    episodes = [_obs_acts(t, i) for i, t in enumerate(trajectories)]
    demos = from_episodes(episodes, world=world, n_states=n_states, n_actions=n_actions)
    return demos if world is None else check_demo_dynamics(demos, world.mdp)


def final_observations(trajectories: Iterable[Any]) -> np.ndarray:
    """The final observation of each trajectory (``obs[-1]``), which demos do not keep."""
    return np.array([int(_obs_acts(t, i)[0][-1]) for i, t in enumerate(trajectories)], dtype=np.int64)


def to_trajectories(demos: Demos, final_obs: Sequence[int]) -> list[Trajectory]:
    """Demos as imitation-shaped :class:`Trajectory` s: each demo's valid steps, with ``final_obs[i]`` (the
    observation after demo ``i``'s last action, e.g. :func:`final_observations` of the trajectories it came
    from) appended to its observations."""
    states, actions, mask = (np.asarray(x) for x in demos)
    final_obs = np.asarray(final_obs)
    if final_obs.shape != (states.shape[0],):
        raise ValueError(f"need one final observation per demo ({states.shape[0]}), got shape {final_obs.shape}")
    out = []
    for s, a, m, last in zip(states, actions, mask, final_obs, strict=True):
        length = int(m.sum())
        out.append(Trajectory(np.append(s[:length], int(last)).astype(np.int64), a[:length].astype(np.int64)))
    return out


# ------------------------------------------------------------------------------------------------- Minari


def require_minari():
    """The ``minari`` module, or an ``ImportError`` that says how to install it."""
    try:
        import minari
    except ImportError:
        raise ImportError('reading a Minari dataset needs minari: pip install "psirl[minari]"') from None
    return minari


def _discrete(space, what: str, name: str) -> int:
    n = getattr(space, "n", None)
    if type(space).__name__ != "Discrete" or n is None:
        raise ValueError(f"Minari dataset {name}: its {what} space {space} is not Discrete")
    return int(n)


def from_minari(dataset, *, world=None) -> Demos:
    """Demos from a local Minari dataset (a ``MinariDataset`` or its id) with Discrete observation and action
    spaces.

    Each episode's observations have ``steps + 1`` entries and its actions ``steps``; a termination or a
    truncation ends the demo (one before the episode's last step is refused). Checked as :func:`from_episodes`
    checks episodes (every observation, the final one included, and with ``world`` the dynamics of every step).
    Nothing is downloaded: an id that is not a local dataset (``MINARI_DATASETS_PATH``) is an error.
    """
    if isinstance(dataset, str | Path):
        minari = require_minari()
        name = str(dataset)
        try:
            dataset = minari.load_dataset(name, download=False)
        except FileNotFoundError:
            raise FileNotFoundError(
                f"Minari dataset {name!r} is not a local dataset (psirl never downloads; its folder is "
                "MINARI_DATASETS_PATH, default ~/.minari/datasets)"
            ) from None
    name = getattr(getattr(dataset, "spec", None), "dataset_id", "dataset")
    spec = dataset.spec
    n_obs = _discrete(spec.observation_space, "observation", name)
    n_act = _discrete(spec.action_space, "action", name)
    if world is not None and (n_obs, n_act) != (world.mdp.n_states, world.mdp.n_actions):
        raise ValueError(
            f"Minari dataset {name}: {n_obs} observations x {n_act} actions, but the world has "
            f"{world.mdp.n_states} states x {world.mdp.n_actions} actions"
        )
    episodes = []
    for i, episode in enumerate(dataset.iterate_episodes()):
        obs, acts = np.asarray(episode.observations), np.asarray(episode.actions)
        ends = np.flatnonzero(np.asarray(episode.terminations) | np.asarray(episode.truncations))
        if ends.size and int(ends[0]) != len(acts) - 1:
            raise ValueError(
                f"Minari dataset {name}: episode {i} terminates or truncates at step {int(ends[0])}, before its "
                f"last step {len(acts) - 1}"
            )
        if len(obs) != len(acts) + 1:
            raise ValueError(
                f"Minari dataset {name}: episode {i} has {len(obs)} observations and {len(acts)} actions "
                "(need steps + 1 observations)"
            )
        episodes.append((obs, acts))
    if not episodes:
        raise ValueError(f"Minari dataset {name} holds no episodes")
    try:
        demos = from_episodes(episodes, world=world, n_states=n_obs, n_actions=n_act)
        return demos if world is None else check_demo_dynamics(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"Minari dataset {name}: {err}") from None
