"""Held-out evaluation on the command line (psirl.cli.evaluation): split, evaluate --demos, compare-fits, fit
sirl --components ... --select heldout. The FrozenLake world, its demos and fits: the ``lake`` fixture
(conftest.py)."""

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from test_cli import run  # noqa: E402

from psirl.io import load_demos  # noqa: E402
from psirl.results import load_result  # noqa: E402


def test_episodes_split_round_trip(lake):
    episodes = json.loads((lake / "episodes.json").read_text())
    demos = load_demos(lake / "demos.nc")
    assert demos.n_demos == 24 and list(demos.lengths) == [len(e["actions"]) for e in episodes]
    train, test = load_demos(lake / "train.nc"), load_demos(lake / "test.nc")
    assert (train.n_demos, test.n_demos) == (18, 6)
    index = json.loads(__import__("xarray").open_dataset(lake / "test.nc", engine="h5netcdf").attrs["index"])
    np.testing.assert_array_equal(np.asarray(test.actions)[0, : test.lengths[0]], episodes[index[0]]["actions"])


@pytest.mark.parametrize("fraction", ["0", "1", "-0.5", "1.5"])
def test_split_fraction_outside_unit_interval(lake, tmp_path, capsys, fraction):
    a, b = tmp_path / "a.nc", tmp_path / "b.nc"
    code, _, err = run(
        capsys, "split", lake / "demos.nc", "--test-fraction", fraction, "--out-train", a, "--out-test", b
    )
    assert code == 2 and "--test-fraction must be in (0, 1)" in err and err.count("\n") == 1
    assert not a.exists() and not b.exists()


def test_evaluate_with_heldout_demos(lake, capsys):
    code, out, _ = run(capsys, "evaluate", lake / "lake.nc", lake / "birl.nc", "--demos", lake / "test.nc", "--json")
    assert code == 0
    metrics = json.loads(out)
    assert metrics["evd_mean"] >= 0 and metrics["heldout_n_demos"] == 6 and metrics["heldout_n_draws"] == 120
    assert metrics["heldout_predictive"] == "boltzmann"
    assert -np.log(4) < metrics["heldout_lpd_per_step"] < 0  # better than the uniform policy


def test_compare_fits_ranks_and_uses_az_compare_only_where_it_applies(lake, capsys):
    fits = [lake / f"{n}.nc" for n in ("maxent", "birl", "birl_beta3")]
    code, out, _ = run(
        capsys, "compare-fits", *fits, "--world", lake / "lake.nc", "--demos", lake / "test.nc", "--json"
    )
    assert code == 0
    payload = json.loads(out)
    rows = payload["fits"]
    assert [r["rank"] for r in rows] == [1, 2, 3]
    assert [r["lpd_per_step"] for r in rows] == sorted((r["lpd_per_step"] for r in rows), reverse=True)
    for r in rows:  # each row is what evaluate --demos reports for that fit
        code, out, _ = run(capsys, "evaluate", lake / "lake.nc", r["fit"], "--demos", lake / "test.nc", "--json")
        assert json.loads(out)["heldout_lpd_per_step"] == pytest.approx(r["lpd_per_step"])
    assert set(payload["az_compare"]) == {str(lake / "birl.nc"), str(lake / "birl_beta3.nc")}
    assert any("maxent.nc: a point fit" in n for n in payload["not_loo"])
    # the world recorded in the fits is the default
    code, out, _ = run(capsys, "compare-fits", *fits[:2], "--demos", lake / "test.nc")
    assert code == 0 and "not applicable" in out and "rank" in out


def test_fit_sirl_selects_components_by_heldout(lake, tmp_path, capsys):
    out = tmp_path / "sirl.nc"
    options = ["--max-iterations", "2", "--draws", "50", "--n-max", "40"]
    code, _, err = run(
        capsys,
        "fit",
        "sirl",
        lake / "lake.nc",
        lake / "train.nc",
        "--components",
        "1,2",
        "--select",
        "heldout",
        "--heldout",
        lake / "test.nc",
        "--out",
        out,
        *options,
    )
    assert code == 0, err
    tree = load_result(out)
    sel = tree["selection"]
    assert list(sel["components"].values) == [1, 2]
    best = int(np.argmax(sel["lpd_per_step"].values))
    assert sel.attrs["chosen_components"] == [1, 2][best] == tree["mixture"].sizes["component"]
    assert tree.attrs["selected_components"] == sel.attrs["chosen_components"]
    # the recorded score is the kept fit's held-out score
    code, text, _ = run(capsys, "evaluate", lake / "lake.nc", out, "--demos", lake / "test.nc", "--json")
    assert json.loads(text)["heldout_lpd_per_step"] == pytest.approx(float(sel["lpd_per_step"].values[best]))
    code, _, err = run(
        capsys, "fit", "sirl", lake / "lake.nc", lake / "train.nc", "--components", "1,2", "--out", tmp_path / "x.nc"
    )
    assert code == 2 and "--select heldout" in err and not (tmp_path / "x.nc").exists()
