"""Every experiment driver end to end at a tiny size: each declared output exists and agrees with the rows."""

import dataclasses
import json
import math

import numpy as np
import pytest
import xarray as xr

from psirl.analysis import hyperparameter, recovery, robustness, transfer
from psirl.analysis.executor import InProcess, ProcessPool, make_executor
from psirl.analysis.methods import ALL_METHODS, METHOD_LABELS, Budget, Setting, trial_key
from psirl.analysis.stats import mean_se, summarise
from psirl.irl.birl import BIRLConfig
from psirl.irl.mcem import SIRLConfig

TINY = Setting(grid_size=5, n_objects=6, n_demos=6, demo_length=4)
TINY_BUDGET = Budget(
    long_epochs=30,
    sirl=SIRLConfig(max_iterations=2, n_max=40),
    birl=BIRLConfig(num_chains=2, num_warmup=30, num_samples=30),
    evd_draws=50,
)


def _report_ok(out, *texts):
    for name in ("report.json", "report.md", "report.html", "summary.json"):
        assert (out / name).is_file(), name
    md = (out / "report.md").read_text()
    for text in texts:
        assert text in md, text
    page = (out / "report.html").read_text()
    figures = [b for b in json.loads((out / "report.json").read_text())["blocks"] if b["type"] == "figure"]
    assert figures and page.count("data:image/png;base64,") == len(figures)
    for block in figures:
        assert (out / block["path"]).read_bytes()[:4] == b"\x89PNG"
    return md


def test_recovery_tiny(tmp_path):
    config = recovery.RecoveryConfig(setting=TINY, budget=TINY_BUDGET, n_trials=2)
    payload = recovery.run(config, tmp_path)
    rows = payload["rows"]
    assert [r["method"] for r in rows] == list(ALL_METHODS) * 2
    for row in rows:
        assert row["evd_mean"] >= -1e-5 and math.isfinite(row["evd_l2"])
        assert row["evd_sum"] == pytest.approx(25 * row["evd_mean"], rel=1e-4, abs=1e-4)
    # the summary is mean_se of the rows
    sirl = [r["evd_mean"] for r in rows if r["method"] == "sirl"]
    assert payload["summary"]["sirl"]["evd_mean"] == pytest.approx(mean_se(sirl))
    assert set(payload["distributional"]) == {"sirl", "dsirl", "birl"}
    for t in range(2):
        assert (tmp_path / "worlds" / f"trial{t}.nc").is_file()
        for m in ALL_METHODS:
            assert (tmp_path / "fits" / f"trial{t}_{m}.nc").is_file()
    tree = xr.open_datatree(tmp_path / "fits" / "trial0_birl.nc")
    assert tree.attrs["method"] == "birl" and "posterior" in tree.children
    md = _report_ok(tmp_path, "Fairness", "48.9", "R-hat max", "MCEM convergence", "Wall time", "95% CI")
    for label in (METHOD_LABELS[m] for m in ALL_METHODS):
        assert f"| {label} |" in md
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["config"]["setting"]["grid_size"] == 5 and len(saved["rows"]) == 14
    # paired comparisons against MaxEnt (paper budget), from the same rows
    assert "Paired comparisons" in md and "wins / worlds" in md
    maxent = {r["trial"]: r["evd_mean"] for r in rows if r["method"] == "maxent"}
    diffs = [r["evd_mean"] - maxent[r["trial"]] for r in rows if r["method"] == "sirl"]
    assert saved["paired"]["sirl"]["mean"] == pytest.approx(np.mean(diffs))
    assert saved["paired"]["sirl"]["wins"] == sum(d < 0 for d in diffs) and "maxent" not in saved["paired"]
    # the scale every gradient-based method used is stated, and recorded in every fit
    assert "gradient scale 'mean'" in md and saved["config"]["budget"]["gradient_scale"] == "mean"
    assert json.loads(tree.attrs["config"]).get("gradient_scale") is None  # BIRL has no gradient scale
    for m in ("maxent", "maxent_long", "deepmaxent", "deepmaxent_long", "sirl", "dsirl"):
        fit_tree = xr.open_datatree(tmp_path / "fits" / f"trial0_{m}.nc")
        assert json.loads(fit_tree.attrs["config"])["gradient_scale"] == "mean", m


