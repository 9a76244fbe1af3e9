"""Worlds with several true rewards (intents), and demos from several experts (design.md section 4, "Several
intents").

A world with ``K`` intents carries ``true_rewards[intent, s]`` (:class:`psirl.mdp.World`), with
``true_rewards[0] == true_reward``; a world with one true reward carries none (``true_rewards is None``) and its
files are those of psirl before intents existed. :func:`with_intents` adds intents to a world:

- ``kind="rule"`` (objectworld only): intent 0 is the preset's rule; the others are rules of the same family,
  the colour roles permuted and the region rewards re-weighted (:func:`objectworld_rules`, tried in that order);
- ``kind="linear"``: ``K`` linear rewards ``r_k = features @ w_k`` with ``w_k ~ N(0, I)`` rescaled to a reward
  span of 2 (the span of the paper's rule), so that the linear methods can represent every intent exactly.

Intents must be told apart by what an expert does: a candidate is kept only when the optimal policy of every
kept intent loses value under the candidate's reward and the candidate's optimal policy loses value under every
kept intent's reward (:func:`policy_gaps`, at least :data:`MIN_POLICY_GAP` of the value scale); a rule that
fails is skipped, a linear draw that fails is drawn again, and a world that cannot get ``K`` such intents is an
error naming why.

Demos from several experts: :func:`check_intent_weights` here; :func:`psirl.demos.intent_policies` and
:func:`psirl.demos.sample_intent_demos` draw them. The labels ``intent[demo]`` travel beside the
:class:`~psirl.mdp.Demos` (saved in the demos file, :func:`psirl.io.save_demos`); fits never read them.
"""

from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl.choices import INTENT_KINDS
from psirl.mdp import World, check_world

__all__ = [
    "INTENT_KINDS",
    "INTENT_STREAM",
    "MIN_POLICY_GAP",
    "IntentRule",
    "objectworld_rules",
    "policy_gaps",
    "with_intents",
    "n_intents",
    "intent_rewards",
    "require_intents",
    "check_n_intents",
    "check_intent_weights",
]

#: ``jax.random.fold_in`` stream of the intents' draws (linear intents) under a world's key, so that the world's
#: own draws (its objects and colours) do not change when intents are added.
INTENT_STREAM = 0x1A7E

#: Smallest value loss, as a fraction of the value scale ``span(r_i) / (1 - gamma)``, that one intent's optimal
#: policy must suffer under another intent's reward (both ways) for the two to count as different experts. On
#: the paper's world (scale 20) this is a mean EVD of 0.2, about MaxEnt's converged EVD there (design.md
#: section 7): intents closer than that could not be told apart by the methods' own error.
MIN_POLICY_GAP = 0.01

#: Draws tried per linear intent before giving up.
MAX_LINEAR_DRAWS = 100


class IntentRule(NamedTuple):
    """One objectworld rule (:func:`psirl.envs.objectworld.rule_reward`): ``reward_both`` near outer colours
    ``colours[0]`` and ``colours[1]``, ``reward_first`` near only the first, 0 elsewhere."""

    colours: tuple[int, int]
    reward_both: float
    reward_first: float


def objectworld_rules(preset: str = "sirl", n_colours: int = 2) -> list[IntentRule]:
    """The candidate rules of an objectworld, in the order :func:`with_intents` tries them.

    The preset's region rewards ``(both, first)`` for each ordered pair of outer colours (``(0, 1)``: the preset's
    rule, intent 0; ``(1, 0)``: the colour roles swapped; then the other pairs), then the same pairs with
    ``(-both, -first)`` (near the first colour only is good, near both is bad), then with ``(both, -first)`` (near
    the first colour is good in both regions; on dense layouts often close to constant, so tried last). Rules that
    are constant on a layout, or too close to a kept one, are skipped by :func:`with_intents`.
    """
    from psirl.envs.objectworld import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"unknown objectworld preset {preset!r}; valid presets are {sorted(PRESETS)}")
    both, first = float(PRESETS[preset]["reward_both"]), float(PRESETS[preset]["reward_first"])
    pairs = [(0, 1), (1, 0)]
    pairs += [(a, b) for a in range(n_colours) for b in range(n_colours) if a != b and (a, b) not in pairs]
    weights = [(both, first), (-both, -first), (both, -first)]
    rules = []
    for w in weights:  # permutations of the preset's rewards first, then the re-weightings
        rules += [IntentRule(pair, *w) for pair in pairs]
    return rules


