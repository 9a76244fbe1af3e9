"""Fixtures shared by the test modules, and the test run's environment.

- The whole run writes JAX's compilation cache (``PSIRL_CACHE_DIR``, :mod:`psirl.runtime`) into a temporary
  folder, never into the user's home: the command-line tests call ``main``, which enables the cache.
- ``x64``: float64 for one test (JAX's float32 default elsewhere).
- ``random_dense``: a factory of random stochastic dense transition tensors ``T[s, a, s']``.
- Tests marked ``gpu`` are skipped where JAX's default backend is not a GPU.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import jax
import numpy as np
import pytest

# set before any test module (or psirl.cli) runs, so no test can reach ~/.cache/psirl
_CACHE = tempfile.mkdtemp(prefix="psirl-test-cache-")
os.environ["PSIRL_CACHE_DIR"] = _CACHE


def pytest_unconfigure(config):
    shutil.rmtree(_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``gpu`` are skipped unless JAX's default backend is a GPU."""
    if jax.default_backend() == "gpu":
        return
    skip = pytest.mark.skip(reason="needs a GPU (JAX's default backend is not gpu)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def x64():
    """float64 for the duration of one test only (other tests keep JAX's float32 default)."""
    with jax.enable_x64(True):
        yield


def _random_dense(seed: int, n_states: int = 7, n_actions: int = 3) -> np.ndarray:
    """A stochastic dense ``T[s, a, s']`` with about half of its entries zero (every row has mass)."""
    rng = np.random.default_rng(seed)
    t = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    t = t * (rng.random(t.shape) < 0.5)
    t[np.arange(n_states), :, rng.integers(n_states, size=n_states)] += 0.2
    return t / t.sum(axis=2, keepdims=True)


@pytest.fixture(scope="session")
def random_dense():
    """``random_dense(seed, n_states=7, n_actions=3) -> T[s, a, s']``: rows are probability vectors with about
    half of their entries zero (so sparse tables get padded rows); the same seed gives the same tensor."""
    return _random_dense