def test_paired_differences_hand_values():
    """Three worlds: MaxEnt EVDs 1, 2, 4; SIRL 0.5, 2.5, 3 -> differences -0.5, 0.5, -1 (mean -1/3, s.e. and
    t-interval below), SIRL lower on 2 of 3 worlds; a method is paired only on worlds the baseline has."""
    from psirl.analysis.stats import paired_differences
    from psirl.analysis.tables import paired_table

    rows = [
        *({"trial": t, "method": "maxent", "evd_mean": v} for t, v in enumerate([1.0, 2.0, 4.0])),
        *({"trial": t, "method": "sirl", "evd_mean": v} for t, v in enumerate([0.5, 2.5, 3.0])),
        {"trial": 1, "method": "maxent_long", "evd_mean": 1.0},
        {"trial": 7, "method": "maxent_long", "evd_mean": 0.0},  # no baseline on world 7: not paired
    ]
    paired = paired_differences(rows)
    d = np.array([-0.5, 0.5, -1.0])
    se = d.std(ddof=1) / math.sqrt(3)
    half = 4.302652729911275 * se  # t_{0.975, 2}
    assert paired["sirl"]["mean"] == pytest.approx(d.mean()) and paired["sirl"]["se"] == pytest.approx(se)
    assert paired["sirl"]["lo"] == pytest.approx(d.mean() - half) and paired["sirl"]["hi"] == pytest.approx(
        d.mean() + half
    )
    assert paired["sirl"]["wins"] == 2 and paired["sirl"]["n"] == 3
    assert paired["maxent_long"]["n"] == 1 and paired["maxent_long"]["mean"] == pytest.approx(-1.0)
    table = paired_table(paired, ["sirl", "maxent_long"])
    assert table["rows"][0][0] == METHOD_LABELS["sirl"] and table["rows"][0][-1] == "2/3"
    assert table["rows"][1][2] == "–"  # one world: no interval
    assert paired_differences([r for r in rows if r["method"] != "maxent"]) == {}  # no baseline, no pairs


def test_recovery_budget_panel(tmp_path):
    """The panel refits each baseline from its paper-budget start: its 20 plain steps of 0.01 are the paper-budget
    row itself; every fit runs its budget (the converged default stops by itself); the paired differences are
    SIRL's EVD minus the panel's, world by world."""
    from psirl.analysis import budget_panel

    config = recovery.RecoveryConfig(
        setting=TINY, budget=TINY_BUDGET, methods=("maxent", "sirl"), n_trials=2, budget_panel=(5, 20)
    )
    payload = recovery.run(config, tmp_path)
    panel = payload["budget_panel"]
    rows = panel["rows"]
    assert {r["family"] for r in rows} == {"maxent"}  # Deep MaxEnt did not run: no panel for it
    assert len(rows) == 2 * (2 * 2 + 1)  # trials x (updates x budgets + converged)
    main = {r["trial"]: r["evd_mean"] for r in payload["rows"] if r["method"] == "maxent"}
    sirl = {r["trial"]: r["evd_mean"] for r in payload["rows"] if r["method"] == "sirl"}
    for r in rows:
        if r["epochs"] != budget_panel.CONVERGED:
            assert r["steps"] == r["epochs"]
        if (r["update"], r["epochs"]) == ("paper", 20):
            assert r["evd_mean"] == pytest.approx(main[r["trial"]], rel=1e-6)
    adam5 = {r["trial"]: r["evd_mean"] for r in rows if (r["update"], r["epochs"]) == ("adam", 5)}
    point = next(p for p in panel["paired"]["maxent"]["adam"] if p["epochs"] == 5)
    assert point["mean"] == pytest.approx(np.mean([sirl[t] - adam5[t] for t in (0, 1)]))
    assert point["wins"] == sum(sirl[t] < adam5[t] for t in (0, 1))
    assert (tmp_path / "figures" / recovery.PANEL_FIGURE).is_file()
    _report_ok(tmp_path, "Budget panel", "converged default")
    with pytest.raises(ValueError, match="budget_panel"):
        recovery.run(dataclasses.replace(config, budget_panel=(0,)), tmp_path / "bad")


