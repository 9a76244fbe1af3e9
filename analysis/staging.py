"""An experiment's output folder: built aside, swapped in whole, never left half-written.

- :func:`with_staged_output`: the decorator of an experiment's ``run(config, out, ...)``: ``run`` writes
  into a staging folder (:func:`staged_output`) that replaces the outputs of ``out`` only when ``run`` returns,
  with SIGINT and SIGTERM held back while the files are swapped in.
- :func:`prepare_output`: empty an output folder of a previous run's outputs (:data:`OUTPUT_FILES`,
  :data:`OUTPUT_FOLDERS`).
- :func:`save_figure`, :func:`write_json`: atomic writes of a figure and of a JSON file.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from psirl.analysis.tasks import TASKS_FOLDER, finished_tasks, task_commits
from psirl.files import pid_alive, source_commit

#: What an experiment writes into its output folder (and so removes from it before a new run).
OUTPUT_FILES = ("report.json", "report.md", "report.html", "summary.json")
OUTPUT_FOLDERS = {"fits": "*.nc", "worlds": "*.nc", "demos": "*.nc", "figures": "*.png"}
#: The report's files: swapped in last, so that a report never describes files that are not there yet.
REPORT_FILES = ("report.json", "report.md", "report.html")

#: A staging (``partial``) or trash (``old``) folder beside output folder NAME, of process PID.
_STAGING = re.compile(r"^\.(?P<name>.+)\.(?P<kind>partial|old)-(?P<pid>\d+)$")


def save_figure(fig, path) -> None:
    """Write a matplotlib figure as PNG atomically (a crash never leaves a truncated figure)."""
    from psirl.files import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))


def write_json(path, payload) -> None:
    """Write JSON atomically; NaN becomes null (JSON has no NaN)."""
    from psirl.files import atomic_write
    from psirl.jsonsafe import jsonsafe

    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(jsonsafe(payload), indent=1, allow_nan=False)))


def prepare_output(out) -> Path:
    """Create ``out`` and remove a previous run's outputs from it (the report, ``summary.json`` and the
    netCDF / PNG files of ``fits/``, ``worlds/``, ``figures/``); nothing else in ``out`` is touched.
    Experiments run inside :func:`staged_output`, so ``out`` here is their fresh staging folder and the
    previous results stay in place until the new ones are complete."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for path in _output_paths(out):
        path.unlink()
    return out


def _output_paths(out: Path) -> list[Path]:
    """The files of ``out`` that are an experiment's outputs (:data:`OUTPUT_FILES`, :data:`OUTPUT_FOLDERS`)."""
    found = [out / name for name in OUTPUT_FILES if (out / name).is_file()]
    for folder, pattern in OUTPUT_FOLDERS.items():
        found += sorted(p for p in (out / folder).glob(pattern) if p.is_file())
    return found


def _staging_folders(out: Path) -> list[tuple[Path, str, int]]:
    """``(folder, kind, pid)`` of the staging / trash folders beside ``out``, newest first."""
    if not out.parent.is_dir():
        return []
    found = []
    for entry in out.parent.iterdir():
        match = _STAGING.match(entry.name)
        if match and match["name"] == out.name and entry.is_dir():
            found.append((entry, match["kind"], int(match["pid"])))
    return sorted(found, key=lambda f: f[0].stat().st_mtime, reverse=True)


def _adopt_or_clear_staging(out: Path, stage: Path, *, resume: bool) -> None:
    """Remove the staging / trash folders of ``out`` left by runs that no longer run (or by an earlier run in
    this process); with ``resume``, first rename the newest interrupted staging folder with finished tasks to
    ``stage`` (this run's)."""
    folders = _staging_folders(out)
    mine = os.getpid()
    if resume:
        live = [
            (f, pid)
            for f, kind, pid in folders
            if kind == "partial" and pid != mine and pid_alive(pid) and finished_tasks(f)
        ]
        if live:
            raise ValueError(f"cannot resume {out}: process {live[0][1]} is running it now ({live[0][0]})")
        interrupted = [f for f, kind, pid in folders if kind == "partial" and finished_tasks(f)]
        if interrupted:
            if interrupted[0] != stage:
                if stage.exists():
                    shutil.rmtree(stage)
                os.replace(interrupted[0], stage)
            folders = [f for f in folders if f[0] not in (interrupted[0], stage)]
    for folder, kind, pid in folders:
        if pid != mine and pid_alive(pid):
            continue
        if not resume and kind == "partial" and finished_tasks(folder):
            print(
                f"note: discarding the {finished_tasks(folder)} finished tasks of an interrupted run of {out} "
                "(--resume reuses them)",
                file=sys.stderr,
            )
        shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def staged_output(out, *, resume: bool = False):
    """Build an experiment's outputs in a staging folder beside ``out``; swap them into ``out`` only when the
    body completes.

    Yields the staging folder (``.OUT.partial-PID`` in ``out``'s parent). On success, the previous run's
    outputs in ``out`` (:func:`_output_paths`) are moved aside and the new ones moved in, with SIGINT and
    SIGTERM held back for those few renames, then the old ones are deleted; files of ``out`` that are not
    outputs are kept, and the run's finished tasks (``tasks/``, :mod:`psirl.analysis.tasks`) are removed. On
    any error or Ctrl-C in the body ``out`` is exactly as before; the staging folder is removed, unless it
    holds finished tasks: then it stays for ``resume=True`` (``--resume``), which adopts the newest such folder
    of a run that no longer runs.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output folder {out} is a file")
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    out.parent.mkdir(parents=True, exist_ok=True)
    _adopt_or_clear_staging(out, stage, resume=resume)
    stage.mkdir(parents=True, exist_ok=True)
    try:
        yield stage
    except BaseException:
        kept = finished_tasks(stage)
        if kept:
            message = f"note: {kept} finished tasks kept in {stage}; run again with --resume to reuse them"
            print(message, file=sys.stderr)
        else:
            shutil.rmtree(stage, ignore_errors=True)
        raise
    shutil.rmtree(stage / TASKS_FOLDER, ignore_errors=True)
    trash = out.parent / f".{out.name}.old-{os.getpid()}"
    with _signals_held():
        out.mkdir(parents=True, exist_ok=True)
        for path in _output_paths(out):
            target = trash / path.relative_to(out)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
        new = [p for p in sorted(stage.rglob("*")) if p.is_file()]
        new.sort(key=lambda p: p.name in REPORT_FILES)  # the report last
        for path in new:
            target = out / path.relative_to(stage)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
    shutil.rmtree(stage, ignore_errors=True)
    shutil.rmtree(trash, ignore_errors=True)


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT / SIGTERM back (delivered on exit) when on the main thread; else do nothing."""
    held = {signal.SIGINT, signal.SIGTERM}
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, held)


