"""Whether two folders of results hold the same numbers, bit for bit: the before/after check of a refactor.

``python -m psirl.analysis.same_results BEFORE AFTER`` compares every netCDF result of ``BEFORE`` with the file
of the same name in ``AFTER`` (every data variable of every group, NaN equal to NaN) and every JSON file
(``psirl evaluate --json`` output, a ``summary.json``) value by value, leaving out what differs between runs
by design: variables and keys whose name contains ``time`` (wall times) and the ``execution`` record (process
ids). It prints one line per difference and exits 1 if there is any.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import xarray as xr

__all__ = ["tree_differences", "json_differences", "folder_differences", "main"]


def _ignored(name: str) -> bool:
    return "time" in name or name == "execution"


def tree_differences(a: xr.DataTree, b: xr.DataTree) -> list[str]:
    """``"group/variable: ..."`` for every data variable of ``a`` that ``b`` lacks or holds other values of."""
    out = []
    for node in a.subtree:
        if node.path != "/" and node.path not in [n.path for n in b.subtree]:
            out.append(f"{node.path}: group missing")
            continue
        other = b[node.path] if node.path != "/" else b
        for name in node.data_vars:
            if _ignored(name):
                continue
            where = f"{node.path.rstrip('/')}/{name}"
            if name not in other.data_vars:
                out.append(f"{where}: missing")
                continue
            x, y = node[name].values, other[name].values
            if x.shape != y.shape or x.dtype != y.dtype:
                out.append(f"{where}: shape/dtype {x.shape} {x.dtype} -> {y.shape} {y.dtype}")
            elif not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
                gap = np.nanmax(np.abs(x.astype(float) - y.astype(float))) if x.dtype.kind in "fiub" else "values"
                out.append(f"{where}: differs (max |difference| {gap})")
    return out


def _flat(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not _ignored(str(k)):
                out.update(_flat(v, f"{prefix}{k}."))
        return out
    if isinstance(value, list):
        out = {}
        for i, v in enumerate(value):
            out.update(_flat(v, f"{prefix}{i}."))
        return out
    return {prefix.rstrip("."): value}


def json_differences(a, b) -> list[str]:
    """``"key: old -> new"`` for every (dotted) key where two JSON values differ."""
    fa, fb = _flat(a), _flat(b)
    return [f"{k}: {fa.get(k)!r} -> {fb.get(k)!r}" for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]


def folder_differences(before, after) -> list[str]:
    """Every difference between the results of two folders (files of ``before``, by name, in ``after``)."""
    before, after = Path(before), Path(after)
    out = []
    for path in sorted(before.rglob("*")):
        rel = path.relative_to(before)
        if path.suffix not in (".nc", ".json") or not path.is_file():
            continue
        twin = after / rel
        if not twin.is_file():
            out.append(f"{rel}: missing in {after}")
        elif path.suffix == ".nc":
            with xr.open_datatree(path) as a, xr.open_datatree(twin) as b:
                out += [f"{rel}:{d}" for d in tree_differences(a, b)]
        else:
            out += [f"{rel}: {d}" for d in json_differences(json.loads(path.read_text()), json.loads(twin.read_text()))]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    args = parser.parse_args(argv)
    found = folder_differences(args.before, args.after)
    for line in found:
        print(line)
    n = sum(1 for p in args.before.rglob("*") if p.suffix in (".nc", ".json"))
    print(f"{len(found)} differences in {n} files", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
