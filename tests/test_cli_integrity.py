"""The ``psirl`` command never loses or silently corrupts data: --out never overwrites an input
(property test over every command with an output), checkpoints of another run are refused, non-finite fits
write nothing, solutions refuse a world of another shape, empty layouts are refused."""

from __future__ import annotations

import hashlib
import json
import os
import uuid

import numpy as np
import pytest
import xarray as xr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_cli import ok, run

from psirl.cli import build_parser

SMALL_MCEM = ["--max-iterations", "2", "--n-max", "20", "--draws", "20", "--components", "2"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_integrity")
    p = {name: d / f"{name}.nc" for name in ("world", "demos", "big_world", "big_demos", "sirl", "ckpt")}
    p["dir"] = d
    p["layout"] = d / "layout.json"
    p["layout"].write_text(json.dumps([[0, 0, 0, 1], [2, 3, 1, 0]]))
    ok("world", "--grid-size", "5", "--n-objects", "6", "--seed", "0", "--out", p["world"])
    ok("demos", p["world"], "--n", "8", "--length", "4", "--seed", "1", "--out", p["demos"])
    ok("world", "--grid-size", "6", "--n-objects", "6", "--seed", "0", "--out", p["big_world"])
    ok("demos", p["big_world"], "--n", "8", "--length", "4", "--seed", "1", "--out", p["big_demos"])
    ok("fit", "sirl", p["world"], p["demos"], *SMALL_MCEM, "--checkpoint", p["ckpt"], "--out", p["sirl"])
    return p


# ------------------------------------------------------------------------------ --out equal to an input

#: Every command with an output path: (argv with {placeholders} and {OUT}, the placeholders that are inputs).
COMMANDS = {
    "world": (["world", "--objects", "{layout}", "--grid-size", "5", "--out", "{OUT}"], ["layout"]),
    "demos": (["demos", "{world}", "--out", "{OUT}"], ["world"]),
    "fit maxent": (["fit", "maxent", "{world}", "{demos}", "--out", "{OUT}"], ["world", "demos"]),
    "fit deepmaxent": (["fit", "deepmaxent", "{world}", "{demos}", "--out", "{OUT}"], ["world", "demos"]),
    "fit sirl": (
        ["fit", "sirl", "{world}", "{demos}", "--checkpoint", "{ckpt}", "--out", "{OUT}"],
        ["world", "demos", "ckpt"],
    ),
    "fit dsirl": (
        ["fit", "dsirl", "{world}", "{demos}", "--checkpoint", "{ckpt}", "--out", "{OUT}"],
        ["world", "demos", "ckpt"],
    ),
    "fit birl": (["fit", "birl", "{world}", "{demos}", "--out", "{OUT}"], ["world", "demos"]),
    "fit gpirl": (["fit", "gpirl", "{world}", "{demos}", "--out", "{OUT}"], ["world", "demos"]),
    "fit emirl": (["fit", "emirl", "{world}", "{demos}", "--out", "{OUT}"], ["world", "demos"]),
    "solutions": (
        ["solutions", "{world}", "{sirl}", "--evd-below", "1", "--min-distance", "0.1", "--out", "{OUT}"],
        ["world", "sirl"],
    ),
    "diagnose --plots": (["diagnose", "{sirl}", "--world", "{world}", "--plots", "{OUT}"], ["sirl", "world"]),
    "split --out-train": (
        ["split", "{demos}", "--out-train", "{OUT}", "--out-test", "{dir}/never_test.nc"],
        ["demos"],
    ),
    "split --out-test": (
        ["split", "{demos}", "--out-train", "{dir}/never_train.nc", "--out-test", "{OUT}"],
        ["demos"],
    ),
    "policy": (["policy", "{world}", "{sirl}", "--out", "{OUT}"], ["world", "sirl"]),
    "fit sirl --checkpoint": (
        ["fit", "sirl", "{world}", "{demos}", "--checkpoint", "{OUT}", "--out", "{dir}/never.nc"],
        ["world", "demos"],
    ),
}


def _commands_with_outputs(parser, prefix=()) -> set[str]:
    """Every leaf command of the parser that takes --out (by walking argparse's sub-parsers)."""
    import argparse

    found = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found |= _commands_with_outputs(sub, (*prefix, name))
        elif any(o == "--out" or o.startswith("--out-") for o in action.option_strings) and prefix:
            found.add(" ".join(prefix))
    return found


def test_the_table_covers_every_command_with_a_file_output():
    # compare and experiments write a results folder and read no file: no input to overwrite
    found = {c for c in _commands_with_outputs(build_parser()) if c != "compare" and not c.startswith("experiment ")}
    missing = found - {name.split(" --")[0] for name in COMMANDS}
    assert not missing, f"add {sorted(missing)} to COMMANDS in tests/test_cli_integrity.py (argv, inputs)"


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _alias(path, how: str, scratch) -> str:
    """Another spelling of ``path``: itself, through ``sub/..``, ``./`` relative, a symlink or a hard link."""
    if how == "same":
        return str(path)
    if how == "dotdot":
        (scratch / "sub").mkdir(exist_ok=True)
        return str(scratch / "sub" / ".." / path.relative_to(scratch))
    if how == "relative":
        return os.path.relpath(path)
    if how == "symlink":
        link = scratch / f"link-{uuid.uuid4().hex}.nc"
        link.symlink_to(path)
        return str(link)
    if how == "hardlink":
        link = scratch / f"hard-{uuid.uuid4().hex}.nc"
        os.link(path, link)
        return str(link)
    raise ValueError(how)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=st.data(),
    command=st.sampled_from(sorted(COMMANDS)),
    how=st.sampled_from(["same", "dotdot", "relative", "symlink", "hardlink"]),
)
def test_out_equal_to_any_input_is_refused_and_the_input_is_unchanged(files, capsys, data, command, how):
    argv, inputs = COMMANDS[command]
    victim = data.draw(st.sampled_from(inputs), label="input")
    names = {k: v for k, v in files.items() if k != "dir"}
    before = {k: _digest(v) for k, v in names.items()}
    out = _alias(files[victim], how, files["dir"])
    argv = [a.replace("{OUT}", out).format(**files) for a in argv]
    code, _, err = run(capsys, *argv)
    assert code == 2, err
    assert "is the same file as" in err and "refusing to overwrite an input" in err
    assert {k: _digest(v) for k, v in names.items()} == before
    assert not list(files["dir"].glob(".*.tmp"))


