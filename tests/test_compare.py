"""The main job's command and the statistics every report uses, against hand-computed values."""

import math

import pytest

from psirl.analysis.stats import mean_se
from psirl.analysis.tables import format_interval, format_mean_se
from psirl.cli import main


def test_mean_se_hand_values():
    # values 1, 2, 3, 6: mean 3, sample sd sqrt(((4 + 1 + 0 + 9) / 3)) = sqrt(14/3), se = sd / 2
    stat = mean_se([1.0, 2.0, 3.0, 6.0])
    assert stat["mean"] == pytest.approx(3.0)
    assert stat["se"] == pytest.approx(math.sqrt(14 / 3) / 2)
    # 95% t-interval with 3 degrees of freedom: t = 3.182446305284263
    assert stat["hi"] - stat["mean"] == pytest.approx(3.182446305284263 * stat["se"])
    assert stat["mean"] - stat["lo"] == pytest.approx(stat["hi"] - stat["mean"])
    assert format_mean_se(stat, 2) == "3.00 ± 1.08"
    assert (
        format_interval(stat, 1)
        == f"[{3 - 3.182446305284263 * 1.0801234:.1f}, {3 + 3.182446305284263 * 1.0801234:.1f}]"
    )
    single = mean_se([2.5])
    assert single["mean"] == 2.5 and math.isnan(single["se"])
    assert format_mean_se(single) == "2.500" and format_interval(single) == "–"


def test_mean_se_refuses_nan_and_empty():
    with pytest.raises(ValueError, match="non-finite"):
        mean_se([1.0, float("nan")])
    with pytest.raises(ValueError, match="no values"):
        mean_se([])


def test_compare_and_experiment_are_psirl_commands(capsys):
    assert main(["compare", "--help"]) == 0
    assert "--full" in capsys.readouterr().out
    for name in ("recovery", "robustness", "hyperparameter", "transfer"):
        assert main(["experiment", name, "--help"]) == 0
    assert main(["experiment", "nonsense"]) == 2


def test_compare_command_runs_one_method(tmp_path, capsys):
    # the real command on the paper's 10x10 world, one cheap method and one world
    out = tmp_path / "compare"
    assert main(["compare", "--trials", "1", "--methods", "maxent", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "| MaxEnt (paper budget) |" in printed and "results written to" in printed
    assert (out / "report.html").is_file() and (out / "fits" / "trial0_maxent.nc").is_file()
    assert main(["compare", "--trials", "0", "--out", str(out)]) == 1
    assert "--trials must be >= 1" in capsys.readouterr().err
