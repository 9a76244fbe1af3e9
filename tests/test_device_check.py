"""The GPU check (psirl.analysis.device_check): its CPU mode runs and writes every figure; on a GPU (tests
marked ``gpu``, skipped without one) the full check runs and the planning core agrees with float64."""

from __future__ import annotations

import json

import jax
import pytest

from psirl.analysis import device_check


def test_quick_check_on_cpu_writes_every_part(tmp_path, capsys):
    out = tmp_path / "device.json"
    assert device_check.main(["--out", str(out), "--allow-cpu", "--quick", "--quiet"]) == 0
    report = json.loads(out.read_text())
    assert report["ok"] is True and report["quick"] is True
    assert report["device"]["backend"] == jax.default_backend()
    planning = report["planning"]["10x10"]
    for name in ("value_iteration", "soft_value_iteration", "occupancy"):
        assert planning[name]["max_rel_error"] <= device_check.PLANNING_REL_TOL
    assert planning["agree"] is True
    assert report["fits"]["sirl/10x10"]["finite"] and report["fits"]["sirl/10x10"]["iterations"] >= 1
    assert report["fits"]["birl_svi/10x10"]["finite"]
    row = report["first_stage"]["10x10/5"]
    assert row["updates_s"] > 0 and row["block"] * row["workers"] > 0
    assert "ok on" in capsys.readouterr().out


def test_refuses_the_cpu_unless_allowed(tmp_path, capsys):
    if jax.default_backend() != "cpu":
        pytest.skip("a GPU is present")
    out = tmp_path / "device.json"
    assert device_check.main(["--out", str(out), "--quick"]) == 2
    assert "no GPU found" in capsys.readouterr().err
    assert not out.exists()


def test_a_failing_part_is_recorded_and_fails_the_check(monkeypatch, tmp_path):
    def broken(n, horizon=8):
        raise RuntimeError("planning broke")

    monkeypatch.setattr(device_check, "check_planning", broken)
    report, ok = device_check.run_check(quick=True, progress=False)
    assert not ok and "planning broke" in report["planning"]["10x10"]["error"]
    assert report["fits"]["sirl/10x10"]["finite"]  # the other parts still ran


@pytest.mark.gpu
def test_full_check_on_the_gpu(tmp_path):
    out = tmp_path / "device.json"
    assert device_check.main(["--out", str(out), "--quiet"]) == 0
    report = json.loads(out.read_text())
    assert report["device"]["backend"] == "gpu" and report["seconds"] < 8 * 60
    assert all(row["agree"] for row in report["planning"].values())