def test_two_outputs_that_are_one_file_are_refused(files, capsys):
    out = files["dir"] / "both.nc"
    code, _, err = run(capsys, "split", files["demos"], "--out-train", out, "--out-test", out)
    assert code == 2 and "--out-test" in err and "--out-train" in err and not out.exists()


def test_checkpoint_equal_to_out_is_refused(files, capsys):
    out = files["dir"] / "same.nc"
    code, _, err = run(capsys, "fit", "sirl", files["world"], files["demos"], "--checkpoint", out, "--out", out)
    assert code == 2 and "--out" in err and "--checkpoint" in err and not out.exists()


# ---------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_of_another_world_is_refused_by_the_cli(files, capsys):
    out = files["dir"] / "small.nc"
    code, _, err = run(
        capsys,
        "fit",
        "sirl",
        files["big_world"],
        files["big_demos"],
        *SMALL_MCEM,
        "--checkpoint",
        files["ckpt"],
        "--out",
        out,
    )
    assert code == 1 and "belongs to another run" in err and "world" in err and "demos" in err
    assert not out.exists()


def test_checkpoint_of_another_seed_is_refused_by_the_cli(files, capsys):
    out = files["dir"] / "seed5.nc"
    argv = ["fit", "sirl", files["world"], files["demos"], *SMALL_MCEM, "--seed", "5"]
    code, _, err = run(capsys, *argv, "--checkpoint", files["ckpt"], "--out", out)
    assert code == 1 and "its seed differs from" in err and not out.exists()


def test_checkpoint_run_extended_by_the_cli_equals_the_longer_run(files, capsys, tmp_path):
    ckpt = tmp_path / "ck.nc"
    argv = ["fit", "sirl", files["world"], files["demos"], "--components", "2", "--n-max", "20", "--draws", "20"]
    ok(*argv, "--max-iterations", "1", "--checkpoint", ckpt, "--out", tmp_path / "one.nc")
    code, _, err = run(capsys, *argv, "--max-iterations", "3", "--checkpoint", ckpt, "--out", tmp_path / "ext.nc")
    assert code == 0, err
    assert "max_iterations changed from 1 to 3: run extended" in err
    ok(*argv, "--max-iterations", "3", "--out", tmp_path / "fresh.nc")
    ext, fresh = (xr.open_datatree(tmp_path / f"{n}.nc") for n in ("ext", "fresh"))
    for name in ("weights", "means", "covariances"):
        np.testing.assert_array_equal(ext["mixture"][name].values, fresh["mixture"][name].values)
    np.testing.assert_array_equal(ext["posterior"]["W"].values, fresh["posterior"]["W"].values)


