"""Roofline accounting for the benchmarks: what each update of the planning core and the first stage needs
(floating-point operations and bytes, counted from the algorithm), what the machine can do (peak FLOP/s
and bytes/s, measured in the same process), and how far a measured time stands from the binding bound.

An *update* is one (sample, state, time step) of a finite-horizon pass, the unit of the scale ladder's
throughput. ``A`` actions, ``J`` union successors per state (``mdp.union_successors``: 5 on grids), ``I``
predecessor pairs per state (``mdp.predecessors``), ``B`` samples sharing one pass over the tables.

Counts (float32; a multiply and an add are two operations, an ``exp`` or ``log`` one operation and also one
*transcendental*):

- soft backup, values only (:func:`psirl.planning.soft_backup_values`): ``E_a = sum_j p V`` and ``q_a = r +
  gamma E_a`` (``A (2J + 1)``), the max, the exponentials, their sum and the log (``4A``): ``A (2J + 5)``.
- soft policy (:func:`psirl.planning.soft_policy`): ``q`` again and ``exp(q - V)``: ``A (2J + 3)``.
- propagate (:func:`psirl.planning.propagate`): the mass ``d pi`` (``A``), ``sum_a p mass`` per successor
  pair (``J (2A - 1)``), the sum over predecessors (``I - 1``).
- the first stage's maxent gradient (:func:`psirl.likelihood.maxent_reward_gradient`), per update: a backup,
  then in the forward pass either a recomputed policy (values-only path) or the kept one, a propagate and
  three more operations (discount, start mass, running total).

Bytes, two models. *Compulsory* bytes are the traffic no cache can save: the arrays that outlive a time step,
the ``[H, S, B]`` stacks (values written by the backward pass and read back by the forward pass, the start
mass, a stored policy). The first stage's blocks are sized to the cache (:func:`psirl.memory.cache_block`),
so the ``[S, B]`` arrays of one step stay there. *Streamed* bytes count every array a pass reads or writes
once per step, and the tables once per step per pass (shared by the ``B`` samples of a block): what the
traffic would be with no cache at all. The roofline bound uses the compulsory bytes (a lower bound on
time, as a roofline must be); the streamed ones show what the caches are saving. XLA's own cost analysis of
the same pieces (``Compiled.cost_analysis()``) is the cross-check: its ``flops`` leave out the
transcendentals and a discount of 1 (the first stage is undiscounted) folds away, and its ``bytes accessed``
count each fusion's operands and outputs, the streamed model's view.
"""

from __future__ import annotations

import statistics
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Cost",
    "backup_cost",
    "policy_cost",
    "propagate_cost",
    "first_stage_cost",
    "soft_vi_cost",
    "occupancy_cost",
    "xla_cost",
    "Peak",
    "machine_peak",
    "roofline",
    "last_level_cache",
    "table_sizes",
    "planning_rooflines",
]

_F32 = 4  # bytes per float32 / int32 entry


class Cost(NamedTuple):
    """Per-update work: ``flops`` (transcendentals included), ``transcendentals``, ``bytes`` (compulsory) and
    ``streamed`` bytes (see the module docstring)."""

    flops: float
    transcendentals: float
    bytes: float
    streamed: float

    def __add__(self, other):  # noqa: D105 - costs of consecutive pieces add up
        return Cost(*(a + b for a, b in zip(self, other, strict=True)))


def _tables(n_actions: int, n_union: int) -> float:
    """Bytes of one state's ``union_probs[A, J]`` and ``union_successors[J]``."""
    return _F32 * (n_actions * n_union + n_union)


def backup_cost(n_actions: int, n_union: int, block: int, *, discounted: bool = False) -> Cost:
    """One values-only soft backup: reads ``V_{t+1}`` and ``r``, writes ``V_t`` (``[S, B]`` each; ``V_t`` joins
    the stack: 4 compulsory bytes). A discount of 1 (the first stage's) multiplies nothing."""
    a, j = n_actions, n_union
    return Cost(a * (2 * j + 4 + discounted), a + 1, _F32, 3 * _F32 + _tables(a, j) / block)


def policy_cost(n_actions: int, n_union: int, block: int, *, discounted: bool = False) -> Cost:
    """A recomputed soft policy: reads ``V_t`` (back from the stack: 4 compulsory bytes), ``V_{t+1}`` and ``r``;
    its ``[S, A, B]`` is used in place."""
    a, j = n_actions, n_union
    return Cost(a * (2 * j + 2 + discounted), a, _F32, 3 * _F32 + _tables(a, j) / block)