def test_trend_hand_values():
    """Two worlds over x = 1, 2, 4 (log2 x = 0, 1, 2): world 0's EVDs 3, 2, 1 fall by 1 per doubling, world 1's
    4, 4, 1 by 1.5 (least squares); Spearman's rho over the six pairs is scipy's."""
    from scipy import stats

    from psirl.analysis.stats import trend

    ys = {0: [3.0, 2.0, 1.0], 1: [4.0, 4.0, 1.0]}
    rows = [{"trial": t, "value": x, "evd_mean": y} for t in ys for x, y in zip((1, 2, 4), ys[t], strict=True)]
    found = trend(rows, log_x=True)
    assert found["slope"]["mean"] == pytest.approx(-1.25) and found["slope"]["n"] == 2
    assert found["slope"]["se"] == pytest.approx(np.std([-1.0, -1.5], ddof=1) / math.sqrt(2))
    assert found["falls"] == 2 and found["worlds"] == 2
    rho = stats.spearmanr([0, 1, 2, 0, 1, 2], [3, 2, 1, 4, 4, 1]).statistic
    assert found["spearman_rho"] == pytest.approx(rho)
    # on the linear scale the slopes are those of EVD against x itself
    linear = trend(rows)
    assert linear["slope"]["mean"] == pytest.approx(np.mean([np.polyfit([1, 2, 4], ys[t], 1)[0] for t in ys]))
    assert trend([{"trial": 0, "value": 1, "evd_mean": 1.0}]) == {}  # one grid value: no slope


def test_gradient_scale_flag_reaches_the_budget():
    import argparse

    from psirl.analysis import driver

    parser = argparse.ArgumentParser()
    recovery.COMMAND.add_arguments(parser)
    args = parser.parse_args(["--gradient-scale", "sum", "--trials", "3"])
    config = driver.config_from_args(args, quick=recovery.QUICK, full=recovery.FULL)
    assert config.budget.gradient_scale == "sum" and config.n_trials == 3
    assert config.budget.birl == recovery.QUICK.budget.birl  # the rest of the budget is kept
    assert config.budget.sirl.gradient_scale == "sum"  # the scale flows into the SIRL config
    default = driver.config_from_args(parser.parse_args([]), quick=recovery.QUICK, full=recovery.FULL)
    assert default.budget.gradient_scale == "mean"
    with pytest.raises(ValueError, match="gradient_scale must be one of"):
        Budget(gradient_scale="median")


def test_budget_holds_the_library_configs():
    """``Budget.sirl`` / ``Budget.birl`` are the library's configs; each method's fit config is what the
    budget's former copied fields produced (``module.CONFIG`` with max_iterations, n_max, eps, gradient_scale)."""
    import dataclasses

    import psirl.models.dsirl as deep_sirl
    import psirl.models.sirl as linear_sirl

    assert Budget().sirl == SIRLConfig() and Budget().birl == BIRLConfig()
    short = Budget(sirl=SIRLConfig(max_iterations=2, n_max=40, eps=0.8), gradient_scale="sum")
    assert short.sirl.gradient_scale == "sum"  # one scale: the budget's flows into the SIRL config
    for name, module in (("sirl", linear_sirl), ("dsirl", deep_sirl)):
        former = dataclasses.replace(module.CONFIG, max_iterations=2, n_max=40, eps=0.8, gradient_scale="sum")
        assert short.mcem_config(name) == former, name
    assert short.mcem_config("dsirl").covariance_type == "diag" and short.mcem_config("sirl").covariance_type == "full"
    with pytest.raises(TypeError, match="Budget.birl must be a BIRLConfig"):
        Budget(birl={"num_chains": 2})
    with pytest.raises(TypeError, match="Budget.sirl must be a SIRLConfig"):
        Budget(sirl=BIRLConfig())


