"""Worlds from gymnasium environments that expose their tabular model (optional extra ``[gym]``).

``pip install -e ".[gym]"``. gymnasium is imported only inside the functions of this module (and in
:func:`psirl.demos.rollout`), so psirl works without it.

Any environment whose unwrapped form has ``P[s][a] = [(prob, next_state, reward, terminated), ...]`` (the
toy-text environments FrozenLake, CliffWalking, Taxi) becomes a :class:`~psirl.mdp.World`:

- **dynamics**: ``successors`` / ``probs`` are ``P`` exactly (duplicated successors are kept; their
  probabilities add up); ``init_dist`` is the environment's ``initial_state_distrib`` (uniform if it has none).
- **terminal states** (those an episode enters by a transition with ``terminated=True``; episodes start in the
  support of ``initial_state_distrib`` and follow non-terminating transitions) become absorbing: every action
  stays there with probability 1. gymnasium ends the episode there, so their own rows of ``P`` are never used.
  Rows of states no episode reaches (Taxi's "passenger already delivered" states) are kept as they are and
  their rewards ignored.
- **rewards**: psirl's rewards are state rewards received in the current state (design.md section 5), gym's
  are received on a transition ``(s, a, s')``. They are mapped by the *arrival* state ``s'``: a reward
  ``R`` paid on entering ``s'`` becomes ``r(s') = R`` for non-terminal ``s'`` and ``r(s') = (1 - gamma) R`` for an
  absorbing terminal ``s'`` (received at every step after arrival, its discounted total is ``gamma^t R``,
  like the single payment). When every transition into each state pays the same reward (FrozenLake), the
  mapping is **exact**: for every policy and non-terminal ``s``, ``V_psirl(s) = r(s) + gamma V_gym(s)``, so
  optimal policies and every value difference (EVD) agree up to the factor ``gamma``
  (``settings["reward_mapping"] = "arrival"``).
  When the reward of entering a state depends on where it came from or on the action (Taxi's -10 for an
  illegal pick-up, CliffWalking's -100 for falling back to the start), ``r(s')`` is the most frequent reward
  among the transitions into ``s'`` (ties: the larger) and the world is only an approximation of the task:
  ``settings["reward_mapping"] = "arrival-mode"``, ``settings["reward_exact"] = False``. States that are
  never entered get reward 0. ``reward="none"`` keeps no reward at all (``settings["has_true_reward"] =
  False``; EVD then cannot be computed, held-out metrics can, see :mod:`psirl.heldout`).
- **features**: one-hot states by default (``features[s] = e_s``), or a user array ``[S, D]``, or a function
  of the state index returning a vector of length ``D``.
- ``grid_size``: the map side for square FrozenLake maps (``s = x + N y``, gym's ``row * ncol + col``), else 0
  (no grid: plots that need a grid refuse the world).
"""

from __future__ import annotations

import json
from collections import Counter

import jax.numpy as jnp
import numpy as np

from psirl.choices import GYM_REWARDS
from psirl.mdp import World, check_features, make_mdp

__all__ = ["REWARDS", "require_gymnasium", "from_env", "make_world", "tabular_model"]

#: ``reward=`` choices of :func:`from_env` (the one source: :data:`psirl.choices.GYM_REWARDS`).
REWARDS = GYM_REWARDS


def require_gymnasium():
    """The ``gymnasium`` module, or an ``ImportError`` that says how to install it."""
    try:
        import gymnasium
    except ImportError as err:
        raise ImportError('gymnasium is not installed: pip install "psirl[gym]" (or pip install gymnasium)') from err
    return gymnasium


def _env_name(env) -> str:
    spec = getattr(env, "spec", None)
    return getattr(spec, "id", None) or type(getattr(env, "unwrapped", env)).__name__


def _discrete_size(space, what: str, name: str) -> int:
    n = getattr(space, "n", None)
    if n is None or getattr(space, "shape", ()) not in ((), None):
        raise ValueError(f"{name}: the {what} space must be Discrete to build a tabular world, got {space}")
    return int(n)


