"""The levine objectworld benchmark (GPIRL paper) at a tiny size: outputs, paired differences, transfer EVDs on
the new worlds' own true rewards, report headings, and bad configs refused."""

import dataclasses
import json

import numpy as np
import pytest

from psirl.analysis import levine
from psirl.analysis.methods import Budget, fit_method, trial_key
from psirl.irl.birl import BIRLConfig
from psirl.irl.gpirl import GPIRLConfig

TINY = levine.LevineConfig(
    grid_size=8,
    n_demos=(3, 6),
    demo_length=4,
    # two methods keep the test short (each new shape compiles); the distributional methods' path (EVD over
    # draws on the new worlds) is the quick run's. GPIRL's inducing points are every distinct feature vector
    # (n_inducing >= the 64 states), so its program compiles once per world and feature kind.
    methods=("gpirl", "maxent_converged"),
    budget=Budget(birl=BIRLConfig(inference="svi")),
    gpirl=GPIRLConfig(n_inducing=64, n_restarts=1, max_iterations=15),
    n_test=2,
    n_trials=2,
    seed=1,
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("levine")
    return out, levine.run(TINY, out)


def test_levine_outputs(tiny_run):
    out, payload = tiny_run
    rows = payload["rows"]
    assert len(rows) == 2 * 2 * 2 * 2  # feature kinds x demo counts x trials x methods
    assert {(r["features"], r["n_demos"], r["trial"], r["method"]) for r in rows} == {
        (k, n, t, m) for k in TINY.features for n in TINY.n_demos for t in range(2) for m in TINY.methods
    }
    for r in rows:
        assert len(r["transfer"]) == TINY.n_test and np.isfinite(r["evd_mean"]) and r["wall_time"] > 0
        assert r["transfer_evd_mean"] == pytest.approx(np.mean([t["evd_mean"] for t in r["transfer"]]))
    assert (out / "figures" / levine.FIGURE).read_bytes()[:4] == b"\x89PNG"
    assert (out / "worlds" / "train1.nc").is_file() and (out / "worlds" / "test1_1.nc").is_file()
    saved = json.loads((out / "summary.json").read_text())
    assert saved["experiment"] == "levine" and saved["config"]["grid_size"] == 8
    stat = saved["stats"]["discrete"]["evd_mean"]["gpirl"][1]
    values = [r["evd_mean"] for r in rows if (r["features"], r["n_demos"], r["method"]) == ("discrete", 6, "gpirl")]
    assert stat["n_demos"] == 6 and stat["mean"] == pytest.approx(np.mean(values)) and stat["n"] == 2
    # the feature kinds share layouts and demos: the same demo count's worlds differ in features only
    d, c = (levine.make_world(trial_key(TINY.seed, 0), TINY, kind) for kind in ("discrete", "continuous"))
    assert np.array_equal(d.true_reward, c.true_reward) and d.features.shape[1] > c.features.shape[1]


def test_paired_difference_by_hand(tiny_run):
    _, payload = tiny_run
    rows = payload["rows"]
    for metric in ("evd_mean", "transfer_evd_mean"):
        point = next(p for p in payload["paired"]["continuous"][metric]["gpirl"] if p["n_demos"] == 3)

        def at(method, t, metric=metric):
            (r,) = [
                r
                for r in rows
                if (r["features"], r["n_demos"], r["trial"], r["method"]) == ("continuous", 3, t, method)
            ]
            return r[metric]

        diffs = [at("gpirl", t) - at(levine.BASELINE, t) for t in (0, 1)]
        assert point["mean"] == pytest.approx(np.mean(diffs))
        assert point["se"] == pytest.approx(np.std(diffs, ddof=1) / np.sqrt(2))
        assert point["wins"] == sum(d < 0 for d in diffs) and point["n"] == 2


def test_transfer_uses_the_new_worlds_true_rewards(tiny_run):
    from psirl.metrics import evaluate_reward

    _, payload = tiny_run
    kind, n, t, method = "discrete", 6, 1, "maxent_converged"
    (row,) = [
        r for r in payload["rows"] if (r["features"], r["n_demos"], r["trial"], r["method"]) == (kind, n, t, method)
    ]
    world = levine.make_world(trial_key(TINY.seed, t), TINY, kind)
    demos = levine.make_demos(TINY, t, n, world)
    fit = fit_method(method, trial_key(TINY.seed, t, kind, n, method), world, demos, TINY.budget)
    assert fit.row["evd_mean"] == pytest.approx(row["evd_mean"], rel=1e-5, abs=1e-6)
    tests = levine.new_worlds(TINY, t, kind)
    assert not any(np.array_equal(w.objects, world.objects) for w in tests)  # fresh layouts
    for j, test in enumerate(tests):
        reward = fit.reward_on(test.features)
        mine = evaluate_reward(test.mdp, test.true_reward, reward)
        assert row["transfer"][j]["evd_mean"] == pytest.approx(mine["evd_mean"], rel=1e-5, abs=1e-6)
    # scored against the training world's reward instead, some new world's EVD would differ
    wrong = [evaluate_reward(w.mdp, world.true_reward, fit.reward_on(w.features))["evd_mean"] for w in tests]
    assert any(abs(a - r["evd_mean"]) > 1e-4 for a, r in zip(wrong, row["transfer"], strict=True))


def test_report_headings(tiny_run):
    out, _ = tiny_run
    md = (out / "report.md").read_text()
    for heading in (
        "EVD against the number of demonstrations",
        "Discrete features",
        "Continuous features",
        "Paired comparisons, discrete features",
        "Runtimes",
        "Diagnostics",
        "Configuration",
    ):
        assert f"# {heading}" in md, heading
    for text in ("GPIRL L-BFGS diagnostics", "Levine, Popović and Koltun", "SIRL paper has no such figure"):
        assert text in md, text
    assert "GPIRL maximises its objective" in md and "'Converging default'" in md  # the fairness statement
    assert "MaxEnt (converging default)" in md and "GPIRL (GP mean) − MaxEnt (converging default)" in md


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"features": ("discrete", "rgb")}, "unknown feature kind 'rgb'"),
        ({"n_demos": (4, 0)}, "demo count must be an integer >= 1"),
        ({"n_demos": ()}, "no demo count"),
        ({"methods": ("gpirl", "nope")}, "unknown method 'nope'; choose from .*gpirl"),
        ({"expert": "random"}, "unknown expert"),
        ({"n_test": 0}, "n_test must be >= 1"),
    ],
)
def test_bad_config_refused(tmp_path, changes, match):
    config = dataclasses.replace(TINY, **changes)
    with pytest.raises(ValueError, match=match):
        levine.run(config, tmp_path / "bad")
    assert not (tmp_path / "bad" / "summary.json").exists()


