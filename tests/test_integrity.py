"""Integrity (issue 12): checkpoints of another run refused, whole-file validation at load, stale temporary
files, non-finite rewards, seeds by method name, outputs swapped in only when complete, report paths."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
import xarray as xr

import psirl.models.dsirl as deep_sirl
import psirl.models.sirl as linear_sirl
from psirl import io
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.io import load_checkpoint, load_demos, load_result, load_world, save_demos, save_world
from psirl.irl import sirl
from psirl.mdp import check_demo_dynamics, make_demos

CONFIG = sirl.SIRLConfig(max_iterations=2, n_max=40)


@pytest.fixture(scope="module")
def problem():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    return world, demos


def _fit(world, demos, *, seed=7, config=CONFIG, module=linear_sirl, progress=False, **kwargs):
    return module.fit(
        jax.random.key(seed), world.mdp, world.features, demos, config=config, progress=progress, **kwargs
    )


# ------------------------------------------------------------------------------------------ checkpoints


@pytest.fixture()
def checkpoint(problem, tmp_path):
    world, demos = problem
    path = tmp_path / "ck.nc"
    _fit(world, demos, checkpoint=path)
    return path


def test_checkpoint_of_another_world_is_refused(problem, checkpoint):
    _, demos = problem
    other = objectworld(jax.random.key(3), grid_size=5, n_objects=6)  # same shapes, other arrays
    with pytest.raises(ValueError, match=r"belongs to another run: its .*world.* differ"):
        _fit(other, demos, checkpoint=checkpoint)


def test_checkpoint_of_other_demos_is_refused(problem, checkpoint):
    world, demos = problem
    other = sample_demos(jax.random.key(9), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    assert not np.array_equal(np.asarray(other.states), np.asarray(demos.states))
    with pytest.raises(ValueError, match=r"its .*demos.* differ") as err:
        _fit(world, other, checkpoint=checkpoint)
    assert "world" not in str(err.value).split("its ")[1].split(" differ")[0]


def test_checkpoint_of_another_seed_is_refused(problem, checkpoint):
    world, demos = problem
    with pytest.raises(ValueError, match=r"its seed differs from"):
        _fit(world, demos, seed=8, checkpoint=checkpoint)


def test_checkpoint_of_another_model_is_refused(problem, checkpoint):
    world, demos = problem
    dsirl_config = sirl.SIRLConfig(max_iterations=2, n_max=40)  # the same config: only the model differs
    with pytest.raises(ValueError, match=r"its .*model.* differ"):
        _fit(world, demos, module=deep_sirl, config=dsirl_config, checkpoint=checkpoint)


def test_checkpoint_with_another_config_names_the_key(problem, checkpoint):
    world, demos = problem
    with pytest.raises(ValueError, match=r"different config: eps \(checkpoint 0.95, this run 0.5\)"):
        _fit(world, demos, config=sirl.SIRLConfig(max_iterations=2, n_max=40, eps=0.5), checkpoint=checkpoint)


def test_extending_max_iterations_resumes_and_equals_the_longer_run(problem, checkpoint):
    world, demos = problem
    longer = sirl.SIRLConfig(max_iterations=4, n_max=40)
    resumed = _fit(world, demos, config=longer, checkpoint=checkpoint)
    fresh = _fit(world, demos, config=longer)
    assert resumed.state.iteration == fresh.state.iteration == 4
    for a, b in zip(resumed.mixture, fresh.mixture, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(resumed.draws), np.asarray(fresh.draws))
    np.testing.assert_array_equal(resumed.history["relative_change"], fresh.history["relative_change"])


def test_extension_notice_is_printed(problem, checkpoint, capsys):
    world, demos = problem
    _fit(world, demos, config=sirl.SIRLConfig(max_iterations=3, n_max=40), checkpoint=checkpoint, progress=True)
    assert "max_iterations changed from 2 to 3: run extended" in capsys.readouterr().err


def test_lowering_max_iterations_below_the_checkpoint_is_refused(problem, checkpoint):
    world, demos = problem
    with pytest.raises(ValueError, match="past this run's max_iterations 1"):
        _fit(world, demos, config=sirl.SIRLConfig(max_iterations=1, n_max=40), checkpoint=checkpoint)


def test_checkpoint_without_fingerprint_is_refused(problem, checkpoint):
    world, demos = problem
    with xr.open_dataset(checkpoint, engine="h5netcdf") as ds:
        ds = ds.load()
    del ds.attrs["fingerprint"]
    ds.to_netcdf(checkpoint, engine="h5netcdf")
    with pytest.raises(ValueError, match="no run fingerprint"):
        _fit(world, demos, checkpoint=checkpoint)


def test_fingerprint_parts_are_sha256_of_the_content():
    a = io.fingerprint(x=np.arange(3), key=jax.random.key(1), text={"b": 1, "a": 2})
    assert all(len(v) == 64 for v in a.values())
    assert a == io.fingerprint(x=np.arange(3), key=jax.random.key(1), text={"a": 2, "b": 1})
    assert io.fingerprint(x=np.arange(3.0))["x"] != a["x"]  # dtype is part of the content
    assert io.fingerprint(key=jax.random.key(2))["key"] != a["key"]


def test_directory_as_checkpoint_is_a_clear_error(problem, tmp_path):
    world, demos = problem
    with pytest.raises(IsADirectoryError, match="is a directory"):
        _fit(world, demos, checkpoint=tmp_path)
    with pytest.raises(IsADirectoryError, match="is a directory"):
        load_checkpoint(tmp_path)


# ------------------------------------------------------------------------------------- temporary files


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_temporary_of_a_killed_writer_is_removed_on_the_next_write(tmp_path):
    target = tmp_path / "x.nc"
    stale = tmp_path / f".x.nc.{_dead_pid()}.abc123.tmp"
    live = tmp_path / f".x.nc.{os.getppid()}.def456.tmp"  # a running process: maybe writing right now
    other = tmp_path / f".y.nc.{_dead_pid()}.abc123.tmp"  # another target's
    for p in (stale, live, other):
        p.write_bytes(b"partial")
    io.atomic_write(target, lambda tmp: open(tmp, "w").write("done"))
    assert target.read_text() == "done"
    assert not stale.exists() and live.exists() and other.exists()


def test_kill_9_during_a_write_leaves_a_temporary_that_the_next_write_removes(tmp_path):
    target = tmp_path / "x.nc"
    script = (
        "import os, signal\n"
        "from psirl.io import atomic_write\n"
        "def write(tmp):\n"
        "    open(tmp, 'w').write('half')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        f"atomic_write({str(target)!r}, write)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], check=False)
    assert proc.returncode == -9
    assert not target.exists() and len(list(tmp_path.glob(".x.nc.*.tmp"))) == 1
    io.atomic_write(target, lambda tmp: open(tmp, "w").write("done"))
    assert target.read_text() == "done" and list(tmp_path.iterdir()) == [target]


def test_write_errors_name_the_target_not_the_temporary(tmp_path):
    target = tmp_path / "x.nc"

    def write(tmp):
        raise ValueError(f"cannot serialise into {tmp}")

    with pytest.raises(ValueError) as err:
        io.atomic_write(target, write)
    assert str(target) in str(err.value) and ".tmp" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_write_onto_a_directory_is_refused(tmp_path):
    with pytest.raises(IsADirectoryError, match=f"cannot write {tmp_path}: it is a directory"):
        io.atomic_write(tmp_path, lambda tmp: None)


# ---------------------------------------------------------------------------------- validation at load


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


def test_sampled_demos_are_possible_under_the_dynamics(problem):
    world, demos = problem
    assert check_demo_dynamics(demos, world.mdp) is not None
    policy = optimal_policy(world.mdp, world.true_reward)
    many = sample_demos(jax.random.key(5), world.mdp, 0.5 * policy + 0.5 / 5, n=200, length=10)
    check_demo_dynamics(many, world.mdp)  # wind and random actions: every sampled step has positive probability


def test_index_message_without_world_has_no_none():
    with pytest.raises(ValueError, match=r"demo state indices must be >= 0, got range \[-1, 0\]"):
        make_demos(np.array([[-1, 0]]), np.array([[0, 0]]))


def test_result_labelled_with_another_method_is_refused(problem, tmp_path):
    from psirl.io import point_fit_datatree, save_result
    from psirl.irl.maxent import PointFitConfig, fit_maxent

    world, demos = problem
    result = fit_maxent(jax.random.key(0), world.mdp, world.features, demos, config=PointFitConfig(epochs=2))
    tree = point_fit_datatree(result, demos)
    tree.attrs["method"] = "sirl"
    path = tmp_path / "labelled.nc"
    save_result(tree, path)
    with pytest.raises(ValueError, match=r"method is 'sirl' but the file has no mixture, mcem group"):
        load_result(path)


# ------------------------------------------------------------------------------------ non-finite rewards


def test_evaluate_reward_refuses_a_non_finite_reward(problem):
    from psirl.metrics import evaluate_reward

    world, _ = problem
    reward = np.asarray(world.true_reward).copy()
    assert evaluate_reward(world.mdp, world.true_reward, reward)["evd_mean"] == 0.0
    for bad in (np.nan, np.inf):
        reward[4] = bad
        with pytest.raises(ValueError, match=r"reward is not finite \(NaN or inf in 1 of 25 states\)"):
            evaluate_reward(world.mdp, world.true_reward, reward)


# ------------------------------------------------------------------------------------ seeds by method name


def _tiny():
    from psirl.analysis.common import Budget, Setting

    return Setting(grid_size=5, n_objects=6, n_demos=6, demo_length=4), Budget(long_epochs=30)


def test_a_method_subset_reproduces_the_full_runs_rows():
    from psirl.analysis import recovery

    setting, budget = _tiny()

    def rows(methods):
        config = recovery.RecoveryConfig(setting=setting, budget=budget, methods=methods, n_trials=1, seed=3)
        return {r["method"]: r for r in recovery.run_trial(recovery.Task(config, 0, False))["rows"]}

    full = rows(("maxent", "deepmaxent", "maxent_long"))
    for subset in (("maxent_long",), ("deepmaxent", "maxent")):
        part = rows(subset)
        for name in subset:
            for key in ("evd_mean", "evd_l2", "reward_correlation", "misprediction"):
                assert part[name][key] == full[name][key], (subset, name, key)


def test_method_words_are_distinct_and_far_from_small_path_indices():
    from psirl.analysis.common import ALL_METHODS, name_word, trial_key

    words = [name_word(m) for m in ALL_METHODS]
    assert len(set(words)) == len(words) and min(words) > 10_000  # trials, points, 1000 + j never collide
    assert name_word("sirl") == int.from_bytes(__import__("hashlib").sha256(b"sirl").digest()[:4], "little")
    a, b = trial_key(0, 1, "sirl"), trial_key(0, 1, "dsirl")
    assert not np.array_equal(jax.random.key_data(a), jax.random.key_data(b))
    np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(trial_key(0, 1, name_word("sirl"))))


# ------------------------------------------------------------------------------- outputs swapped in whole


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_interrupted_rerun_leaves_the_previous_results_intact(tmp_path, monkeypatch):
    from psirl.analysis import recovery

    setting, budget = _tiny()
    out = tmp_path / "compare"
    config = recovery.RecoveryConfig(setting=setting, budget=budget, methods=("maxent",), n_trials=1)
    recovery.run(config, out)
    (out / "notes.txt").write_text("mine")
    before = _snapshot(out)
    assert "report.html" in before and "fits/trial0_maxent.nc" in before

    def interrupt(directory):  # Ctrl-C after fits, worlds and summary.json of the new run were written
        assert (directory / "summary.json").is_file() and directory != out
        raise KeyboardInterrupt

    import psirl.report

    monkeypatch.setattr(psirl.report, "write_report", interrupt)
    with pytest.raises(KeyboardInterrupt):
        recovery.run(_with_seed(config, 1), out)
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compare"]  # no staging folder left


def _with_seed(config, seed):
    import dataclasses

    return dataclasses.replace(config, seed=seed)


def test_completed_rerun_replaces_outputs_and_keeps_other_files(tmp_path):
    from psirl.analysis import recovery

    setting, budget = _tiny()
    out = tmp_path / "compare"
    config = recovery.RecoveryConfig(setting=setting, budget=budget, methods=("maxent",), n_trials=2)
    recovery.run(config, out)
    (out / "notes.txt").write_text("mine")
    recovery.run(_with_seed(dataclasses_replace_trials(config, 1), 1), out)
    assert sorted(p.name for p in (out / "fits").iterdir()) == ["trial0_maxent.nc"]  # trial1 was the old run's
    assert json.loads((out / "summary.json").read_text())["config"]["seed"] == 1
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compare"]


def dataclasses_replace_trials(config, n):
    import dataclasses

    return dataclasses.replace(config, n_trials=n)


def test_staging_left_by_a_killed_run_is_removed(tmp_path):
    from psirl.analysis.common import staged_output

    out = tmp_path / "res"
    stale = tmp_path / f".res.partial-{_dead_pid()}"
    (stale / "fits").mkdir(parents=True)
    with staged_output(out) as stage:
        (stage / "summary.json").write_text("{}")
    assert not stale.exists() and (out / "summary.json").read_text() == "{}"


# ----------------------------------------------------------------------------------- report figure paths


def _png_file(path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))
    fig.subplots().plot([0, 1])
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")


@pytest.mark.parametrize("kind", ["absolute", "dotdot", "symlink"])
def test_report_figures_must_stay_inside_the_results_folder(tmp_path, kind):
    from psirl.report import write_report

    secret = tmp_path / "elsewhere" / "secret.png"
    _png_file(secret)
    results = tmp_path / "results"
    results.mkdir()
    if kind == "absolute":
        path = str(secret)
    elif kind == "dotdot":
        path = "../elsewhere/secret.png"
    else:
        (results / "figures").mkdir()
        (results / "figures" / "link.png").symlink_to(secret)
        path = "figures/link.png"
    manifest = {"title": "t", "blocks": [{"type": "figure", "path": path, "caption": "c"}]}
    (results / "report.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="absolute|outside the results folder"):
        write_report(results)
    assert not (results / "report.html").exists() and not (results / "report.md").exists()


# --------------------------------------------------------------------------------------------- progress


def test_compare_reports_progress_within_a_long_method(capsys):
    from psirl.analysis import recovery
    from psirl.analysis.common import Budget

    setting, _ = _tiny()
    budget = Budget(sirl=sirl.SIRLConfig(max_iterations=2, n_max=40))
    config = recovery.RecoveryConfig(setting=setting, budget=budget, methods=("sirl",), n_trials=1)
    recovery.run_trial(recovery.Task(config, 0, True))
    err = capsys.readouterr().err.splitlines()
    start = err.index("[recovery] trial 0 sirl             fitting ...")
    iterations = [line for line in err if line.startswith("[sirl] iter")]
    assert len(iterations) == 2 and err.index(iterations[0]) > start
    assert err[-1].startswith("[recovery] trial 0 sirl") and "EVD mean" in err[-1]
    recovery.run_trial(recovery.Task(config, 0, False))
    assert capsys.readouterr().err == ""  # silent without progress


# ------------------------------------------------------------------------------------- same-file checks


def test_same_file_sees_through_dots_symlinks_and_hard_links(tmp_path):
    from psirl.paths import check_outputs, same_file

    a = tmp_path / "a.nc"
    a.write_text("x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.nc").symlink_to(a)
    os.link(a, tmp_path / "hard.nc")
    for alias in (a, tmp_path / "sub" / ".." / "a.nc", tmp_path / "link.nc", tmp_path / "hard.nc"):
        assert same_file(alias, a)
    assert not same_file(tmp_path / "b.nc", a) and not same_file(tmp_path / "sub", a)
    with pytest.raises(ValueError, match=r"--out .*link.nc is the same file as WORLD .*a.nc: refusing"):
        check_outputs({"--out": tmp_path / "link.nc"}, {"WORLD": a, "DEMOS": None})
    check_outputs({"--out": tmp_path / "b.nc", "--plots": None}, {"WORLD": a})


def test_nonfinite_parameters_names_the_variables(problem):
    from psirl.io import nonfinite_parameters, point_fit_datatree
    from psirl.irl.maxent import PointFitConfig, fit_maxent

    world, demos = problem
    result = fit_maxent(jax.random.key(0), world.mdp, world.features, demos, config=PointFitConfig(epochs=2))
    tree = point_fit_datatree(result, demos)
    assert nonfinite_parameters(tree) is None
    tree["posterior"]["W"] = tree["posterior"]["W"].copy(data=np.full((1, 1, 4), np.nan))
    assert nonfinite_parameters(tree) == "posterior/W: 4 of 4 values"


@pytest.mark.parametrize("chain_method", ["mapped", "sequential"])
def test_birl_reports_progress_per_chain_and_its_draws_do_not_depend_on_it(capsys, chain_method):
    from psirl.envs import gridworld
    from psirl.irl import birl
    from psirl.models import birl as model_birl

    world = gridworld(3, goal=(2, 2), features="coords", discount=0.5)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=5, length=4)
    config = birl.BIRLConfig(
        inference="policywalk", num_chains=2, num_warmup=20, num_samples=40, chain_method=chain_method
    )

    def fit(progress):
        return birl.fit_birl(
            jax.random.key(0),
            world.mdp,
            world.features,
            demos,
            model=model_birl.model,
            config=config,
            progress=progress,
        )

    quiet = fit(False)
    assert capsys.readouterr().err == ""
    loud = fit(True)
    err = capsys.readouterr().err
    np.testing.assert_array_equal(quiet.W, loud.W)
    assert "[birl] policywalk: 2 chain(s) x (20 warm-up + 40) steps" in err and "[birl] sampled 2 chain(s)" in err
    if chain_method == "mapped":  # no NumPyro bar in this mode: one line per chain, in order
        lines = [line for line in err.splitlines() if "done (" in line]
        assert [line.split()[2] for line in lines] == ["1/2", "2/2"]


def test_zero_feature_columns_are_refused_by_every_fit(problem):
    from psirl.irl.maxent import PointFitConfig, fit_maxent

    world, demos = problem
    empty = np.zeros((25, 0), np.float32)
    with pytest.raises(ValueError, match="features have no columns"):
        fit_maxent(jax.random.key(0), world.mdp, empty, demos, config=PointFitConfig(epochs=2))
    with pytest.raises(ValueError, match="features have no columns"):
        linear_sirl.fit(jax.random.key(0), world.mdp, empty, demos, config=CONFIG)


def test_interrupted_write_leaves_no_file_and_no_temporary(tmp_path):
    target = tmp_path / "x.nc"

    def write(tmp):
        open(tmp, "w").write("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        io.atomic_write(target, write)
    assert list(tmp_path.iterdir()) == []


def test_two_runs_cannot_share_one_checkpoint(problem, tmp_path):
    world, demos = problem
    path = tmp_path / "shared.nc"
    with io.checkpoint_lock(path):  # another run holds it (flock: per open file, so this process counts)
        with pytest.raises(
            ValueError, match=rf"checkpoint {path} is in use by another running fit \(pid {os.getpid()}"
        ):
            _fit(world, demos, checkpoint=path)
        assert not path.exists()
    _fit(world, demos, checkpoint=path)  # released: the run goes ahead, and leaves no lock file behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.nc"]