def propagate_cost(n_actions: int, n_union: int, n_pred: int, block: int) -> Cost:
    """``d pi`` pushed through the dynamics: reads ``d`` and writes then gathers the ``[S J, B]`` pair sums
    (all of one step: no compulsory bytes)."""
    a, j = n_actions, n_union
    flops = a + j * (2 * a - 1) + (n_pred - 1)
    moved = _F32 * (2 + 2 * j)  # d in, the pair sums out and back in, d' out
    return Cost(flops, 0, 0, moved + (_F32 * (a * j + n_pred)) / block)


def first_stage_cost(
    n_actions: int, n_union: int, n_pred: int, block: int, *, keep_policies: bool, discounted: bool = False
) -> Cost:
    """One update of the maxent gradient (the first stage's step), on either path of
    :func:`psirl.likelihood.maxent_reward_gradient`: kept policies (written by the backward pass, read back
    by the forward pass) or policies recomputed from the values."""
    a, j = n_actions, n_union
    backward = backup_cost(a, j, block, discounted=discounted)
    # the start mass (read from its [H, S, B] stack), the running total, and a discount where there is one
    tail = Cost(2 + discounted, 0, _F32, 4 * _F32)
    if keep_policies:  # pi = exp(q - V) in the backward pass, pi[S, A, B] written and read back
        kept = Cost(2 * a, a, 2 * _F32 * a, 2 * _F32 * a)
        return backward + kept + propagate_cost(a, j, n_pred, block) + tail
    return backward + policy_cost(a, j, block, discounted=discounted) + propagate_cost(a, j, n_pred, block) + tail


def soft_vi_cost(n_actions: int, n_union: int, block: int, *, discounted: bool = False) -> Cost:
    """One step of finite-horizon soft value iteration, values only (a backup)."""
    return backup_cost(n_actions, n_union, block, discounted=discounted)


def occupancy_cost(n_actions: int, n_union: int, n_pred: int, block: int) -> Cost:
    """One step of the finite-horizon occupancy under a time-dependent policy: a propagate (reading
    ``pi_t[S, A, B]`` from its stack: ``4 A`` compulsory bytes), the start mass and the running total."""
    base = propagate_cost(n_actions, n_union, n_pred, block)
    return base + Cost(2, 0, _F32 * (n_actions + 1), _F32 * (n_actions + 3))


def xla_cost(fn, *args) -> dict:
    """XLA's cost analysis of ``jax.jit(fn)`` on ``args``: ``flops``, ``transcendentals`` and ``bytes`` (``{}``
    where this backend reports none)."""
    compiled = jax.jit(fn).lower(*args).compile()
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list | tuple):
        analysis = analysis[0] if analysis else {}
    if not analysis:
        return {}
    return {
        "flops": float(analysis.get("flops", np.nan)),
        "transcendentals": float(analysis.get("transcendentals", 0.0)),
        "bytes": float(analysis.get("bytes accessed", np.nan)),
    }


class Peak(NamedTuple):
    """What the machine did in this process: ``flops_s`` (a large float32 matmul), ``bytes_s`` (a large
    streaming read and write), ``exp_s`` (float32 ``exp`` of an array, many per entry)."""

    flops_s: float
    bytes_s: float
    exp_s: float