def test_birl_trials_share_one_compiled_sampler():
    """A run's trials fit BIRL through one sampler per config and shapes; the draws are those of fits that
    each compile their own."""
    import pickle

    from psirl.analysis.methods import BIRLSamplers

    config = recovery.RecoveryConfig(setting=TINY, budget=TINY_BUDGET, methods=("birl",), n_trials=2)
    samplers = BIRLSamplers()
    shared = [recovery.run_trial(recovery.Task(config, t, False, samplers)) for t in range(2)]
    assert len(samplers) == 1
    alone = [recovery.run_trial(recovery.Task(config, t, False)) for t in range(2)]
    for a, b in zip(shared, alone, strict=True):
        w = a["trees"]["birl"]["posterior"]["W"].values
        np.testing.assert_array_equal(w, b["trees"]["birl"]["posterior"]["W"].values)
        assert a["rows"][0]["evd_mean"] == b["rows"][0]["evd_mean"]
    assert not np.array_equal(shared[0]["trees"]["birl"]["posterior"]["W"].values, w)  # two different worlds
    # compiled programs do not cross processes: a task sent to a worker carries an empty set of samplers
    assert len(pickle.loads(pickle.dumps(samplers))) == 0


def test_robustness_tiny(tmp_path):
    config = robustness.RobustnessConfig(setting=TINY, budget=TINY_BUDGET, n_trials=2, size=3, max_draws=512)
    payload = robustness.run(config, tmp_path)
    assert [r["method"] for r in payload["rows"]] == ["sirl", "dsirl"] * 2
    assert [r["method"] for r in payload["references"]] == ["maxent", "maxent_long"] * 2
    for row in payload["rows"]:
        if row["trial"] == 1:
            continue
        tree = xr.open_datatree(tmp_path / "fits" / f"trial0_{row['method']}_solutions.nc")
        members = tree["solutions"]["W"].values
        evds = tree["solutions"]["evd"].values
        assert len(members) == row["n_members"] <= 3
        assert np.all(evds < row["evd_below"])  # Algorithm 2's acceptance rule, checked on the output
        for i in range(len(members)):
            for j in range(i):
                assert np.linalg.norm(members[i] - members[j]) > row["min_distance"]
        assert row["n_members"] + row["n_rejected_separation"] <= row["n_below_threshold"] <= row["n_drawn"]
        assert (tmp_path / "figures" / f"solutions_trial0_{row['method']}.png").is_file()
        # the set's statistics, recomputed from the stored members
        rewards = tree["solutions"]["reward"].values
        assert row["member_evd_max"] == pytest.approx(evds.max())
        if len(members) >= 2:
            corr = np.corrcoef(rewards)
            pairs = [corr[i, j] for i in range(len(members)) for j in range(i)]
            assert row["member_reward_corr_min"] == pytest.approx(min(pairs))
            gaps = [np.linalg.norm(members[i] - members[j]) for i in range(len(members)) for j in range(i)]
            assert row["member_distance_mean"] == pytest.approx(np.mean(gaps))
    # paired: the members' mean EVD minus MaxEnt's, world by world
    sirl = {r["trial"]: r["member_evd_mean"] for r in payload["rows"] if r["method"] == "sirl"}
    base = {r["trial"]: r["evd_mean"] for r in payload["references"] if r["method"] == "maxent"}
    d = payload["paired"]["sirl:member_evd_mean-maxent"]
    assert d["mean"] == pytest.approx(np.mean([sirl[t] - base[t] for t in (0, 1)])) and d["n"] == 2
    assert payload["sets"]["sirl"]["member_evd_max"]["n"] == 2
    _report_ok(tmp_path, "Acceptance statistics", "member EVDs", "The solution sets over worlds", "Paired differences")


