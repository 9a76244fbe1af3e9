"""Expert policies and demonstration sampling.

Experts are stationary policies ``pi[s, a]`` over the world's true reward: the optimal deterministic policy
(the paper's experts), a Boltzmann policy ``pi(a|s) ∝ exp(Q*(s, a) / temperature)``, and an epsilon-noisy
optimal policy. Demonstrations are sampled through the MDP's own dynamics (:func:`sample_demos`), built from
recorded episodes (:func:`from_episodes`, :func:`load_episodes`), or recorded by stepping a real gymnasium
environment (:func:`rollout`); :func:`split_demos` makes a train / held-out split.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from psirl.choices import EXPERTS
from psirl.mdp import ROW_SUM_TOL, Demos, TabularMDP, make_demos
from psirl.planning import greedy_policy, policy_matrix, value_iteration

__all__ = [
    "optimal_policy",
    "boltzmann_policy",
    "noisy_policy",
    "expert_policy",
    "sample_demos",
    "from_episodes",
    "load_episodes",
    "rollout",
    "split_demos",
    "EXPERTS",
]


def optimal_policy(mdp: TabularMDP, reward) -> jax.Array:
    """Deterministic optimal policy ``pi[s, a]`` (one-hot) of discounted value iteration on ``reward``."""
    _, q = value_iteration(mdp, reward)
    return policy_matrix(greedy_policy(q), mdp.n_actions)


def boltzmann_policy(mdp: TabularMDP, reward, *, temperature: float = 1.0) -> jax.Array:
    """``pi(a|s) ∝ exp(Q*(s, a) / temperature)`` with ``Q*`` from hard value iteration."""
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    _, q = value_iteration(mdp, reward)
    return jax.nn.softmax(q / temperature, axis=1)


def noisy_policy(mdp: TabularMDP, reward, *, epsilon: float = 0.1) -> jax.Array:
    """The optimal action with probability ``1 - epsilon``, a uniform random action with ``epsilon``."""
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    return (1.0 - epsilon) * optimal_policy(mdp, reward) + epsilon / mdp.n_actions


def expert_policy(mdp: TabularMDP, reward, expert: str = "optimal", **kwargs) -> jax.Array:
    """Dispatch on ``expert`` in :data:`EXPERTS` (keyword options go to the chosen builder)."""
    builders = {"optimal": optimal_policy, "boltzmann": boltzmann_policy, "noisy": noisy_policy}
    if expert not in builders:
        raise ValueError(f"unknown expert {expert!r}; expected one of {', '.join(EXPERTS)}")
    return builders[expert](mdp, reward, **kwargs)


def sample_demos(key: jax.Array, mdp: TabularMDP, policy: jax.Array, *, n: int, length: int, start_dist=None) -> Demos:
    """Sample ``n`` demonstrations of ``length`` steps from ``policy[s, a]`` through the dynamics.

    Start states come from ``start_dist[s]`` (default: ``mdp.init_dist``, uniform for the built-in worlds).
    Raises ``ValueError`` if ``n`` or ``length`` is below 1, or ``policy`` / ``start_dist`` has the wrong
    shape or is not a probability distribution (per row).
    """
    if int(n) < 1 or int(length) < 1:
        raise ValueError(f"need n >= 1 demos of length >= 1, got n={n}, length={length}")
    policy = jnp.asarray(policy)
    if policy.shape != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"policy must have shape [{mdp.n_states}, {mdp.n_actions}], got {policy.shape}")
    start = mdp.init_dist if start_dist is None else jnp.asarray(start_dist)
    if start.shape != (mdp.n_states,):
        raise ValueError(f"start_dist must have shape [{mdp.n_states}], got {start.shape}")
    _check_distribution(policy, "policy rows")
    _check_distribution(start, "start_dist")
    states, actions = _sample(key, mdp, policy, start, int(n), int(length))
    return Demos(states, actions, jnp.ones(states.shape, dtype=bool))


def _check_distribution(p, what: str) -> None:
    """Non-negative, finite, summing to 1 over the last axis (else sampling would silently go wrong)."""
    p = np.asarray(p, dtype=np.float64)
    if not np.all(np.isfinite(p)) or p.min() < 0 or np.abs(p.sum(axis=-1) - 1.0).max() > ROW_SUM_TOL:
        raise ValueError(f"{what} must be probability distributions (finite, non-negative, summing to 1)")


@jax.jit(static_argnums=(4, 5))
def _sample(key, mdp, policy, start, n, length):
    k_start, k_steps = jax.random.split(key)
    # the carry must keep the successor table's dtype (categorical gives int64 under x64)
    s0 = jax.random.categorical(k_start, jnp.log(start), shape=(n,)).astype(mdp.successors.dtype)
    log_pi = jnp.log(policy)
    log_p = jnp.log(mdp.probs)

    def step(s, k):
        ka, kt = jax.random.split(k)
        a = jax.random.categorical(ka, log_pi[s])
        j = jax.random.categorical(kt, log_p[s, a])
        return mdp.successors[s, a, j], (s, a)

    _, (states, actions) = jax.lax.scan(step, s0, jax.random.split(k_steps, length))
    return states.T.astype(jnp.int32), actions.T.astype(jnp.int32)


# ----------------------------------------------------------------------------- episodes from outside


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


def rollout(key: jax.Array, env, policy, n: int, max_steps: int) -> Demos:
    """``n`` demonstrations recorded by stepping the **real** gymnasium environment ``env`` with ``policy``.

    ``policy[s, a]`` gives action probabilities per (Discrete) observation. Each episode starts with
    ``env.reset(seed=...)`` and ends when the environment terminates or truncates, or after ``max_steps``
    steps; the seeds of the environment and of the action draws come from ``key``, so the same key gives the
    same demos. The recorded steps are ``(observation, action)`` pairs (the final observation, in which no
    action is taken, is not a step). Requires gymnasium (``pip install "psirl[gym]"``).
    """
    from psirl.envs.gymnasium import _require_gymnasium

    _require_gymnasium()
    if int(n) < 1 or int(max_steps) < 1:
        raise ValueError(f"need n >= 1 episodes of max_steps >= 1, got n={n}, max_steps={max_steps}")
    n_states = getattr(env.observation_space, "n", None)
    n_actions = getattr(env.action_space, "n", None)
    if n_states is None or n_actions is None:
        raise ValueError("rollout needs Discrete observation and action spaces")
    pi = np.asarray(policy, dtype=np.float64)
    if pi.shape != (int(n_states), int(n_actions)):
        raise ValueError(f"policy must have shape [{n_states}, {n_actions}], got {pi.shape}")
    _check_distribution(pi, "policy rows")
    pi = pi / pi.sum(axis=1, keepdims=True)
    seeds = np.asarray(jax.random.randint(key, (int(n), 2), 0, np.iinfo(np.int32).max))
    episodes = []
    for env_seed, action_seed in seeds:
        rng = np.random.default_rng(int(action_seed))
        obs, _ = env.reset(seed=int(env_seed))
        states, actions = [], []
        for _ in range(int(max_steps)):
            a = int(rng.choice(int(n_actions), p=pi[int(obs)]))
            states.append(int(obs))
            actions.append(a)
            obs, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                break
        episodes.append((states, actions))
    return from_episodes(episodes, n_states=int(n_states), n_actions=int(n_actions))


def split_demos(key: jax.Array, demos: Demos, test_fraction: float) -> tuple[Demos, Demos, np.ndarray, np.ndarray]:
    """A random train / test split of whole demonstrations: ``(train, test, train_index, test_index)``.

    ``round(test_fraction * n)`` demos (at least 1, at most ``n - 1``) go to the test set, chosen by a random
    permutation from ``key``; both parts keep the original order. Raises ``ValueError`` if ``test_fraction``
    is not in ``(0, 1)`` or there are fewer than 2 demos.
    """
    fraction = float(test_fraction)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"test fraction must be in (0, 1), got {test_fraction}")
    n = demos.n_demos
    if n < 2:
        raise ValueError(f"need at least 2 demos to split, got {n}")
    n_test = min(max(1, round(fraction * n)), n - 1)
    perm = np.asarray(jax.random.permutation(key, n))
    test_index = np.sort(perm[:n_test])
    train_index = np.sort(perm[n_test:])

    def take(index):
        # trim padding that no kept demo uses
        mask = np.asarray(demos.mask)[index]
        horizon = int(mask.sum(axis=1).max())
        return make_demos(
            np.asarray(demos.states)[index, :horizon], np.asarray(demos.actions)[index, :horizon], mask[:, :horizon]
        )

    return take(train_index), take(test_index), train_index, test_index
