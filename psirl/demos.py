"""Expert policies and demonstration sampling.

Experts are stationary policies ``pi[s, a]`` over the world's true reward: the optimal deterministic policy
(the paper's experts), a Boltzmann policy ``pi(a|s) ∝ exp(Q*(s, a) / temperature)``, and an epsilon-noisy
optimal policy. Demonstrations are sampled through the MDP's own dynamics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from psirl.mdp import ROW_SUM_TOL, Demos, TabularMDP
from psirl.planning import greedy_policy, policy_matrix, value_iteration

__all__ = ["optimal_policy", "boltzmann_policy", "noisy_policy", "expert_policy", "sample_demos", "EXPERTS"]

EXPERTS = ("optimal", "boltzmann", "noisy")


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
