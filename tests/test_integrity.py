"""Integrity across modules: demos possible under the dynamics, non-finite rewards refused, seeds by method name,
experiment outputs swapped in only when complete, report figure paths, progress lines, same-file checks.

(Checkpoints: test_sirl_io.py; atomic writes and fingerprints: test_files.py; world and demos files:
test_io.py; result files: test_results.py.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import psirl.models.sirl as linear_sirl
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.irl import sirl
from psirl.mdp import check_demo_dynamics, make_demos

CONFIG = sirl.SIRLConfig(max_iterations=2, n_max=40)


@pytest.fixture(scope="module")
def problem():
    world = objectworld(jax.random.key(0), grid_size=5, n_objects=6)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    return world, demos


# ------------------------------------------------------------------------------------------- helpers


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# ------------------------------------------------------------------------------------------- demos


def test_sampled_demos_are_possible_under_the_dynamics(problem):
    world, demos = problem
    assert check_demo_dynamics(demos, world.mdp) is not None
    policy = optimal_policy(world.mdp, world.true_reward)
    many = sample_demos(jax.random.key(5), world.mdp, 0.5 * policy + 0.5 / 5, n=200, length=10)
    check_demo_dynamics(many, world.mdp)  # wind and random actions: every sampled step has positive probability


def test_index_message_without_world_has_no_none():
    with pytest.raises(ValueError, match=r"demo state indices must be >= 0, got range \[-1, 0\]"):
        make_demos(np.array([[-1, 0]]), np.array([[0, 0]]))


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
    from psirl.analysis.methods import Budget, Setting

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
    from psirl.analysis.methods import ALL_METHODS, name_word, trial_key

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
    # the interrupted run's staging folder stays, for --resume: it holds the one finished task
    stage = f".compare.partial-{os.getpid()}"
    assert sorted(p.name for p in tmp_path.iterdir()) == [stage, "compare"]
    assert (tmp_path / stage / "tasks" / "trial0-maxent.json").is_file()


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
    from psirl.analysis.staging import staged_output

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
    from psirl.analysis.methods import Budget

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
