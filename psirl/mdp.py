"""Core types: tabular MDPs with sparse transitions, demonstrations, worlds.

Index conventions (used throughout psirl):

- ``successors[s, a, k]`` (int32) is the k-th possible next state after action ``a`` in state ``s`` and
  ``probs[s, a, k]`` its probability; ``sum_k probs[s, a, k] == 1``. Duplicated successors are allowed
  (their probabilities add up). A dense ``T[s, a, s']`` is accepted by :func:`from_dense`.
- ``features[s, d]`` is the feature vector of state ``s``; rewards are state rewards ``r[s]``, received in
  the current state before the transition (design.md section 5).
- Demonstrations are padded: ``states[n, t]``, ``actions[n, t]``, ``mask[n, t]``; the mask of a demo is a
  prefix (``True`` for its first ``length_n`` steps).

Validation happens eagerly at public boundaries (:func:`make_mdp`, :func:`make_demos`) and raises
``ValueError`` naming the problem; code under ``jit`` never validates.
"""

from __future__ import annotations

import numbers
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

#: Tolerance on ``sum_k probs[s, a, k] == 1`` (float32 transition tables are accepted).
ROW_SUM_TOL = 1e-5


class TabularMDP(NamedTuple):
    """A finite MDP with a sparse transition table (a pytree: it can be passed through ``jit``).

    Attributes
    ----------
    successors : int32[S, A, K]
        ``successors[s, a, k]``: the k-th possible next state of ``(s, a)``.
    probs : float[S, A, K]
        ``probs[s, a, k]``: probability of that successor; rows sum to 1.
    discount : float
        ``gamma`` in ``[0, 1)``.
    init_dist : float[S]
        Start-state distribution (used to sample demonstrations).
    union_successors : int32[S, J]
        Derived by :func:`make_mdp`: ``union_successors[s, j]``, the distinct states reachable from ``s``
        by any action (padded with ``s``).
    union_probs : float[S, A, J]
        Derived: ``union_probs[s, a, j] = P(union_successors[s, j] | s, a)``.
    predecessors : int32[S, I]
        Derived: ``predecessors[s', i]`` indexes the flattened ``[S * J]`` table of ``(s, j)`` pairs with
        ``union_successors[s, j] == s'``; the pad value ``S * J`` points at an appended zero row.

    The derived tables let the planning core gather whole rows ``V[union_successors]`` (batch axis last)
    for backups and gather (never scatter) for the forward occupancy pass: on grids, every action shares
    the same five successor cells, so J = 5 and backups cost a 5 x 5 mix per state instead of 25 gathers.
    """

    successors: Any
    probs: Any
    discount: Any
    init_dist: Any
    union_successors: Any
    union_probs: Any
    predecessors: Any

    @property
    def n_states(self) -> int:
        return int(self.successors.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.successors.shape[1])

    @property
    def n_successors(self) -> int:
        return int(self.successors.shape[2])


class Demos(NamedTuple):
    """Padded expert demonstrations: ``states[n, t]``, ``actions[n, t]``, ``mask[n, t]`` (a prefix).

    ``terminated[n]`` (bool, NumPy) says which demos come from episodes that ended in a terminal (absorbing)
    state of the world: such a demo keeps that state and is padded with it, as valid steps, up to the demos'
    horizon (docs/design.md section 14), so every likelihood scores having entered it. ``None`` means not
    recorded (demos files written before psirl recorded it). Likelihoods never read the flag: the padding is
    in ``states`` / ``mask``; the flag lets a round trip to episodes drop the padding again.
    """

    states: Any
    actions: Any
    mask: Any
    terminated: Any = None

    @property
    def n_demos(self) -> int:
        return int(self.states.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.states.shape[1])

    @property
    def lengths(self) -> np.ndarray:
        return np.asarray(self.mask).sum(axis=1)


