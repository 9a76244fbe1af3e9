"""Deciding with a result's reward draws: ``psirl bound`` (a high-confidence bound on a policy's loss,
:mod:`psirl.bounds`), ``psirl policy`` (a risk-averse policy, :mod:`psirl.broil`) and ``psirl query`` (where to ask
the expert next, :mod:`psirl.active`)."""

from __future__ import annotations

import argparse
import json
import sys
import zipfile
from pathlib import Path

import numpy as np

from psirl.cli.options import check_world_fits_result, int_at_least
from psirl.jsonsafe import jsonsafe

__all__ = [
    "add_bound_parser",
    "cmd_bound",
    "policy_of",
    "add_query_parser",
    "cmd_query",
    "model_beta",
    "add_policy_parser",
    "cmd_policy",
]


def _level(name: str):
    def parse(text: str) -> float:
        from psirl.bounds import check_level  # at parse time: building the parser imports no JAX

        try:
            return check_level(text, name)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return parse


def add_bound_parser(commands, parents) -> None:
    """Register ``psirl bound``."""
    bound = commands.add_parser(
        "bound",
        parents=parents,
        help="bound a policy's loss (EVD in reward ranges) under a result's reward draws",
        description="A 1 - delta upper bound on the alpha-quantile (value at risk) of a policy's loss over the "
        "reward draws a result stores (Brown & Niekum 2018; docs/design.md section 9). The loss under a draw is "
        "the policy's EVD mean with the draw scaled to unit range. By default the policy is the optimal policy of "
        "the result's headline reward.",
    )
    bound.add_argument("world", type=Path, help="world file")
    bound.add_argument("result", type=Path, help="result file with reward draws (BIRL, SIRL, DSIRL)")
    bound.add_argument(
        "--policy",
        type=Path,
        default=None,
        metavar="FILE",
        help="the policy to bound: another result file (its headline reward's optimal policy) or an NPZ with an "
        "array 'policy' [S, A] whose rows sum to 1 (default: RESULT's own)",
    )
    bound.add_argument("--alpha", type=_level("alpha"), default=0.95, help="quantile of the loss (default 0.95)")
    bound.add_argument("--delta", type=_level("delta"), default=0.05, help="1 - confidence (default 0.05)")
    bound.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    bound.set_defaults(command=cmd_bound)


