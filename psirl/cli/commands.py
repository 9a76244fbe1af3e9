"""Handlers of the ``psirl`` commands: each ``cmd_NAME(args) -> exit status`` (heavy imports inside)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from psirl.cli.methods import FIT_METHODS, first_stage_from_tree
from psirl.cli.options import UsageError, check_world_fits_result, log_progress, note_termination
from psirl.jsonsafe import jsonsafe

__all__ = [
    "FOUNDATION_METRICS",
    "NONFINITE_HINTS",
    "DIVERGENCE_CODES",
    "evaluate_result",
    "intent_metrics",
    "heldout_responsibilities",
    "cmd_world",
    "cmd_demos",
    "cmd_fit",
    "cmd_evaluate",
    "cmd_solutions",
    "cmd_report",
    "cmd_diagnose",
]

#: Order of the foundation metrics in the table printed by ``psirl evaluate``.
FOUNDATION_METRICS = ("evd_mean", "evd_sum", "evd_l2", "reward_correlation", "misprediction")


def _read_layout(path: Path) -> list:
    """The object list of a layout JSON file (validated further by the objectworld builder)."""
    try:
        layout = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"layout file {path} is not valid JSON ({err})") from None
    except FileNotFoundError:
        raise FileNotFoundError(f"layout file not found: {path}") from None
    if not isinstance(layout, list):
        raise ValueError(f"layout file {path} must hold a JSON list of objects, got {type(layout).__name__}")
    if not layout:
        raise ValueError(
            f"layout file {path} holds no objects: the true reward would be 0 in every state (nothing to learn)"
        )
    for i, obj in enumerate(layout):
        if not isinstance(obj, dict | list):
            raise ValueError(
                f'layout file {path}: object {i} must be {{"x": .., "y": .., "inner": .., "outer": ..}} or '
                f"[x, y, inner, outer], got {obj!r}"
            )
    return layout


def cmd_world(args: argparse.Namespace) -> int:
    """``psirl world``: build an objectworld (or a ``--gym`` world) and save it."""
    if args.gym is not None:
        from psirl.cli.user_worlds import world_from_gym
        from psirl.io import save_world

        world = _with_intents(args, world_from_gym(args))
        save_world(world, args.out)
        mapping = world.settings["reward_mapping"]
        log_progress(args, f"wrote {args.out}: {args.gym}, {world.mdp.n_states} states, reward mapping {mapping}")
        return 0
    if args.gym_kwargs is not None:
        raise UsageError("--gym-kwargs applies to --gym only")
    if args.objects is not None and args.n_objects is not None:
        raise UsageError("give either --objects or --n-objects, not both")
    import jax

    from psirl.envs import objectworld, objectworld_from_objects
    from psirl.io import save_world

    options = dict(
        preset=args.preset,
        grid_size=args.grid_size,
        n_colours=args.n_colours,
        discount=args.discount,
        features=args.features,
        wind=args.wind,
    )
    if args.objects is not None:
        world = objectworld_from_objects(_read_layout(args.objects), **options)
    else:
        n_objects = 25 if args.n_objects is None else args.n_objects
        world = objectworld(jax.random.key(args.seed), n_objects=n_objects, **options)
        world.settings["seed"] = args.seed
    world = _with_intents(args, world)
    import numpy as np

    if np.ptp(np.asarray(world.true_reward)) == 0:
        print(
            f"psirl: warning: the world's true reward is {float(world.true_reward[0]):g} in every state "
            f"({len(world.objects)} objects): demos and EVD carry no information about it",
            file=sys.stderr,
        )
    save_world(world, args.out)
    log_progress(args, f"wrote {args.out}: {args.grid_size}x{args.grid_size} objectworld, {len(world.objects)} objects")
    return 0


def _with_intents(args: argparse.Namespace, world):
    """``world`` with ``--intents`` true rewards (:func:`psirl.intents.with_intents`); one rule intent: itself."""
    intents = getattr(args, "intents", 1)
    kind = getattr(args, "intent_kind", "rule")
    if intents == 1 and kind == "rule":
        return world
    import jax

    from psirl.intents import INTENT_STREAM, with_intents

    key = jax.random.fold_in(jax.random.key(args.seed), INTENT_STREAM)  # the world's own draws are unchanged
    return with_intents(key, world, intents, kind=kind)


def cmd_demos(args: argparse.Namespace) -> int:
    """``psirl demos``: sample expert demos in a world, or read recorded episodes / a Minari dataset."""
    if args.temperature is not None and args.expert != "boltzmann":
        raise UsageError("--temperature applies to --expert boltzmann only")
    if args.epsilon is not None and args.expert != "noisy":
        raise UsageError("--epsilon applies to --expert noisy only")
    import jax

    from psirl.cli.user_worlds import demos_from_episodes, has_true_reward
    from psirl.demos import expert_policy, sample_demos
    from psirl.io import load_world, save_demos

    if args.from_episodes is not None and args.from_minari is not None:
        raise UsageError("--from-episodes and --from-minari are alternatives: give one")
    world = load_world(args.world)
    if args.from_minari is not None:
        from psirl.demos import from_minari

        demos = from_minari(args.from_minari, world=world)
        save_demos(demos, args.out, attrs={"source": f"minari:{args.from_minari}", "world_file": str(args.world)})
        log_progress(args, f"wrote {args.out}: {demos.n_demos} Minari episodes, up to {demos.horizon} steps")
        return 0
    if args.from_episodes is not None:
        demos = demos_from_episodes(args, world)
        save_demos(demos, args.out, attrs={"source": str(args.from_episodes), "world_file": str(args.world)})
        log_progress(args, f"wrote {args.out}: {demos.n_demos} recorded episodes, up to {demos.horizon} steps")
        return 0
    if not has_true_reward(world):
        raise ValueError(
            f"world {args.world} has no true reward to sample an expert from: record episodes (--from-episodes) or "
            "roll out a policy in the environment (psirl.demos.rollout)"
        )
    options = {k: v for k, v in (("temperature", args.temperature), ("epsilon", args.epsilon)) if v is not None}
    attrs = {
        "seed": args.seed,
        "expert": args.expert,
        "expert_options": json.dumps(options),
        "world_file": str(args.world),
    }
    from psirl.intents import check_intent_weights, intent_rewards, n_intents

    k = n_intents(world)
    weights = getattr(args, "intent_weights", None)
    if weights is not None:
        weights = check_intent_weights(weights, k)
    if k == 1:  # one expert: the demos of psirl without intents, to the bit (no intent is drawn or stored)
        policy = expert_policy(world.mdp, world.true_reward, args.expert, **options)
        demos = sample_demos(jax.random.key(args.seed), world.mdp, policy, n=args.n, length=args.length)
        save_demos(demos, args.out, attrs=attrs)
        log_progress(args, f"wrote {args.out}: {args.n} demos of {args.length} steps ({args.expert} expert)")
        return 0
    from psirl.demos import intent_policies, sample_intent_demos

    weights = [1.0 / k] * k if weights is None else weights
    policies = intent_policies(world.mdp, intent_rewards(world), args.expert, **options)
    demos, intent = sample_intent_demos(
        jax.random.key(args.seed), world.mdp, policies, weights, n=args.n, length=args.length
    )
    attrs["intent_weights"] = json.dumps([float(w) for w in weights])
    save_demos(demos, args.out, attrs=attrs, intent=intent)
    counts = ", ".join(f"{int((intent == i).sum())} of intent {i}" for i in range(k))
    log_progress(args, f"wrote {args.out}: {args.n} demos of {args.length} steps ({args.expert} experts: {counts})")
    return 0


def _load_world_and_demos(world_path: Path, demos_path: Path):
    """The world and the demos, checked against it: indices in range, every step possible under its
    dynamics (:func:`psirl.mdp.check_demo_dynamics`)."""
    from psirl.io import load_demos, load_world
    from psirl.mdp import check_demo_dynamics

    world = load_world(world_path)
    demos = load_demos(demos_path)
    try:
        demos = check_demo_dynamics(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"demos {demos_path} do not fit world {world_path}: {err}") from None
    note_termination(demos, world, demos_path)
    return world, demos


#: What to try when a method's fit diverges to NaN / inf.
NONFINITE_HINTS = {
    "maxent": "the gradient ascent diverged: try a smaller --lr or --optimizer adam",
    "deepmaxent": "the gradient ascent diverged: try a smaller --lr or --optimizer adam",
    "sirl": "the MCEM mixture diverged: try a smaller --init-scale or --lr",
    "dsirl": "the MCEM mixture diverged: try a smaller --init-scale or --lr",
    "birl": "the sampler diverged: try a smaller --prior-scale or --step-size",
    "gpirl": "L-BFGS diverged: try a larger --jitter or a smaller --beta-init",
}


def cmd_fit(args: argparse.Namespace) -> int:
    """``psirl fit METHOD``: fit a reward to demos and save the result, refusing non-finite parameters."""
    from psirl.results import nonfinite_parameters, save_result

    world, demos = _load_world_and_demos(args.world, args.demos)
    log_progress(args, f"fitting {args.method} to {demos.n_demos} demos ...")
    tree = args.fit_method.run(args, world, demos)
    bad = nonfinite_parameters(tree)
    if bad is not None:
        hint = NONFINITE_HINTS.get(args.method, "the fit diverged")
        if getattr(args, "gradient_scale", None) == "sum":
            hint += " (or --gradient-scale mean: a step on the average per-demonstration log-likelihood)"
        if not getattr(args, "keep_nonfinite", False):
            raise ValueError(
                f"fit {args.method}: the fitted parameters are not finite (NaN or inf in {bad}); {hint}. Nothing "
                f"was written to {args.out} (--keep-nonfinite writes it anyway)"
            )
        print(
            f"psirl: warning: fit {args.method}: NaN or inf in {bad} ({hint}); writing it (--keep-nonfinite)",
            file=sys.stderr,
        )
    _warn_divergence(tree)
    tree.attrs.update(world_file=str(args.world), demos_file=str(args.demos))
    save_result(tree, args.out)
    log_progress(args, f"wrote {args.out}")
    return 0


#: Diagnostics that mean the optimisation itself went wrong: ``fit`` prints them (the rest: ``psirl diagnose``).
DIVERGENCE_CODES = ("first_stage_diverging", "nonfinite_samples", "degenerate_component", "optimizer_diverging")


def _warn_divergence(tree) -> None:
    from psirl.checks import check

    for warning in check(tree):
        if warning.code in DIVERGENCE_CODES:
            print(f"psirl: warning: [{warning.code}] {warning.message}", file=sys.stderr)


def evaluate_result(world, tree) -> dict:
    """Metrics of a result DataTree's reward in ``world``.

    The reward evaluated is the result's headline (:func:`psirl.results.headline_reward`: the mixture mean's for
    SIRL/DSIRL, the point fit's, or the posterior mean of ``rewards/reward``). Returns the foundation keys
    :data:`FOUNDATION_METRICS` from :func:`psirl.metrics.evaluate_reward`, plus whatever the result method's
    ``FitMethod.evaluate`` adds.
    """
    from psirl.metrics import evaluate_reward
    from psirl.results import headline_reward

    reward = headline_reward(tree)[0]
    if reward.shape != (world.mdp.n_states,):
        raise ValueError(f"result reward has shape {reward.shape} but the world has {world.mdp.n_states} states")
    metrics = evaluate_reward(world.mdp, world.true_reward, reward)
    method = FIT_METHODS.get(tree.attrs.get("method"))
    if method is not None and method.evaluate is not None:
        metrics.update(method.evaluate(world, tree))
    return metrics


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``psirl evaluate``: the metrics of a result in its world (EVD; held-out metrics with ``--demos``)."""
    from psirl.cli.evaluation import heldout_metrics_of, load_heldout
    from psirl.cli.user_worlds import has_true_reward
    from psirl.io import load_world
    from psirl.irl.gpirl_io import result_on_world
    from psirl.results import load_result

    world = load_world(args.world)
    tree = result_on_world(load_result(args.result), world)  # GPIRL: its reward on this world's features
    check_world_fits_result(world, tree, args.world, args.result)
    if not has_true_reward(world) and args.demos is None:
        raise ValueError(
            f"world {args.world} has no true reward (no EVD): give --demos HELDOUT.nc for held-out metrics"
        )
    metrics = evaluate_result(world, tree) if has_true_reward(world) else {}
    metrics.update(intent_metrics(world, tree))
    table = None
    if args.demos is not None:
        heldout = load_heldout(args.demos, world, args.world)
        held = heldout_metrics_of(world, tree, heldout)
        metrics.update({f"heldout_{k}": v for k, v in held.items()})
        table = heldout_responsibilities(world, tree, heldout, args.demos)
        if table is not None:
            metrics.update({f"heldout_{k}": v for k, v in table.items() if k != "rows"})
    if args.json:
        if table is not None:
            metrics["heldout_responsibilities"] = table["rows"]
        print(json.dumps(jsonsafe(metrics), allow_nan=False))
    else:
        width = max(map(len, metrics))
        for key, value in metrics.items():
            text = f"{value:.6g}" if isinstance(value, float) else str(value)
            print(f"{key:<{width}}  {text}")
        if table is not None:
            _print_responsibilities(table)
    return 0