def tabular_model(env):
    """``(n_states, n_actions, P)`` of a gymnasium environment with a tabular model, validated.

    Raises ``ValueError`` (naming the environment) when ``env.unwrapped.P`` is missing or malformed.
    """
    name = _env_name(env)
    unwrapped = getattr(env, "unwrapped", env)
    model = getattr(unwrapped, "P", None)
    if model is None:
        raise ValueError(
            f"{name} does not expose a tabular model (env.unwrapped.P): psirl needs an environment such as "
            "FrozenLake, CliffWalking or Taxi"
        )
    n_states = _discrete_size(env.observation_space, "observation", name)
    n_actions = _discrete_size(env.action_space, "action", name)
    for s in range(n_states):
        row = model[s] if s in model or not isinstance(model, dict) else None
        if row is None or len(row) < n_actions:
            raise ValueError(f"{name}: env.unwrapped.P has no entry for state {s} and every action")
        for a in range(n_actions):
            entries = row[a]
            if len(entries) == 0:
                raise ValueError(f"{name}: env.unwrapped.P[{s}][{a}] is empty")
            for entry in entries:
                if len(entry) != 4:
                    raise ValueError(
                        f"{name}: env.unwrapped.P[{s}][{a}] entries must be (prob, next_state, reward, terminated), "
                        f"got {entry!r}"
                    )
                if not 0 <= int(entry[1]) < n_states:
                    raise ValueError(
                        f"{name}: env.unwrapped.P[{s}][{a}] has next state {entry[1]} outside [0, {n_states})"
                    )
    return n_states, n_actions, model


def _features(features, n_states: int) -> tuple[np.ndarray, str]:
    if features is None:
        return np.eye(n_states, dtype=np.float32), "one-hot"
    if callable(features):
        rows = [np.asarray(features(s), dtype=np.float64).reshape(-1) for s in range(n_states)]
        if len({len(r) for r in rows}) != 1:
            raise ValueError("the features function must return vectors of one length for every state")
        return check_features(np.stack(rows).astype(np.float32), n_states), "function"
    return check_features(np.asarray(features, dtype=np.float32), n_states), "array"


def _json_safe(value):
    return json.loads(json.dumps(value, default=str))


