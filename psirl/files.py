"""File utilities every psirl file writer shares: atomic writes, stale temporaries, a run lock, digests.

Writes are atomic (:func:`atomic_write`: a temporary file in the same folder, then ``os.replace``), so an
interrupted write never leaves a file that looks complete; the temporary file of a writer killed outright
(``kill -9``) is removed by the next write of the same target (:func:`remove_stale_temporaries`).
:func:`file_lock` keeps two runs off one file; :func:`fingerprint` digests what determines a run so that a
resumed run can be matched to the one that wrote its state. :func:`open_dataset` reads a netCDF file whole
with errors that name the file.

This module imports no other psirl module.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import xarray as xr

__all__ = [
    "ENGINE",
    "psirl_version",
    "source_commit",
    "temporary_pattern",
    "pid_alive",
    "remove_stale_temporaries",
    "atomic_write",
    "open_dataset",
    "file_lock",
    "digest",
    "fingerprint",
]

#: The netCDF engine of every psirl file.
ENGINE = "h5netcdf"


def psirl_version() -> str:
    """The installed psirl version (``"0+unknown"`` in a source tree without installation)."""
    try:
        return version("psirl")
    except PackageNotFoundError:  # running from a source tree without installation
        return "0+unknown"


def source_commit() -> str:
    """The git commit of the psirl source tree that runs (``+ local changes`` when it has uncommitted edits), or
    ``"unknown"`` outside a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[1]  # the checkout holding psirl/
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + (" + local changes" if dirty else "")


def temporary_pattern(name: str) -> re.Pattern:
    """Temporary files of target ``name``: ``.NAME.PID.RANDOM.tmp`` (see :func:`atomic_write`)."""
    return re.compile(rf"^\.{re.escape(name)}\.(\d+)\.[^.]+\.tmp$")


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (this process counts; so does another user's live process)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temporaries(path) -> list[Path]:
    """Remove temporary files left beside ``path`` by writers that no longer run (e.g. killed by ``kill -9``).

    A temporary file is ``.NAME.PID.RANDOM.tmp`` beside ``NAME``; it is stale when process ``PID`` is gone. A
    live writer's temporary file (another process writing the same target right now) is left alone.

    Returns
    -------
    list of Path
        The files removed.
    """
    path = Path(path)
    pattern = temporary_pattern(path.name)
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = pattern.match(entry.name)
        if match and not pid_alive(int(match.group(1))):
            try:
                entry.unlink()
                removed.append(entry)
            except OSError:  # removed meanwhile by another writer: fine
                pass
    return removed


def atomic_write(path, write) -> Path:
    """Call ``write(tmp_path)`` then move the temporary file onto ``path`` (same folder, atomic).

    Stale temporary files of the same target (from writers killed outright) are removed first. Errors name
    ``path``, never the hidden temporary file.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {path}: it is a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except Exception as err:
        _remove(tmp)
        text = str(err)
        if tmp in text or Path(tmp).name in text:
            message = text.replace(tmp, str(path)).replace(Path(tmp).name, path.name)
            try:
                renamed = type(err)(f"cannot write {path}: {message}")
            except Exception:
                renamed = OSError(f"cannot write {path}: {message}")
            raise renamed from None
        raise
    except BaseException:  # KeyboardInterrupt, SystemExit: no partial file is left, and nothing to rename
        _remove(tmp)
        raise
    return path


def _remove(tmp: str) -> None:
    if os.path.exists(tmp):
        os.remove(tmp)


def open_dataset(path, kind: str) -> xr.Dataset:
    """Read netCDF file ``path`` whole into memory; ``kind`` (``"world"``, ``"demos"``, ...) names it in errors.

    Raises
    ------
    FileNotFoundError, IsADirectoryError
        If ``path`` is missing or a folder.
    ValueError
        If it is not a readable netCDF file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{kind} file not found: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"{kind} file {path} is a directory, not a netCDF file")
    try:
        with xr.open_dataset(path, engine=ENGINE) as ds:
            return ds.load()
    except Exception as err:  # h5py/xarray raise many types for corrupt files
        raise ValueError(f"cannot read {kind} file {path}: not a valid netCDF file ({err})") from err


@contextlib.contextmanager
def file_lock(path, *, kind: str = "file", holder: str = "process"):
    """Hold an exclusive lock on ``path`` for the duration of a run (``None``: no lock).

    The lock is ``flock`` on a hidden ``.NAME.lock`` beside ``path`` (released by the system if the process
    dies, so ``kill -9`` leaves no stale lock; the lock file is removed on release). ``kind`` and ``holder``
    name the file and its user in the error, e.g. ``kind="checkpoint", holder="fit"``.

    Raises
    ------
    ValueError
        If another running process holds it: two runs sharing one file would overwrite each other's state.
    """
    if path is None:
        yield
        return
    try:
        import fcntl
    except ImportError:  # no flock on this platform: run unlocked
        yield
        return
    path = Path(path)
    lock = path.parent / f".{path.name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ValueError(
                f"{kind} {path} is in use by another running {holder} (pid {pid}): two runs must not share a "
                f"{kind} file"
            ) from None
        try:  # the lock file may have been removed (released) between open and flock: lock the current one
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        try:
            os.unlink(lock)
        except FileNotFoundError:
            pass
        os.close(fd)


def digest(value) -> str:
    """sha256 hex digest of a value: a pytree of arrays (JAX keys by their key data), numbers, strings,
    JSON-able dicts. An array's dtype and shape are part of its digest."""
    import jax  # not at module level: importing psirl.files stays light

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(value):
        if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            h.update(f"key:{jax.random.key_impl(leaf)}".encode())
            leaf = jax.random.key_data(leaf)
        if isinstance(leaf, np.ndarray | np.generic | jax.Array):
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"array:{a.dtype.str}:{a.shape}:".encode())
            h.update(a.tobytes())
        else:
            h.update(f"json:{json.dumps(leaf, sort_keys=True, default=str)};".encode())
    return h.hexdigest()


def fingerprint(**parts) -> dict[str, str]:
    """``{name: sha256 hex digest}`` (:func:`digest`) of each named part of what determines a run (world arrays,
    demos, model, config, seed key, ...), so that a resumed run can compare them part by part and name the ones
    that differ (:func:`psirl.irl.sirl_io.resume_checkpoint`)."""
    return {name: digest(value) for name, value in parts.items()}