def _component_rewards(tree):
    """``r[component, state]`` of a result: its mixture's or components' rewards, else its headline reward alone."""
    from psirl.heldout import representative_reward

    for group in ("mixture", "components"):
        if group in tree.children and "component_reward" in tree[group].data_vars:
            return tree[group]["component_reward"].values
    return representative_reward(tree)[None]


def intent_metrics(world, tree) -> dict:
    """Matched EVD of a result in a world with several intents (:func:`psirl.metrics.matched_evd`: each intent's
    EVD under the component assigned to it; a one-reward result's reward serves every intent); ``{}`` in a world
    with one intent."""
    from psirl.intents import n_intents, require_intents
    from psirl.metrics import matched_evd

    if n_intents(world) < 2:
        return {}
    matched = matched_evd(world.mdp, require_intents(world, "matched EVD"), _component_rewards(tree))
    return {
        "matched_evd_mean": matched.mean,
        "matched_evd": [float(v) for v in matched.evd],
        "matched_component": [int(v) for v in matched.assignment],
    }


def heldout_responsibilities(world, tree, demos, demos_path) -> dict | None:
    """Which component explains each held-out demo: ``p(component | demo)`` of a result with components (SIRL /
    DSIRL over their stored component draws, EM-MLIRL at its rewards; :func:`psirl.responsibilities.
    tree_responsibilities`), with NMI and ARI against the demos' intents when their file has them. ``None`` for
    a result without components."""
    if not any(g in tree.children for g in ("mixture", "components")):
        return None
    from psirl.io import load_demo_intents
    from psirl.metrics import clustering_agreement
    from psirl.responsibilities import HEADLINE, tree_responsibilities

    reward_of = None
    if "mixture" in tree.children:
        reward_of = first_stage_from_tree(world, tree).reward
    resp = tree_responsibilities(world.mdp, tree, demos, reward_of)
    headline = resp.over_draws if HEADLINE == "over_draws" else resp.at_means
    intent = load_demo_intents(demos_path)
    out = {"rows": headline.tolist(), "intent": None if intent is None else intent.tolist()}
    out["responsibility_reading"] = "over draws" if resp.n_draws > 1 else "at the components"
    if intent is not None:
        agreement = clustering_agreement(intent, headline)
        out.update(nmi=agreement["nmi"], ari=agreement["ari"])
    return out


