"""The trajectory likelihood ``g(O | W)`` (design.md section 6) as a NumPyro model, and its analytic gradient.

Finite-horizon soft value iteration with ``H`` = the demos' (padded) length, ``V_H = 0``, undiscounted by
default. A demo of length ``L < H`` is scored with the horizon-``L`` values, which are ``V_{H-L}`` of the
horizon-``H`` recursion (the dynamics are time-homogeneous), so ragged demos share one backward pass.

- ``maxent`` form (default): ``log g = sum_i [ sum_t r(s_t^i) - V_{H-L_i}(s_0^i) ]``, the MaxEnt /
  MaxCausalEnt dual objective. Its gradient w.r.t. ``r`` is empirical visit counts minus expected visit counts
  under ``pi_t`` started from the demos' own start states (:func:`maxent_reward_gradient`).
- ``causal`` form: ``log g = sum_i sum_t log pi_t(a_t^i | s_t^i)``.

Demo subsets (SIRL's representative trajectory class) enter as non-negative demo weights ``w[n, b]``: sample
``b`` scores ``sum_i w[i, b] log g_i``.

Gradient scale (design.md section 6). The fits ascend ``(1/|O|) log g(O | W)``, the **average
per-demonstration** log-likelihood, by default (``gradient_scale="mean"``), or the sum ``log g(O | W)``
(``"sum"``). The functions here compute the sum; :func:`demo_scale` gives the factor ``1/|O_b|`` (or 1) of
each sample, by which the optimisers multiply both the gradient and the reported ``log g``. On the mean scale
a fixed learning rate is the same step at every number of demos, as in the widely used NumPy MaxEnt that the
paper's objectworld baselines follow (it divides the expert feature expectations and the expected visitation
by the number of trajectories); on the sum scale the step grows with the number (and length) of the demos.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from psirl import choices
from psirl.mdp import Demos, TabularMDP
from psirl.planning import (
    PLANNING_TOL,
    UNROLL_MAX_HORIZON,
    expected_next,
    optimal_q,
    propagate,
    soft_backups,
    soft_policy,
    writes_out,
)

__all__ = [
    "GRADIENT_SCALES",
    "GRADIENT_SCALE_HELP",
    "check_gradient_scale",
    "demo_scale",
    "scale_description",
    "DemoCounts",
    "demo_counts",
    "weighted_counts",
    "demo_log_likelihoods",
    "step_log_policies",
    "boltzmann_logits",
    "boltzmann_log_likelihoods",
    "maxent_log_likelihood",
    "causal_log_likelihood",
    "maxent_reward_gradient",
    "trajectory_likelihood",
    "KEEP_POLICIES_MAX_STATES",
]

#: The unrolled maxent gradient (``H <=`` :data:`psirl.planning.UNROLL_MAX_HORIZON`) keeps the backward pass's
#: policies for the forward pass on worlds of at most this many states; on larger worlds, when its backups are
#: written out (:func:`psirl.planning.writes_out`: a batch of samples, not MaxEnt's single reward), it keeps
#: only the values (:func:`psirl.planning.soft_backup_values`) and the forward pass recomputes each policy, as
#: the scanned path does. Below the bound, the kept policies go with XLA's single-dot fusion option
#: (:data:`psirl.irl.first_stage.UNROLLED_CPU_COMPILER_OPTIONS`) and are faster; above it recomputing them is
#: (docs/design.md section 12, "Measured choices").
KEEP_POLICIES_MAX_STATES = 4096


#: The gradient scales: ``"mean"`` (default) ascends ``(1/|O|) log g(O | W)``, ``"sum"`` ascends ``log g(O | W)``
#: (one source: :data:`psirl.choices.GRADIENT_SCALES`).
GRADIENT_SCALES = choices.GRADIENT_SCALES

#: The help text of every ``gradient_scale`` config field (SIRLConfig, PointFitConfig) and CLI option.
GRADIENT_SCALE_HELP = (
    "ascend the average per-demonstration log-likelihood (1/|O|) log g (mean) or the sum log g (sum); "
    "see docs/design.md section 6"
)


def check_gradient_scale(gradient_scale: str) -> str:
    """``gradient_scale`` if it is one of :data:`GRADIENT_SCALES`, else a ``ValueError`` naming the choices."""
    if gradient_scale not in GRADIENT_SCALES:
        raise ValueError(
            f"gradient_scale must be one of {', '.join(repr(g) for g in GRADIENT_SCALES)}, got {gradient_scale!r}"
        )
    return gradient_scale


def scale_description(gradient_scale: str) -> str:
    """What a reported ``log g`` is on ``gradient_scale`` (stored beside every reported likelihood)."""
    if check_gradient_scale(gradient_scale) == "mean":
        return "mean: (1/|O|) log g(O | W), the average per-demonstration log-likelihood"
    return "sum: log g(O | W), summed over the demonstrations"


def demo_scale(demo_weights: jax.Array, gradient_scale: str) -> jax.Array:
    """Per-sample factor ``[B]`` that puts the sum ``sum_i w[i, b] log g_i`` (and its gradient) on
    ``gradient_scale``: ``1 / sum_i w[i, b]`` (``1/|O_b|`` for 0/1 subset indicators) for ``"mean"``, 1 for
    ``"sum"``. A sample with no demo weight gets 0 on the mean scale (its gradient is 0 anyway)."""
    check_gradient_scale(gradient_scale)
    total = jnp.sum(demo_weights, axis=0)
    if gradient_scale == "sum":
        return jnp.ones_like(total)
    return jnp.where(total > 0, 1.0 / jnp.where(total > 0, total, 1.0), 0.0)


class DemoCounts(NamedTuple):
    """Per-demo sufficient statistics of the maxent form.

    ``visits[s, n]``: visits of demo ``n`` to ``s`` (valid steps); ``starts[t, s, n]``: 1 where demo ``n``
    starts at ``s`` and its scoring begins at time index ``t = H - L_n``; ``start_index[n]``: that entry's
    flat index ``t * S + s`` (:func:`weighted_counts` scatters the weights there instead of a dense product).
    """

    visits: jax.Array
    starts: jax.Array
    start_index: jax.Array


def demo_counts(demos: Demos, n_states: int, *, dtype=jnp.float32) -> DemoCounts:
    """Visit and start counts of each demo (computed once, outside the hot loop)."""
    states = np.asarray(demos.states)
    mask = np.asarray(demos.mask)
    n, horizon = states.shape
    visits = np.zeros((n_states, n))
    np.add.at(visits, (states[mask], np.nonzero(mask)[0]), 1.0)
    starts = np.zeros((horizon, n_states, n))
    offsets = horizon - mask.sum(axis=1)
    starts[offsets, states[:, 0], np.arange(n)] = 1.0
    start_index = (offsets * n_states + states[:, 0]).astype(np.int32)
    return DemoCounts(jnp.asarray(visits, dtype), jnp.asarray(starts, dtype), jnp.asarray(start_index))


def weighted_counts(counts: DemoCounts, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Empirical visits ``[S, B]`` and start mass ``[H, S, B]`` of demo weights ``weights[n, B]``.

    The start mass ``sum_n starts[t, s, n] weights[n, b]`` is a scatter-add of each demo's weights at its one
    start entry: ``O(n B)`` work instead of the dense product's ``O(H S n B)``."""
    horizon, n_states = counts.starts.shape[:2]
    mass = jnp.zeros((horizon * n_states, weights.shape[1]), weights.dtype).at[counts.start_index].add(weights)
    return counts.visits @ weights, mass.reshape(horizon, n_states, -1)


