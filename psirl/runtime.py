"""Process-level settings for command-line entry points (never applied on ``import psirl``)."""

from __future__ import annotations

import os
from pathlib import Path

#: Environment variable naming the compilation cache folder; set it to an empty string to disable the cache.
CACHE_ENV = "PSIRL_CACHE_DIR"


def enable_compilation_cache() -> Path | None:
    """Use JAX's persistent compilation cache so repeated runs skip XLA compilation.

    The folder is ``$PSIRL_CACHE_DIR`` or ``~/.cache/psirl/jax``; ``PSIRL_CACHE_DIR=""`` disables it. It holds
    compiled XLA executables written by JAX itself (no psirl data). Returns the folder, or ``None`` when disabled.
    """
    import jax

    folder = os.environ.get(CACHE_ENV)
    if folder == "":
        return None
    path = Path(folder) if folder else Path.home() / ".cache" / "psirl" / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path