def policy_gaps(mdp, rewards) -> np.ndarray:
    """``gap[i, j]``: the mean EVD of reward ``j``'s optimal policy under reward ``i`` (:func:`psirl.metrics.evd`),
    over the value scale ``span(r_i) / (1 - gamma)`` (0 where reward ``i`` is constant). ``rewards[K, S]``."""
    from psirl.metrics import evd_function

    r = np.asarray(rewards, dtype=np.float32)
    k = r.shape[0]
    gaps = np.zeros((k, k))
    for i in range(k):
        span = float(np.ptp(r[i]))
        if span == 0:
            continue
        evd_of = evd_function(mdp, jnp.asarray(r[i]))
        gaps[i] = np.asarray(evd_of(jnp.asarray(r.T)).mean) / (span / (1.0 - float(mdp.discount)))
    np.fill_diagonal(gaps, 0.0)
    return gaps


def _distinct(mdp, kept: list[np.ndarray], candidate: np.ndarray, min_gap: float) -> bool:
    if np.ptp(candidate) == 0:
        return False
    gaps = policy_gaps(mdp, np.stack([*kept, candidate]))
    return bool(np.all(gaps[-1, :-1] >= min_gap) and np.all(gaps[:-1, -1] >= min_gap))


def check_n_intents(n_intents) -> int:
    """``n_intents`` as an int ``>= 1`` (``ValueError`` otherwise)."""
    if isinstance(n_intents, bool) or not isinstance(n_intents, numbers.Integral) or n_intents < 1:
        raise ValueError(f"the number of intents K must be an integer >= 1, got {n_intents!r}")
    return int(n_intents)


def with_intents(
    key: jax.Array, world: World, n_intents: int, *, kind: str = "rule", min_gap: float = MIN_POLICY_GAP
) -> World:
    """``world`` with ``n_intents`` true rewards ``true_rewards[intent, s]`` (see the module docstring).

    Parameters
    ----------
    key : jax.random key
        Draws the linear intents (``kind="linear"``); the rules draw nothing.
    world : World
        An objectworld for ``kind="rule"``; any world with features for ``"linear"``.
    n_intents : int
        K >= 1. ``K = 1`` with ``kind="rule"`` returns ``world`` itself (one intent: the preset's rule).
    kind : {"rule", "linear"}
    min_gap : float
        :data:`MIN_POLICY_GAP`.

    Returns
    -------
    World
        ``true_rewards`` float32 ``[K, S]``, ``true_reward = true_rewards[0]`` and ``settings["intents"]``: the
        kind and the rules (``[[colour, colour, both, first], ...]``) or the linear weights ``w[intent, feature]``.

    Raises
    ------
    ValueError
        On K < 1, an unknown kind, ``kind="rule"`` on a world that is not an objectworld, or when fewer than K
        intents with different optimal policies can be found (naming how many were).
    """
    k = check_n_intents(n_intents)
    if kind not in INTENT_KINDS:
        raise ValueError(f"unknown intent kind {kind!r}; valid kinds are {', '.join(INTENT_KINDS)}")
    settings = world.settings if isinstance(world.settings, dict) else {}
    if kind == "rule":
        if k == 1:
            return world
        return _rule_intents(world, k, settings, min_gap)
    return _linear_intents(key, world, k, settings, min_gap)