def maxent_reward_gradient(
    mdp: TabularMDP, reward: jax.Array, empirical: jax.Array, starts: jax.Array, *, discount: float = 1.0
) -> tuple[jax.Array, jax.Array]:
    """Analytic ``d log g / d r`` of the maxent form and ``log g`` itself, batched (``reward[S, B]``).

    One backward soft-VI pass and one forward occupancy pass (the "custom first-stage update"), unrolled up
    to :data:`psirl.planning.UNROLL_MAX_HORIZON` steps and one ``lax.scan`` each beyond (compile time
    independent of ``H``):
    ``grad[s] = empirical[s] - sum_t d_t[s]``, ``d_t = propagate(d_{t-1} * pi_{t-1}) + starts[t]``.
    Returns ``(grad[S, B], log_g[B])``.
    """
    horizon = starts.shape[0]
    unrolled = horizon <= UNROLL_MAX_HORIZON
    # scanned, or unrolled on a large world: only the values are kept from the backward pass and the forward
    # pass recomputes each policy from them, A times less memory than keeping the policies (and faster where
    # memory traffic dominates)
    n_states = reward.shape[0]
    keep = unrolled and (n_states <= KEEP_POLICIES_MAX_STATES or not writes_out(n_states, reward.shape[1]))
    values, policies = soft_backups(mdp, reward, horizon, discount, keep_policies=keep)  # V_t, t = 0..H-1
    if unrolled:
        log_g = jnp.sum(empirical * reward, axis=0) - sum(
            jnp.sum(starts[t] * values[t], axis=0) for t in range(len(values))
        )
        d = total = starts[0]
        for t in range(1, len(values)):
            pi = policies[t - 1] if keep else soft_policy(mdp, reward, values[t - 1], values[t], discount)
            d = discount * propagate(mdp, d[:, None, :] * pi) + starts[t]
            total = total + d
        return empirical - total, log_g
    log_g = jnp.sum(empirical * reward, axis=0) - jnp.sum(starts * values, axis=(0, 1))

    def forward(carry, t):
        d, total = carry
        # pi_{t-1} from V_{t-1} and V_t, indexed in place (slices as scan inputs would copy the stacks)
        pi_prev = soft_policy(mdp, reward, values[t - 1], values[t], discount)
        d = discount * propagate(mdp, d[:, None, :] * pi_prev) + starts[t]
        return (d, total + d), None

    (_, total), _ = jax.lax.scan(forward, (starts[0], starts[0]), jnp.arange(1, horizon))
    return empirical - total, log_g