def test_hyperparameter_tiny(tmp_path):
    config = hyperparameter.HyperparameterConfig(
        setting=TINY, budget=TINY_BUDGET, n_trials=2, n_demos=(4, 8), demo_length=(2, 4), eps=(0.7, 0.95)
    )
    payload = hyperparameter.run(config, tmp_path)
    stats = payload["stats"]
    for sweep in hyperparameter.SWEEPS:
        assert (tmp_path / "figures" / f"sweep_{sweep}.png").is_file()
        for m in ("sirl", "dsirl"):
            assert [p["value"] for p in stats[sweep][m]] == list(getattr(config, sweep))
            assert all(p["evd_mean"]["n"] == 2 for p in stats[sweep][m])
    # references do not use eps: fitted once per trial, one flat entry
    assert [p["value"] for p in stats["eps"]["maxent"]] == [None]
    assert stats["eps"]["maxent"][0]["evd_mean"]["n"] == 2
    # the demo-count sweep really changes the number of demos
    sizes = {r["value"] for r in payload["rows"] if r["sweep"] == "n_demos"}
    assert sizes == {4, 8}
    # paired per grid point (the eps references stand for every eps point) and a trend per swept method
    for sweep in hyperparameter.SWEEPS:
        points = payload["paired"][sweep]["sirl-maxent"]
        assert [p["value"] for p in points] == list(getattr(config, sweep))
        assert all(p["n"] == 2 for p in points)
        assert payload["trends"][sweep]["sirl"]["worlds"] == 2
    assert "maxent" not in payload["trends"]["eps"]  # fitted once: no trend along eps
    sirl = {
        (r["trial"], r["point"]): r["evd_mean"]
        for r in payload["rows"]
        if r["sweep"] == "eps" and r["method"] == "sirl"
    }
    base = {r["trial"]: r["evd_mean"] for r in payload["rows"] if r["sweep"] == "eps" and r["method"] == "maxent"}
    last = payload["paired"]["eps"]["sirl-maxent"][-1]
    assert last["mean"] == pytest.approx(np.mean([sirl[(t, 1)] - base[t] for t in (0, 1)]))
    _report_ok(
        tmp_path,
        "EVD vs number of demonstrations",
        "EVD vs eps",
        "MCEM convergence per method",
        "Paired differences",
        "Trend of EVD mean",
    )


def test_transfer_tiny(tmp_path):
    config = transfer.TransferConfig(
        setting=TINY, budget=TINY_BUDGET, methods=("maxent", "sirl", "birl"), n_trials=2, n_test=2
    )
    payload = transfer.run(config, tmp_path)
    rows = payload["rows"]
    assert len(rows) == 2 * 2 * 4  # trials x new worlds x (methods + constant reference)
    assert set(payload["stats"]["evd_mean"]) == {"maxent", "sirl", "birl", transfer.CONSTANT}
    # per-trial means first, then over trials
    per_trial = [np.mean([r["evd_mean"] for r in rows if r["method"] == "sirl" and r["trial"] == t]) for t in (0, 1)]
    assert payload["stats"]["evd_mean"]["sirl"]["mean"] == pytest.approx(np.mean(per_trial))
    # the new worlds are new layouts
    train = xr.open_dataset(tmp_path / "worlds" / "train0.nc")
    test = xr.open_dataset(tmp_path / "worlds" / "test0_0.nc")
    assert not np.array_equal(train["features"].values, test["features"].values)
    # paired trial by trial on the per-trial means
    base = [np.mean([r["evd_mean"] for r in rows if r["method"] == "maxent" and r["trial"] == t]) for t in (0, 1)]
    diff = payload["paired"]["maxent"]["sirl"]
    assert diff["mean"] == pytest.approx(np.mean(np.subtract(per_trial, base))) and diff["n"] == 2
    assert "maxent_long" not in payload["paired"]  # not run: no table against it
    _report_ok(tmp_path, "new layouts", "constant reward (reference)", "Paired differences")


