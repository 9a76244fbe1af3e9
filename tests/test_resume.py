"""Resumable experiments (psirl.analysis.tasks): an interrupted run carried on with ``resume=True`` gives the
summary of an uninterrupted run, on every executor; a resume under another config is refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from psirl.analysis import recovery
from psirl.analysis.executor import InProcess, ProcessPool
from psirl.analysis.methods import Budget, Setting
from psirl.analysis.staging import read_provenance, source_commit
from psirl.analysis.tasks import NOT_RECORDED, ResumeError, TaskStore, config_differences, task_commits
from psirl.irl.mcem import SIRLConfig

CONFIG = recovery.RecoveryConfig(
    setting=Setting(grid_size=5, n_objects=6, n_demos=6, demo_length=4),
    budget=Budget(long_epochs=30, sirl=SIRLConfig(max_iterations=2, n_max=40), evd_draws=50),
    methods=("maxent", "sirl", "deepmaxent"),
    n_trials=2,
)
N_TASKS = CONFIG.n_trials * len(CONFIG.methods)


def _comparable(value):
    """A summary without what differs between runs: timings and where the work ran."""
    if isinstance(value, dict):
        return {k: _comparable(v) for k, v in value.items() if "time" not in k and k != "execution"}
    if isinstance(value, list):
        return [_comparable(v) for v in value]
    return value


def _summary(out: Path) -> dict:
    return _comparable(json.loads((out / "summary.json").read_text()))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    recovery.run(CONFIG, out)
    return _summary(out)


def _staging(out: Path) -> list[Path]:
    return sorted(out.parent.glob(f".{out.name}.partial-*"))


def _interrupt_after(monkeypatch, out: Path, n_fits: int) -> None:
    """Run CONFIG into ``out`` and press Ctrl-C (KeyboardInterrupt) when the (n_fits + 1)-th fit starts."""
    real, calls = recovery.fit_method, []

    def fit_then_interrupt(*args, **kwargs):
        if len(calls) == n_fits:
            raise KeyboardInterrupt
        calls.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(recovery, "fit_method", fit_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        recovery.run(CONFIG, out)
    monkeypatch.setattr(recovery, "fit_method", real)
    assert not out.exists()  # nothing swapped in
    (stage,) = _staging(out)
    assert TaskStore.open(stage, experiment="recovery", config=CONFIG).finished() == n_fits


def test_kill_9_then_resume_gives_the_uninterrupted_summary(tmp_path, uninterrupted, monkeypatch):
    out = tmp_path / "run"
    script = (
        "import sys; from tests.test_resume import CONFIG; from psirl.analysis import recovery; "
        f"recovery.run(CONFIG, {str(out)!r})"
    )
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            tasks = [p for s in _staging(out) for p in (s / "tasks").glob("trial*.json")]
            if len(tasks) >= 2:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read().decode()
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    (stage,) = _staging(out)
    kept = TaskStore.open(stage, experiment="recovery", config=CONFIG).finished()
    assert 2 <= kept < N_TASKS
    fits = []
    real = recovery.fit_method
    monkeypatch.setattr(recovery, "fit_method", lambda *a, **k: fits.append(a[0]) or real(*a, **k))
    recovery.run(CONFIG, out, resume=True)
    assert len(fits) == N_TASKS - kept  # only the unfinished tasks ran
    assert _summary(out) == uninterrupted
    assert not _staging(out) and not (out / "tasks").exists()


@pytest.mark.parametrize("executor", ["inprocess", "process"])
def test_every_executor_resumes(tmp_path, uninterrupted, monkeypatch, executor):
    out = tmp_path / "run"
    _interrupt_after(monkeypatch, out, 2)
    recovery.run(CONFIG, out, resume=True, executor=InProcess() if executor == "inprocess" else ProcessPool(2))
    assert _summary(out) == uninterrupted
    assert "(resumed: 2 finished tasks reused)" in (out / "report.md").read_text()
    # the provenance names the code that made the reused tasks (this checkout's commit, both of them)
    assert read_provenance(out / "report.md")["reused tasks made by"] == f"{source_commit()} (2)"


def test_ray_resumes(tmp_path, uninterrupted, monkeypatch):
    ray = pytest.importorskip("ray", reason="the 'ray' extra is not installed (pip install -e '.[ray]')")
    from psirl.analysis.executor import RayExecutor

    out = tmp_path / "run"
    _interrupt_after(monkeypatch, out, 3)
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        recovery.run(CONFIG, out, resume=True, executor=RayExecutor())
    finally:
        ray.shutdown()
    assert _summary(out) == uninterrupted
    assert "(resumed: 3 finished tasks reused)" in (out / "report.md").read_text()


def test_resume_under_another_config_is_refused_and_keeps_the_tasks(tmp_path, monkeypatch):
    out = tmp_path / "run"
    _interrupt_after(monkeypatch, out, 1)
    other = recovery.RecoveryConfig(**{**CONFIG.__dict__, "seed": 1})
    with pytest.raises(ResumeError, match=r"seed: 0 -> 1"):
        recovery.run(other, out, resume=True)
    (stage,) = _staging(out)  # the refused resume left the interrupted run's tasks as they were
    assert TaskStore.open(stage, experiment="recovery", config=CONFIG).finished() == 1


def test_a_run_without_resume_starts_afresh(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    _interrupt_after(monkeypatch, out, 1)
    fits = []
    real = recovery.fit_method
    monkeypatch.setattr(recovery, "fit_method", lambda *a, **k: fits.append(a[0]) or real(*a, **k))
    recovery.run(CONFIG, out)
    assert len(fits) == N_TASKS and not _staging(out)
    assert "discarding the 1 finished tasks" in capsys.readouterr().err


def test_a_task_of_another_run_is_refused(tmp_path):
    store = TaskStore.open(tmp_path, experiment="recovery", config=CONFIG)
    store.save("trial0-maxent", {"row": {"evd_mean": 1.5, "nan": float("nan")}})
    assert store.load("trial0-maxent")["row"]["evd_mean"] == 1.5
    record = json.loads((tmp_path / "tasks" / "trial0-maxent.json").read_text())
    record["fingerprint"] = "0" * 64
    (tmp_path / "tasks" / "trial0-maxent.json").write_text(json.dumps(record))
    with pytest.raises(ResumeError, match="another config"):
        store.load("trial0-maxent")
    with pytest.raises(ValueError, match="task key"):
        store.load("../escape")


def test_config_differences_name_nested_fields():
    old = {"seed": 0, "budget": {"sirl": {"n_max": 40}, "x": float("nan")}}
    new = {"seed": 0, "budget": {"sirl": {"n_max": 80}, "x": float("nan")}, "extra": 1}
    assert config_differences(old, new) == ["budget.sirl.n_max: 40 -> 80", "extra: '(absent)' -> 1"]


def test_task_files_record_their_commit_and_older_ones_are_counted_as_not_recorded(tmp_path):
    store = TaskStore.open(tmp_path, experiment="recovery", config=CONFIG)
    store.save("trial0-maxent", {"row": {"evd": 1.0}})
    store.save("trial1-maxent", {"row": {"evd": 2.0}})
    assert json.loads((tmp_path / "tasks" / "trial0-maxent.json").read_text())["commit"] == source_commit()
    old = tmp_path / "tasks" / "trial1-maxent.json"
    record = json.loads(old.read_text())
    del record["commit"]  # as written before task files recorded their commit
    old.write_text(json.dumps(record))
    assert task_commits(tmp_path) == {source_commit(): 1, NOT_RECORDED: 1}
    assert store.load("trial1-maxent")["row"] == {"evd": 2.0}  # the commit is provenance, not a resume check
    assert task_commits(tmp_path / "nothing") == {}