def with_staged_output(run):
    """Decorator of an experiment's ``run(config, out, ...)``: ``run`` writes into a :func:`staged_output`
    folder, swapped into ``out`` when ``run`` returns (an interrupted re-run leaves the previous results
    intact). The decorated ``run`` takes ``resume=True`` to carry on an interrupted run's finished tasks."""

    @functools.wraps(run)
    def staged_run(config, out, *args, resume: bool = False, **kwargs):
        with staged_output(out, resume=resume) as stage:
            t0, reused = time.perf_counter(), task_commits(stage)
            result = run(config, stage, *args, **kwargs)
            add_provenance(stage, wall_time=time.perf_counter() - t0, reused=reused)
            return result

    return staged_run


def machine() -> str:
    """This machine in words: CPU cores, memory, JAX's backend and devices."""
    import jax

    from psirl.memory import total_bytes

    total = total_bytes()
    memory = f", {total / 2**30:.0f} GiB memory" if total else ""
    devices = jax.devices()
    return f"{os.cpu_count()} CPU cores{memory}, JAX {jax.default_backend()} ({len(devices)} {devices[0].device_kind})"


def read_provenance(report) -> dict:
    """The ``| key | value |`` rows of a report's Provenance section (:func:`add_provenance`: command, psirl,
    machine, wall time)."""
    rows, inside = {}, False
    for line in Path(report).read_text().splitlines():
        if line.startswith("## "):
            inside = line.strip() == "## Provenance"
        elif inside and line.startswith("| ") and not line.startswith("|  |"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) == 2:
                rows[cells[0]] = cells[1]
    return rows


def portable_argument(arg: str, cwd: Path | None = None) -> str:
    """``arg`` with every absolute path inside ``cwd`` (default: the working directory) written relative to it
    (also in ``--opt=PATH`` and comma-separated lists), so that a committed report names no path of the machine
    that made it."""
    base = Path.cwd() if cwd is None else Path(cwd)

    def one(text: str) -> str:
        path = Path(text)
        if not path.is_absolute():
            return text
        try:
            return str(path.relative_to(base)) or "."
        except ValueError:
            return text

    head, eq, tail = arg.partition("=") if arg.startswith("--") else ("", "", arg)
    return head + eq + ",".join(one(part) for part in tail.split(","))


def provenance_blocks(wall: str, reused_commits: dict[str, int] | None = None) -> list[dict]:
    """The report blocks of a "Provenance" section: this command line, the psirl version and commit, the
    machine, ``wall`` (the wall time, in words) and, for a resumed run, the commits that wrote the finished
    tasks it reused (``{commit: count}``)."""
    from psirl.files import psirl_version

    program = "psirl" if Path(sys.argv[0]).name == "psirl" else Path(sys.argv[0]).name
    command = " ".join([program, *(portable_argument(a) for a in sys.argv[1:])])
    rows = [
        ["command", f"`{command}`"],
        ["psirl", f"{psirl_version()}, commit {source_commit()}"],
        ["machine", machine()],
        ["wall time", wall],
    ]
    if reused_commits:
        rows.append(["reused tasks made by", "; ".join(f"{c} ({n})" for c, n in reused_commits.items())])
    return [
        {"type": "heading", "text": "Provenance", "level": 2},
        {"type": "table", "caption": "How this report was made", "columns": ["", ""], "rows": rows},
    ]


def add_provenance(folder, *, wall_time: float, reused: dict[str, int] | None = None) -> None:
    """Add a "Provenance" section (:func:`provenance_blocks`) to the report in ``folder`` (if it has one) and
    render it again. ``reused`` (:func:`psirl.analysis.tasks.task_commits`: ``{commit: count}``) are the finished
    tasks a resumed run reused: the wall time says how many, and a row which code made them."""
    from psirl.report import MANIFEST, load_manifest, save_manifest, write_report

    folder = Path(folder)
    if not (folder / MANIFEST).is_file():
        return
    manifest = load_manifest(folder)
    n_reused = sum((reused or {}).values())
    wall = f"{wall_time:.0f} s" + (f" (resumed: {n_reused} finished tasks reused)" if n_reused else "")
    blocks = [*manifest["blocks"], *provenance_blocks(wall, reused)]
    save_manifest(folder, manifest.get("title", "psirl report"), blocks)
    write_report(folder)