def _tiny_sweep():
    return hyperparameter.HyperparameterConfig(
        setting=TINY,
        budget=TINY_BUDGET,
        n_trials=2,
        n_demos=(4, 8),
        sweeps=("n_demos",),
        methods=("maxent",),
        reference=("maxent_long",),
    )


def _numbers(rows):
    return [
        (r["point"], r["trial"], r["method"], round(r["evd_mean"], 6), round(r["reward_correlation"], 5)) for r in rows
    ]


def test_same_numbers_under_a_process_pool(tmp_path):
    config = _tiny_sweep()
    local = hyperparameter.run(config, tmp_path / "a", executor=InProcess())
    pooled = hyperparameter.run(config, tmp_path / "b", executor=ProcessPool(2))
    assert _numbers(local["rows"]) == _numbers(pooled["rows"])


def test_same_numbers_under_ray(tmp_path):
    ray = pytest.importorskip("ray", reason="the 'ray' extra is not installed (pip install -e '.[ray]')")
    from psirl.analysis.executor import RayExecutor

    config = _tiny_sweep()
    local = hyperparameter.run(config, tmp_path / "a", executor=InProcess())
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        remote = hyperparameter.run(config, tmp_path / "b", executor=RayExecutor())
    finally:
        ray.shutdown()
    assert _numbers(local["rows"]) == _numbers(remote["rows"])


def test_seeds_come_from_the_config():
    import jax

    assert np.array_equal(jax.random.key_data(trial_key(0, 3, 1)), jax.random.key_data(trial_key(0, 3, 1)))
    assert not np.array_equal(jax.random.key_data(trial_key(0, 3, 1)), jax.random.key_data(trial_key(0, 1, 3)))
    assert not np.array_equal(jax.random.key_data(trial_key(0, 3)), jax.random.key_data(trial_key(1, 3)))


def test_executor_names_and_errors():
    assert make_executor("inprocess").name == "inprocess"
    assert make_executor("process", workers=2).name == "process"
    with pytest.raises(ValueError, match="unknown executor 'dask'"):
        make_executor("dask")
    with pytest.raises(ValueError, match="workers must be >= 1"):
        ProcessPool(0)
    assert InProcess().map(abs, [-1, 2, -3]) == [1, 2, 3]


def test_summarise_groups_in_order():
    rows = [{"method": "b", "x": 1.0}, {"method": "a", "x": 2.0}, {"method": "b", "x": 3.0}]
    out = summarise(rows, keys=("x",))
    assert list(out) == ["b", "a"]
    assert out["b"]["x"]["mean"] == 2.0 and out["b"]["x"]["se"] == pytest.approx(1.0)


def test_bad_configs_are_named(tmp_path):
    with pytest.raises(ValueError, match="unknown method 'maxnet'"):
        recovery.run(recovery.RecoveryConfig(setting=TINY, methods=("maxnet",), n_trials=1), tmp_path)
    with pytest.raises(ValueError, match="robustness needs a mixture"):
        robustness.run(
            robustness.RobustnessConfig(setting=TINY, budget=TINY_BUDGET, methods=("maxent",), n_trials=1), tmp_path
        )
    with pytest.raises(ValueError, match="unknown sweep 'gamma'"):
        hyperparameter.run(hyperparameter.HyperparameterConfig(sweeps=("gamma",)), tmp_path)
    assert not (tmp_path / "report.json").exists()