def _per_demo_times(demos: Demos):
    """``offsets[n] = H - L_n`` (the time index a demo's scoring starts at) and ``times[n, T]``, the time index
    of each of its steps (clipped on the padding, which the mask removes)."""
    horizon = demos.states.shape[1]
    offsets = horizon - jnp.asarray(demos.mask).sum(axis=1)
    times = jnp.clip(offsets[:, None] + jnp.arange(horizon)[None, :], 0, horizon - 1)
    return offsets, times


def _step_log_policy(mdp: TabularMDP, r: jax.Array, values: jax.Array, discount) -> jax.Array:
    """``log pi_t[s, a, t, b] = Q_t - V_t`` with ``Q_t = r + discount E[V_{t+1}]`` and ``V_H = 0`` (no log of an
    underflowed probability), from the backups ``values[H, S, B]``."""
    n_states, n_batch = r.shape
    horizon = values.shape[0]
    v_next = jnp.concatenate([values[1:], jnp.zeros_like(r)[None]])  # V_{t+1}, V_H = 0
    flat = jnp.moveaxis(v_next, 0, 1).reshape(n_states, horizon * n_batch)
    e_next = expected_next(mdp, flat).reshape(n_states, -1, horizon, n_batch)  # [S, A, H, B]
    return r[:, None, None, :] + discount * e_next - jnp.moveaxis(values, 0, 1)[:, None]


def demo_log_likelihoods(
    mdp: TabularMDP, reward: jax.Array, demos: Demos, *, form: str = "maxent", discount: float = 1.0
) -> jax.Array:
    """``log g_i`` of each demo ``i`` under each reward: ``reward[S] -> [n]``, ``reward[S, B] -> [n, B]``.

    The one implementation of the per-demo likelihood (design.md section 6), in both forms:

    - ``"maxent"``: ``log g_i = sum_t r(s_t^i) - V_{H - L_i}(s_0^i)``;
    - ``"causal"``: ``log g_i = sum_t log pi_{H - L_i + t}(a_t^i | s_t^i)``.

    ``V_t`` and ``pi_t`` are the finite-horizon soft backups (:func:`psirl.planning.soft_backups`) with
    ``H`` = the demos' padded length and ``V_H = 0``; padded steps (``mask == False``) do not count. The fits'
    summed ``log g`` (:func:`maxent_log_likelihood`, the models) and the held-out scores
    (:mod:`psirl.heldout`) are this function; :func:`maxent_reward_gradient` returns the same weighted sum
    from its own backward pass (a test holds them together).
    """
    if form not in ("maxent", "causal"):
        raise ValueError(f"unknown likelihood form {form!r}; expected 'maxent' or 'causal'")
    r = jnp.asarray(reward)
    squeeze = r.ndim == 1
    if squeeze:
        r = r[:, None]
    states, mask = jnp.asarray(demos.states), jnp.asarray(demos.mask)
    horizon = states.shape[1]
    values, _ = soft_backups(mdp, r, horizon, discount)  # V_t[S, B], t = 0..H-1
    offsets, times = _per_demo_times(demos)
    if form == "maxent":
        visits = jnp.where(mask[..., None], r[states], 0.0).sum(axis=1)  # [n, B]
        out = visits - values[offsets, states[:, 0]]
    else:
        chosen = _step_log_policy(mdp, r, values, discount)[states, jnp.asarray(demos.actions), times]  # [n, T, B]
        out = jnp.where(mask[..., None], chosen, 0.0).sum(axis=1)
    return out[:, 0] if squeeze else out


