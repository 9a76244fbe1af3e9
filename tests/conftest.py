"""Fixtures shared by the test modules, and the test run's environment.

- The whole run writes JAX's compilation cache (``PSIRL_CACHE_DIR``, :mod:`psirl.runtime`) into a temporary
  folder, never into the user's home: the command-line tests call ``main``, which enables the cache.
- ``x64``: float64 for one test (JAX's float32 default elsewhere).
- ``random_dense``: a factory of random stochastic dense transition tensors ``T[s, a, s']``.
- ``lake``: a FrozenLake world with recorded episodes, a train / test split and fits, for the tests of the
  commands on the user's own problem (``lake_world_args``: its ``psirl world`` options).
- Tests marked ``gpu`` are skipped where JAX's default backend is not a GPU.
"""

from __future__ import annotations

import json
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


#: ``psirl world`` options of a FrozenLake 4x4 world with slippery dynamics (the :func:`lake` fixture's).
LAKE_WORLD_ARGS = ["--gym", "FrozenLake-v1", "--gym-kwargs", '{"map_name": "4x4", "is_slippery": true}']


@pytest.fixture(scope="session")
def lake(tmp_path_factory):
    """A FrozenLake 4x4 world (``psirl world`` with :data:`LAKE_WORLD_ARGS`), recorded episodes from the real
    environment, a train / test split, and fits (test_cli_user_worlds.py, test_cli_evaluation.py)."""
    gym = pytest.importorskip("gymnasium")
    from psirl.cli import main
    from psirl.demos import noisy_policy, rollout
    from psirl.io import load_world

    d = tmp_path_factory.mktemp("lake")
    assert main(["-q", "world", *LAKE_WORLD_ARGS, "--out", str(d / "lake.nc")]) == 0
    world = load_world(d / "lake.nc")
    env = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    demos = rollout(jax.random.key(0), env, noisy_policy(world.mdp, world.true_reward, epsilon=0.1), 24, 40)
    lengths = np.asarray(demos.mask).sum(1)
    episodes = [
        {"states": np.asarray(demos.states)[i, :n].tolist(), "actions": np.asarray(demos.actions)[i, :n].tolist()}
        for i, n in enumerate(lengths)
    ]
    (d / "episodes.json").write_text(json.dumps(episodes))
    assert (
        main(
            [
                "-q",
                "demos",
                str(d / "lake.nc"),
                "--from-episodes",
                str(d / "episodes.json"),
                "--out",
                str(d / "demos.nc"),
            ]
        )
        == 0
    )
    split = ["-q", "split", str(d / "demos.nc"), "--test-fraction", "0.25", "--seed", "0"]
    assert main([*split, "--out-train", str(d / "train.nc"), "--out-test", str(d / "test.nc")]) == 0
    fits = {
        "maxent": [],
        "birl": ["--chains", "2", "--warmup", "60", "--draws", "60"],
        "birl_beta3": ["--chains", "2", "--warmup", "60", "--draws", "60", "--beta", "3"],
    }
    for name, options in fits.items():
        method = name.split("_")[0]
        argv = ["-q", "fit", method, str(d / "lake.nc"), str(d / "train.nc"), "--out", str(d / f"{name}.nc"), *options]
        assert main(argv) == 0, name
    return d


@pytest.fixture(scope="session")
def lake_world_args():
    """The ``psirl world`` options of the :func:`lake` world."""
    return list(LAKE_WORLD_ARGS)
