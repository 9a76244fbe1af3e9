"""Command-line options made from the settings dataclasses (psirl.config), the lazy parser and ``--version``."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys

import pytest

import psirl
from psirl import cli, config
from psirl.cli import main


@dataclasses.dataclass(frozen=True)
class Toy:
    rounds: int = config.option(3, "rounds to run", minimum=1)
    rate: float = config.option(0.5, "the rate", flag="--lr")
    kind: str = config.option("a", "which kind", choices=("a", "b"))
    limit: float | None = config.option(None, "optional limit", type=float, default_text="none")
    fast: bool = config.option(False, "go fast")
    hidden: int = config.option(7, "not on the command line", cli=False)


def _toy_parser(**kwargs) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(exit_on_error=False)
    config.add_arguments(parser, Toy, **kwargs)
    return parser


def test_options_carry_the_dataclass_defaults_and_help():
    parser = _toy_parser()
    assert config.from_args(Toy, parser.parse_args([])) == Toy()
    text = parser.format_help()
    for expected in ("rounds to run (default: 3)", "--lr", "which kind (default: a)", "(default: none)", "--fast"):
        assert expected in text
    assert "--hidden" not in text


def test_options_parse_into_the_dataclass():
    args = _toy_parser().parse_args(["--rounds", "5", "--lr", "0.1", "--kind", "b", "--limit", "2", "--fast"])
    assert config.from_args(Toy, args) == Toy(rounds=5, rate=0.1, kind="b", limit=2.0, fast=True)
    assert config.from_args(Toy, args, rounds=9).rounds == 9  # overrides win
    parser = _toy_parser(defaults=Toy(rounds=4), skip=("fast",))
    assert parser.parse_args([]).rounds == 4 and not hasattr(parser.parse_args([]), "fast")


@pytest.mark.parametrize("argv", [["--rounds", "0"], ["--rounds", "x"], ["--kind", "c"]])
def test_bad_option_values_are_usage_errors(argv):
    with pytest.raises((argparse.ArgumentError, SystemExit)):
        _toy_parser().parse_args(argv)


def _fit_args(method: str, *extra: str) -> argparse.Namespace:
    return cli.build_parser().parse_args(["fit", method, "w.nc", "d.nc", "--out", "r.nc", *extra])


def test_sirl_options_are_the_config_fields():
    from psirl.cli.methods import _sirl_config
    from psirl.irl.sirl import SIRLConfig

    assert _sirl_config(_fit_args("sirl")) == SIRLConfig()
    flags = ["--components", "2", "--lr", "0.05", "--covariance", "diag", "--consecutive", "4", "--draws", "9"]
    args = _fit_args("sirl", *flags, "--n-max", "80", "--stop-on", "alpha_mu", "--eps-mcem", "0.2")
    assert args.components == (2,)  # several K with --select (one here)
    got = _sirl_config(args)
    assert got == SIRLConfig(
        n_components=2,
        learning_rate=0.05,
        covariance_type="diag",
        n_consecutive=4,
        n_draws=9,
        n_max=80,
        stop_on="alpha_mu",
        eps_mcem=0.2,
    )


def test_sirl_long_first_stage_budget():
    """``--budget long`` is SIRLConfig.long_first_stage(); an option given explicitly still applies."""
    from psirl.cli.methods import _sirl_config
    from psirl.irl.mcem import LONG_FIRST_STAGE
    from psirl.irl.sirl import SIRLConfig

    assert _sirl_config(_fit_args("sirl", "--budget", "long")) == SIRLConfig.long_first_stage()
    assert SIRLConfig.long_first_stage().m_steps == LONG_FIRST_STAGE["m_steps"] == 100
    got = _sirl_config(_fit_args("sirl", "--budget", "long", "--m-steps", "40", "--components", "2"))
    assert got == SIRLConfig(n_components=2, m_steps=40, learning_rate=LONG_FIRST_STAGE["learning_rate"])
    assert _sirl_config(_fit_args("sirl", "--budget", "paper")) == SIRLConfig()


def test_dsirl_defaults_come_from_the_model():
    import psirl.models.dsirl as dsirl
    from psirl.cli.methods import _sirl_config

    args = _fit_args("dsirl")
    assert _sirl_config(args) == dsirl.CONFIG and dsirl.CONFIG.covariance_type == "diag"
    assert args.hidden == tuple(dsirl.HIDDEN)


def test_point_fit_options_are_the_config_fields():
    from psirl.irl.ascent import OPTIMIZERS
    from psirl.irl.maxent import PointFitConfig
    from psirl.rewards import DEFAULT_HIDDEN

    assert config.from_args(PointFitConfig, _fit_args("maxent")) == PointFitConfig()
    args = _fit_args("deepmaxent", "--epochs", "5", "--lr", "0.2", "--optimizer", "adam", "--hidden", "8,4")
    assert config.from_args(PointFitConfig, args) == PointFitConfig(epochs=5, learning_rate=0.2, optimizer="adam")
    assert args.hidden == (8, 4) and _fit_args("deepmaxent").hidden == DEFAULT_HIDDEN
    for name in OPTIMIZERS:
        assert _fit_args("maxent", "--optimizer", name).optimizer == name


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"psirl {psirl.__version__}"


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return set(out.stdout.split())


_LOADED = "import sys; {call}; print(' '.join(sys.modules))"


@pytest.mark.parametrize("argv", [["--help"], ["world", "--help"], ["fit", "--help"], ["experiment", "--help"]])
def test_help_imports_no_jax(argv):
    """``psirl --help`` (and the listing of a command's sub-commands) imports neither JAX nor the experiments."""
    loaded = _modules_after(_LOADED.format(call=f"from psirl.cli import main; main({argv!r})"))
    assert "psirl.cli" in loaded  # the probe ran
    if argv[0] == "experiment":  # listing the experiments reads their modules (they import JAX)
        assert "psirl.analysis.recovery" in loaded
        return
    assert "jax" not in loaded
    assert not {m for m in loaded if m.startswith("psirl.analysis.") and m != "psirl.analysis.cli"}


def test_world_imports_no_experiment_module(tmp_path):
    out = tmp_path / "w.nc"
    argv = ["world", "--grid-size", "3", "--n-objects", "2", "--out", str(out)]
    call = f"from psirl.cli import main; assert main({argv!r}) == 0"
    loaded = _modules_after(_LOADED.format(call=call))
    assert out.exists()
    heavy = {m for m in loaded if m.startswith(("psirl.analysis.", "psirl.irl", "psirl.models"))}
    assert heavy == {"psirl.analysis.cli"}  # the entry point that registers compare/experiment, nothing else
