"""Grid dynamics shared by all grid environments, and a plain gridworld (design.md section 4).

Grid conventions
----------------
- An N x N grid; state ``s = x + N * y`` with ``x, y`` in ``[0, N)``.
- Five actions, in this order: 0 right ``(+1, 0)``, 1 up ``(0, +1)``, 2 left ``(-1, 0)``, 3 down ``(0, -1)``,
  4 stay ``(0, 0)``. A move that would leave the grid keeps the agent in place.
- Sparse transitions with K = 5 successors: ``successors[s, a, k]`` is the cell reached by *action k* from
  ``s`` (the same for every ``a``), and ``probs[s, a, k]`` the probability that taking ``a`` results in the
  outcome of action ``k``. Successors may repeat at walls (their probabilities add up).
"""

from __future__ import annotations

import numbers

import jax.numpy as jnp
import numpy as np

from psirl.mdp import World, make_mdp

#: Displacements ``(dx, dy)`` of the five actions: right, up, left, down, stay.
ACTIONS = np.array([(1, 0), (0, 1), (-1, 0), (0, -1), (0, 0)], dtype=np.int64)
N_ACTIONS = len(ACTIONS)

#: Wind models: ``"uniform"`` (preset ``sirl``) and ``"others"`` (preset ``levine``).
WIND_MODES = ("uniform", "others")

GRID_FEATURES = ("onehot", "coords")


def check_grid_size(grid_size) -> int:
    """Validate the grid side ``N`` (an integer ``>= 2``) and return it as ``int``."""
    if isinstance(grid_size, bool) or not isinstance(grid_size, numbers.Integral):
        raise ValueError(f"grid_size must be an integer >= 2, got {grid_size!r}")
    if grid_size < 2:
        raise ValueError(f"grid_size must be an integer >= 2, got {grid_size}")
    return int(grid_size)


def check_wind(wind, wind_mode: str) -> float:
    """Validate ``wind`` (a number in ``[0, 1]``) and ``wind_mode``; return ``wind`` as ``float``."""
    if wind_mode not in WIND_MODES:
        raise ValueError(f"unknown wind_mode {wind_mode!r}; valid wind modes are {WIND_MODES}")
    try:
        w = float(wind)
    except (TypeError, ValueError) as err:
        raise ValueError(f"wind must be a number in [0, 1], got {wind!r}") from err
    if not (0.0 <= w <= 1.0):  # also rejects NaN
        raise ValueError(f"wind must be in [0, 1], got {w}")
    return w


