"""Recorded episodes as demonstrations: psirl's own JSON / NPZ files, imitation's trajectories and Minari
datasets, each checked whole against the world (every observation's range, the final one included, and
every step possible under its dynamics).

A recorded episode is ``L`` steps: observations ``obs[0..L]`` (``L + 1`` of them, the last one seen after the
last action) and actions ``acts[0..L-1]``. A demo keeps the ``L`` (observation, action) pairs. The final
observation is checked; if the episode **terminated** there (a terminal, absorbing state of the world, or an
explicit flag) the demo keeps it, padded up to the demos' horizon, and if it was **truncated** it adds nothing
(docs/design.md section 14). :mod:`psirl.demos` re-exports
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
    "recorded_lengths",
    "termination_note",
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


def from_episodes(
    episodes,
    *,
    n_states: int | None = None,
    n_actions: int | None = None,
    world=None,
    terminated: Sequence[bool | None] | None = None,
) -> Demos:
    """Padded, masked :class:`~psirl.mdp.Demos` from recorded episodes of unequal length.

    ``episodes`` is a sequence of ``(states, actions)`` pairs (or of mappings with keys ``"states"`` and
    ``"actions"``, and optionally ``"terminated"``), as recorded from ``env.reset`` / ``env.step``:
    ``states[t]`` is the observation in which ``actions[t]`` was taken. A ``states`` list one longer than
    ``actions`` (the final observation recorded too) is accepted; its last entry, in which no action was taken,
    is checked like every other (its range, and with ``world`` that the last step can reach it).

    Episodes that end (docs/design.md section 14):

    - **terminated**: the final observation is a terminal (absorbing) state of ``world``, or the episode's
      flag (``terminated[i]``, or its mapping's ``"terminated"``, as gymnasium's, Minari's and imitation's) says
      so. The demo keeps that state: it is padded with it, as valid steps (action 0: an absorbing state's
      actions all lead back to it), up to the demos' horizon ``H = max_i (L_i + [i terminated])``, so every
      likelihood scores having entered it. A flag at a state ``world`` does not make absorbing is refused.
    - **truncated** (an explicit ``False``, or a final observation that is not terminal): the demo is its
      ``L`` recorded steps; the final observation adds nothing.
    - Without ``world`` and without a flag, an episode counts as truncated, and the demos' ``terminated`` is
      ``None`` (not recorded) unless every episode has a flag.

    Indices are checked against ``world`` (or ``n_states`` / ``n_actions``).

    Parameters
    ----------
    episodes : sequence
        The recorded episodes.
    n_states, n_actions : int, optional
        Index ranges (taken from ``world`` when it is given).
    world : World, optional
        The world the episodes were recorded in: its absorbing states are its terminal states.
    terminated : sequence of bool or None, optional
        Per-episode termination flags (``None`` entries: decide from ``world``).

    Returns
    -------
    Demos
        With ``terminated[n]`` recorded (or ``None``, see above).

    Raises
    ------
    ValueError
        No episodes, an empty episode, lengths that do not match, non-integer or out-of-range indices, a
        termination flag without a final observation or at a state the world does not treat as terminal; the
        message names the episode (and step or state).
    """
    absorbing = None
    if world is not None:
        from psirl.mdp import absorbing_states

        n_states, n_actions = world.mdp.n_states, world.mdp.n_actions
        absorbing = absorbing_states(world.mdp)
    if isinstance(episodes, dict):
        raise ValueError("episodes must be a list of (states, actions) pairs, got a mapping")
    episodes = list(episodes)
    if not episodes:
        raise ValueError("no episodes given (need at least one (states, actions) episode)")
    if terminated is not None and len(terminated) != len(episodes):
        raise ValueError(f"need one termination flag per episode ({len(episodes)}), got {len(terminated)}")
    rows, flags, known = [], [], []
    for i, episode in enumerate(episodes):
        flag = None if terminated is None else terminated[i]
        if isinstance(episode, dict):
            if "states" not in episode or "actions" not in episode:
                raise ValueError(f"episode {i} must have keys 'states' and 'actions', got {sorted(episode)}")
            states, actions = episode["states"], episode["actions"]
            if flag is None:
                flag = episode.get("terminated")
        else:
            try:
                states, actions = episode
            except (TypeError, ValueError):
                raise ValueError(f"episode {i} must be a (states, actions) pair") from None
        if flag is not None:
            flag = _as_flag(flag, f"episode {i} terminated")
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
        if flag and final is None:
            raise ValueError(f"episode {i} is flagged terminated but has no final observation (need one more state)")
        if flag and absorbing is not None and not absorbing[final]:
            raise ValueError(
                f"episode {i} is flagged terminated at state {final}, which the world does not treat as terminal "
                "(not absorbing)"
            )
        if flag is None and absorbing is not None:
            flag = final is not None and bool(absorbing[final])
        known.append(flag is not None)
        flags.append(bool(flag))
        rows.append((states, actions, final))
    horizon = max(len(a) + int(f) for (_, a, _), f in zip(rows, flags, strict=True))
    st = np.zeros((len(rows), horizon), dtype=np.int64)
    ac = np.zeros_like(st)
    mask = np.zeros(st.shape, dtype=bool)
    for i, ((states, actions, final), flag) in enumerate(zip(rows, flags, strict=True)):
        length = len(actions)
        st[i, :length] = states
        ac[i, :length] = actions
        mask[i, :length] = True
        if flag:  # the terminal state, absorbing: visited at every step left to the horizon
            st[i, length:] = final
            mask[i, length:] = True
    term = np.asarray(flags, dtype=bool) if all(known) else None
    return make_demos(st, ac, mask, n_states=n_states, n_actions=n_actions, terminated=term)


def _as_flag(value, what: str) -> bool:
    """A termination flag: a bool, or 0 / 1."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer) and int(value) in (0, 1):
        return bool(value)
    raise ValueError(f"{what} must be true/false (or 0/1), got {value!r}")


