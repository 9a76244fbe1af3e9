"""Environments: builders returning :class:`psirl.mdp.World` (design.md section 4)."""

from psirl.envs.gridworld import grid_transitions, gridworld
from psirl.envs.objectworld import PRESETS, objectworld, objectworld_from_objects

__all__ = ["PRESETS", "grid_transitions", "gridworld", "objectworld", "objectworld_from_objects"]
