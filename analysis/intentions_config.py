"""The intentions experiment's configuration: its methods (roles), :class:`IntentionsConfig`, :data:`FULL` and
:data:`QUICK`, the methods' report labels and the config's checks (:mod:`psirl.analysis.intentions` runs it)."""

from __future__ import annotations

import dataclasses

from psirl.analysis.methods import METHOD_LABELS, Budget, Setting
from psirl.irl.birl import BIRLConfig
from psirl.irl.emirl import EMIRLConfig
from psirl.irl.mcem import SIRLConfig

#: The methods (roles), in report order. ``sirl_*``: SIRL with K = K_true or the paper's K, at the paper's eps or
#: the small one; at K_true = 3 the ``k3`` roles are the ``ktrue`` fits themselves.
METHODS = (
    "sirl_ktrue",
    "sirl_k3",
    "sirl_ktrue_small_eps",
    "sirl_k3_small_eps",
    "dsirl",
    "emirl",
    "maxent_default",
    "birl",
)
#: The paired baseline: MaxEnt with the converging default, one reward.
BASELINE = "maxent_default"
#: Methods with components (responsibilities, NMI / ARI).
WITH_COMPONENTS = ("sirl_ktrue", "sirl_k3", "sirl_ktrue_small_eps", "sirl_k3_small_eps", "dsirl", "emirl")
#: Methods whose K can be chosen by held-out likelihood.
SELECTABLE = ("sirl", "emirl")
#: Attempts at a layout that has the largest K's intents (a layout with too few distinct rules is redrawn).
WORLD_ATTEMPTS = 20


@dataclasses.dataclass(frozen=True)
class IntentionsConfig:
    """The intentions experiment. Defaults (= :data:`FULL`): the paper's world, ``K_true`` in {1, 2, 3}, 30 optimal
    demos of length 8 per intent (a quarter held out), 20 worlds.

    ``setting.n_demos`` is the number of demos **per intent** (a world with K intents gets ``K x n_demos``);
    ``budget`` is SIRL / DSIRL / BIRL's (:class:`psirl.analysis.methods.Budget`; its ``evd_draws`` only sets how
    many draws :func:`psirl.analysis.methods.fit_method` scores against intent 0, which this experiment does not
    report); ``emirl`` EM-MLIRL's config (its K is set per fit)."""

    setting: Setting = Setting(n_demos=30, demo_length=8)
    intents: tuple[int, ...] = (1, 2, 3)
    intent_kind: str = "rule"
    budget: Budget = Budget(evd_draws=10)
    emirl: EMIRLConfig = EMIRLConfig()
    methods: tuple[str, ...] = METHODS
    paper_components: int = 3
    small_eps: float = 0.3
    select_components: tuple[int, ...] = (1, 2, 3, 4)
    select_methods: tuple[str, ...] = SELECTABLE
    test_fraction: float = 0.25
    n_trials: int = 20
    seed: int = 0
    #: every layout is redrawn until it has this many intents with different optimal policies (``None``: the
    #: largest of :attr:`intents`); a run over part of the ``K_true`` values (``--intents``) keeps the whole
    #: run's, so its worlds, demos and fits are the whole run's (:func:`merge` joins such runs).
    layout_intents: int | None = None

    @property
    def top_intents(self) -> int:
        """The number of intents every layout supports (:attr:`layout_intents`, default ``max(intents)``)."""
        return max(self.intents) if self.layout_intents is None else int(self.layout_intents)


FULL = IntentionsConfig()
#: A first look in a few minutes on 2 cores: 2 worlds, K_true in {1, 2}, MCEM capped at 4 iterations (N_t up to
#: 160), EM-MLIRL at 30 iterations, a short NUTS run, K chosen among 1, 2, 3.
QUICK = IntentionsConfig(
    intents=(1, 2),
    budget=Budget(
        sirl=SIRLConfig(max_iterations=4, n_max=160, n_draws=200),
        birl=BIRLConfig(num_chains=2, num_warmup=150, num_samples=150),
        evd_draws=10,
    ),
    emirl=EMIRLConfig(max_iterations=30),
    select_components=(1, 2, 3),
    n_trials=2,
)


def method_labels(config: IntentionsConfig) -> dict[str, str]:
    """The report's label of each method (role)."""
    paper, small, k = config.budget.sirl.eps, config.small_eps, config.paper_components
    return {
        "sirl_ktrue": f"SIRL, K = K_true, ε = {paper:g}",
        "sirl_k3": f"SIRL, K = {k}, ε = {paper:g}",
        "sirl_ktrue_small_eps": f"SIRL, K = K_true, ε = {small:g}",
        "sirl_k3_small_eps": f"SIRL, K = {k}, ε = {small:g}",
        "dsirl": "DSIRL (its defaults)",
        "emirl": "EM-MLIRL, K = K_true",
        "maxent_default": "MaxEnt (converging default)",
        "birl": METHOD_LABELS["birl"],
    }


def check_config(config: IntentionsConfig) -> None:
    """``ValueError`` naming what is wrong with a config."""
    from psirl.intents import INTENT_KINDS

    if config.n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {config.n_trials}")
    if not config.intents or min(config.intents) < 1 or len(set(config.intents)) != len(config.intents):
        raise ValueError(f"intents must be distinct integers >= 1, got {config.intents}")
    if config.intent_kind not in INTENT_KINDS:
        raise ValueError(f"unknown intent kind {config.intent_kind!r}; choose from {', '.join(INTENT_KINDS)}")
    unknown = [m for m in config.methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    if BASELINE not in config.methods:
        raise ValueError(f"the methods must include the paired baseline {BASELINE!r}")
    if [m for m in config.select_methods if m not in SELECTABLE]:
        raise ValueError(f"select_methods must be among {', '.join(SELECTABLE)}, got {config.select_methods}")
    if config.select_methods and (not config.select_components or min(config.select_components) < 1):
        raise ValueError(f"select_components must be integers >= 1, got {config.select_components}")
    if not 0 < config.small_eps <= 1:
        raise ValueError(f"small_eps must be in (0, 1], got {config.small_eps}")
    if config.layout_intents is not None and config.layout_intents < max(config.intents):
        raise ValueError(
            f"layout_intents must be at least the largest K_true ({max(config.intents)}), got {config.layout_intents}"
        )