def recorded_lengths(demos: Demos) -> np.ndarray:
    """Each demo's recorded steps ``L_i``: its valid steps, less the terminal-state padding of a terminated
    demo (its first visit to its last state, the terminal one, is where its episode ended)."""
    lengths = np.asarray(demos.mask).sum(axis=1)
    if demos.terminated is None:
        return lengths
    states = np.asarray(demos.states)
    out = lengths.copy()
    for i in np.flatnonzero(np.asarray(demos.terminated)):
        last = states[i, lengths[i] - 1]
        out[i] = int(np.argmax(states[i, : lengths[i]] == last))
    return out


def termination_note(demos: Demos, world) -> str | None:
    """A one-line note when demos that do not record which episodes terminated (files written before psirl
    recorded it) meet a world with terminal states; else ``None``."""
    from psirl.mdp import absorbing_states

    if demos.terminated is not None or not np.any(absorbing_states(world.mdp)):
        return None
    return (
        "note: these demos do not record which episodes terminated (written before psirl kept terminal states); "
        "a final terminal state is not a visit in them: re-record the episodes to score it"
    )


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
    episodes = _npz_pairs(data, path, keys)
    n = len(episodes)
    extra = {}
    for name, what in (("terminated", "a termination flag"), ("final", "a final observation")):
        if name in keys:
            values = np.asarray(data[name])
            if values.shape != (n,):
                raise ValueError(f"{path}: '{name}' must hold {what} per episode, shape ({n},), got {values.shape}")
            extra[name] = values
    if not extra:
        return episodes
    out = []
    for i, (states, actions) in enumerate(episodes):
        states = np.asarray(states)
        if "final" in extra and len(states) == len(actions):
            states = np.append(states, extra["final"][i])
        episode = {"states": states, "actions": actions}
        if "terminated" in extra:
            episode["terminated"] = extra["terminated"][i].item()
        out.append(episode)
    return out