def test_directory_as_checkpoint_is_one_clear_line(files, capsys):
    code, _, err = run(
        capsys, "fit", "sirl", files["world"], files["demos"], "--checkpoint", files["dir"], "--out", "x.nc"
    )
    assert code == 1 and err.count("\n") == 1 and "is a directory" in err


# -------------------------------------------------------------------------------------- non-finite fits


def test_nonfinite_point_fit_exits_nonzero_and_writes_nothing(files, capsys):
    out = files["dir"] / "nan.nc"
    argv = ["fit", "maxent", files["world"], files["demos"], "--lr", "1e38", "--out", out]
    code, _, err = run(capsys, *argv)
    assert code == 1 and "not finite" in err and "posterior/W" in err and "--keep-nonfinite" in err
    assert not out.exists()
    code, _, err = run(capsys, *argv, "--keep-nonfinite")
    assert code == 0, err
    assert "warning" in err and out.exists()
    code, _, err = run(capsys, "evaluate", files["world"], out)
    assert code == 1 and "not finite" in err


# ---------------------------------------------------------------------------------------- solutions / world


def test_solutions_refuses_a_world_of_another_shape(files, capsys):
    out = files["dir"] / "sol.nc"
    argv = ["--evd-below", "10", "--min-distance", "0.1", "--out", out]
    code, _, err = run(capsys, "solutions", files["big_world"], files["sirl"], *argv)
    assert code == 1 and "36 states" in err and "25" in err and not out.exists()
    code, _, err = run(capsys, "solutions", files["world"], files["sirl"], *argv)
    assert code == 0, err


def test_empty_layout_is_refused(files, capsys):
    layout = files["dir"] / "empty.json"
    layout.write_text("[]")
    out = files["dir"] / "empty_world.nc"
    code, _, err = run(capsys, "world", "--objects", layout, "--out", out)
    assert code == 1 and "no objects" in err and not out.exists()


# ------------------------------------------------------------------------------- what already holds


def test_kill_9_then_resume_is_bit_identical(files, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from psirl.irl.sirl_io import load_checkpoint

    ckpt = tmp_path / "ck.nc"
    argv = ["fit", "sirl", files["world"], files["demos"], "--components", "2", "--n-max", "40", "--draws", "20"]
    argv = [str(a) for a in (*argv, "--max-iterations", "12", "--seed", "4", "--checkpoint", ckpt)]
    proc = subprocess.Popen([sys.executable, "-m", "psirl", *argv, "--out", str(tmp_path / "killed.nc")])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if ckpt.exists() and load_checkpoint(ckpt)[0].iteration >= 2:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -9, "the run finished before it could be killed"
    iteration = load_checkpoint(ckpt)[0].iteration
    assert 2 <= iteration < 12 and not (tmp_path / "killed.nc").exists()
    ok(*argv, "--out", tmp_path / "resumed.nc")
    ok(*argv[:-2], "--out", tmp_path / "fresh.nc")  # the same run without a checkpoint
    resumed, fresh = (xr.open_datatree(tmp_path / f"{n}.nc") for n in ("resumed", "fresh"))
    for name in ("weights", "means", "covariances"):
        np.testing.assert_array_equal(resumed["mixture"][name].values, fresh["mixture"][name].values)
    np.testing.assert_array_equal(resumed["posterior"]["W"].values, fresh["posterior"]["W"].values)
    np.testing.assert_array_equal(resumed["mcem"]["relative_change"].values, fresh["mcem"]["relative_change"].values)


def test_ctrl_c_during_shutdown_exits_130_quietly(tmp_path):
    # the console script's run(): once the command has finished, a SIGINT (here sent by an atexit hook, as a
    # Ctrl-C landing while JAX's atexit hooks run) exits 130 without a traceback, and the output is complete
    import subprocess
    import sys

    out = tmp_path / "w.nc"
    code = (
        "import atexit, os, signal, sys\n"
        "from psirl.cli import run\n"
        "status = run(['world', '--grid-size', '4', '--n-objects', '2', '--out', sys.argv[1]])\n"
        "atexit.register(lambda: os.kill(os.getpid(), signal.SIGINT))\n"
        "sys.exit(status)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130, proc.stderr
    assert "Traceback" not in proc.stderr
    from psirl.io import load_world

    assert load_world(out).mdp.n_states == 16