def machine_peak(*, n: int = 2048, copy_mib: int = 256, repeats: int = 5) -> Peak:
    """Measure the peaks: ``x @ x`` of ``[n, n]`` float32 (``2 n^3`` operations), ``x * 1.5`` over ``copy_mib``
    MiB (read once, written once) and 16 independent ``exp`` of each of 2^20 floats, medians of ``repeats``
    calls after a warm-up."""
    x = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    t_mm = _median_call(jax.jit(lambda a: a @ a), x, repeats=repeats, min_time=0.0)
    y = jnp.ones((copy_mib * 2**20 // _F32,), jnp.float32)
    t_copy = _median_call(jax.jit(lambda a: a * 1.5), y, repeats=repeats, min_time=0.0)
    z = jax.random.uniform(jax.random.key(1), (2**20,), jnp.float32, -1.0, 0.0)

    def exps(v):  # 16 independent exponentials per entry (a chain of dependent ones runs 3.5x slower)
        return sum(jnp.exp(v * (1.0 + 0.01 * k)) for k in range(16))

    t_exp = _median_call(jax.jit(exps), z, repeats=repeats, min_time=0.0)
    return Peak(2.0 * n**3 / t_mm, 2.0 * y.nbytes / t_copy, 16.0 * z.size / t_exp)


def last_level_cache() -> int:
    """Bytes of the last-level cache (``sysconf``'s L3, else L2; 32 MiB where neither is known)."""
    import os

    for name in ("SC_LEVEL3_CACHE_SIZE", "SC_LEVEL2_CACHE_SIZE"):
        try:
            size = int(os.sysconf(name))
        except (ValueError, OSError):
            continue
        if size > 0:
            return size
    return 32 * 2**20


def roofline(cost: Cost, updates: float, seconds: float, peak: Peak, *, live_bytes: float | None = None) -> dict:
    """The bound of ``updates`` updates of ``cost`` on ``peak`` and the fraction of it a run of ``seconds``
    achieved: ``bound_s = max(arithmetic / flops_s + transcendentals / exp_s, bytes / bytes_s)`` (compulsory
    bytes; ``arithmetic = flops - transcendentals``), ``fraction = bound_s /
    seconds``, which limit binds (``"compute"`` or ``"memory"``), and ``streamed_s``, the time the streamed
    bytes alone would take at the peak bandwidth (above ``seconds`` where the caches serve the rest).
    ``live_bytes``: the bytes of the stacks live at once (``cost.bytes x H x S x B`` per concurrent pass); when
    they fit :func:`last_level_cache` the compulsory bytes stay in cache and only compute binds."""
    compute = updates * ((cost.flops - cost.transcendentals) / peak.flops_s + cost.transcendentals / peak.exp_s)
    # stacks that fit the last-level cache all at once (live_bytes: every worker's) never reach memory
    in_cache = live_bytes is not None and live_bytes <= last_level_cache()
    memory = 0.0 if in_cache else updates * cost.bytes / peak.bytes_s
    bound = max(compute, memory)
    return {
        "bound_s": bound,
        "fraction": bound / seconds,
        "binding": "compute" if compute >= memory else "memory",
        "achieved_flops_s": updates * cost.flops / seconds,
        "achieved_bytes_s": updates * cost.bytes / seconds,
        "streamed_s": updates * cost.streamed / peak.bytes_s,
        "stacks_in_cache": bool(in_cache),
    }


def _median_call(fn, *args, repeats: int, min_time: float = 0.5) -> float:
    """Median seconds of ``fn(*args)`` after a warm-up call (at least ``repeats`` calls and ``min_time`` s)."""
    jax.block_until_ready(fn(*args))
    times: list[float] = []
    while len(times) < repeats or (sum(times) < min_time and len(times) < 200):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def table_sizes(mdp) -> tuple[int, int, int]:
    """``(A, J, I)``: actions, union successors and predecessor pairs per state of ``mdp``."""
    _, n_actions, n_union = mdp.union_probs.shape
    return int(n_actions), int(n_union), int(mdp.predecessors.shape[1])


def planning_rooflines(mdp, horizon: int, block: int, peak: Peak, *, repeats: int = 3) -> dict:
    """Soft value iteration (values only, :func:`psirl.planning.soft_backups`) and the finite-horizon
    occupancy (:func:`psirl.planning.occupancy`, a time-dependent policy ``[H, S, A, B]``) of ``block``
    rewards over ``horizon`` steps, timed, with their counts, XLA's count of one step and the roofline of each."""
    from psirl.planning import occupancy, propagate, soft_backup_values, soft_backups

    n_states = mdp.n_states
    a, j, i = table_sizes(mdp)
    reward = jax.random.normal(jax.random.key(0), (n_states, block), jnp.float32)
    policy = jnp.full((horizon, n_states, a, block), 1.0 / a, jnp.float32)  # time-dependent, as a plan's
    start = jnp.full((n_states, block), 1.0 / n_states, jnp.float32)
    vi = jax.jit(lambda r: soft_backups(mdp, r, horizon, keep_policies=False)[0][0])
    occ = jax.jit(lambda p, d: occupancy(mdp, p, d, horizon=horizon))
    updates = block * n_states * horizon
    out = {}
    for name, fn, args, cost, step in (
        ("soft_vi", vi, (reward,), soft_vi_cost(a, j, block), lambda r: soft_backup_values(mdp, r, r)),
        ("occupancy", occ, (policy, start), occupancy_cost(a, j, i, block), lambda p: propagate(mdp, p[0])),
    ):
        seconds = _median_call(fn, *args, repeats=repeats)
        live = cost.bytes * horizon * n_states * block
        xla = xla_cost(step, args[0])
        per_step = n_states * block
        out[name] = {
            "updates_s": updates / seconds,
            "flops": cost.flops,
            "bytes": cost.bytes,
            "streamed": cost.streamed,
            "xla_flops": xla.get("flops", np.nan) / per_step,
            "xla_bytes": xla.get("bytes", np.nan) / per_step,
            **roofline(cost, updates, seconds, peak, live_bytes=live),
        }
    return out
