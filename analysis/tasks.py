"""Resumable experiments: every finished task of a run is kept, so an interrupted run loses nothing.

A run's staging folder (:func:`psirl.analysis.staging.staged_output`) holds a ``tasks/`` folder. Its
``run.json`` names the experiment, its config and the psirl version; each finished task (one trial x method x
grid point) is one ``KEY.json`` (its row and small arrays) beside its result trees ``KEY.NAME.nc``, written
atomically as the task finishes, the JSON last, so a task file that exists is complete. Each task file carries
the run's fingerprint (a digest of the config), its key and the psirl version.

``--resume`` (:func:`psirl.analysis.staging.staged_output` with ``resume=True``) adopts the staging folder of
an interrupted run of the same output folder, and :class:`TaskStore` hands back every finished task whose
fingerprint matches; the run computes only the rest. A run under another config or psirl version is refused,
naming what differs. Tasks carry their own seeds (:func:`psirl.analysis.methods.trial_key`), so a resumed run
gives the same results as an uninterrupted one.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
import re
from pathlib import Path
from typing import Any

import xarray as xr

from psirl.files import ENGINE, atomic_write, digest, psirl_version, source_commit
from psirl.jsonsafe import jsonsafe

__all__ = [
    "TASKS_FOLDER",
    "ResumeError",
    "TaskStore",
    "config_differences",
    "run_task",
    "finished_tasks",
    "task_commits",
    "NOT_RECORDED",
]

#: The folder of finished tasks inside a run's staging folder.
TASKS_FOLDER = "tasks"

_KEY = re.compile(r"^[A-Za-z0-9_.=-]+$")


#: What :func:`task_commits` says of a task file written before task files recorded their commit.
NOT_RECORDED = "not recorded"


@functools.cache
def _commit() -> str:
    """The commit of the code this process runs (read once: a process keeps the code it imported)."""
    return source_commit()


class ResumeError(ValueError):
    """A finished task (or a run's record) was written under another config or psirl version."""


def _plain(value: Any) -> Any:
    """``value`` as JSON data that keeps NaN and infinities (task files are psirl's own; Python reads them)."""
    return jsonsafe(value, nonfinite_as_none=False)


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): value}


def config_differences(old: dict, new: dict) -> list[str]:
    """``"field: old -> new"`` for every (nested, dotted) field where two config dicts differ."""
    a, b = _flat(_plain(old)), _flat(_plain(new))

    def same(x, y) -> bool:
        both_nan = isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)
        return x == y or both_nan

    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k, '(absent)')!r} -> {b.get(k, '(absent)')!r}" for k in keys if not same(a.get(k), b.get(k))]