def test_command_line_options():
    import argparse

    parser = argparse.ArgumentParser()
    levine.COMMAND.add_arguments(parser)
    args = parser.parse_args(["--features", "continuous", "--demo-counts", "2,4", "--methods", "gpirl,sirl"])
    config = levine.COMMAND.config_from_args(args)
    assert config.features == ("continuous",) and config.n_demos == (2, 4) and config.methods == ("gpirl", "sirl")
    with pytest.raises(ValueError, match="demo count"):
        levine.COMMAND.config_from_args(parser.parse_args(["--demo-counts", "0"]))
    with pytest.raises(ValueError, match="unknown feature kind"):
        levine.COMMAND.config_from_args(parser.parse_args(["--features", "pixels"]))
    full = levine.FULL
    assert (full.grid_size, full.n_colours, full.wind, full.discount, full.demo_length) == (32, 2, 0.3, 0.9, 8)
    assert full.n_demos == (4, 8, 16, 32, 64, 128) and set(full.features) == {"discrete", "continuous"}
    assert full.methods == levine.LEVINE_METHODS and full.n_test == 4 and full.expert == "soft"


def test_default_method_lists_are_unchanged():
    # the experiments' defaults, and so their config digests, are those of the runs already committed
    from psirl.analysis import hyperparameter, recovery, transfer
    from psirl.analysis.methods import ALL_METHODS, SELECTABLE_METHODS

    before = ("maxent", "maxent_long", "deepmaxent", "deepmaxent_long", "sirl", "dsirl", "birl")
    assert ALL_METHODS == before
    assert recovery.FULL.methods == transfer.FULL.methods == before
    assert hyperparameter.FULL.reference == ("maxent", "deepmaxent", "maxent_long", "deepmaxent_long")
    assert {"gpirl", "maxent_converged", "deepmaxent_converged"} <= set(SELECTABLE_METHODS)