class World(NamedTuple):
    """An environment instance.

    Attributes
    ----------
    mdp : TabularMDP
    features : float[S, D]
    true_reward : float[S]
    grid_size : int
        Side N of the grid (state ``s = x + N * y``).
    objects : int[n_objects, 4]
        Rows ``(x, y, inner_colour, outer_colour)``; empty for worlds without objects.
    settings : dict
        The builder's settings (preset, wind, feature kind, ...), recorded in saved files.
    true_rewards : float[K, S], optional
        ``true_rewards[intent, s]``: the true rewards of a world with several experts (intents,
        :mod:`psirl.intents`), ``true_rewards[0] == true_reward``; ``None`` for a world with one true reward.
    """

    mdp: TabularMDP
    features: Any
    true_reward: Any
    grid_size: int
    objects: Any
    settings: dict
    true_rewards: Any = None


def _check_discount(discount: float) -> float:
    try:
        gamma = float(discount)
    except (TypeError, ValueError) as err:
        raise ValueError(f"discount must be a number in [0, 1), got {discount!r}") from err
    if not (0.0 <= gamma < 1.0):
        raise ValueError(f"discount must be in [0, 1), got {gamma}")
    return gamma


def make_mdp(successors, probs, discount: float, init_dist=None, *, dtype=jnp.float32) -> TabularMDP:
    """Build a validated :class:`TabularMDP` from a sparse transition table.

    Raises
    ------
    ValueError
        If shapes disagree, a successor index is out of range, a probability is negative or not finite,
        a row does not sum to 1, ``discount`` is outside ``[0, 1)`` or ``init_dist`` is not a distribution.
    """
    succ = np.asarray(successors)
    p = np.asarray(probs, dtype=np.float64)
    if succ.ndim != 3:
        raise ValueError(f"successors must have shape [S, A, K], got shape {succ.shape}")
    if p.shape != succ.shape:
        raise ValueError(f"probs shape {p.shape} does not match successors shape {succ.shape}")
    if not np.issubdtype(succ.dtype, np.integer):
        raise ValueError(f"successors must be integers, got dtype {succ.dtype}")
    n_states = succ.shape[0]
    if n_states == 0 or succ.shape[1] == 0 or succ.shape[2] == 0:
        raise ValueError(f"transition table must be non-empty, got shape {succ.shape}")
    if succ.min() < 0 or succ.max() >= n_states:
        raise ValueError(f"successor state indices must be in [0, {n_states}), got range [{succ.min()}, {succ.max()}]")
    if not np.all(np.isfinite(p)):
        raise ValueError("transition probabilities contain NaN or inf")
    if p.min() < 0:
        raise ValueError(f"transition probabilities must be non-negative, min is {p.min()}")
    row_sums = p.sum(axis=2)
    bad = np.abs(row_sums - 1.0) > ROW_SUM_TOL
    if bad.any():
        s, a = np.argwhere(bad)[0]
        raise ValueError(
            f"transition probabilities must sum to 1 over successors: row (s={s}, a={a}) sums to "
            f"{row_sums[s, a]:.6g} ({int(bad.sum())} bad rows)"
        )
    gamma = _check_discount(discount)
    if init_dist is None:
        init = np.full(n_states, 1.0 / n_states)
    else:
        init = np.asarray(init_dist, dtype=np.float64)
        if init.shape != (n_states,):
            raise ValueError(f"init_dist must have shape ({n_states},), got {init.shape}")
        if not np.all(np.isfinite(init)) or init.min() < 0 or abs(init.sum() - 1.0) > ROW_SUM_TOL:
            raise ValueError("init_dist must be a probability distribution (non-negative, sums to 1)")
    union, union_p, pred = _operator_tables(succ, p)
    return TabularMDP(
        successors=jnp.asarray(succ, dtype=jnp.int32),
        probs=jnp.asarray(p, dtype=dtype),
        discount=gamma,
        init_dist=jnp.asarray(init, dtype=dtype),
        union_successors=jnp.asarray(union, dtype=jnp.int32),
        union_probs=jnp.asarray(union_p, dtype=dtype),
        predecessors=jnp.asarray(pred, dtype=jnp.int32),
    )


