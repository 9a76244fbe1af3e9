"""Output paths that must not be inputs: a command never overwrites a file it reads.

:func:`same_file` compares two paths as the file system does (resolved, through symbolic links, and hard
links by inode); :func:`check_outputs` raises if any output path of a command is one of its input paths.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

__all__ = ["same_file", "check_outputs"]


def same_file(a, b) -> bool:
    """Whether paths ``a`` and ``b`` name the same file: equal once resolved (``..``, ``.``, symbolic links),
    or, when both exist, the same inode (hard links)."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(outputs: Mapping[str, object], inputs: Mapping[str, object]) -> None:
    """Raise ``ValueError`` if an output path is one of the input paths, or two outputs are one file.

    Parameters
    ----------
    outputs, inputs : mapping of str to path or None
        ``{label: path}``, e.g. ``{"--out": Path("w.nc")}`` and ``{"WORLD": Path("w.nc")}``; ``None`` values
        (options not given) are skipped. An output may not be an input even when it is both (a
        ``--checkpoint`` is read and written; it may still not be ``--out``).
    """
    for out_label, out in outputs.items():
        if out is None:
            continue
        for in_label, source in inputs.items():
            if source is None or in_label == out_label:
                continue
            if same_file(out, source):
                raise ValueError(
                    f"{out_label} {out} is the same file as {in_label} {source}: refusing to overwrite an input "
                    f"(choose another {out_label})"
                )
    given = [(label, path) for label, path in outputs.items() if path is not None]
    for i, (label, path) in enumerate(given):
        for other_label, other in given[:i]:
            if same_file(path, other):
                raise ValueError(f"{label} {path} is the same file as {other_label} {other}: give two different files")