def test_gpirl_is_selectable_in_the_experiments(tmp_path):
    import argparse

    from psirl.analysis import hyperparameter, recovery, transfer
    from psirl.analysis.methods import Setting

    for command in (recovery.COMMAND, transfer.COMMAND):
        assert "gpirl" in command.methods
        parser = argparse.ArgumentParser()
        command.add_arguments(parser)
        assert command.config_from_args(parser.parse_args(["--methods", "maxent,gpirl"])).methods == ("maxent", "gpirl")
    tiny = Setting(grid_size=5, n_objects=6, n_demos=6, demo_length=4)
    with pytest.raises(ValueError, match="unknown method 'gpirll'; choose from .*gpirl"):
        recovery.run(recovery.RecoveryConfig(setting=tiny, methods=("gpirll",), n_trials=1), tmp_path / "r")
    with pytest.raises(ValueError, match="unknown method 'gpirll'; choose from .*gpirl"):
        transfer.run(transfer.TransferConfig(setting=tiny, methods=("gpirll",), n_trials=1), tmp_path / "t")
    # hyperparameter: GPIRL joins the reference lines
    parser = argparse.ArgumentParser()
    hyperparameter.COMMAND.add_arguments(parser)
    config = hyperparameter.COMMAND.config_from_args(parser.parse_args(["--add-reference", "gpirl"]))
    assert config.reference == (*hyperparameter.QUICK.reference, "gpirl")
    with pytest.raises(ValueError, match="unknown method 'gp' in --add-reference; choose from .*gpirl"):
        hyperparameter.COMMAND.config_from_args(parser.parse_args(["--add-reference", "gp"]))
    with pytest.raises(ValueError, match="unknown method 'gp'; choose from .*gpirl"):
        hyperparameter.run(dataclasses.replace(hyperparameter.QUICK, reference=("gp",)), tmp_path / "h")


def test_fairness_text_describes_gpirl_and_the_converging_baselines():
    from psirl.analysis.tables import fairness_text

    text = fairness_text(Budget(), ("gpirl", "maxent_converged"), gpirl=GPIRLConfig(n_restarts=3))[0]
    assert "GPIRL maximises its objective" in text and "from 3 starts" in text and "'sum' gradient" in text
    assert "'Converging default'" in text and "'Paper budget'" not in text
    assert "GPIRL" not in fairness_text(Budget(), ("maxent", "sirl"))[0]


def test_transfer_with_gpirl(tmp_path):
    from psirl.analysis import transfer
    from psirl.analysis.methods import Setting

    config = transfer.TransferConfig(
        setting=Setting(grid_size=5, n_objects=6, n_demos=6, demo_length=4),
        methods=("maxent", "gpirl"),
        n_trials=1,
        n_test=1,
    )
    payload = transfer.run(config, tmp_path)
    gp = [r for r in payload["rows"] if r["method"] == "gpirl"]
    assert len(gp) == 1 and np.isfinite(gp[0]["evd_mean"]) and "restarts_agreeing" in gp[0]
    md = (tmp_path / "report.md").read_text()
    assert "| GPIRL (GP mean) |" in md and "GPIRL maximises its objective" in md and "GPIRL L-BFGS diagnostics" in md
