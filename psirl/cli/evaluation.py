"""Held-out evaluation on the command line: ``psirl split``, the held-out metrics of ``psirl evaluate --demos``,
``psirl compare-fits``, and choosing SIRL's number of components by held-out score (``psirl fit sirl
--components K[,K...] --select heldout``).

::

    psirl split demos.nc --test-fraction 0.25 --seed 0 --out-train train.nc --out-test test.nc
    psirl fit sirl world.nc train.nc --components 1,2,3 --select heldout --heldout test.nc --out sirl.nc
    psirl evaluate world.nc sirl.nc --demos test.nc [--json]
    psirl compare-fits maxent.nc sirl.nc birl.nc --world world.nc --demos test.nc [--json]

Held-out metrics: :mod:`psirl.heldout`. A world without a true reward has no EVD
(:func:`psirl.cli.user_worlds.has_true_reward`); ``evaluate`` then needs ``--demos``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from psirl.cli.options import UsageError, add_seed, check_world_fits_result, log_progress, note_termination
from psirl.cli.user_worlds import has_true_reward

__all__ = [
    "SELECT_CRITERIA",
    "HELDOUT_KEYS",
    "add_split_parser",
    "heldout_metrics_of",
    "load_heldout",
    "add_compare_fits_parser",
    "components_list",
    "add_select_arguments",
    "select_components",
]

#: Criteria of ``psirl fit sirl --select``.
SELECT_CRITERIA = ("heldout",)


# -------------------------------------------------------------------------------------------------- split


def add_split_parser(commands, parents) -> None:
    """The ``psirl split`` command."""
    split = commands.add_parser(
        "split",
        parents=parents,
        help="split demos into train and held-out parts",
        description="Split a demos file into train and held-out (test) demos, whole demonstrations at random.",
    )
    split.add_argument("demos", type=Path, help="demos file")
    split.add_argument(
        "--test-fraction", type=float, default=0.25, help="fraction of demos held out, in (0, 1) (default: 0.25)"
    )
    add_seed(split)
    split.add_argument("--out-train", type=Path, required=True, metavar="FILE", help="train demos file to write")
    split.add_argument("--out-test", type=Path, required=True, metavar="FILE", help="held-out demos file to write")
    split.set_defaults(command=_cmd_split)


def _cmd_split(args: argparse.Namespace) -> int:
    if not 0.0 < args.test_fraction < 1.0:
        raise UsageError(f"--test-fraction must be in (0, 1), got {args.test_fraction}")
    from psirl.paths import same_file

    if same_file(args.out_train, args.out_test):
        raise UsageError("--out-train and --out-test are the same file")
    import jax

    from psirl.demos import split_demos
    from psirl.io import load_demo_intents, load_demos, save_demos

    demos = load_demos(args.demos)
    intent = load_demo_intents(args.demos)  # demos from several experts keep their intents in both parts
    train, test, i_train, i_test = split_demos(jax.random.key(args.seed), demos, args.test_fraction)
    common = {"seed": args.seed, "test_fraction": args.test_fraction, "source": str(args.demos)}
    save_demos(
        train,
        args.out_train,
        attrs={**common, "part": "train", "index": json.dumps(i_train.tolist())},
        intent=None if intent is None else intent[i_train],
    )
    save_demos(
        test,
        args.out_test,
        attrs={**common, "part": "test", "index": json.dumps(i_test.tolist())},
        intent=None if intent is None else intent[i_test],
    )
    log_progress(args, f"wrote {args.out_train} ({train.n_demos} demos) and {args.out_test} ({test.n_demos} demos)")
    return 0


# ------------------------------------------------------------------------------------------ held-out metrics

#: Order of the held-out metrics in tables.
HELDOUT_KEYS = ("lpd_per_step", "action_agreement", "visitation_tv")


def heldout_metrics_of(world, tree, demos) -> dict:
    """:func:`psirl.heldout.evaluate_heldout` of a result on held-out demos of ``world``."""
    from psirl.heldout import evaluate_heldout

    return evaluate_heldout(world.mdp, tree, demos)


def load_heldout(path: Path, world, world_path):
    """Held-out demos, checked against the world (ranges and dynamics)."""
    from psirl.io import load_demos
    from psirl.mdp import check_demo_dynamics, check_demos

    demos = load_demos(path)
    try:
        demos = check_demos(demos, world.mdp)
        check_demo_dynamics(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"demos {path} do not fit world {world_path}: {err}") from None
    note_termination(demos, world, path)
    return demos


def _fmt(value, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "nan"
    return f"{value:.{digits}f}"


# ------------------------------------------------------------------------------------------- compare-fits


def add_compare_fits_parser(commands, parents) -> None:
    """The ``psirl compare-fits`` command."""
    parser = commands.add_parser(
        "compare-fits",
        parents=parents,
        help="rank fits by held-out metrics (and ArviZ LOO where it applies)",
        description="One table of the held-out metrics of every fit on the same held-out demos, with standard "
        "errors over demos, ranked by log predictive density per step; EVD too when the world has a true "
        "reward. arviz.compare (PSIS-LOO on the training demos) is added for the fits where its assumptions hold "
        "(posterior draws from MCMC, several draws, the same training demos); the others are named with the "
        "reason.",
    )
    parser.add_argument("fits", type=Path, nargs="+", help="result files (from psirl fit)")
    parser.add_argument("--demos", type=Path, required=True, help="held-out demos file")
    parser.add_argument(
        "--world", type=Path, default=None, help="world file (default: the world_file recorded in the fits)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    parser.set_defaults(command=_cmd_compare_fits)


def _loo_obstacle(tree) -> str | None:
    """Why PSIS-LOO (az.loo / az.compare) does not apply to a result, or None when it does."""
    method = tree.attrs.get("method")
    if "log_likelihood" not in tree.children:
        return "no log_likelihood group"
    n_draws = int(tree["posterior"].sizes.get("chain", 1) * tree["posterior"].sizes.get("draw", 1))
    if n_draws < 2:
        return "a point fit (one draw): LOO needs posterior draws"
    if method in ("sirl", "dsirl"):
        return "SIRL's mixture is not a posterior of this likelihood: importance weights do not estimate LOO"
    if method != "birl":
        return f"method {method!r}: draws are not known to be posterior draws"
    return None


def _world_for(args, trees):
    from psirl.io import load_world

    if args.world is not None:
        return load_world(args.world), args.world
    recorded = {t.attrs.get("world_file") for t in trees}
    if len(recorded) != 1 or None in recorded:
        raise UsageError("give --world: the fits do not record one common world_file")
    path = Path(recorded.pop())
    if not path.is_file():
        raise UsageError(f"give --world: the recorded world file {path} does not exist")
    return load_world(path), path


def _cmd_compare_fits(args: argparse.Namespace) -> int:
    import numpy as np

    from psirl.heldout import representative_reward
    from psirl.irl.gpirl_io import result_on_world
    from psirl.jsonsafe import jsonsafe
    from psirl.metrics import evaluate_reward
    from psirl.results import load_result

    names = [str(p) for p in args.fits]
    if len(set(names)) != len(names):
        raise UsageError("a fit file is given twice")
    trees = [load_result(p) for p in args.fits]
    world, world_path = _world_for(args, trees)
    demos = load_heldout(args.demos, world, world_path)
    rows = []
    for path, tree in zip(args.fits, trees, strict=True):
        tree = result_on_world(tree, world)  # GPIRL: its reward on this world's features
        check_world_fits_result(world, tree, world_path, path)
        row = {
            "fit": str(path),
            "method": tree.attrs.get("method", "unknown"),
            **heldout_metrics_of(world, tree, demos),
        }
        if has_true_reward(world):
            # the headline reward of psirl evaluate: mixture mean (SIRL/DSIRL), else the mean over draws
            row["evd_mean"] = evaluate_reward(world.mdp, world.true_reward, representative_reward(tree))["evd_mean"]
        rows.append(row)
    order = sorted(range(len(rows)), key=lambda i: -rows[i]["lpd_per_step"])
    for rank, i in enumerate(order, start=1):
        rows[i]["rank"] = rank
    rows = [rows[i] for i in order]

    eligible = {}
    notes = []
    for path, tree in zip(args.fits, trees, strict=True):
        obstacle = _loo_obstacle(tree)
        if obstacle is None:
            eligible[str(path)] = tree
        else:
            notes.append(f"{path}: {obstacle}")
    compare, compare_note = None, None
    if len(eligible) >= 2:
        obs = [np.asarray(t["observed_data"]["states"].values) for t in eligible.values()]
        acts = [np.asarray(t["observed_data"]["actions"].values) for t in eligible.values()]
        same = all(o.shape == obs[0].shape and np.array_equal(o, obs[0]) for o in obs) and all(
            a.shape == acts[0].shape and np.array_equal(a, acts[0]) for a in acts
        )
        if same:
            import arviz as az

            table = az.compare(eligible, round_to="none")
            compare = {str(name): jsonsafe(record) for name, record in table.to_dict(orient="index").items()}
        else:
            compare_note = "the fits eligible for LOO were fitted on different demos: az.compare does not apply"
    else:
        compare_note = (
            f"az.compare needs at least two fits with posterior draws on the same training demos; {len(eligible)} "
            "eligible"
        )

    if args.json:
        payload = {
            "demos": str(args.demos),
            "world": str(world_path),
            "fits": [jsonsafe(r) for r in rows],
            "az_compare": compare,
            "az_compare_note": compare_note,
            "not_loo": notes,
        }
        print(json.dumps(payload, allow_nan=False))
        return 0
    header = ["rank", "fit", "method", "lpd/step ± s.e.", "agreement ± s.e.", "visitation TV ± s.e."]
    if has_true_reward(world):
        header.append("EVD mean")
    lines = []
    for r in rows:
        line = [
            str(r["rank"]),
            r["fit"],
            r["method"],
            f"{_fmt(r['lpd_per_step'])} ± {_fmt(r['lpd_per_step_se'])}",
            f"{_fmt(r['action_agreement'], 3)} ± {_fmt(r['action_agreement_se'], 3)}",
            f"{_fmt(r['visitation_tv'], 3)} ± {_fmt(r['visitation_tv_se'], 3)}",
        ]
        if has_true_reward(world):
            line.append(_fmt(r["evd_mean"]))
        lines.append(line)
    widths = [max(len(h), *(len(x[i]) for x in lines)) for i, h in enumerate(header)]
    print(f"held-out demos: {args.demos} ({demos.n_demos} demos, {int(demos.lengths.sum())} steps)")
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    for line in lines:
        print("  ".join(x.ljust(w) for x, w in zip(line, widths, strict=True)))
    print("az.compare (PSIS-LOO on the training demos):")
    if compare is not None:
        for name, record in compare.items():
            elpd = record.get("elpd")
            print(f"  {name}: rank {record.get('rank')}, elpd_loo {_fmt(elpd, 2)}, se {_fmt(record.get('se'), 2)}")
    else:
        print(f"  not applicable: {compare_note}")
    for note in notes:
        print(f"  not LOO-comparable: {note}")
    return 0


# ----------------------------------------------------------------------------------- choosing SIRL's K


def components_list(text: str) -> tuple[int, ...]:
    """``"1,2,3"`` -> ``(1, 2, 3)``: distinct integers >= 1."""
    try:
        ks = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an integer or comma-separated integers such as 1,2,3, got {text!r}"
        ) from None
    if min(ks) < 1:
        raise argparse.ArgumentTypeError(f"components must be integers >= 1, got {text!r}")
    if len(set(ks)) != len(ks):
        raise argparse.ArgumentTypeError(f"components are repeated in {text!r}")
    return ks


def add_select_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--select``, ``--heldout`` and ``--select-fraction`` options of ``psirl fit sirl`` / ``dsirl``."""
    add = parser.add_argument
    add(
        "--select",
        choices=SELECT_CRITERIA,
        default=None,
        help="with several --components: fit each and keep the best by held-out log predictive density per step "
        "(the result records the table in its 'selection' group)",
    )
    add(
        "--heldout",
        type=Path,
        default=None,
        metavar="DEMOS.nc",
        help="held-out demos for --select (default: hold out --select-fraction of the given demos; the kept fit is "
        "then fitted on the rest)",
    )
    add(
        "--select-fraction",
        type=float,
        default=0.25,
        help="fraction of the demos held out for --select without --heldout (default: 0.25)",
    )


