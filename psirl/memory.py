"""Memory budgets: how many samples (or rewards) one compiled call may hold at once.

The first stage (:class:`psirl.irl.ascent.Ascent`) and EVD over many rewards
(:func:`psirl.metrics.evd_function`) process their batch in blocks whose size comes from a byte budget and the
known per-item footprint, instead of a fixed count: small worlds keep the throughput-best block
(:data:`MAX_BLOCK`), large worlds get smaller blocks and never run out of memory.

The default budget is :data:`DEFAULT_FRACTION` of the memory available when it is asked for
(``MemAvailable`` in ``/proc/meminfo``), capped at :data:`DEFAULT_CAP`. Blocks are powers of two, so a
sample count drawn in whole :data:`MAX_BLOCK` blocks splits evenly for any budget.
"""

from __future__ import annotations

import os
import re

__all__ = [
    "BUDGET_ENV",
    "DEFAULT_FRACTION",
    "MAX_BLOCK",
    "CACHE_BLOCK_STATES",
    "cache_block",
    "available_bytes",
    "total_bytes",
    "default_budget",
    "parse_bytes",
    "format_bytes",
    "block_plan",
]

#: Environment variable holding the default budget in bytes (``psirl --memory-budget`` sets it).
BUDGET_ENV = "PSIRL_MEMORY_BUDGET"

#: Fraction of the currently available memory used when no budget is given ...
DEFAULT_FRACTION = 0.5

#: ... but at most this many bytes: bigger blocks stop paying off long before (docs/design.md section 12), and a
#: process stays well inside a shared machine's memory.
DEFAULT_CAP = 2 * 2**30

#: Concurrent blocks are used only while each stays at least this big (else fewer threads, bigger blocks).
#: Blocks of 32 to 256 samples gave bit-identical first-stage results in our tests (tests/test_scale.py), so a
#: fit does not depend on the budget; only a budget below 32 samples' footprint (then one thread, smaller
#: blocks) can change the last bits.
MIN_PARALLEL_BLOCK = 32

#: The largest block: larger blocks gave a lower first-stage throughput on the paper's world (docs/design.md
#: section 12, "Measured choices").
MAX_BLOCK = 256

#: Cache-aware cap of a block over a world of S states: at most ``CACHE_BLOCK_STATES / S`` samples (a power of
#: two, at least :data:`MIN_PARALLEL_BLOCK`), so one step's ``[S, A, block]`` arrays stay a few MiB (smaller
#: blocks than that vectorise poorly on the short batch axis; docs/design.md section 12).
CACHE_BLOCK_STATES = 2**19


def cache_block(n_states: int) -> int:
    """The largest useful block over ``n_states`` states (:data:`CACHE_BLOCK_STATES`), within
    ``[MIN_PARALLEL_BLOCK, MAX_BLOCK]``."""
    fit = max(1, CACHE_BLOCK_STATES // max(1, int(n_states)))
    return min(MAX_BLOCK, max(MIN_PARALLEL_BLOCK, 1 << (fit.bit_length() - 1)))


_FALLBACK_AVAILABLE = 4 * 2**30
_UNITS = {"": 1, "b": 1, "k": 2**10, "kb": 10**3, "kib": 2**10, "m": 2**20, "mb": 10**6, "mib": 2**20}
_UNITS.update({"g": 2**30, "gb": 10**9, "gib": 2**30, "t": 2**40, "tb": 10**12, "tib": 2**40})


def _meminfo_bytes(field: str) -> int | None:
    """Field ``field`` of ``/proc/meminfo`` in bytes, or ``None`` where there is none."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith(f"{field}:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def total_bytes() -> int | None:
    """The machine's physical memory (``MemTotal``; else the physical pages), or ``None`` where unknown."""
    total = _meminfo_bytes("MemTotal")
    if total is not None:
        return total
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def available_bytes() -> int:
    """Memory available to new allocations now (``MemAvailable``; else free physical pages; else 4 GiB)."""
    available = _meminfo_bytes("MemAvailable")
    if available is not None:
        return available
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return _FALLBACK_AVAILABLE


def default_budget() -> int:
    """``$PSIRL_MEMORY_BUDGET`` (any :func:`parse_bytes` size) if set, else :data:`DEFAULT_FRACTION` of
    :func:`available_bytes`, at most :data:`DEFAULT_CAP`, in bytes."""
    text = os.environ.get(BUDGET_ENV, "").strip()
    if text:
        try:
            return parse_bytes(text)
        except ValueError as err:
            raise ValueError(f"${BUDGET_ENV}: {err}") from None
    return int(min(DEFAULT_FRACTION * available_bytes(), DEFAULT_CAP))


def parse_bytes(text) -> int:
    """A byte count from ``"4GiB"``, ``"512M"``, ``"1.5g"``, ``"2e9"`` or a number (binary units for K/M/G/T).

    Raises
    ------
    ValueError
        If ``text`` is not a positive size.
    """
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value, unit = float(text), ""
    else:
        match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
        if match is None or match.group(2).lower() not in _UNITS:
            raise ValueError(f"memory budget must be a size such as 4GiB, 512MiB or a byte count, got {text!r}")
        value, unit = float(match.group(1)), match.group(2).lower()
    size = int(value * _UNITS[unit])
    if not size > 0:
        raise ValueError(f"memory budget must be positive, got {text!r}")
    return size


def format_bytes(n: float) -> str:
    """``n`` bytes as a short human-readable string (binary units)."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def block_plan(per_item: int, budget: int, *, max_block: int = MAX_BLOCK, max_workers: int = 1) -> tuple[int, int]:
    """``(block, workers)``: the most concurrent blocks ``<= max_workers`` and the largest power-of-two block
    ``<= max_block`` with ``workers * block * per_item <= budget``, preferring more workers as long as each
    block keeps at least :data:`MIN_PARALLEL_BLOCK` items (or ``max_block``, if smaller).

    Raises
    ------
    ValueError
        If the budget cannot hold even one item.
    """
    per_item, budget = max(1, int(per_item)), int(budget)
    if per_item > budget:
        raise ValueError(
            f"memory budget {format_bytes(budget)} is below the footprint of a single item "
            f"({format_bytes(per_item)}); raise the budget (--memory-budget) or shorten the demos"
        )
    cap = 1 << (max(1, int(max_block)).bit_length() - 1)  # max_block rounded down to a power of two
    for workers in range(max(1, int(max_workers)), 0, -1):
        block = cap
        while block > 1 and workers * block * per_item > budget:
            block //= 2
        if workers * block * per_item <= budget and (workers == 1 or block >= min(MIN_PARALLEL_BLOCK, cap)):
            return block, workers
    return 1, 1
