"""The shared small helpers: the JSON cleaner, the summary over draws, a result's recorded settings."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

from psirl.jsonsafe import jsonsafe
from psirl.metrics import draws_summary
from psirl.results import result_config


def test_jsonsafe_cleans_recursively():
    value = {
        "a": np.float32(1.5),
        "b": [np.nan, math.inf, -math.inf, 2.0],
        "c": (np.int64(3), np.bool_(True)),
        "d": {"e": np.array([[1.0, np.nan]]), 4: jnp.asarray(0.25)},
        "f": None,
        "g": "text",
    }
    clean = jsonsafe(value)
    assert clean == {
        "a": 1.5,
        "b": [None, None, None, 2.0],
        "c": [3, True],
        "d": {"e": [[1.0, None]], "4": 0.25},
        "f": None,
        "g": "text",
    }
    assert json.loads(json.dumps(clean, allow_nan=False)) == clean
    assert type(clean["c"][0]) is int and type(clean["a"]) is float


def test_draws_summary_matches_the_definition():
    values = np.arange(101.0)  # quantile q of 0..100 (linear interpolation) is 100 q exactly
    assert draws_summary(values) == {"mean": 50.0, "q05": 5.0, "q50": 50.0, "q95": 95.0}
    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, 13))
    got = draws_summary(x)
    assert got["mean"] == pytest.approx(x.mean()) and got["q50"] == pytest.approx(np.median(x))


def test_result_config():
    def tree(attrs):
        return xr.DataTree.from_dict({"/": xr.Dataset(attrs=attrs)})

    assert result_config(tree({"config": json.dumps({"lr": 0.1})})) == {"lr": 0.1}
    assert result_config(tree({})) == {}
    assert result_config(tree({"config": "not json"})) == {}
    assert result_config(tree({"config": "[1, 2]"})) == {}


def test_the_test_run_keeps_the_compilation_cache_out_of_home():
    import os
    import tempfile
    from pathlib import Path

    from psirl.runtime import CACHE_ENV

    folder = Path(os.environ[CACHE_ENV]).resolve()
    assert folder.is_relative_to(Path(tempfile.gettempdir()).resolve())
    assert not folder.is_relative_to(Path.home().resolve() / ".cache")