def select_components(args, world, demos, fit_one):
    """Fit each K in ``args.components`` with ``fit_one(demos, k) -> DataTree``, score each on held-out demos,
    keep the best (largest held-out log predictive density per step) and record the table."""
    import jax
    import numpy as np
    import xarray as xr

    from psirl.demos import split_demos

    ks = args.components
    if len(ks) > 1 and args.select is None:
        raise UsageError("several --components need --select heldout")
    if len(ks) > 1 and args.checkpoint is not None:
        raise UsageError("--checkpoint applies to one fit: not with several --components")
    if args.select is None:
        return fit_one(demos, ks[0])
    if args.heldout is not None:
        heldout = load_heldout(args.heldout, world, args.world)
        train, source = demos, str(args.heldout)
    else:
        if not 0.0 < args.select_fraction < 1.0:
            raise UsageError(f"--select-fraction must be in (0, 1), got {args.select_fraction}")
        # a stream of its own: the fits use jax.random.key(seed) itself
        key = jax.random.fold_in(jax.random.key(args.seed), 0x5E1EC7)
        train, heldout, _, i_test = split_demos(key, demos, args.select_fraction)
        source = f"{heldout.n_demos} of the {demos.n_demos} given demos held out (index {json.dumps(i_test.tolist())})"
    rows, trees = [], []
    for k in ks:
        log_progress(args, f"fitting K = {k} ...")
        tree = fit_one(train, k)
        metrics = heldout_metrics_of(world, tree, heldout)
        rows.append({"components": k, **metrics, "converged": int(tree.attrs.get("converged", 0))})
        trees.append(tree)
        log_progress(
            args, f"K = {k}: held-out lpd/step {_fmt(metrics['lpd_per_step'])} ± {_fmt(metrics['lpd_per_step_se'])}"
        )
    best = int(np.argmax([r["lpd_per_step"] for r in rows]))
    columns = ["lpd_per_step", "lpd_per_step_se", "action_agreement", "action_agreement_se", "visitation_tv"]
    table = xr.Dataset(
        {
            "components": (("candidate",), np.array(ks)),
            **{c: (("candidate",), np.array([r[c] for r in rows], dtype=float)) for c in columns},
            "converged": (("candidate",), np.array([r["converged"] for r in rows])),
        },
        attrs={
            "criterion": "heldout lpd_per_step (psirl.heldout)",
            "chosen_components": int(ks[best]),
            "heldout": source,
            "n_train": int(train.n_demos),
            "n_heldout": int(heldout.n_demos),
        },
    )
    chosen = trees[best]
    chosen["selection"] = xr.DataTree(table)
    chosen.attrs["selected_components"] = int(ks[best])
    if not args.quiet:
        import sys

        print("K  lpd/step ± s.e.        agreement  visitation TV", file=sys.stderr)
        for r in rows:
            mark = "  <- kept" if r["components"] == ks[best] else ""
            print(
                f"{r['components']:<2} {_fmt(r['lpd_per_step'])} ± {_fmt(r['lpd_per_step_se'])}   "
                f"{_fmt(r['action_agreement'], 3)}      {_fmt(r['visitation_tv'], 3)}{mark}",
                file=sys.stderr,
            )
    return chosen