def from_env(env, features=None, *, discount: float = 0.9, reward: str = "auto") -> World:
    """A :class:`~psirl.mdp.World` from a gymnasium environment's tabular model (see the module docstring).

    Parameters
    ----------
    env : gymnasium.Env
        An environment (wrapped or not) whose ``env.unwrapped.P`` is the tabular model, with Discrete
        observation and action spaces.
    features : array ``[S, D]``, callable ``state -> vector``, or None
        State features (default: one-hot states).
    discount : float
        ``gamma`` in ``[0, 1)`` (gymnasium environments do not define one).
    reward : {"auto", "none"}
        ``"auto"``: map ``P``'s rewards to state rewards by arrival state; ``"none"``: no true reward.

    Raises
    ------
    ValueError
        If the environment has no tabular model, its spaces are not Discrete, ``P`` is malformed, or a state is
        terminal on some transitions into it and not on others (it cannot be made absorbing).
    """
    if reward not in REWARDS:
        raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
    name = _env_name(env)
    n_states, n_actions, model = tabular_model(env)
    unwrapped = getattr(env, "unwrapped", env)
    init = getattr(unwrapped, "initial_state_distrib", None)
    init = None if init is None else np.asarray(init, dtype=np.float64)
    # states reachable in an episode: from the start states through non-terminating transitions
    starts = np.arange(n_states) if init is None else np.flatnonzero(init > 0)
    reachable = np.zeros(n_states, dtype=bool)
    reachable[starts] = True
    entered_open = np.zeros(n_states, dtype=bool)  # entered by a non-terminating transition of an episode
    is_terminal = np.zeros(n_states, dtype=bool)
    queue = list(starts)
    n_successors = 1
    while queue:
        s = queue.pop()
        for a in range(n_actions):
            for p, s2, _, terminated in model[s][a]:
                s2 = int(s2)
                if float(p) <= 0:
                    continue
                if terminated:
                    is_terminal[s2] = True
                else:
                    entered_open[s2] = True
                    if not reachable[s2]:
                        reachable[s2] = True
                        queue.append(s2)
    start_mask = np.zeros(n_states, dtype=bool)
    start_mask[starts] = True
    mixed = np.flatnonzero(is_terminal & (entered_open | start_mask))
    if mixed.size:
        raise ValueError(
            f"{name}: state {int(mixed[0])} is entered both by terminating and by non-terminating transitions "
            "(or is a start state); it cannot be made absorbing"
        )
    terminal = np.flatnonzero(is_terminal)
    for s in range(n_states):
        for a in range(n_actions):
            n_successors = max(n_successors, len(model[s][a]))
    arrivals: dict[int, Counter] = {}
    successors = np.repeat(np.arange(n_states)[:, None, None], n_actions, axis=1).repeat(n_successors, axis=2)
    probs = np.zeros((n_states, n_actions, n_successors))
    for s in range(n_states):
        for a in range(n_actions):
            if is_terminal[s]:
                probs[s, a, 0] = 1.0  # absorbing: the episode is over
                continue
            for k, (p, s2, r, _) in enumerate(model[s][a]):
                successors[s, a, k] = int(s2)
                probs[s, a, k] = float(p)
                if float(p) > 0 and reachable[s]:  # rewards that an episode can collect
                    arrivals.setdefault(int(s2), Counter())[float(r)] += 1
    mdp = make_mdp(successors, probs, discount, init)

    exact = all(len(c) == 1 for c in arrivals.values())
    true_reward = np.zeros(n_states)
    for s2, counter in arrivals.items():
        top = max(counter.values())
        true_reward[s2] = max(r for r, c in counter.items() if c == top)
    true_reward[is_terminal] *= 1.0 - mdp.discount
    if reward == "none":
        true_reward[:] = 0.0
    feature_array, feature_kind = _features(features, n_states)

    desc = getattr(unwrapped, "desc", None)
    grid_size = 0
    if desc is not None and np.ndim(desc) == 2 and np.shape(desc)[0] == np.shape(desc)[1]:
        grid_size = int(np.shape(desc)[0])
    spec = getattr(env, "spec", None)
    settings = {
        "source": "gymnasium",
        "env_id": name,
        "env_kwargs": _json_safe(dict(getattr(spec, "kwargs", {}) or {})),
        "features": feature_kind,
        "terminal_states": [int(s) for s in terminal],
        "has_true_reward": reward != "none",
        "reward_mapping": "none" if reward == "none" else ("arrival" if exact else "arrival-mode"),
        "reward_exact": reward != "none" and exact,
        "init_dist": "uniform" if init is None else "initial_state_distrib",
    }
    return World(
        mdp=mdp,
        features=jnp.asarray(feature_array),
        true_reward=jnp.asarray(true_reward, dtype=mdp.probs.dtype),
        grid_size=grid_size,
        objects=np.zeros((0, 4), dtype=np.int32),
        settings=settings,
    )


def make_world(env_id: str, *, env_kwargs: dict | None = None, features=None, discount: float = 0.9, reward="auto"):
    """``from_env(gymnasium.make(env_id, **env_kwargs), ...)`` (the environment is closed afterwards)."""
    gymnasium = require_gymnasium()
    try:
        env = gymnasium.make(env_id, **(env_kwargs or {}))
    except Exception as err:  # gymnasium raises its own error types for unknown ids and bad kwargs
        text = " ".join(str(err).split())
        if isinstance(err, KeyError) and env_kwargs:  # a bad value looked up in a table, e.g. map_name "9x9"
            text = f"{text} is not a value it accepts (keyword arguments {json.dumps(env_kwargs)})"
        raise ValueError(f"cannot make gymnasium environment {env_id!r}: {text}") from err
    try:
        return from_env(env, features, discount=discount, reward=reward)
    finally:
        env.close()