def policy_of(world, path: Path, world_path) -> tuple[np.ndarray, str]:
    """``(policy[S, A], description)`` from ``--policy FILE``: an NPZ with ``policy``, or a result file."""
    from psirl.bounds import check_policy, headline_policy

    if not path.is_file():
        raise FileNotFoundError(f"policy file not found: {path}")
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                if "policy" not in data.files:
                    raise ValueError(f"policy file {path} has no array 'policy' (found {sorted(data.files)})")
                pi = data["policy"]
        except (OSError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(f"cannot read policy file {path}: not a valid .npz file ({err})") from None
        try:
            return check_policy(pi, world.mdp.n_states, world.mdp.n_actions), f"NPZ policy {path}"
        except ValueError as err:
            raise ValueError(f"policy file {path}: {err}") from None
    from psirl.irl.gpirl_io import result_on_world
    from psirl.results import load_result

    other = result_on_world(load_result(path), world)
    check_world_fits_result(world, other, world_path, path)
    return headline_policy(world, other), f"optimal policy of {path}'s headline reward"


def cmd_bound(args: argparse.Namespace) -> int:
    """``psirl bound``: print the bound (a table, or ``--json``); writes nothing."""
    from psirl.bounds import BOUND_KEYS, bound_of_result, headline_policy, point_masses, reward_draw_matrix
    from psirl.io import load_world
    from psirl.irl.gpirl_io import result_on_world
    from psirl.results import load_result

    world = load_world(args.world)
    tree = result_on_world(load_result(args.result), world)
    check_world_fits_result(world, tree, args.world, args.result)
    if point_masses(tree) is None:
        reward_draw_matrix(tree)  # refuse a point estimate before any other work
    if args.policy is None:
        policy, what = headline_policy(world, tree), f"optimal policy of {args.result}'s headline reward"
    else:
        policy, what = policy_of(world, args.policy, args.world)
    out = bound_of_result(world, tree, policy, alpha=args.alpha, delta=args.delta)
    if args.json:
        print(json.dumps(jsonsafe({k: out[k] for k in BOUND_KEYS}), allow_nan=False))
        return 0
    print(f"policy: {what}")
    if out.get("point_masses"):
        print(
            f"draws: none; {out['n_draws']} components of {args.result} as alpha-weighted point masses (their exact "
            "quantile: the bound equals the VaR, no sampling error)"
        )
    else:
        print(f"draws: {out['n_draws']} from {args.result} ({out['zero_range_draws']} of zero range: loss 0)")
    print(f"loss (EVD mean in reward ranges): mean {out['loss_mean']:.6g}")
    print(f"VaR at alpha {out['alpha']:g}: {out['var']:.6g}")
    print(f"upper bound (confidence {1 - out['delta']:g}): {out['upper']:.6g}")
    if out["true_loss"] is None:
        print(f"true loss: none (world {args.world} has no true reward)")
    else:
        print(f"true loss: {out['true_loss']:.6g} ({'within' if out['within_bound'] else 'above'} the bound)")
    return 0


# ------------------------------------------------------------------------------------------------------ query


def add_query_parser(commands, parents) -> None:
    """Register ``psirl query``."""
    query = commands.add_parser(
        "query",
        parents=parents,
        help="the states where a result's reward draws disagree most about the expert's action (active IRL)",
        description="Score each state by how much the reward draws' Boltzmann policies disagree there: the mean "
        "over actions of the entropy of a 10-bin histogram on [0, 1] of that action's probability over the draws "
        "(Lopes, Melo & Montesano 2009; docs/design.md section 9). Prints the K best states to ask the expert about.",
    )
    query.add_argument("world", type=Path, help="world file")
    query.add_argument("result", type=Path, help="result file with reward draws")
    query.add_argument("--k", type=int_at_least(1), default=5, help="how many states (default 5)")
    query.add_argument("--json", action="store_true", help='print {"states": [...], "scores": [...]}')
    query.set_defaults(command=cmd_query)


def model_beta(tree) -> float:
    """The Boltzmann rationality of a result's likelihood: BIRL's ``beta``, else 1."""
    from psirl.heldout import likelihood_of

    return float(likelihood_of(tree).get("beta", 1.0))


def cmd_query(args: argparse.Namespace) -> int:
    """``psirl query``: the ``--k`` highest-scoring states; writes nothing."""
    from psirl.active import query_scores, top_states
    from psirl.bounds import reward_draw_matrix
    from psirl.io import load_world
    from psirl.irl.gpirl_io import result_on_world
    from psirl.results import load_result

    world = load_world(args.world)
    if args.k > world.mdp.n_states:
        raise ValueError(f"--k {args.k} is more than the world's {world.mdp.n_states} states")
    tree = result_on_world(load_result(args.result), world)
    check_world_fits_result(world, tree, args.world, args.result)
    draws = reward_draw_matrix(tree)
    beta = model_beta(tree)
    states, scores = top_states(query_scores(world.mdp, draws, beta=beta), args.k)
    if args.json:
        print(json.dumps({"states": [int(s) for s in states], "scores": [float(v) for v in scores]}))
        return 0
    print(f"{len(draws)} reward draws, Boltzmann policies at beta {beta:g}; the {args.k} states to ask about:")
    for s, v in zip(states, scores, strict=True):
        print(f"state {int(s):>6}  score {float(v):.6g}")
    return 0


# ----------------------------------------------------------------------------------------------------- policy


def _lam(text: str) -> float:
    from psirl.broil import check_lam

    try:
        return check_lam(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


#: ``psirl policy``'s default cap on the draws BROIL's LP uses (32x32 with 1,000 draws solves in ~30 s on 2 cores;
#: 64x64 with 1,000 in ~7 min: docs/design.md section 9, "Risk-averse policies").
BROIL_MAX_DRAWS = 1000


def add_policy_parser(commands, parents) -> None:
    """Register ``psirl policy``."""
    policy = commands.add_parser(
        "policy",
        parents=parents,
        help="a policy for a result's reward draws: the mean reward's optimal policy, or risk-averse (BROIL)",
        description="BROIL (Brown, Niekum & Petrik 2020; docs/design.md section 9): the occupancy linear program "
        "that maximises lam * E[psi] + (1 - lam) * CVaR_alpha[psi] over the result's reward draws, psi_d = r_d . u "
        "(or, with --regret, r_d . (u - u_E), u_E the result's demos' discounted occupancy), solved by HiGHS. "
        "--objective mean gives the mean reward's optimal policy instead. Writes an NPZ with policy[S, A] (the "
        "format psirl bound --policy reads), the objective, the expected return and the CVaR under the draws.",
    )
    policy.add_argument("world", type=Path, help="world file")
    policy.add_argument("result", type=Path, help="result file with reward draws")
    policy.add_argument("--objective", choices=("broil", "mean"), default="broil", help="default: broil")
    policy.add_argument("--lam", type=_lam, default=0.5, help="weight of the expected return in [0, 1] (0.5)")
    policy.add_argument("--alpha", type=_level("alpha"), default=0.95, help="CVaR level in (0, 1) (0.95)")
    policy.add_argument("--regret", action="store_true", help="psi_d is the return's regret against the demos'")
    policy.add_argument(
        "--max-draws",
        type=int_at_least(1),
        default=BROIL_MAX_DRAWS,
        help=f"use at most this many of the result's draws, evenly spaced (default {BROIL_MAX_DRAWS}: the LP's time "
        "grows with draws x states; measured in the benchmark, psirl.analysis.benchmark --only broil)",
    )
    policy.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    policy.add_argument("--out", type=Path, required=True, metavar="POLICY.npz", help="policy file to write (.npz)")
    policy.set_defaults(command=cmd_policy)


def cmd_policy(args: argparse.Namespace) -> int:
    """``psirl policy``: solve, then write ``--out`` (atomically) and print its figures."""
    from psirl.bounds import optimal_policy_matrix, reward_draw_matrix
    from psirl.broil import broil_policy, demo_occupancy, occupancy_of_policy, return_figures
    from psirl.files import atomic_write
    from psirl.io import load_world
    from psirl.irl.gpirl_io import result_on_world
    from psirl.mdp import make_demos
    from psirl.results import load_result

    if args.out.suffix.lower() != ".npz":
        raise ValueError(f"--out {args.out} must be an .npz file")
    world = load_world(args.world)
    tree = result_on_world(load_result(args.result), world)
    check_world_fits_result(world, tree, args.world, args.result)
    draws = reward_draw_matrix(tree).astype(np.float64)
    n_stored = len(draws)
    if n_stored > args.max_draws:  # evenly spaced, so that chains and restarts are all represented
        draws = draws[np.unique(np.linspace(0, n_stored - 1, args.max_draws).astype(int))]
        print(f"psirl: note: policy uses {len(draws)} of the result's {n_stored} draws (--max-draws)", file=sys.stderr)
    mdp = world.mdp
    u_e = None
    if args.regret:
        obs = tree["observed_data"]
        demos = make_demos(obs["states"].values, obs["actions"].values, obs["mask"].values.astype(bool))
        u_e = demo_occupancy(demos, mdp.n_states, mdp.n_actions, float(mdp.discount))
    if args.objective == "mean":
        pi = optimal_policy_matrix(world.mdp, draws.mean(axis=0))
        expected, tail = return_figures(draws, occupancy_of_policy(mdp, pi), args.alpha, u_e)
        status = "optimal policy of the mean reward"
        objective = args.lam * expected + (1 - args.lam) * tail
    else:
        res = broil_policy(mdp, draws, lam=args.lam, alpha=args.alpha, regret_occupancy=u_e)
        pi, expected, tail, objective, status = res.policy, res.expected_return, res.cvar, res.objective, res.status
    figures = {
        "objective_kind": args.objective,
        "lam": float(args.lam),
        "alpha": float(args.alpha),
        "regret": bool(args.regret),
        "n_draws": int(len(draws)),
        "n_draws_stored": int(n_stored),
        "objective": float(objective),
        "expected_return": float(expected),
        "cvar": float(tail),
    }

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, policy=pi, **{k: np.asarray(v) for k, v in figures.items()})

    atomic_write(args.out, write)
    if args.json:
        print(json.dumps(jsonsafe({**figures, "status": status, "out": str(args.out)}), allow_nan=False))
        return 0
    kind = "BROIL" if args.objective == "broil" else "mean reward"
    print(f"{kind} policy over {len(draws)} draws ({'regret' if args.regret else 'return'}; {status})")
    print(f"objective {objective:.6g} = {args.lam:g} * E[psi] {expected:.6g} + {1 - args.lam:g} * CVaR {tail:.6g}")
    print(f"wrote {args.out}")
    return 0
