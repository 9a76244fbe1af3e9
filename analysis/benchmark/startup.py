"""Benchmark of the command line's start-up time (``psirl --help`` in a fresh interpreter)."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time


def bench_cli(repeats: int) -> None:
    """Start-up time of ``psirl --help`` in a fresh interpreter (target < 0.5 s: no JAX, no experiment module
    is imported to list the commands), beside the time of importing JAX alone."""

    def run(code: str) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    help_s = run("from psirl.cli import main; main(['--help'])")
    jax_s = run("import jax")
    bare_s = run("pass")
    print("\n## Command line start-up (fresh interpreter, median of repeats)")
    print(f"psirl --help: {help_s:.3f} s   python alone: {bare_s:.3f} s   import jax alone: {jax_s:.3f} s")