def _print_responsibilities(table: dict) -> None:
    rows, intent = table["rows"], table["intent"]
    k = len(rows[0]) if rows else 0
    print(f"held-out responsibilities p(component | demo), {table['responsibility_reading']}:")
    print("  ".join(["demo", *(["intent"] if intent is not None else []), *(f"k={j}" for j in range(k)), "best"]))
    for i, row in enumerate(rows):
        cells = [f"{i:<4d}", *([f"{intent[i]:<6d}"] if intent is not None else [])]
        cells += [f"{p:.3f}".ljust(len(f"k={j}")) for j, p in enumerate(row)]
        print("  ".join([*cells, str(max(range(k), key=row.__getitem__))]))


def cmd_solutions(args: argparse.Namespace) -> int:
    """``psirl solutions``: a robust solution set from a SIRL/DSIRL result's mixture."""
    import jax
    import numpy as np
    import xarray as xr

    from psirl.files import ENGINE, atomic_write
    from psirl.io import load_world
    from psirl.irl.generative import solution_set
    from psirl.metrics import evd_function
    from psirl.mixture import GaussianMixture
    from psirl.results import load_result

    world = load_world(args.world)
    tree = load_result(args.result)
    if "mixture" not in tree.children:
        raise ValueError(f"{args.result} has no mixture group: solution sets need a SIRL or DSIRL result")
    m = tree["mixture"]
    check_world_fits_result(world, tree, args.world, args.result)
    mixture = GaussianMixture(*(jax.numpy.asarray(m[k].values) for k in ("weights", "means", "covariances")))
    first_stage = first_stage_from_tree(world, tree)
    if first_stage.n_params != m["means"].shape[1]:
        raise ValueError(
            f"world {args.world} has {world.features.shape[1]} features, giving {first_stage.n_params} reward "
            f"parameters, but result {args.result} has {m['means'].shape[1]}: it was fitted on another world"
        )
    evd_of = evd_function(world.mdp, world.true_reward)
    which = {"mean": 0, "sum": 1, "l2": 2}[args.aggregate]
    result = solution_set(
        jax.random.key(args.seed),
        mixture,
        lambda w: evd_of(first_stage.reward(w))[which],
        size=args.n,
        evd_below=args.evd_below,
        min_distance=args.min_distance,
        max_draws=args.max_draws,
    )
    rewards = (
        np.asarray(first_stage.reward(jax.numpy.asarray(result.members))).T
        if len(result.members)
        else np.zeros((0, world.mdp.n_states))
    )
    ds = xr.Dataset(
        {
            "W": (("member", "weight"), result.members),
            "reward": (("member", "state"), rewards),
            "evd": (("member",), result.evds),
        },
        attrs={
            "kind": "psirl.solutions",
            "evd_aggregate": args.aggregate,
            "evd_below": args.evd_below,
            "min_distance": args.min_distance,
            "n_requested": args.n,
            "n_drawn": result.n_drawn,
            "n_below_threshold": result.n_below_threshold,
            "n_rejected_separation": result.n_rejected_separation,
            "complete": int(result.complete),
            "seed": args.seed,
            "source": str(args.result),
        },
    )
    atomic_write(args.out, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))
    print(
        f"{len(result.members)}/{args.n} members after {result.n_drawn} draws "
        f"({result.n_below_threshold} below EVD {args.evd_below}, {result.n_rejected_separation} too close)"
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """``psirl report``: render a results folder's report.json as report.md and report.html."""
    import matplotlib

    matplotlib.use("Agg")
    from psirl.report import write_report

    for path in write_report(args.results):
        print(path)
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    """``psirl diagnose``: a summary of W, the diagnostics' warnings and, with ``--plots``, figures."""
    from psirl import checks, diagnostics
    from psirl.io import load_world
    from psirl.results import load_result

    tree = load_result(args.result)
    world = load_world(args.world) if args.world is not None else None
    if args.json:
        print(json.dumps(diagnostics.diagnose(tree), allow_nan=False))
    else:
        table = checks.summary(tree)
        shown = [c for c in table.columns if not c.startswith("mcse_")]
        print(f"method: {tree.attrs.get('method', 'unknown')}")
        if tree.attrs.get("approximation"):
            print(f"approximation: {tree.attrs['approximation']}")
        print(table[shown].to_string(float_format=lambda v: f"{v:.4g}"))
        found = checks.check(tree)
        print(f"warnings: {len(found)}" if found else "warnings: none")
        for warning in found:
            print(f"  [{warning.code}] {warning.message}")
    if args.plots is not None:
        import matplotlib

        matplotlib.use("Agg")
        from psirl.plots import write_plots

        for path in write_plots(tree, args.plots, world=world):
            log_progress(args, f"wrote {path}")
    return 0