def test_ray_executor_without_the_extra_says_so(monkeypatch):
    import sys

    from psirl.analysis.executor import RayExecutor, executor_from_args

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(ImportError, match=r"pip install -e '\.\[ray\]'"):
        RayExecutor()

    class Args:
        executor, address, workers = "inprocess", "10.0.0.1:6379", 2

    with pytest.raises(ValueError, match="--address needs --executor ray"):
        executor_from_args(Args())


def test_a_new_run_replaces_the_previous_outputs(tmp_path):
    (tmp_path / "fits").mkdir()
    (tmp_path / "fits" / "trial9_maxent.nc").write_text("stale")
    (tmp_path / "report.html").write_text("stale")
    (tmp_path / "notes.txt").write_text("mine")
    config = recovery.RecoveryConfig(setting=TINY, budget=TINY_BUDGET, methods=("maxent",), n_trials=1)
    recovery.run(config, tmp_path)
    assert sorted(p.name for p in (tmp_path / "fits").iterdir()) == ["trial0_maxent.nc"]
    assert "stale" not in (tmp_path / "report.html").read_text()
    assert (tmp_path / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("name", ["maxent", "deepmaxent_long", "sirl", "dsirl", "birl"])
def test_headline_reward_is_the_model_applied_to_the_params(name):
    from psirl.analysis.methods import fit_method, make_trial

    world, demos = make_trial(trial_key(0, 0), TINY)
    fit = fit_method(name, trial_key(0, 0, 1), world, demos, TINY_BUDGET)
    # the function transfer applies to new features reproduces the reward fitted on this world's features
    np.testing.assert_allclose(fit.reward_on(world.features), fit.reward, rtol=1e-4, atol=1e-4)
    if name in ("sirl", "dsirl", "birl"):
        assert fit.draws_on(world.features).shape == (len(fit.draws), 25)


def test_same_results_finds_a_changed_bit_and_ignores_timings(tmp_path):
    from psirl.analysis.same_results import folder_differences, main

    def tree(w, seconds):
        return xr.DataTree.from_dict(
            {"/": xr.Dataset(), "posterior": xr.Dataset({"W": ("w", np.asarray(w, np.float32)), "wall_time": seconds})}
        )

    for name, w, seconds in (("a", [1.0, np.nan], 1.0), ("b", [1.0, np.nan], 2.0)):
        (tmp_path / name).mkdir()
        tree(w, seconds).to_netcdf(tmp_path / name / "fit.nc", engine="h5netcdf")
        (tmp_path / name / "eval.json").write_text(json.dumps({"lpd": 0.5, "time": seconds, "execution": [seconds]}))
    assert folder_differences(tmp_path / "a", tmp_path / "b") == []
    assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    w = np.asarray([1.0, np.nan], np.float32)
    w[0] = np.nextafter(w[0], np.float32(2))  # one ulp
    tree(w, 2.0).to_netcdf(tmp_path / "b" / "fit.nc", engine="h5netcdf")
    (tmp_path / "b" / "eval.json").write_text(json.dumps({"lpd": 0.25, "time": 9}))
    found = folder_differences(tmp_path / "a", tmp_path / "b")
    assert len(found) == 2 and "fit.nc:/posterior/W: differs" in found[1] and "lpd: 0.5 -> 0.25" in found[0]


def test_every_report_records_its_command_commit_machine_and_wall_time(tmp_path):
    config = recovery.RecoveryConfig(setting=TINY, budget=TINY_BUDGET, methods=("maxent",), n_trials=1)
    recovery.run(config, tmp_path / "run")
    md = (tmp_path / "run" / "report.md").read_text()
    section = md.split("## Provenance", 1)[1]
    for text in ("command", "commit ", "CPU cores", "GiB memory", "JAX cpu", "wall time"):
        assert text in section, text
    assert "Provenance" in (tmp_path / "run" / "report.html").read_text()