def _operator_tables(succ: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Union-of-successors form of a sparse table and its transposed (predecessor) index.

    Vectorised over states (a 256 x 256 grid builds in a fraction of a second); the result equals the plain
    per-state loop (``tests/test_scale.py`` keeps it as the reference).
    """
    n_states, n_actions, n_succ = succ.shape
    flat_succ = succ.reshape(n_states, n_actions * n_succ).astype(np.int64)
    flat_p = p.reshape(n_states, n_actions * n_succ)
    # distinct successors with positive probability, per state, ascending (sentinel n_states for the rest)
    ordered = np.sort(np.where(flat_p > 0, flat_succ, n_states), axis=1)
    first = np.ones(ordered.shape, dtype=bool)
    first[:, 1:] = ordered[:, 1:] != ordered[:, :-1]
    first &= ordered < n_states
    n_distinct = first.sum(axis=1)
    n_union = max(1, int(n_distinct.max()))
    rank = np.cumsum(first, axis=1) - 1  # position of each distinct value in its row
    union = np.repeat(np.arange(n_states)[:, None], n_union, axis=1)
    rows, cols = np.nonzero(first)
    union[rows, rank[rows, cols]] = ordered[rows, cols]
    # position of each original successor in the union row; zero-probability entries are dropped
    keep = p > 0
    s_idx, a_idx, _ = np.nonzero(keep)
    values = succ[keep].astype(np.int64)
    is_real = np.arange(n_union)[None, :] < n_distinct[:, None]
    below = (union[s_idx] < values[:, None]) & is_real[s_idx]  # union rows are ascending over real entries
    pos = below.sum(axis=1)
    union_p = np.zeros((n_states, n_actions, n_union))
    np.add.at(union_p, (s_idx, a_idx, pos), p[keep])
    flat = union.reshape(-1)
    real = (union_p.sum(axis=1) > 0).reshape(-1)  # padded (s, j) pairs carry no mass
    idx = np.flatnonzero(real)
    target = flat[idx]
    counts = np.bincount(target, minlength=n_states)
    pred = np.full((n_states, max(1, int(counts.max(initial=0)))), n_states * n_union)
    order = np.argsort(target, kind="stable")  # pairs of one target stay in ascending pair order
    target, idx = target[order], idx[order]
    group_start = np.concatenate([[0], np.cumsum(counts)])[target]
    pred[target, np.arange(len(target)) - group_start] = idx
    return union, union_p, pred


def from_dense(transitions, discount: float, init_dist=None, *, dtype=jnp.float32) -> TabularMDP:
    """Build a :class:`TabularMDP` from a dense ``T[s, a, s']``.

    K is the largest number of non-zero successors of any ``(s, a)``; shorter rows are padded with
    zero-probability self-transitions.
    """
    t = np.asarray(transitions, dtype=np.float64)
    if t.ndim != 3 or t.shape[0] != t.shape[2]:
        raise ValueError(f"dense transitions must have shape [S, A, S], got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("transition probabilities contain NaN or inf")
    n_states, n_actions, _ = t.shape
    nonzero = t != 0
    k = max(1, int(nonzero.sum(axis=2).max()))
    succ = np.zeros((n_states, n_actions, k), dtype=np.int64)
    probs = np.zeros((n_states, n_actions, k))
    for s in range(n_states):
        for a in range(n_actions):
            idx = np.flatnonzero(nonzero[s, a])
            succ[s, a, : len(idx)] = idx
            succ[s, a, len(idx) :] = s
            probs[s, a, : len(idx)] = t[s, a, idx]
    return make_mdp(succ, probs, discount, init_dist, dtype=dtype)


def dense_transitions(mdp: TabularMDP) -> np.ndarray:
    """The dense ``T[s, a, s']`` (float64 NumPy) of a sparse MDP; duplicated successors are summed."""
    succ = np.asarray(mdp.successors)
    p = np.asarray(mdp.probs, dtype=np.float64)
    n_states, n_actions, _ = succ.shape
    t = np.zeros((n_states, n_actions, n_states))
    s_idx, a_idx, _ = np.indices(succ.shape)
    np.add.at(t, (s_idx, a_idx, succ), p)
    return t


def make_demos(
    states, actions, mask=None, *, n_states: int | None = None, n_actions: int | None = None, terminated=None
) -> Demos:
    """Build validated :class:`Demos` from padded arrays (``mask`` defaults to all valid).

    ``terminated[n]`` (bool, or ``None`` for not recorded) marks demos padded with their terminal state
    (:class:`Demos`); a terminated demo's padded steps must repeat its last state.

    Raises
    ------
    ValueError
        On empty demos, shape mismatches, a mask that is not a prefix, indices out of range, or a
        ``terminated`` flag of the wrong shape.
    """
    st = np.asarray(states)
    ac = np.asarray(actions)
    if st.ndim == 1:
        st, ac = st[None], (ac[None] if ac.ndim == 1 else ac)
    if st.ndim != 2 or st.shape[0] == 0 or st.shape[1] == 0:
        raise ValueError(f"demos must be non-empty with shape [n_demos, length], got states shape {st.shape}")
    if ac.shape != st.shape:
        raise ValueError(f"actions shape {ac.shape} does not match states shape {st.shape}")
    if not (np.issubdtype(st.dtype, np.integer) and np.issubdtype(ac.dtype, np.integer)):
        raise ValueError("demo states and actions must be integers")
    m = np.ones(st.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != st.shape:
        raise ValueError(f"mask shape {m.shape} does not match states shape {st.shape}")
    lengths = m.sum(axis=1)
    if lengths.min() == 0:
        raise ValueError(f"demo {int(np.argmin(lengths))} is empty (its mask has no valid step)")
    prefix = np.arange(st.shape[1])[None, :] < lengths[:, None]
    if not np.array_equal(prefix, m):
        raise ValueError("each demo's mask must be a prefix (valid steps first, padding after)")
    valid_s, valid_a = st[m], ac[m]
    for what, values, upper in (("state", valid_s, n_states), ("action", valid_a, n_actions)):
        if values.min() < 0 or (upper is not None and values.max() >= upper):
            allowed = f"in [0, {upper})" if upper is not None else ">= 0"
            raise ValueError(f"demo {what} indices must be {allowed}, got range [{values.min()}, {values.max()}]")
    term = None if terminated is None else check_terminated(terminated, st.shape[0])
    # padding entries are set to 0 so they are always valid gather indices
    st = np.where(m, st, 0)
    ac = np.where(m, ac, 0)
    return Demos(jnp.asarray(st, jnp.int32), jnp.asarray(ac, jnp.int32), jnp.asarray(m), term)


def check_terminated(terminated, n_demos: int) -> np.ndarray:
    """``terminated[demo]`` as a NumPy bool array of one entry per demo (0/1 or bool values), else a
    ``ValueError`` naming what is wrong."""
    flags = np.asarray(terminated)
    if flags.shape != (int(n_demos),):
        raise ValueError(f"terminated must have one entry per demo, shape ({n_demos},), got {flags.shape}")
    if flags.size and not (flags.dtype == bool or np.all(np.isin(flags, (0, 1)))):
        raise ValueError(f"terminated flags must be 0/1 or booleans, got {np.unique(flags)[:5].tolist()}")
    return flags.astype(bool)


def absorbing_states(mdp: TabularMDP) -> np.ndarray:
    """``absorbing[s]`` (bool): every action keeps ``s`` where it is with probability 1 (within
    :data:`ROW_SUM_TOL`). These are the world's terminal states (docs/design.md section 14)."""
    succ = np.asarray(mdp.successors)
    p = np.asarray(mdp.probs, dtype=np.float64)
    stay = np.sum(np.where(succ == np.arange(succ.shape[0])[:, None, None], p, 0.0), axis=-1)  # [S, A]
    return np.all(stay >= 1.0 - ROW_SUM_TOL, axis=1)


def check_terminations(demos: Demos, mdp: TabularMDP) -> Demos:
    """A demo flagged ``terminated`` must end in a state ``mdp`` makes absorbing (``ValueError`` naming the demo
    and the state otherwise). Returns the demos."""
    if demos.terminated is None or not np.any(demos.terminated):
        return demos
    last = np.asarray(demos.states)[np.arange(demos.n_demos), np.asarray(demos.mask).sum(axis=1) - 1]
    bad = np.flatnonzero(np.asarray(demos.terminated) & ~absorbing_states(mdp)[last])
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"demo {i} is flagged terminated at state {int(last[i])}, which the world does not treat as terminal "
            f"(not absorbing; {bad.size} such demo(s))"
        )
    return demos


def check_demos(demos: Demos, mdp: TabularMDP) -> Demos:
    """Validate ``demos`` against ``mdp`` (index ranges, and terminations at absorbing states); returns the
    demos."""
    demos = make_demos(
        demos.states,
        demos.actions,
        demos.mask,
        n_states=mdp.n_states,
        n_actions=mdp.n_actions,
        terminated=demos.terminated,
    )
    return check_terminations(demos, mdp)


def check_demo_dynamics(demos: Demos, mdp: TabularMDP) -> Demos:
    """Validate ``demos`` against ``mdp``: index ranges, and every step ``(s_t, a_t) -> s_{t+1}`` has positive
    probability under the MDP's dynamics. Returns the demos.

    Raises
    ------
    ValueError
        Naming the first impossible step (demo, step, states and action) and how many there are.
    """
    demos = check_demos(demos, mdp)
    states, actions, mask = (np.asarray(x) for x in demos[:3])
    if states.shape[1] < 2:
        return demos
    s, a, nxt = states[:, :-1], actions[:, :-1], states[:, 1:]
    steps = mask[:, 1:]  # the mask is a prefix: step t+1 valid implies step t valid
    succ = np.asarray(mdp.successors)[s, a]  # [n, T-1, K]
    p = np.asarray(mdp.probs)[s, a]
    prob = np.sum(np.where(succ == nxt[..., None], p, 0.0), axis=-1)
    impossible = steps & ~(prob > 0)
    if impossible.any():
        n, t = (int(v) for v in np.argwhere(impossible)[0])
        raise ValueError(
            f"demo {n} step {t}: state {int(s[n, t])} with action {int(a[n, t])} cannot lead to state "
            f"{int(nxt[n, t])} under the world's dynamics ({int(impossible.sum())} impossible step(s))"
        )
    return demos


#: ``settings["env"]`` of worlds whose states are the cells of a ``grid_size x grid_size`` grid.
GRID_ENVS = ("objectworld", "gridworld")


def check_world(world: World) -> World:
    """Validate a :class:`World` as a whole: ``features[S, D]`` finite with ``D >= 1``, ``true_reward[S]``
    finite, ``true_rewards[K, S]`` (when present) finite with intent 0 equal to ``true_reward``, ``objects[n, 4]``
    integer; for grid worlds (``settings["env"]`` in :data:`GRID_ENVS`)
    ``grid_size ** 2 == S`` and every object on a distinct cell of the grid with colours in
    ``[0, n_colours)``; ``settings["grid_size"]`` (when present) equal to ``grid_size``. Returns the world.
    """
    n_states = world.mdp.n_states
    check_features(world.features, n_states)
    reward = np.asarray(world.true_reward)
    if reward.shape != (n_states,):
        raise ValueError(f"true_reward must have shape ({n_states},), got {reward.shape}")
    if not np.all(np.isfinite(reward)):
        raise ValueError(f"true_reward contains NaN or inf ({int((~np.isfinite(reward)).sum())} states)")
    if world.true_rewards is not None:
        intents = np.asarray(world.true_rewards)
        if intents.ndim != 2 or intents.shape[0] < 1 or intents.shape[1] != n_states:
            raise ValueError(f"true_rewards must have shape [n_intents >= 1, {n_states}], got {intents.shape}")
        if not np.all(np.isfinite(intents)):
            raise ValueError("true_rewards contains NaN or inf")
        if not np.array_equal(intents[0], reward):
            raise ValueError("true_rewards[0] (intent 0) must equal true_reward")
    settings = world.settings if isinstance(world.settings, dict) else {}
    grid = world.grid_size
    if isinstance(grid, bool) or not isinstance(grid, int | np.integer) or grid < 0:
        raise ValueError(f"grid_size must be a non-negative integer, got {grid!r}")
    if "grid_size" in settings and settings["grid_size"] != grid:
        raise ValueError(f"grid_size {grid} disagrees with settings grid_size {settings['grid_size']!r}")
    objects = np.asarray(world.objects)
    if objects.size and (objects.ndim != 2 or objects.shape[1] != 4 or not np.issubdtype(objects.dtype, np.integer)):
        raise ValueError(f"objects must be integers [n_objects, 4] (x, y, inner, outer), got shape {objects.shape}")
    if settings.get("env") in GRID_ENVS:
        if grid * grid != n_states:
            raise ValueError(f"grid_size {grid} does not match the state count: {grid}x{grid} != {n_states} states")
        if objects.size:
            n_colours = int(settings.get("n_colours", int(objects[:, 2:].max()) + 1))
            check_objects(objects.reshape(-1, 4).tolist(), grid, n_colours)
    return world


_OBJECT_KEYS = ("x", "y", "inner", "outer")


def check_objects(objects, n: int, n_colours: int) -> np.ndarray:
    """Validate an object list of an ``n x n`` grid world with ``n_colours`` colours (each object
    ``{"x", "y", "inner", "outer"}`` or ``(x, y, inner, outer)``, on distinct cells) and return it as int32
    ``[n_objects, 4]``."""
    rows = []
    for i, obj in enumerate(objects):
        if isinstance(obj, dict):
            missing = [k for k in _OBJECT_KEYS if k not in obj]
            if missing:
                raise ValueError(f"object {i} lacks key(s) {missing}; objects need keys {_OBJECT_KEYS}")
            obj = [obj[k] for k in _OBJECT_KEYS]
        obj = list(np.asarray(obj).reshape(-1)) if isinstance(obj, np.ndarray) else list(obj)
        if len(obj) != 4:
            raise ValueError(f"object {i} must be (x, y, inner, outer), got {obj!r}")
        for v in obj:
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ValueError(f"object {i} must hold integers (x, y, inner, outer), got {obj!r}")
        x, y, inner, outer = (int(v) for v in obj)
        if not (0 <= x < n and 0 <= y < n):
            raise ValueError(f"object {i} at cell ({x}, {y}) is outside the {n}x{n} grid")
        for name, col in (("inner", inner), ("outer", outer)):
            if not (0 <= col < n_colours):
                raise ValueError(f"object {i} has {name} colour {col}, not in [0, {n_colours})")
        rows.append((x, y, inner, outer))
    objs = np.asarray(rows, dtype=np.int32).reshape(-1, 4)
    cells = objs[:, 0] + n * objs[:, 1]
    uniq, counts = np.unique(cells, return_counts=True)
    if (counts > 1).any():
        dup = int(uniq[counts > 1][0])
        raise ValueError(f"duplicate cells: more than one object at cell ({dup % n}, {dup // n})")
    return objs


def check_features(features, n_states: int) -> np.ndarray:
    """Validate ``features[s, d]``: two-dimensional, one row per state, at least one column, finite."""
    f = np.asarray(features)
    if f.ndim != 2 or f.shape[0] != n_states:
        raise ValueError(f"features must have shape [{n_states}, D], got {f.shape}")
    if f.shape[1] == 0:
        raise ValueError(f"features have no columns (shape {f.shape}): a reward cannot depend on them")
    if not np.all(np.isfinite(f)):
        raise ValueError("features contain NaN or inf")
    return f
