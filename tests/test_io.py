"""Tests for psirl.io: worlds and demos are validated as a whole when loaded, errors name the file."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import xarray as xr

from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.io import load_demos, load_world, save_demos, save_world
from psirl.mdp import make_demos


@pytest.fixture(scope="module")
def problem():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    return world, demos


def _tamper(path, change) -> None:
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    ds = change(ds) or ds
    ds.to_netcdf(path, engine="h5netcdf")


@pytest.fixture()
def world_file(problem, tmp_path):
    path = tmp_path / "world.nc"
    save_world(problem[0], path)
    return path


def _bad_world(world, case: str):
    """The world with one defect (save_world writes what it is given: validation is at load)."""
    features = np.asarray(world.features)
    settings = dict(world.settings)
    if case == "NaN true reward":
        return world._replace(true_reward=np.where(np.arange(25) == 3, np.nan, np.asarray(world.true_reward)))
    if case == "no feature columns":
        return world._replace(features=features[:, :0])
    if case == "grid size wrong":
        return world._replace(grid_size=6, settings={**settings, "grid_size": 6})
    if case == "grid size disagrees":
        return world._replace(grid_size=6)
    if case == "object off the grid":
        objects = np.asarray(world.objects).copy()
        objects[0, 0] = 7
        return world._replace(objects=objects)
    raise KeyError(case)


BAD_WORLDS = {
    "NaN true reward": "true_reward contains NaN or inf (1 states)",
    "no feature columns": "features have no columns",
    "grid size wrong": "grid_size 6 does not match the state count: 6x6 != 25 states",
    "grid size disagrees": "grid_size 6 disagrees with settings grid_size 5",
    "object off the grid": "object 0 at cell (7,",
}


@pytest.mark.parametrize("case", list(BAD_WORLDS))
def test_bad_world_is_refused_at_load(problem, tmp_path, case):
    path = tmp_path / "bad_world.nc"
    save_world(_bad_world(problem[0], case), path)
    with pytest.raises(ValueError) as err:
        load_world(path)
    assert BAD_WORLDS[case] in str(err.value) and str(path) in str(err.value)


@pytest.mark.parametrize(
    "case, rows, phrase",
    [("S-1 rows", slice(0, 24), "got (24, 4)"), ("transposed", None, "got (4, 25)")],
)
def test_features_of_the_wrong_shape_are_refused_at_load(world_file, case, rows, phrase):
    def change(ds):
        f = ds["features"].values
        f = f.T if rows is None else f[rows]
        return ds.drop_vars("features").assign(features=(("row", "column"), f))

    _tamper(world_file, change)
    with pytest.raises(ValueError, match=r"features must have shape \[25, D\]") as err:
        load_world(world_file)
    assert phrase in str(err.value)


def test_world_settings_not_json_names_file_and_attribute(world_file):
    _tamper(world_file, lambda ds: ds.assign_attrs(settings="{not json"))
    with pytest.raises(ValueError, match=rf"world file {world_file}: attribute 'settings' is not valid JSON"):
        load_world(world_file)


def test_saved_world_loads_unchanged(problem, world_file):
    loaded = load_world(world_file)
    np.testing.assert_array_equal(np.asarray(loaded.features), np.asarray(problem[0].features))
    assert loaded.grid_size == 5 and loaded.settings == problem[0].settings


@pytest.fixture()
def demos_file(problem, tmp_path):
    path = tmp_path / "demos.nc"
    save_demos(problem[1], path)
    return path


@pytest.mark.parametrize("value", [2, -1])
def test_mask_values_other_than_0_and_1_are_refused(demos_file, value):
    _tamper(
        demos_file,
        lambda ds: ds.assign(mask=(("demo", "step"), np.where(ds["mask"].values == 1, value, 0).astype(np.int8))),
    )
    with pytest.raises(ValueError, match=rf"{demos_file}: mask values must be 0 or 1, got \[{value}\]"):
        load_demos(demos_file)


def test_demos_against_the_dynamics_name_the_first_impossible_step(problem, tmp_path):
    world, _ = problem
    states = np.array([[0, 24, 0], [0, 0, 1]])  # 0 -> 24 jumps across the grid
    demos = make_demos(states, np.zeros_like(states))
    path = tmp_path / "jump.nc"
    save_demos(demos, path)
    load_demos(path)  # without a world only the indices can be checked
    with pytest.raises(ValueError, match=r"demo 0 step 0: state 0 with action 0 cannot lead to state 24 .*\(2 imp"):
        load_demos(path, world=world)
