"""Objectworld (Levine et al. 2011), the paper's benchmark (design.md section 4).

Conventions
-----------
- N x N grid, state ``s = x + N * y``, five actions (right, up, left, down, stay); dynamics from
  :func:`psirl.envs.gridworld.grid_transitions`.
- ``objects[i] = (x, y, inner_colour, outer_colour)`` (int32), at most one object per cell. Colours are
  ``0 .. n_colours - 1``; colour 0 is "red", colour 1 "blue".
- The true reward depends on the distances to the nearest objects of *outer* colour 0 and 1.
- Continuous features ``[S, 2C]``: for each colour c, the Euclidean distance to the nearest object with inner
  colour c, then to the nearest with outer colour c (order inner_0, outer_0, inner_1, outer_1, ...). A colour
  with no such object gets ``sqrt(2) * N``.
- Discrete features ``[S, 2C * D]``: for each of those 2C distances (distance-major), the indicators
  ``1[dist < d]`` for ``d = 1 .. D`` with ``D = N`` (preset ``sirl``) or ``D = N - 1`` (preset ``levine``).
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from psirl.choices import OBJECTWORLD_FEATURES, OBJECTWORLD_PRESETS
from psirl.envs.gridworld import cell_coords, check_grid_size, check_wind, grid_transitions
from psirl.mdp import World, make_mdp
from psirl.mdp import check_objects as _check_objects

#: Settings of each preset, and the feature kinds (the one source: :mod:`psirl.choices`, which the CLI reads).
PRESETS = OBJECTWORLD_PRESETS


def objectworld(
    key,
    *,
    preset: str = "sirl",
    grid_size: int = 10,
    n_objects: int = 25,
    n_colours: int = 2,
    discount: float = 0.9,
    features: str = "continuous",
    wind: float | None = None,
) -> World:
    """A random objectworld.

    Parameters
    ----------
    key : jax.random key
        The only source of randomness: the same key gives the same world.
    preset : {"sirl", "levine"}
        ``"sirl"`` (the paper's setting): ``n_objects`` objects at distinct uniform random cells.
        ``"levine"``: each cell holds an object with probability 0.05; ``n_objects`` is ignored.
        Inner and outer colours are each uniform over ``n_colours`` in both presets.
    grid_size : int
        Side N (``>= 2``).
    n_objects : int
        Number of objects (preset ``sirl`` only), in ``[0, N**2]``.
    n_colours : int
        Number of colours C (``>= 2``: the reward uses colours 0 and 1).
    discount : float
        ``gamma`` in ``[0, 1)``.
    features : {"continuous", "discrete"}
        Feature kind, see the module docstring.
    wind : float, optional
        Wind in ``[0, 1]``; ``None`` uses the preset's (0.3 for both; the presets spread it differently).

    Returns
    -------
    World
        See :func:`objectworld_from_objects`.

    Raises
    ------
    ValueError
        On an unknown preset, ``n_objects`` outside ``[0, N**2]`` (preset ``sirl``), or any setting rejected
        by :func:`objectworld_from_objects`.
    """
    cfg = _preset(preset)
    n = check_grid_size(grid_size)
    c = _check_n_colours(n_colours)
    n_states = n * n
    k_cells, k_colours = jax.random.split(key)
    if cfg["placement"] == "count":
        if isinstance(n_objects, bool) or not isinstance(n_objects, numbers.Integral) or n_objects < 0:
            raise ValueError(f"n_objects must be a non-negative integer, got {n_objects!r}")
        if n_objects > n_states:
            raise ValueError(f"n_objects = {n_objects} exceeds the {n_states} cells of a {n}x{n} grid")
        cells = np.asarray(jax.random.choice(k_cells, n_states, (int(n_objects),), replace=False))
    else:
        cells = np.flatnonzero(np.asarray(jax.random.bernoulli(k_cells, cfg["object_prob"], (n_states,))))
    # colours are drawn for every cell (fixed shape), then those of the chosen cells are kept
    colours = np.asarray(jax.random.randint(k_colours, (n_states, 2), 0, c))[: len(cells)]
    objects = np.column_stack([cells % n, cells // n, colours])
    return objectworld_from_objects(
        objects, preset=preset, grid_size=n, n_colours=c, discount=discount, features=features, wind=wind
    )


def objectworld_from_objects(
    objects,
    *,
    preset: str = "sirl",
    grid_size: int = 10,
    n_colours: int = 2,
    discount: float = 0.9,
    features: str = "continuous",
    wind: float | None = None,
) -> World:
    """An objectworld with an explicit object layout (to reproduce a layout or transfer rewards).

    Parameters
    ----------
    objects : sequence of (x, y, inner, outer), or of dicts with keys x, y, inner, outer, or int array [n, 4]
        The objects; cells must be distinct and inside the grid, colours in ``[0, n_colours)``. May be empty.
    preset, grid_size, n_colours, discount, features, wind
        As in :func:`objectworld` (the preset fixes dynamics, reward rule and discrete thresholds).

    Returns
    -------
    World
        ``mdp``: float32 transitions, uniform ``init_dist``; ``features``: float32 ``[S, 2C]`` (continuous) or
        ``[S, 2C * D]`` (discrete); ``true_reward``: float32 ``[S]``; ``objects``: int32 ``[n_objects, 4]``;
        ``settings``: ``env``, ``preset``, ``grid_size``, ``n_colours``, ``n_objects`` (actual), ``discount``,
        ``features``, ``wind``, ``wind_mode`` and ``objects`` (a list of ``[x, y, inner, outer]``), so that
        ``objectworld_from_objects(s["objects"], preset=s["preset"], grid_size=..., n_colours=...,
        discount=..., features=..., wind=...)`` rebuilds the world.

    Raises
    ------
    ValueError
        On an unknown preset or feature kind, a bad ``grid_size``, ``n_colours``, ``wind`` or ``discount``, a
        malformed object, an object outside the grid, two objects in one cell, or a colour out of range.
    """
    cfg = _preset(preset)
    n = check_grid_size(grid_size)
    c = _check_n_colours(n_colours)
    if features not in OBJECTWORLD_FEATURES:
        raise ValueError(f"unknown objectworld features {features!r}; valid choices are {OBJECTWORLD_FEATURES}")
    w = check_wind(cfg["wind"] if wind is None else wind, cfg["wind_mode"])
    objs = _check_objects(objects, n, c)

    successors, probs = grid_transitions(n, wind=w, wind_mode=cfg["wind_mode"])
    mdp = make_mdp(successors, probs, discount)
    feats = object_features(objs, n, c, kind=features, discrete_max=n + cfg["discrete_offset"])
    reward = true_reward(objs, n, preset)
    settings = {
        "env": "objectworld",
        "preset": preset,
        "grid_size": n,
        "n_colours": c,
        "n_objects": len(objs),
        "discount": mdp.discount,
        "features": features,
        "wind": w,
        "wind_mode": cfg["wind_mode"],
        "objects": objs.tolist(),
    }
    return World(
        mdp=mdp,
        features=jnp.asarray(feats, dtype=jnp.float32),
        true_reward=jnp.asarray(reward, dtype=jnp.float32),
        grid_size=n,
        objects=objs,
        settings=settings,
    )


def nearest_distances(objects: np.ndarray, grid_size: int, n_colours: int, metric: str = "euclidean"):
    """Distance from every state to the nearest object of each colour (``inf`` where there is none).

    Computed by exact distance transforms of the grid (``scipy.ndimage``: Euclidean, or city-block for
    ``metric="manhattan"``), one per (part, colour): ``O(S)`` time and memory per transform, no ``[S, O]``
    pairwise table (a 128 x 128 world with 4096 objects builds in well under a second).

    Returns
    -------
    float64[S, 2, C]
        ``d[s, 0, c]``: to the nearest object with inner colour c; ``d[s, 1, c]``: with outer colour c.
    """
    if metric not in ("euclidean", "manhattan"):
        raise ValueError(f"metric must be 'euclidean' or 'manhattan', got {metric!r}")
    n = int(grid_size)
    objects = np.asarray(objects).reshape(-1, 4)
    out = np.full((n * n, 2, n_colours), np.inf)
    for part in (0, 1):
        for c in range(n_colours):
            chosen = objects[objects[:, 2 + part] == c]
            if len(chosen) == 0:
                continue
            free = np.ones((n, n), dtype=bool)  # free[y, x]; state s = x + N * y is free.reshape(-1)[s]
            free[chosen[:, 1], chosen[:, 0]] = False
            if metric == "euclidean":
                d = ndimage.distance_transform_edt(free)
            else:
                d = ndimage.distance_transform_cdt(free, metric="taxicab").astype(np.float64)
            out[:, part, c] = d.reshape(-1)
    return out


def _nearest_distances_pairwise(objects: np.ndarray, grid_size: int, n_colours: int, metric: str = "euclidean"):
    """Brute-force reference of :func:`nearest_distances` (an ``[S, O]`` table; for tests on small grids)."""
    x, y = cell_coords(grid_size)
    dx = np.abs(x[:, None] - objects[None, :, 0])
    dy = np.abs(y[:, None] - objects[None, :, 1])
    dist = np.hypot(dx, dy) if metric == "euclidean" else (dx + dy).astype(np.float64)  # [S, O]
    has = objects.T[2:4, None, :] == np.arange(n_colours)[None, :, None]
    return np.min(np.where(has[None], dist[:, None, None, :], np.inf), axis=-1, initial=np.inf)


def object_features(objects: np.ndarray, grid_size: int, n_colours: int, *, kind: str, discrete_max: int):
    """Continuous ``[S, 2C]`` (float64) or discrete ``[S, 2C * discrete_max]`` (float32 0/1) features."""
    d = nearest_distances(objects, grid_size, n_colours, "euclidean")
    d = np.where(np.isinf(d), np.sqrt(2.0) * grid_size, d)
    d = d.transpose(0, 2, 1).reshape(d.shape[0], 2 * n_colours)  # order inner_0, outer_0, inner_1, ...
    if kind == "continuous":
        return d
    thresholds = np.arange(1, discrete_max + 1)
    # float32 indicators (exact 0/1): the [S, 2C * D] table is the largest array of a big world's build
    return (d[:, :, None] < thresholds).reshape(d.shape[0], -1).astype(np.float32)


def true_reward(objects: np.ndarray, grid_size: int, preset: str = "sirl") -> np.ndarray:
    """The preset's true reward ``r[s]`` (float64) for an object layout (needs colours 0 and 1 only)."""
    cfg = _preset(preset)
    outer = nearest_distances(objects, grid_size, 2, cfg["metric"])[:, 1]  # [S, 2]: outer colours 0, 1
    radius = np.asarray(cfg["radius"])
    near = outer < radius if cfg["strict"] else outer <= radius
    first_only = np.where(near[:, 0], cfg["reward_first"], 0.0)
    return np.where(near[:, 0] & near[:, 1], cfg["reward_both"], first_only)


def rule_reward(
    objects: np.ndarray,
    grid_size: int,
    preset: str = "sirl",
    *,
    colours: tuple[int, int] = (0, 1),
    reward_both: float | None = None,
    reward_first: float | None = None,
) -> np.ndarray:
    """The preset's reward rule ``r[s]`` (float64) with other colour roles or region rewards (the intents of a
    world with several experts, :mod:`psirl.intents`).

    ``reward_both`` where a state is near an object of outer colour ``colours[0]`` *and* near one of outer colour
    ``colours[1]``, ``reward_first`` where only the first holds, 0 otherwise; "near" is the preset's metric and
    radii (the first colour takes the first radius). ``colours=(0, 1)`` with the preset's rewards (the ``None``
    defaults) is :func:`true_reward`, to the bit.
    """
    cfg = _preset(preset)
    first, second = (int(c) for c in colours)
    if first == second or min(first, second) < 0:
        raise ValueError(f"colours must be two distinct non-negative colours, got {colours!r}")
    both = cfg["reward_both"] if reward_both is None else float(reward_both)
    only = cfg["reward_first"] if reward_first is None else float(reward_first)
    outer = nearest_distances(objects, grid_size, max(first, second) + 1, cfg["metric"])[:, 1][:, [first, second]]
    radius = np.asarray(cfg["radius"])
    near = outer < radius if cfg["strict"] else outer <= radius
    first_only = np.where(near[:, 0], only, 0.0)
    return np.where(near[:, 0] & near[:, 1], both, first_only)


def _preset(preset: str) -> dict:
    if preset not in PRESETS:
        raise ValueError(f"unknown objectworld preset {preset!r}; valid presets are {sorted(PRESETS)}")
    return PRESETS[preset]


def _check_n_colours(n_colours) -> int:
    if isinstance(n_colours, bool) or not isinstance(n_colours, numbers.Integral) or n_colours < 2:
        raise ValueError(f"n_colours must be an integer >= 2 (the reward uses colours 0 and 1), got {n_colours!r}")
    return int(n_colours)