def _npz_pairs(data, path, keys) -> list:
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

    JSON: a list of ``[states, actions]`` pairs or of ``{"states": [...], "actions": [...], "terminated":
    true}`` objects (``"terminated"`` optional; or an object with such a list under ``"episodes"``). NPZ (read
    without pickle): ``states`` and ``actions`` padded ``[n, T]`` with an optional boolean ``mask``, or flat with
    ``lengths``; or ``states_0``, ``actions_0``, ``states_1``, ...; optionally ``terminated[n]`` (flags) and
    ``final[n]`` (each episode's final observation, where ``states`` does not hold it). Terminated episodes
    keep their terminal state (:func:`from_episodes`).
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
    """One recorded episode in imitation's shape: ``obs[L + 1]`` (the last one seen after the last action),
    ``acts[L]`` and ``terminal`` (whether the episode terminated at ``obs[-1]``; ``None``: not recorded).
    imitation's ``Trajectory`` and ``TrajectoryWithRew`` have these fields too."""

    obs: np.ndarray
    acts: np.ndarray
    terminal: bool | None = None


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

    A trajectory's ``terminal`` flag, where it has one, says whether it terminated (:func:`from_episodes`:
    a terminated one keeps its terminal state). Every observation is checked, the final one included; with
    ``world`` every step, the last one into the final observation included, must be possible under its
    dynamics.
    """
    trajectories = list(trajectories)
    episodes = [_obs_acts(t, i) for i, t in enumerate(trajectories)]
    flags = [getattr(t, "terminal", None) for t in trajectories]
    demos = from_episodes(episodes, world=world, n_states=n_states, n_actions=n_actions, terminated=flags)
    return demos if world is None else check_demo_dynamics(demos, world.mdp)


def final_observations(trajectories: Iterable[Any]) -> np.ndarray:
    """The final observation of each trajectory (``obs[-1]``), which a truncated demo does not keep."""
    return np.array([int(_obs_acts(t, i)[0][-1]) for i, t in enumerate(trajectories)], dtype=np.int64)


def to_trajectories(demos: Demos, final_obs: Sequence[int] | None = None) -> list[Trajectory]:
    """Demos as imitation-shaped :class:`Trajectory` s: each demo's recorded steps (:func:`recorded_lengths`:
    a terminated demo's terminal-state padding dropped) with its final observation appended and its
    ``terminal`` flag (``demos.terminated``; ``None`` where not recorded).

    ``final_obs[i]`` is the observation after demo ``i``'s last action (e.g. :func:`final_observations` of the
    trajectories it came from); a terminated demo's is its terminal state, so ``final_obs`` may be omitted when
    every demo terminated.
    """
    states, actions, mask = (np.asarray(x) for x in demos[:3])
    lengths = recorded_lengths(demos)
    flags = np.zeros(len(lengths), bool) if demos.terminated is None else np.asarray(demos.terminated)
    ends = states[np.arange(len(lengths)), mask.sum(axis=1) - 1]
    if final_obs is None:
        if not flags.all():
            raise ValueError("need the final observations of the demos that did not terminate (final_obs)")
        final_obs = ends
    final_obs = np.asarray(final_obs)
    if final_obs.shape != (states.shape[0],):
        raise ValueError(f"need one final observation per demo ({states.shape[0]}), got shape {final_obs.shape}")
    wrong = np.flatnonzero(flags & (final_obs != ends))
    if wrong.size:
        i = int(wrong[0])
        raise ValueError(f"demo {i} terminated at state {int(ends[i])}, but its final_obs is {int(final_obs[i])}")
    out = []
    for i, (s, a, last, length) in enumerate(zip(states, actions, final_obs, lengths, strict=True)):
        terminal = None if demos.terminated is None else bool(flags[i])
        out.append(Trajectory(np.append(s[:length], int(last)).astype(np.int64), a[:length].astype(np.int64), terminal))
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
    truncation ends the demo (one before the episode's last step is refused). A terminated episode (its
    ``terminations`` flag at the last step) keeps its terminal state (:func:`from_episodes`); a truncated one
    adds nothing. Checked as :func:`from_episodes`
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
    episodes, flags = [], []
    for i, episode in enumerate(dataset.iterate_episodes()):
        obs, acts = np.asarray(episode.observations), np.asarray(episode.actions)
        terminations = np.asarray(episode.terminations, dtype=bool)
        ends = np.flatnonzero(terminations | np.asarray(episode.truncations))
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
        flags.append(bool(terminations[-1]) if terminations.size else False)
    if not episodes:
        raise ValueError(f"Minari dataset {name} holds no episodes")
    try:
        demos = from_episodes(episodes, world=world, n_states=n_obs, n_actions=n_act, terminated=flags)
        return demos if world is None else check_demo_dynamics(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"Minari dataset {name}: {err}") from None