def _rule_intents(world: World, k: int, settings: dict, min_gap: float) -> World:
    from psirl.envs.objectworld import rule_reward

    if settings.get("env") != "objectworld":
        raise ValueError(
            f"intent kind 'rule' permutes objectworld's colour roles; this world is {settings.get('env')!r}: use "
            "kind 'linear'"
        )
    preset, n_colours = settings["preset"], int(settings.get("n_colours", 2))
    objects = np.asarray(world.objects).reshape(-1, 4)
    kept = [np.asarray(world.true_reward, dtype=np.float64)]
    rules = objectworld_rules(preset, n_colours)
    chosen = [rules[0]]
    for rule in rules[1:]:
        if len(kept) == k:
            break
        candidate = rule_reward(
            objects,
            world.grid_size,
            preset,
            colours=rule.colours,
            reward_both=rule.reward_both,
            reward_first=rule.reward_first,
        )
        if _distinct(world.mdp, kept, candidate, min_gap):
            kept.append(candidate)
            chosen.append(rule)
    if len(kept) < k:
        raise ValueError(
            f"this objectworld layout gives only {len(kept)} rules with different optimal policies (of "
            f"{len(rules)} candidates, min gap {min_gap:g}), {k} intents asked: use more colours (--n-colours), "
            "more objects, or intent kind 'linear'"
        )
    record = {"kind": "rule", "rules": [[*r.colours, r.reward_both, r.reward_first] for r in chosen]}
    return _attach(world, np.stack(kept), settings, record)


def _linear_intents(key, world: World, k: int, settings: dict, min_gap: float) -> World:
    features = np.asarray(world.features, dtype=np.float64)
    kept, weights = [], []
    for intent in range(k):
        for attempt in range(MAX_LINEAR_DRAWS):
            draw_key = jax.random.fold_in(jax.random.fold_in(key, intent), attempt)
            w = np.asarray(jax.random.normal(draw_key, (features.shape[1],)), dtype=np.float64)
            span = float(np.ptp(features @ w))
            if not span > 0 or not math.isfinite(span):
                continue
            w = w * (2.0 / span)
            reward = (features @ w).astype(np.float32)
            if not kept or _distinct(world.mdp, kept, reward, min_gap):
                kept.append(reward)
                weights.append(w)
                break
        else:
            raise ValueError(
                f"no linear intent {intent} with an optimal policy different from the {len(kept)} before it in "
                f"{MAX_LINEAR_DRAWS} draws (min gap {min_gap:g}): the features may not tell the rewards apart"
            )
    record = {"kind": "linear", "weights": np.stack(weights).astype(np.float32).tolist()}
    return _attach(world, np.stack(kept), settings, record)


def _attach(world: World, rewards: np.ndarray, settings: dict, record: dict) -> World:
    rewards = jnp.asarray(rewards, dtype=jnp.float32)
    out = world._replace(
        true_reward=rewards[0],
        true_rewards=rewards,
        settings={**settings, "intents": {"n_intents": int(rewards.shape[0]), **record}},
    )
    return check_world(out)


def n_intents(world: World) -> int:
    """The number of true rewards of a world (1 for a world without ``true_rewards``)."""
    return 1 if world.true_rewards is None else int(np.shape(world.true_rewards)[0])


def intent_rewards(world: World) -> np.ndarray:
    """``true_rewards[intent, s]`` of a world; ``true_reward[None]`` for a one-intent world."""
    if world.true_rewards is None:
        return np.asarray(world.true_reward)[None]
    return np.asarray(world.true_rewards)


def require_intents(world: World, what: str) -> np.ndarray:
    """``true_rewards[intent, s]`` of a world with at least two intents, else a ``ValueError`` saying that
    ``what`` (a multiple-intention metric) needs one."""
    if n_intents(world) < 2:
        raise ValueError(
            f"{what} needs a world with several intents (true_rewards[intent, state], K >= 2), but this world has "
            "one true reward: build it with psirl world --intents K (psirl.intents.with_intents), or use EVD"
        )
    return intent_rewards(world)


def check_intent_weights(weights, n_intents: int) -> np.ndarray:
    """The probability of each intent, float64 ``[K]``: one finite non-negative weight per intent, summing to 1
    within 1e-6 (``ValueError`` naming what is wrong)."""
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (int(n_intents),):
        raise ValueError(f"intent weights: the world has {n_intents} intent(s), got {w.size} weight(s)")
    if not np.all(np.isfinite(w)) or w.min() < 0:
        raise ValueError(f"intent weights must be finite and non-negative, got {w.tolist()}")
    if abs(w.sum() - 1.0) > 1e-6:
        raise ValueError(f"intent weights must sum to 1, got {' + '.join(f'{v:g}' for v in w)} = {w.sum():g}")
    return w
