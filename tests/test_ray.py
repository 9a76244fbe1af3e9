"""The Ray executor against a real cluster: a local head started with ``ray start --head`` on a free port, a
recovery experiment's trials run through ``psirl experiment recovery --executor ray --address``, in Ray's
worker processes, with the same numbers as in-process. Needs the ``ray`` extra (CI installs it)."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="the 'ray' extra is not installed (pip install -e '.[ray]')")

RAY = Path(sys.executable).with_name("ray")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _psirl(*args, env=None, timeout=600):
    code = "import sys; from psirl.cli import run; sys.exit(run(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    ray = str(RAY) if RAY.exists() else shutil.which("ray")
    if ray is None:
        pytest.fail("the ray extra is installed but its 'ray' command is not on PATH")
    port = _free_port()
    temp = tmp_path_factory.mktemp("ray")
    # Ray >= 2.61 authenticates every cluster by a token: this cluster's own, shared by the head and the driver
    env = {
        **os.environ,
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN": secrets.token_hex(32),
    }
    start = [ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2"]
    start += ["--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"]
    proc = subprocess.run(start, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([ray, "stop", "--force"], capture_output=True, text=True, env=env, timeout=300)


def test_recovery_trials_run_on_ray_workers_with_the_same_numbers(head, tmp_path):
    address, env = head
    common = ["experiment", "recovery", "--trials", "2", "--methods", "maxent,sirl", "--quiet"]
    local = _psirl(*common, "--out", str(tmp_path / "local"), env=env)
    assert local.returncode == 0, local.stderr
    remote = _psirl(*common, "--executor", "ray", "--address", address, "--out", str(tmp_path / "ray"), env=env)
    assert remote.returncode == 0, remote.stderr
    a = json.loads((tmp_path / "local" / "summary.json").read_text())
    b = json.loads((tmp_path / "ray" / "summary.json").read_text())
    keys = ("trial", "method", "evd_mean", "evd_sum", "reward_correlation")
    assert [tuple(r[k] for k in keys) for r in a["rows"]] == [tuple(r[k] for k in keys) for r in b["rows"]]
    execution = b["execution"]
    assert execution["executor"] == "ray" and a["execution"]["executor"] == "inprocess"
    pids = {t["pid"] for t in execution["trials"]}
    assert execution["driver_pid"] not in pids  # the trials ran in Ray's worker processes, not the driver
    assert {t["pid"] for t in a["execution"]["trials"]} == {a["execution"]["driver_pid"]}
