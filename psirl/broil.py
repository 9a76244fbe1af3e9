"""A risk-averse policy under a reward distribution: BROIL (Brown, Niekum & Petrik, NeurIPS 2020; docs/design.md
section 9, "Risk-averse policies").

The linear program over discounted state-action occupancies ``u[s, a] >= 0``:

    sum_a u[s', a] = p0[s'] + gamma sum_{s, a} P(s' | s, a) u[s, a]     for every s'    (p0 uniform, as EVD's mean)

    maximise  lam * E_d[psi_d] + (1 - lam) * CVaR_alpha[psi_d]

over the reward draws ``r_d`` (uniform weights), with ``psi_d = r_d . u`` (robust) or ``psi_d = r_d . u -
r_d . u_E`` (``regret``; ``u_E`` the demos' empirical discounted occupancy). The CVaR of the lower tail is
Rockafellar & Uryasev's ``max_sigma sigma - E_d[(sigma - psi_d)_+] / (1 - alpha)``, linear with slack variables
``z_d >= sigma - psi_d, z_d >= 0``. Solved by SciPy's HiGHS with sparse constraints. The policy is
``pi(a | s) = u[s, a] / sum_a u[s, a]``, uniform where a state has no occupancy.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from psirl.mdp import Demos, TabularMDP

__all__ = [
    "BROILResult",
    "cvar",
    "return_figures",
    "demo_occupancy",
    "occupancy_of_policy",
    "broil_policy",
    "policy_from_occupancy",
    "check_lam",
]


class BROILResult(NamedTuple):
    """A BROIL solution: ``policy[S, A]``, the occupancy ``u[S, A]``, the objective, ``E_d[psi_d]`` and
    ``CVaR_alpha[psi_d]`` at ``u`` (recomputed from ``u``, not read from the solver), and HiGHS's status."""

    policy: np.ndarray
    occupancy: np.ndarray
    objective: float
    expected_return: float
    cvar: float
    status: str


def check_lam(lam) -> float:
    """``lam`` as a float in [0, 1], else a ``ValueError`` naming the value."""
    try:
        x = float(lam)
    except (TypeError, ValueError):
        raise ValueError(f"lam must be a number in [0, 1], got {lam!r}") from None
    if not (math.isfinite(x) and 0.0 <= x <= 1.0):
        raise ValueError(f"lam must be in [0, 1], got {lam!r}")
    return x


def cvar(values, alpha: float) -> float:
    """``CVaR_alpha`` of the lower tail of equally weighted ``values[D]``: the mean of the worst ``1 - alpha``
    mass (fractional at the boundary), i.e. ``max_sigma sigma - E[(sigma - X)_+] / (1 - alpha)``."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    n = x.size
    tail = (1.0 - float(alpha)) * n  # draws' worth of mass in the tail
    full = int(math.floor(tail + 1e-12))
    total = x[:full].sum() + (tail - full) * (x[full] if full < n else 0.0)
    return float(total / tail)


def return_figures(rewards, occupancy, alpha: float, regret_occupancy=None) -> tuple[float, float]:
    """``(E_d[psi_d], CVaR_alpha[psi_d])`` of an occupancy ``u[S, A]`` under draws ``rewards[D, S]``:
    ``psi_d = r_d . u`` (state rewards), or ``r_d . (u - u_E)`` with ``regret_occupancy`` ``u_E``."""
    u = np.asarray(occupancy, dtype=np.float64)
    if regret_occupancy is not None:
        u = u - np.asarray(regret_occupancy, dtype=np.float64)
    psi = np.asarray(rewards, dtype=np.float64) @ u.sum(axis=1)
    return float(psi.mean()), cvar(psi, alpha)


def _flow_matrix(mdp: TabularMDP):
    """The sparse ``[S, S * A]`` matrix of the occupancy constraints' left side (column ``s * A + a``)."""
    from scipy import sparse

    succ = np.asarray(mdp.successors)
    p = np.asarray(mdp.probs, dtype=np.float64)
    n_states, n_actions, k = succ.shape
    gamma = float(mdp.discount)
    cols = np.arange(n_states * n_actions)
    rows_out = np.repeat(np.arange(n_states), n_actions)  # +u[s', a] in row s'
    rows_in = succ.reshape(-1)  # -gamma P(s'|s, a) u[s, a] in row s'
    cols_in = np.repeat(cols, k)
    data = np.concatenate([np.ones(cols.size), -gamma * p.reshape(-1)])
    return sparse.csr_matrix(
        (data, (np.concatenate([rows_out, rows_in]), np.concatenate([cols, cols_in]))),
        shape=(n_states, n_states * n_actions),
    )


def occupancy_of_policy(mdp: TabularMDP, policy) -> np.ndarray:
    """``u[s, a] = d[s] pi(a | s)``, ``d = (I - gamma P_pi^T)^{-1} p0`` with ``p0`` uniform (an exact solve)."""
    from scipy.sparse.linalg import spsolve

    pi = np.asarray(policy, dtype=np.float64)
    n_states, n_actions = pi.shape
    flow = _flow_matrix(mdp)  # flow @ vec(u) = p0
    # with u = d * pi: sum_a u[s', a] = d[s'], so flow @ vec(d * pi) is linear in d
    m = (flow.multiply(pi.reshape(1, -1))) @ _expand(n_states, n_actions)
    d = spsolve(m.tocsc(), np.full(n_states, 1.0 / n_states))
    return d[:, None] * pi


