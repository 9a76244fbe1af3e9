"""What the benchmarks share: the timing of a compiled call, the process's peak memory, the paper's world."""

from __future__ import annotations

import resource
import statistics
import time

import jax


def timed(fn, *args, repeats: int, min_time: float = 1.0, max_calls: int = 200):
    """``(median, compile)`` of ``fn(*args)``: the median of at least ``repeats`` calls after the first, and of
    more (up to ``max_calls``) until they add up to ``min_time`` seconds, so that calls of a few milliseconds
    are not timed from three samples of a shared machine's noise; compile = first call minus the median."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times: list[float] = []
    while len(times) < repeats or (sum(times) < min_time and len(times) < max_calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return median, max(0.0, first - median)


def peak_rss_mib() -> float:
    """The process's maximum resident set size so far, in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def paper_world_and_demos(seed: int = 0):
    """``(world, demos)``: the paper's objectworld from ``seed`` and 20 optimal demos of length 5."""
    from psirl.demos import optimal_policy, sample_demos
    from psirl.envs import objectworld

    world = objectworld(jax.random.key(seed))
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(seed + 1), world.mdp, policy, n=20, length=5)
    return world, demos
