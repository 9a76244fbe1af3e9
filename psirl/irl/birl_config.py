"""The settings of a BIRL fit (:class:`BIRLConfig`).

:mod:`psirl.irl.birl` (MCMC) and :mod:`psirl.irl.birl_svi` (variational inference) both read them;
:mod:`psirl.irl.birl` re-exports every name.
"""

from __future__ import annotations

import dataclasses

from psirl.config import option
from psirl.planning import PLANNING_TOL

__all__ = [
    "SAMPLERS",
    "INFERENCES",
    "GUIDES",
    "CHAIN_METHODS",
    "CHAIN_METHOD",
    "PRIORS",
    "BIRLConfig",
]

SAMPLERS = ("nuts", "policywalk")

#: How a BIRL fit infers the posterior: an MCMC sampler (:data:`SAMPLERS`) or variational inference
#: (``"svi"``: NumPyro's SVI with an automatic guide, :mod:`psirl.irl.birl_svi`).
INFERENCES = (*SAMPLERS, "svi")

#: SVI guides (:mod:`numpyro.infer.autoguide`): ``normal`` = ``AutoNormal`` (mean-field), ``lowrank`` =
#: ``AutoLowRankMultivariateNormal``, ``delta`` = ``AutoDelta`` (a point: the MAP).
GUIDES = ("normal", "lowrank", "delta")
CHAIN_METHODS = ("mapped", "sequential", "vectorized", "parallel")

#: Prior families over each reward weight (:func:`psirl.models.birl.weight_prior`).
PRIORS = ("normal", "laplace")

#: Default chain method (the fastest on the paper's world: :mod:`psirl.irl.birl`, docs/design.md section 12).
CHAIN_METHOD = "mapped"


# ----------------------------------------------------------------------------------------------- fitting


@dataclasses.dataclass(frozen=True)
class BIRLConfig:
    """Settings of a BIRL fit (recorded in the result's attrs).

    ``inference`` chooses NUTS, PolicyWalk (MCMC) or SVI (variational: :mod:`psirl.irl.birl_svi`, which
    reads the ``svi_*`` fields and ``guide``; the chain fields are MCMC's). ``beta``, ``prior``, ``prior_scale``
    define the posterior (:func:`psirl.models.birl.model`); ``planning_tol``
    fixes the number of value-iteration backups ``K = ceil(log(tol) / log(gamma))``. NUTS: ``target_accept_prob``,
    ``max_tree_depth``, ``dense_mass``. PolicyWalk: ``step_size`` (the grid step delta) and ``bound`` (R).
    ``num_warmup`` is NUTS's adaptation phase, PolicyWalk's burn-in (no adaptation: choose ``step_size``
    near the posterior's per-weight standard deviation; an acceptance rate of 0.2-0.6 is a good range, and
    ``thinning`` saves memory on long walks). The default 0.1 suits the paper's world (posterior standard
    deviations 0.1-0.2 at beta = 1, acceptance about 0.6).
    """

    inference: str = option(
        "nuts", "inference: an MCMC sampler (nuts, policywalk) or variational inference (svi)", choices=INFERENCES
    )
    num_chains: int = option(4, "number of chains", flag="--chains", minimum=1)
    num_warmup: int = option(500, "warm-up (NUTS) / burn-in steps per chain", flag="--warmup", minimum=0)
    num_samples: int = option(1000, "steps per chain after warm-up, before thinning", cli=False)
    thinning: int = option(1, "keep every THIN-th step: DRAWS * THIN steps per chain", flag="--thin", minimum=1)
    chain_method: str = option(
        CHAIN_METHOD,
        "how chains run (mapped: one after the other in one compiled program; no progress bar)",
        choices=CHAIN_METHODS,
    )
    beta: float = option(1.0, "Boltzmann inverse temperature of the expert")
    prior: str = option("normal", "prior over each weight", choices=PRIORS)
    prior_scale: float = option(1.0, "prior standard deviation / Laplace scale")
    planning_tol: float = option(PLANNING_TOL, "gamma^K bound fixing the value-iteration backups K")
    target_accept_prob: float = option(0.8, "NUTS target acceptance probability", flag="--target-accept")
    max_tree_depth: int = option(10, "NUTS maximum tree depth", minimum=1)
    dense_mass: bool = option(False, "NUTS dense mass matrix")
    step_size: float = option(0.1, "PolicyWalk grid step delta")
    bound: float | None = option(None, "PolicyWalk box |W_d| <= BOUND", type=float, default_text="unbounded")
    guide: str = option("normal", "SVI guide (normal: mean-field Gaussian; lowrank; delta: MAP)", choices=GUIDES)
    svi_steps: int = option(1000, "SVI optimisation steps of the kept restart", minimum=1)
    svi_learning_rate: float = option(
        0.05, "SVI Adam learning rate (cosine decay to a tenth at the last step)", flag="--svi-lr"
    )
    svi_restarts: int = option(8, "SVI restarts from prior draws; the best ELBO is kept", minimum=1)
    svi_screen_steps: int = option(200, "SVI steps every restart runs before the best one goes on", minimum=1)
    svi_draws: int = option(1000, "posterior draws from the SVI guide (1 for the delta guide)", minimum=1)

    def __post_init__(self):
        checks = [
            (self.inference in INFERENCES, f"inference must be one of {', '.join(INFERENCES)}"),
            (self.num_chains >= 1, "num_chains must be >= 1"),
            (self.num_warmup >= 0, "num_warmup must be >= 0"),
            (self.num_samples >= 1, "num_samples must be >= 1"),
            (self.thinning >= 1, "thinning must be >= 1"),
            (self.chain_method in CHAIN_METHODS, f"chain_method must be one of {', '.join(CHAIN_METHODS)}"),
            (self.beta > 0, "beta must be > 0"),
            (self.prior in PRIORS, f"prior must be one of {', '.join(PRIORS)}"),
            (self.prior_scale > 0, "prior_scale must be > 0"),
            (0 < self.planning_tol < 1, "planning_tol must be in (0, 1)"),
            (0 < self.target_accept_prob < 1, "target_accept_prob must be in (0, 1)"),
            (self.max_tree_depth >= 1, "max_tree_depth must be >= 1"),
            (self.step_size > 0, "step_size must be > 0"),
            (self.bound is None or self.bound >= self.step_size, "bound must be >= step_size"),
            (self.guide in GUIDES, f"guide must be one of {', '.join(GUIDES)}"),
            (self.svi_steps >= 1, "svi_steps must be >= 1"),
            (self.svi_learning_rate > 0, "svi_learning_rate must be > 0"),
            (self.svi_restarts >= 1, "svi_restarts must be >= 1"),
            (self.svi_screen_steps >= 1, "svi_screen_steps must be >= 1"),
            (self.svi_draws >= 1, "svi_draws must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"BIRLConfig: {message}")