def step_log_policies(mdp: TabularMDP, reward: jax.Array, demos: Demos, *, discount: float = 1.0) -> jax.Array:
    """``log pi_{H - L_i + t}(. | s_t^i)`` at every demo step for one reward ``r[S]``: ``[n, T, A]`` (the
    causal form's action logits, as :func:`demo_log_likelihoods` scores them)."""
    r = jnp.asarray(reward)[:, None]
    values, _ = soft_backups(mdp, r, demos.states.shape[1], discount)
    _, times = _per_demo_times(demos)
    log_pi = _step_log_policy(mdp, r, values, discount)[..., 0]  # [S, A, H]
    return jnp.moveaxis(log_pi, -1, 0)[times, demos.states]


def boltzmann_logits(mdp: TabularMDP, reward, demos: Demos, *, beta: float, n_iter: int) -> jax.Array:
    """BIRL's action logits ``beta * Q_W(s_t^i, .)`` at every demo step: ``[n_demos, horizon, n_actions]``.

    ``Q_W`` by :func:`psirl.planning.optimal_q` (value iteration stopped on ``PLANNING_TOL``, at most ``n_iter``
    backups, implicit-function gradient). The BIRL model (:mod:`psirl.models.birl`) samples the demonstrated
    actions from these logits; :func:`boltzmann_log_likelihoods` scores them.
    """
    q = optimal_q(mdp, reward, tol=PLANNING_TOL, max_iter=n_iter)
    return beta * q[demos.states]


def boltzmann_log_likelihoods(mdp: TabularMDP, reward, demos: Demos, *, beta: float, n_iter: int) -> jax.Array:
    """``sum_t log Categorical(a_t^i | logits = beta Q_W(s_t^i, .))`` of each demo ``i`` for one reward ``r[S]``:
    ``[n_demos]``, padded steps left out. The BIRL model's ``actions`` site summed over steps: held-out scores
    (:mod:`psirl.heldout`) and the result's ``log_likelihood`` group are this function."""
    logits = boltzmann_logits(mdp, reward, demos, beta=beta, n_iter=n_iter)
    per_step = dist.Categorical(logits=logits).log_prob(demos.actions)
    return jnp.where(demos.mask, per_step, 0.0).sum(axis=1)


def maxent_log_likelihood(mdp: TabularMDP, reward: jax.Array, demos: Demos, *, discount: float = 1.0):
    """Maxent-form ``log g(O | r) = sum_i log g_i`` of all demos for one reward ``r[S]`` (differentiable)."""
    return jnp.sum(demo_log_likelihoods(mdp, reward, demos, form="maxent", discount=discount))


def causal_log_likelihood(mdp: TabularMDP, reward: jax.Array, demos: Demos, *, discount: float = 1.0):
    """Causal-form ``log g = sum_i sum_t log pi_t(a_t^i | s_t^i)`` for one reward ``r[S]``."""
    return jnp.sum(demo_log_likelihoods(mdp, reward, demos, form="causal", discount=discount))


def trajectory_likelihood(
    mdp: TabularMDP, reward: jax.Array, demos: Demos, *, form: str = "maxent", discount: float = 1.0
) -> None:
    """NumPyro model of ``g(O | W)`` given the reward ``r[S] = R_W``.

    ``maxent``: ``numpyro.factor("log_g", ...)``. ``causal``: the demonstrated actions as observed
    ``Categorical(logits=log pi_t(. | s_t))`` draws under a ``demos`` plate, padding masked out.
    """
    if form == "maxent":
        numpyro.factor("log_g", maxent_log_likelihood(mdp, reward, demos, discount=discount))
    elif form == "causal":
        log_pi = step_log_policies(mdp, reward, demos, discount=discount)
        with numpyro.plate("demos", demos.n_demos, dim=-2), numpyro.plate("steps", demos.horizon, dim=-1):
            with numpyro.handlers.mask(mask=demos.mask):
                numpyro.sample("actions", dist.Categorical(logits=log_pi), obs=demos.actions)
    else:
        raise ValueError(f"unknown likelihood form {form!r}; expected 'maxent' or 'causal'")
