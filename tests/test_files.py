"""Tests for psirl.files: atomic writes, stale temporary files of killed writers, run fingerprints."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from psirl import files


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_fingerprint_parts_are_sha256_of_the_content():
    a = files.fingerprint(x=np.arange(3), key=jax.random.key(1), text={"b": 1, "a": 2})
    assert all(len(v) == 64 for v in a.values())
    assert a == files.fingerprint(x=np.arange(3), key=jax.random.key(1), text={"a": 2, "b": 1})
    assert files.fingerprint(x=np.arange(3.0))["x"] != a["x"]  # dtype is part of the content
    assert files.fingerprint(key=jax.random.key(2))["key"] != a["key"]


# ------------------------------------------------------------------------------------- temporary files


def test_stale_temporary_of_a_killed_writer_is_removed_on_the_next_write(tmp_path):
    target = tmp_path / "x.nc"
    stale = tmp_path / f".x.nc.{_dead_pid()}.abc123.tmp"
    live = tmp_path / f".x.nc.{os.getppid()}.def456.tmp"  # a running process: maybe writing right now
    other = tmp_path / f".y.nc.{_dead_pid()}.abc123.tmp"  # another target's
    for p in (stale, live, other):
        p.write_bytes(b"partial")
    files.atomic_write(target, lambda tmp: open(tmp, "w").write("done"))
    assert target.read_text() == "done"
    assert not stale.exists() and live.exists() and other.exists()


def test_kill_9_during_a_write_leaves_a_temporary_that_the_next_write_removes(tmp_path):
    target = tmp_path / "x.nc"
    script = (
        "import os, signal\n"
        "from psirl.files import atomic_write\n"
        "def write(tmp):\n"
        "    open(tmp, 'w').write('half')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        f"atomic_write({str(target)!r}, write)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], check=False)
    assert proc.returncode == -9
    assert not target.exists() and len(list(tmp_path.glob(".x.nc.*.tmp"))) == 1
    files.atomic_write(target, lambda tmp: open(tmp, "w").write("done"))
    assert target.read_text() == "done" and list(tmp_path.iterdir()) == [target]


def test_write_errors_name_the_target_not_the_temporary(tmp_path):
    target = tmp_path / "x.nc"

    def write(tmp):
        raise ValueError(f"cannot serialise into {tmp}")

    with pytest.raises(ValueError) as err:
        files.atomic_write(target, write)
    assert str(target) in str(err.value) and ".tmp" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_write_onto_a_directory_is_refused(tmp_path):
    with pytest.raises(IsADirectoryError, match=f"cannot write {tmp_path}: it is a directory"):
        files.atomic_write(tmp_path, lambda tmp: None)


def test_interrupted_write_leaves_no_file_and_no_temporary(tmp_path):
    target = tmp_path / "x.nc"

    def write(tmp):
        open(tmp, "w").write("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(target, write)
    assert list(tmp_path.iterdir()) == []