@dataclasses.dataclass(frozen=True)
class TaskStore:
    """The finished tasks of one run, in ``folder`` (``STAGING/tasks``).

    Open it with :meth:`open`; a task function checks :meth:`load` before it computes and calls :meth:`save`
    when it has finished. It is plain data (a folder and strings), so it travels to process-pool and Ray
    workers, which write their tasks themselves.
    """

    folder: Path
    experiment: str
    fingerprint: str
    version: str

    @classmethod
    def open(cls, stage, *, experiment: str, config) -> TaskStore:
        """The store of the run staged in ``stage``, for ``config`` (a dataclass or dict).

        A new run writes ``run.json``; a resumed one (``run.json`` already there) must have been written by the
        same experiment, config and psirl version, else :class:`ResumeError` names what differs.
        """
        folder = Path(stage) / TASKS_FOLDER
        folder.mkdir(parents=True, exist_ok=True)
        config = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
        record = {"experiment": experiment, "config": _plain(config), "psirl_version": psirl_version()}
        store = cls(folder, experiment, digest(json.dumps(record["config"], sort_keys=True)), psirl_version())
        run = folder / "run.json"
        if run.exists():
            old = json.loads(run.read_text())
            problems = []
            if old.get("experiment") != experiment:
                problems.append(f"experiment: {old.get('experiment')!r} -> {experiment!r}")
            problems += config_differences(old.get("config", {}), record["config"])
            if old.get("psirl_version") != record["psirl_version"]:
                problems.append(f"psirl version: {old.get('psirl_version')} -> {record['psirl_version']}")
            if problems:
                raise ResumeError(
                    f"cannot resume: the interrupted run in {Path(stage)} was written under another config ("
                    + "; ".join(problems)
                    + "); run without --resume to start afresh"
                )
        else:
            atomic_write(run, lambda tmp: Path(tmp).write_text(json.dumps(record, indent=1, sort_keys=True)))
        return store

    def _path(self, key: str) -> Path:
        if not _KEY.match(key):
            raise ValueError(f"task key {key!r} must be letters, digits and ._=-")
        return self.folder / f"{key}.json"

    def load(self, key: str) -> dict | None:
        """The saved payload of task ``key`` (``None`` when it has not finished), with its trees under
        ``"trees"``. Raises :class:`ResumeError` if the task was written under another config or version."""
        path = self._path(key)
        if not path.exists():
            return None
        saved = json.loads(path.read_text())
        stamp = (saved.get("fingerprint"), saved.get("task"), saved.get("psirl_version"))
        if stamp != (self.fingerprint, key, self.version):
            raise ResumeError(
                f"cannot resume: task {path} was written under another config or psirl version "
                f"(fingerprint {stamp[0]}, version {stamp[2]}; this run: {self.fingerprint}, {self.version})"
            )
        trees = {}
        for name in saved.get("trees", []):
            with xr.open_datatree(self.folder / f"{key}.{name}.nc", engine=ENGINE) as tree:
                trees[name] = tree.load()
        return {**saved["payload"], "trees": trees}

    def save(self, key: str, payload: dict, *, trees: dict | None = None) -> None:
        """Keep task ``key``'s ``payload`` (JSON data: numbers, strings, lists, arrays) and its result
        ``trees`` (``{name: DataTree}``). The trees are written first and the JSON last, each atomically."""
        path = self._path(key)
        trees = trees or {}
        for name, tree in trees.items():
            atomic_write(self.folder / f"{key}.{name}.nc", lambda tmp, tree=tree: tree.to_netcdf(tmp, engine=ENGINE))
        record = {
            "fingerprint": self.fingerprint,
            "task": key,
            "psirl_version": self.version,
            "commit": _commit(),  # provenance only: a resumed run may carry on under a later commit
            "trees": sorted(trees),
            "payload": _plain(payload),
        }
        atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(record, allow_nan=True)))

    def run(self, key: str, compute) -> dict:
        """Task ``key``'s payload: the saved one if the task has finished, else ``compute() -> (payload,
        trees)``, saved first. Either way the payload comes back through its file (JSON lists for arrays,
        the trees read back), so a resumed run and an uninterrupted one continue from the same data."""
        saved = self.load(key)
        if saved is None:
            payload, trees = compute()
            self.save(key, payload, trees=trees)
            saved = self.load(key)
        return saved

    def finished(self) -> int:
        """How many tasks of this run have finished."""
        return finished_tasks(self.folder.parent)


def run_task(store: TaskStore | None, key: str, compute) -> dict:
    """:meth:`TaskStore.run` of ``store``; without a store, ``compute()``'s payload with its trees."""
    if store is not None:
        return store.run(key, compute)
    payload, trees = compute()
    return {**payload, "trees": trees}


def _task_files(stage) -> list[Path]:
    """The finished tasks' files in the staging folder ``stage`` (none without a ``tasks/`` folder)."""
    tasks = Path(stage) / TASKS_FOLDER
    return [p for p in tasks.glob("*.json") if p.name != "run.json"] if tasks.is_dir() else []


def finished_tasks(stage) -> int:
    """How many finished tasks the staging folder ``stage`` holds (0 without a ``tasks/`` folder)."""
    return len(_task_files(stage))


def task_commits(stage) -> dict[str, int]:
    """``{commit: number of finished tasks}`` of the staging folder ``stage``: the commits that wrote its task
    files (:data:`NOT_RECORDED` for files from before they recorded it), so that the provenance of a resumed
    run names the code of the tasks it reused."""
    commits = (json.loads(p.read_text()).get("commit", NOT_RECORDED) for p in _task_files(stage))
    return dict(collections.Counter(commits).most_common())