def cell_coords(grid_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The coordinates ``(x[s], y[s])`` (int64) of every state ``s = x + N * y``."""
    s = np.arange(grid_size * grid_size)
    return s % grid_size, s // grid_size


def grid_transitions(grid_size: int, *, wind: float = 0.3, wind_mode: str = "uniform"):
    """Sparse transition table of the N x N grid with five actions.

    Parameters
    ----------
    grid_size : int
        Side N of the grid (``>= 2``); there are ``S = N**2`` states.
    wind : float
        Probability mass in ``[0, 1]`` taken away from the intended action.
    wind_mode : {"uniform", "others"}
        How the wind mass is spread. ``"uniform"`` (preset ``sirl``): the intended action has probability
        ``1 - wind``, else an action drawn uniformly from all five, so the intended outcome gets
        ``1 - wind + wind / 5`` and every other outcome ``wind / 5``. ``"others"`` (preset ``levine``,
        "determinism 0.7" is ``wind = 0.3``): the intended outcome gets ``1 - wind`` and each of the four
        other actions ``wind / 4``.

    Returns
    -------
    successors : int64[S, 5, 5]
        ``successors[s, a, k]``: the cell reached from ``s`` by action ``k`` (independent of ``a``).
    probs : float64[S, 5, 5]
        ``probs[s, a, k]``: probability that taking action ``a`` in ``s`` produces the outcome of action
        ``k``; every row ``probs[s, a, :]`` sums to 1.

    Raises
    ------
    ValueError
        If ``grid_size`` is not an integer ``>= 2``, ``wind`` is outside ``[0, 1]`` or ``wind_mode`` is
        unknown.
    """
    n = check_grid_size(grid_size)
    w = check_wind(wind, wind_mode)
    x, y = cell_coords(n)
    nx = x[:, None] + ACTIONS[None, :, 0]
    ny = y[:, None] + ACTIONS[None, :, 1]
    inside = (nx >= 0) & (nx < n) & (ny >= 0) & (ny < n)
    outcome = np.where(inside, nx + n * ny, (x + n * y)[:, None])  # [S, K]: cell reached by action k
    successors = np.broadcast_to(outcome[:, None, :], (n * n, N_ACTIONS, N_ACTIONS)).copy()

    eye = np.eye(N_ACTIONS)
    if wind_mode == "uniform":
        table = (1.0 - w) * eye + w / N_ACTIONS
    else:
        table = (1.0 - w) * eye + w / (N_ACTIONS - 1) * (1.0 - eye)
    probs = np.broadcast_to(table[None], (n * n, N_ACTIONS, N_ACTIONS)).copy()
    return successors, probs


def gridworld(
    grid_size: int,
    *,
    reward=None,
    goal: tuple[int, int] | None = None,
    wind: float = 0.3,
    wind_mode: str = "uniform",
    discount: float = 0.9,
    features: str = "onehot",
) -> World:
    """A plain N x N gridworld with a user-given reward or a goal cell (used in tests).

    Parameters
    ----------
    grid_size : int
        Side N (``>= 2``).
    reward : array_like of float, shape [N**2], optional
        State rewards ``r[s]``, ``s = x + N * y``. Exactly one of ``reward`` and ``goal`` must be given.
    goal : (int, int), optional
        Goal cell ``(x, y)``: reward 1 there and 0 elsewhere.
    wind, wind_mode
        Dynamics, see :func:`grid_transitions`.
    discount : float
        ``gamma`` in ``[0, 1)``.
    features : {"onehot", "coords"}
        ``"onehot"``: the identity ``[S, S]``. ``"coords"``: ``[x / (N - 1), y / (N - 1)]``, shape ``[S, 2]``,
        each coordinate scaled to ``[0, 1]``.

    Returns
    -------
    World
        float32 transitions, uniform ``init_dist``, float32 ``features`` and ``true_reward``, no objects
        (``objects`` is an empty int32 array of shape ``(0, 4)``) and ``settings`` recording the arguments
        (``settings["env"] == "gridworld"``).

    Raises
    ------
    ValueError
        On a bad ``grid_size``, ``wind``, ``wind_mode``, ``discount`` or ``features``; if not exactly one of
        ``reward`` and ``goal`` is given; if ``goal`` is outside the grid; if ``reward`` has the wrong shape
        or is not finite.
    """
    n = check_grid_size(grid_size)
    w = check_wind(wind, wind_mode)
    if features not in GRID_FEATURES:
        raise ValueError(f"unknown gridworld features {features!r}; valid choices are {GRID_FEATURES}")
    n_states = n * n
    if (reward is None) == (goal is None):
        raise ValueError("give exactly one of reward and goal")
    if goal is not None:
        gx, gy = _check_goal(goal, n)
        r = np.zeros(n_states)
        r[gx + n * gy] = 1.0
        goal = (gx, gy)
    else:
        try:
            r = np.asarray(reward, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"reward must be an array of numbers with shape ({n_states},)") from err
        if r.shape != (n_states,):
            raise ValueError(f"reward must have shape ({n_states},) for grid_size {n}, got {r.shape}")
        if not np.all(np.isfinite(r)):
            raise ValueError("reward contains NaN or inf")

    successors, probs = grid_transitions(n, wind=w, wind_mode=wind_mode)
    mdp = make_mdp(successors, probs, discount)
    if features == "onehot":
        feats = np.eye(n_states)
    else:
        x, y = cell_coords(n)
        feats = np.stack([x, y], axis=1) / (n - 1)
    settings = {
        "env": "gridworld",
        "grid_size": n,
        "reward": None if reward is None else r.tolist(),
        "goal": None if goal is None else list(goal),
        "wind": w,
        "wind_mode": wind_mode,
        "discount": mdp.discount,
        "features": features,
    }
    return World(
        mdp=mdp,
        features=jnp.asarray(feats, dtype=jnp.float32),
        true_reward=jnp.asarray(r, dtype=jnp.float32),
        grid_size=n,
        objects=np.zeros((0, 4), dtype=np.int32),
        settings=settings,
    )


def _check_goal(goal, n: int) -> tuple[int, int]:
    try:
        gx, gy = goal
    except (TypeError, ValueError) as err:
        raise ValueError(f"goal must be a cell (x, y), got {goal!r}") from err
    for v in (gx, gy):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise ValueError(f"goal must be a cell (x, y) of integers, got {goal!r}")
    if not (0 <= gx < n and 0 <= gy < n):
        raise ValueError(f"goal {(int(gx), int(gy))} is outside the {n}x{n} grid")
    return int(gx), int(gy)
