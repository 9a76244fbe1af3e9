"""Expert policies and demonstration sampling.

Experts are stationary policies ``pi[s, a]`` over the world's true reward: the optimal deterministic policy
(the paper's experts), a Boltzmann policy ``pi(a|s) ∝ exp(Q*(s, a) / temperature)``, and an epsilon-noisy
optimal policy. Demonstrations are sampled through the MDP's own dynamics (:func:`sample_demos`), built from
recorded episodes (:func:`from_episodes`, :func:`load_episodes`, imitation's trajectories
:func:`from_trajectories`, a Minari dataset :func:`from_minari`: :mod:`psirl.episodes`), or recorded by
stepping a real gymnasium environment (:func:`rollout`, or :func:`to_minari` into a Minari dataset);
:func:`split_demos` makes a train / held-out split. Demos from several experts (one per intent of a world
with several true rewards, :mod:`psirl.intents`): :func:`sample_intent_demos`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from psirl.choices import EXPERTS
from psirl.episodes import (
    final_observations,
    from_episodes,
    from_minari,
    from_trajectories,
    load_episodes,
    recorded_lengths,
    termination_note,
    to_trajectories,
)
from psirl.mdp import ROW_SUM_TOL, Demos, TabularMDP, make_demos
from psirl.planning import greedy_policy, policy_matrix, value_iteration

__all__ = [
    "optimal_policy",
    "boltzmann_policy",
    "noisy_policy",
    "expert_policy",
    "sample_demos",
    "sample_intent_demos",
    "intent_policies",
    "from_episodes",
    "load_episodes",
    "from_trajectories",
    "to_trajectories",
    "final_observations",
    "recorded_lengths",
    "termination_note",
    "from_minari",
    "to_minari",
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
    # fixed-length draws through the dynamics: no episode ends (an absorbing state is simply stayed in)
    return Demos(states, actions, jnp.ones(states.shape, dtype=bool), np.zeros(int(n), dtype=bool))


def intent_policies(mdp: TabularMDP, true_rewards, expert: str = "optimal", **kwargs) -> jax.Array:
    """``pi[intent, s, a]``: the expert policy (:func:`expert_policy`) of each true reward ``true_rewards[K, S]``."""
    return jnp.stack([expert_policy(mdp, jnp.asarray(r), expert, **kwargs) for r in np.asarray(true_rewards)])


def sample_intent_demos(
    key: jax.Array, mdp: TabularMDP, policies, weights, *, n: int, length: int, start_dist=None
) -> tuple[Demos, np.ndarray]:
    """``n`` demonstrations from several experts: each demo's intent ``k ~ Categorical(weights)``, then the demo
    from ``policies[k, s, a]`` through the dynamics (as :func:`sample_demos`).

    Returns ``(demos, intent[demo])`` (int32). The key is split once, into the intents' draw and the demos'
    draws. ``weights`` must be a distribution over the ``K = policies.shape[0]`` intents
    (:func:`psirl.intents.check_intent_weights`). A one-expert sample is :func:`sample_demos`, which draws no
    intents.
    """
    from psirl.intents import check_intent_weights

    if int(n) < 1 or int(length) < 1:
        raise ValueError(f"need n >= 1 demos of length >= 1, got n={n}, length={length}")
    policies = jnp.asarray(policies)
    if policies.ndim != 3 or policies.shape[1:] != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"policies must have shape [K, {mdp.n_states}, {mdp.n_actions}], got {policies.shape}")
    w = check_intent_weights(weights, policies.shape[0])
    start = mdp.init_dist if start_dist is None else jnp.asarray(start_dist)
    if start.shape != (mdp.n_states,):
        raise ValueError(f"start_dist must have shape [{mdp.n_states}], got {start.shape}")
    _check_distribution(policies, "policy rows")
    _check_distribution(start, "start_dist")
    k_intent, k_demos = jax.random.split(key)
    log_w = jnp.log(jnp.asarray(w, dtype=policies.dtype))
    intent = jax.random.categorical(k_intent, log_w, shape=(int(n),)).astype(jnp.int32)
    states, actions = _sample_mixed(k_demos, mdp, policies, intent, start, int(n), int(length))
    return Demos(states, actions, jnp.ones(states.shape, dtype=bool), np.zeros(int(n), dtype=bool)), np.asarray(intent)


@jax.jit(static_argnums=(5, 6))
def _sample_mixed(key, mdp, policies, intent, start, n, length):
    """:func:`_sample` with demo ``i`` acting by ``policies[intent[i]]``."""
    k_start, k_steps = jax.random.split(key)
    s0 = jax.random.categorical(k_start, jnp.log(start), shape=(n,)).astype(mdp.successors.dtype)
    log_pi = jnp.log(policies)
    log_p = jnp.log(mdp.probs)

    def step(s, k):
        ka, kt = jax.random.split(k)
        a = jax.random.categorical(ka, log_pi[intent, s])
        j = jax.random.categorical(kt, log_p[s, a])
        return mdp.successors[s, a, j], (s, a)

    _, (states, actions) = jax.lax.scan(step, s0, jax.random.split(k_steps, length))
    return states.T.astype(jnp.int32), actions.T.astype(jnp.int32)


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


def rollout(key: jax.Array, env, policy, n: int, max_steps: int) -> Demos:
    """``n`` demonstrations recorded by stepping the **real** gymnasium environment ``env`` with ``policy``.

    ``policy[s, a]`` gives action probabilities per (Discrete) observation. Each episode starts with
    ``env.reset(seed=...)`` and ends when the environment terminates or truncates, or after ``max_steps``
    steps; the seeds of the environment and of the action draws come from ``key``, so the same key gives the
    same demos. The recorded steps are ``(observation, action)`` pairs; an episode the environment
    **terminated** keeps its final (terminal) observation, padded to the demos' horizon, and one that was
    truncated (by the environment or ``max_steps``) does not (:func:`psirl.episodes.from_episodes`; the flags
    are the environment's own ``terminated``, recorded in ``demos.terminated``). Requires gymnasium
    (``pip install "psirl[gym]"``).
    """
    n_states, n_actions, episodes, flags = _record(key, env, policy, n, max_steps)
    return from_episodes(episodes, n_states=n_states, n_actions=n_actions, terminated=flags)


def to_minari(key: jax.Array, env, policy, n: int, max_steps: int, *, dataset_id: str, **metadata):
    """Record ``n`` episodes of ``policy`` in the real environment ``env`` into a local Minari dataset
    ``dataset_id`` with minari's own ``DataCollector`` (in ``MINARI_DATASETS_PATH``); the same episodes, seeds
    and steps as :func:`rollout`, which returns them as demos. Episodes longer than ``max_steps`` are
    truncated by a ``TimeLimit``, so every recorded episode ends in a termination or a truncation.
    ``metadata`` goes to ``DataCollector.create_dataset`` (e.g. ``author``, ``description``). Returns the
    ``MinariDataset``. Requires minari (``pip install "psirl[minari]"``).
    """
    from psirl.episodes import require_minari

    minari = require_minari()
    import gymnasium

    collector = minari.DataCollector(gymnasium.wrappers.TimeLimit(env, max_episode_steps=int(max_steps)))
    try:
        _record(key, collector, policy, n, max_steps)
        metadata.setdefault("algorithm_name", "psirl.demos.to_minari")
        return collector.create_dataset(dataset_id=dataset_id, **metadata)
    finally:
        collector.close()


def _record(key, env, policy, n, max_steps):
    """``(n_states, n_actions, episodes, terminated)``: ``n`` episodes ``(observations, actions)`` of
    ``policy`` in ``env``, each with its final observation (one more observation than actions), and whether the
    environment terminated each one (``False`` for a truncation or the ``max_steps`` cut)."""
    from psirl.envs.gymnasium import require_gymnasium

    require_gymnasium()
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
    episodes, flags = [], []
    for env_seed, action_seed in seeds:
        rng = np.random.default_rng(int(action_seed))
        obs, _ = env.reset(seed=int(env_seed))
        states, actions, terminated = [int(obs)], [], False
        for _ in range(int(max_steps)):
            a = int(rng.choice(int(n_actions), p=pi[int(obs)]))
            actions.append(a)
            obs, _, terminated, truncated, _ = env.step(a)
            states.append(int(obs))
            if terminated or truncated:
                break
        episodes.append((states, actions))
        flags.append(bool(terminated))
    return int(n_states), int(n_actions), episodes, flags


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
            np.asarray(demos.states)[index, :horizon],
            np.asarray(demos.actions)[index, :horizon],
            mask[:, :horizon],
            terminated=None if demos.terminated is None else np.asarray(demos.terminated)[index],
        )

    return take(train_index), take(test_index), train_index, test_index
