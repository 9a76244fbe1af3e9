"""The user's own worlds and demonstrations: ``psirl world --gym`` and ``psirl demos --from-episodes``.

::

    psirl world --gym FrozenLake-v1 --gym-kwargs '{"map_name": "8x8", "is_slippery": true}' --out world.nc
    psirl demos world.nc --from-episodes episodes.json --out demos.nc

A world without a true reward (``psirl world --gym ... --gym-reward none``, :func:`has_true_reward`) has no
EVD: demos then come from recorded episodes and fits are judged on held-out demos
(:mod:`psirl.cli.evaluation`).
"""

from __future__ import annotations

import argparse
import json

from psirl.choices import GYM_REWARDS
from psirl.cli.options import UsageError

__all__ = [
    "has_true_reward",
    "add_world_gym_arguments",
    "world_from_gym",
    "demos_from_episodes",
]


def has_true_reward(world) -> bool:
    """False for worlds built without a reward (``settings["has_true_reward"] = False``)."""
    return bool(world.settings.get("has_true_reward", True))


# -------------------------------------------------------------------------------------------------- world


def add_world_gym_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--gym``, ``--gym-kwargs`` and ``--gym-reward`` options of ``psirl world``."""
    add = parser.add_argument
    add(
        "--gym",
        default=None,
        metavar="ENV_ID",
        help="build the world from a gymnasium environment's tabular model (env.unwrapped.P), e.g. FrozenLake-v1, "
        "Taxi-v4, CliffWalking-v1; needs the [gym] extra. Features: one-hot states; the objectworld options "
        "are not used",
    )
    add("--gym-kwargs", default=None, metavar="JSON", help="keyword arguments of gymnasium.make, as a JSON object")
    add(
        "--gym-reward",
        choices=GYM_REWARDS,
        default="auto",
        help="auto: the environment's rewards mapped to state rewards by arrival state (psirl.envs.gymnasium); "
        "none: no true reward (no EVD) (default: auto)",
    )


def world_from_gym(args: argparse.Namespace):
    """The world of ``psirl world --gym``."""
    if args.objects is not None or args.n_objects is not None:
        raise UsageError("--gym builds the world from the environment: not with --objects or --n-objects")
    kwargs = {}
    if args.gym_kwargs is not None:
        try:
            kwargs = json.loads(args.gym_kwargs)
        except json.JSONDecodeError as err:
            raise UsageError(f"--gym-kwargs is not valid JSON ({err})") from None
        if not isinstance(kwargs, dict):
            raise UsageError(f"--gym-kwargs must be a JSON object, got {type(kwargs).__name__}")
    from psirl.envs.gymnasium import make_world

    return make_world(args.gym, env_kwargs=kwargs, discount=args.discount, reward=args.gym_reward)


# -------------------------------------------------------------------------------------------------- demos


def demos_from_episodes(args: argparse.Namespace, world):
    """The demos of ``psirl demos --from-episodes``, checked against the world (ranges and dynamics)."""
    from psirl.demos import load_episodes
    from psirl.mdp import check_demo_dynamics

    demos = load_episodes(args.from_episodes, world=world)
    try:
        check_demo_dynamics(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"episodes file {args.from_episodes} does not fit world {args.world}: {err}") from None
    return demos