def _expand(n_states: int, n_actions: int):
    """``E[s * A + a, s] = 1``: maps ``d[s]`` to the flat ``[S * A]`` vector ``d[s]`` per action."""
    from scipy import sparse

    rows = np.arange(n_states * n_actions)
    return sparse.csr_matrix((np.ones(rows.size), (rows, rows // n_actions)), shape=(n_states * n_actions, n_states))


def demo_occupancy(demos: Demos, n_states: int, n_actions: int, discount: float) -> np.ndarray:
    """``u_E[s, a] = (1/n) sum_i sum_t gamma^t 1[s_t^i = s, a_t^i = a]``: the demos' empirical discounted
    state-action occupancy (valid steps only)."""
    states, actions, mask = (np.asarray(x) for x in demos[:3])
    u = np.zeros((n_states, n_actions))
    t = np.broadcast_to(np.arange(states.shape[1]), states.shape)
    np.add.at(u, (states[mask], actions[mask]), float(discount) ** t[mask])
    return u / states.shape[0]


def policy_from_occupancy(u) -> np.ndarray:
    """``pi(a | s) = u[s, a] / sum_a u[s, a]``; uniform where a state has (numerically) no occupancy."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, None)
    total = u.sum(axis=1, keepdims=True)
    empty = total <= 1e-12 * max(1.0, float(total.max()))
    return np.where(empty, 1.0 / u.shape[1], u / np.where(empty, 1.0, total))


def broil_policy(
    mdp: TabularMDP,
    rewards,
    *,
    lam: float = 0.5,
    alpha: float = 0.95,
    regret_occupancy=None,
) -> BROILResult:
    """Solve BROIL's LP (module docstring) over draws ``rewards[D, S]`` (state rewards).

    Parameters
    ----------
    mdp : TabularMDP
        Dynamics ``successors[s, a, k]`` / ``probs[s, a, k]`` and ``discount``.
    rewards : float[D, S]
        Reward draws, equally weighted.
    lam : float
        Weight of the expected return, in [0, 1] (1: the mean reward's optimal policy; 0: fully robust).
    alpha : float
        The CVaR's level, in (0, 1).
    regret_occupancy : float[S, A], optional
        ``u_E``: with it, ``psi_d = r_d . (u - u_E)`` (regret).

    Returns
    -------
    BROILResult

    Raises
    ------
    ValueError
        Bad shapes or levels, non-finite draws, or an LP that HiGHS does not solve (its status named).
    """
    from scipy import sparse
    from scipy.optimize import linprog

    from psirl.bounds import check_level

    lam = check_lam(lam)
    alpha = check_level(alpha, "alpha")
    from psirl.bounds import check_reward_draws

    n_states, n_actions = mdp.n_states, mdp.n_actions
    r = check_reward_draws(rewards, n_states).astype(np.float64)
    n_draws, n_u = r.shape[0], n_states * n_actions
    r_sa = np.repeat(r, n_actions, axis=1)  # psi_d = r_sa[d] @ vec(u) (+ offset_d)
    offset = np.zeros(n_draws)
    if regret_occupancy is not None:
        u_e = np.asarray(regret_occupancy, dtype=np.float64)
        if u_e.shape != (n_states, n_actions):
            raise ValueError(f"the demos' occupancy must have shape [{n_states}, {n_actions}], got {u_e.shape}")
        offset = -r_sa @ u_e.reshape(-1)
    # variables x = [vec(u) (S A), sigma, z (D)]; linprog minimises, so the objective is negated
    c = np.concatenate(
        [-(lam / n_draws) * r_sa.sum(axis=0), [-(1.0 - lam)], np.full(n_draws, (1.0 - lam) / ((1.0 - alpha) * n_draws))]
    )
    # z_d >= sigma - psi_d  <=>  -r_sa[d] . u + sigma - z_d <= offset_d
    a_ub = sparse.hstack(
        [sparse.csr_matrix(-r_sa), sparse.csr_matrix(np.ones((n_draws, 1))), -sparse.identity(n_draws, format="csr")],
        format="csr",
    )
    b_ub = offset
    a_eq = sparse.hstack([_flow_matrix(mdp), sparse.csr_matrix((n_states, 1 + n_draws))], format="csr")
    b_eq = np.full(n_states, 1.0 / n_states)
    bounds = [(0, None)] * n_u + [(None, None)] + [(0, None)] * n_draws
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs")
    if res.status != 0 or res.x is None:
        raise ValueError(f"BROIL's linear program was not solved: HiGHS status {res.status} ({res.message})")
    u = np.clip(res.x[:n_u].reshape(n_states, n_actions), 0.0, None)
    expected, tail = return_figures(r, u, alpha, regret_occupancy)
    return BROILResult(
        policy=policy_from_occupancy(u),
        occupancy=u,
        objective=lam * expected + (1.0 - lam) * tail,
        expected_return=expected,
        cvar=tail,
        status=str(res.message),
    )
