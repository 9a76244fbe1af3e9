"""The choice tables that the library and the command line share, in one module that imports nothing heavy.

``psirl --help`` and ``psirl world`` must not import JAX, so the argument parser cannot read these tables from
the library modules that use them (those import JAX). Both import them from here instead: each table below is
the one source of its choices, re-exported where the library documents it.

- :data:`OBJECTWORLD_PRESETS`: the objectworld presets and their settings (:func:`psirl.envs.objectworld`,
  ``psirl world --preset``), also :data:`psirl.envs.PRESETS`.
- :data:`OBJECTWORLD_FEATURES`: objectworld feature kinds (``psirl world --features``).
- :data:`EXPERTS`: the experts demonstrations are drawn from (:func:`psirl.demos.expert_policy`,
  ``psirl demos --expert``).
- :data:`GYM_REWARDS`: how a gymnasium environment's rewards become a true reward
  (:func:`psirl.envs.gymnasium.from_env`, ``psirl world --gym-reward``).
- :data:`INTENT_KINDS`: how a world's further true rewards are made (:func:`psirl.intents.with_intents`,
  ``psirl world --intent-kind``).
- :data:`GRADIENT_SCALES`: the likelihood scales the fits ascend (:data:`psirl.likelihood.GRADIENT_SCALES`,
  ``--gradient-scale`` of ``psirl fit``, ``psirl compare`` and ``psirl experiment``).
"""

from __future__ import annotations

__all__ = ["OBJECTWORLD_PRESETS", "OBJECTWORLD_FEATURES", "EXPERTS", "GYM_REWARDS", "GRADIENT_SCALES", "INTENT_KINDS"]

#: How the intents of a world with several true rewards are made (design.md section 4, "Several intents"):
#: ``"rule"``, objectworld's rule with the colour roles permuted or re-weighted; ``"linear"``, linear rewards in
#: the features.
INTENT_KINDS = ("rule", "linear")

#: ``"mean"`` (default) ascends ``(1/|O|) log g(O | W)``, ``"sum"`` ascends ``log g(O | W)`` (design.md section 6).
GRADIENT_SCALES = ("mean", "sum")

#: Settings of each objectworld preset.
#:
#: - ``wind``, ``wind_mode``: dynamics (see :func:`~psirl.envs.gridworld.grid_transitions`).
#: - ``placement``: ``"count"`` (``n_objects`` at distinct uniform cells) or ``"bernoulli"`` (each cell holds
#:   an object with probability ``object_prob``).
#: - ``metric``, ``strict``, ``radius``: a state is "near" outer colour c if its ``metric`` distance to such
#:   an object is ``< radius[c]`` (``strict``) or ``<= radius[c]``.
#: - ``reward_both``, ``reward_first``: reward when near both colours 0 and 1 / only colour 0 (else 0).
#: - ``discrete_offset``: discrete indicators use ``d = 1 .. N + discrete_offset``.
OBJECTWORLD_PRESETS: dict[str, dict] = {
    "sirl": {
        "wind": 0.3,
        "wind_mode": "uniform",
        "placement": "count",
        "object_prob": None,
        "metric": "manhattan",
        "strict": False,
        "radius": (3.0, 2.0),
        "reward_both": 1.0,
        "reward_first": -1.0,
        "discrete_offset": 0,
    },
    "levine": {
        "wind": 0.3,
        "wind_mode": "others",
        "placement": "bernoulli",
        "object_prob": 0.05,
        "metric": "euclidean",
        "strict": True,
        "radius": (3.0, 2.0),
        "reward_both": 5.0,
        "reward_first": -10.0,
        "discrete_offset": -1,
    },
}

#: Objectworld feature kinds.
OBJECTWORLD_FEATURES = ("continuous", "discrete")

#: Experts of :func:`psirl.demos.expert_policy`.
EXPERTS = ("optimal", "boltzmann", "noisy")

#: ``reward=`` choices of :func:`psirl.envs.gymnasium.from_env`.
GYM_REWARDS = ("auto", "none")
