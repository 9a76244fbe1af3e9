"""Warnings about a result DataTree of any method (design.md sections 8 and 11): :func:`summary`, the ArviZ
summary of the reward weights the checks read, and :func:`check`.

A list of :class:`Finding` s ``(code, message, threshold)``. Which checks run depends on
  what the tree holds, not on its method name alone:

  ==============================  ===============================================================  ==========
  code                            fires when                                                       applies to
  ==============================  ===============================================================  ==========
  ``rhat``                        rank-normalised split R-hat > :data:`RHAT_MAX` (or undefined)    MCMC
  ``ess_bulk`` / ``ess_tail``     ESS < :data:`ESS_MIN_PER_CHAIN` x chains (or undefined)          MCMC
  ``divergences``                 more than :data:`MAX_DIVERGENCES` divergent transitions          MCMC
  ``few_chains``                  fewer than :data:`MIN_CHAINS` chains                             MCMC
  ``mcem_not_converged``          MCEM stopping rule never held (``mcem`` attrs ``converged=0``)   SIRL/DSIRL
  ``em_not_converged``            the last iteration's EM hit ``max_em_iter``                      SIRL/DSIRL
  ``empty_component``             ``n_empty > 0`` at the last iteration, or ``alpha_k N_t`` below  SIRL/DSIRL
                                  :data:`psirl.mixture.EMPTY_COMPONENT_THRESHOLD`
  ``collapsed_component``         ``alpha_k`` < :data:`COMPONENT_WEIGHT_MIN`, or the smallest      SIRL/DSIRL
                                  eigenvalue of ``Sigma_k`` < :data:`COLLAPSE_EIG_FACTOR` x
                                  ``reg_covar``
  ``near_singular_covariance``    condition number of ``Sigma_k`` > :data:`COND_MAX` (or not       SIRL/DSIRL
                                  positive definite)
  ``nonfinite_samples``           first-stage samples were non-finite (``mcem/n_nonfinite``)       SIRL/DSIRL
  ``first_stage_diverging``       log g fell during some samples' m-step ascent                    SIRL/DSIRL
                                  (``mcem/n_falling > 0``): the step is too large
  ``degenerate_component``        EM refused a covariance update (not positive definite in         SIRL/DSIRL
                                  float32; ``mcem/em_degenerate > 0`` after the first iteration)
  ``elbo_not_converged``          the ELBO's relative change over its last window is above         BIRL (SVI)
                                  :data:`psirl.irl.birl_svi.ELBO_REL_TOL`
  ``svi_single_restart_mode``     no other restart came within                                     BIRL (SVI)
                                  :data:`psirl.irl.birl_svi.RESTART_AGREEMENT_NATS` of the best
  ``optimizer_not_converged``     ``optimization`` attrs ``converged=0``                           MaxEnt
  ``optimizer_diverging``         the log-likelihood trace ends below where it started             MaxEnt
  ``lbfgs_not_converged``         the kept L-BFGS restart stopped at its iteration cap (or         GPIRL
                                  non-finite), not on ``grad_tol`` / ``rel_tol``
  ``restarts_disagree``           no other restart ended within                                    GPIRL
                                  :data:`psirl.irl.gpirl.RESTART_AGREEMENT_RTOL` of the best
                                  objective: the objective has several optima
  ``nonfinite_values``            NaN/inf in posterior, mixture or optimization arrays             all
  ==============================  ===============================================================  ==========

  A result is treated as MCMC when its posterior has more than one draw and either its ``sample_stats``
  has ``diverging`` or its ``method`` attribute is ``"birl"``. SIRL's posterior draws are i.i.d. draws
  from the fitted mixture, so R-hat/ESS say nothing about them and are not checked; neither are a BIRL SVI
  fit's (root attr ``inference="svi"``), draws from its variational guide, labelled as an approximation.

The thresholds are named constants with their sources.
"""

from __future__ import annotations

import warnings as _warnings
from typing import NamedTuple

import numpy as np
import xarray as xr

from psirl.jsonsafe import jsonsafe
from psirl.mixture import EMPTY_COMPONENT_THRESHOLD
from psirl.results import is_mcmc, posterior_group, result_config, result_group

__all__ = [
    "Finding",
    "RHAT_MAX",
    "ESS_MIN_PER_CHAIN",
    "MIN_CHAINS",
    "MAX_DIVERGENCES",
    "COMPONENT_WEIGHT_MIN",
    "COLLAPSE_EIG_FACTOR",
    "COND_MAX",
    "DEFAULT_REG_COVAR",
    "summary",
    "check",
]


def json_number(value):
    """A number as JSON (:func:`psirl.jsonsafe.jsonsafe`: NaN -> ``None``; a bool as 0/1)."""
    value = jsonsafe(value)
    return int(value) if isinstance(value, bool) else value


# ------------------------------------------------------------------------------------------ thresholds

#: R-hat above this flags non-convergence. Vehtari, Gelman, Simpson, Carpenter & Buerkner (2021),
#: "Rank-normalization, folding, and localization: an improved R-hat for assessing convergence of MCMC",
#: Bayesian Analysis 16(2), 667-718, Section 4: use the sample only if R-hat < 1.01.
RHAT_MAX = 1.01

#: Bulk and tail ESS must each be at least this many per chain (400 in total with the recommended four
#: chains). Vehtari et al. (2021), Section 4: "ESS > 400" with four chains, i.e. 100 per chain, so that
#: R-hat and the MCSE estimates themselves are reliable.
ESS_MIN_PER_CHAIN = 100

#: Fewer chains than this flags the run: R-hat needs several chains started apart to detect
#: non-mixing. Vehtari et al. (2021), Section 4: "we recommend running at least four chains".
MIN_CHAINS = 4

#: Any divergent transition flags the run: HMC divergences mean the sampler could not follow the
#: posterior's geometry and estimates may be biased. Betancourt (2017), "A conceptual introduction to
#: Hamiltonian Monte Carlo", arXiv:1701.02434, Section 6.2; Stan's default diagnostics warn on any.
MAX_DIVERGENCES = 0

#: A mixture component with less mass than this is *collapsed*: it is expected to supply fewer than one
#: of the 1000 posterior draws SIRL saves by default (``SIRLConfig.n_draws``), so it no longer describes
#: the reward distribution. (Not from the paper; a psirl choice.)
COMPONENT_WEIGHT_MIN = 1e-3

#: A component whose covariance has an eigenvalue below this multiple of ``reg_covar`` has collapsed onto
#: a point or a subspace: EM's M step adds ``reg_covar * I`` to every covariance (psirl.mixture, as
#: scikit-learn), so the smallest possible eigenvalue is ``reg_covar`` itself. (A psirl choice.)
COLLAPSE_EIG_FACTOR = 10.0

#: Covariances with a condition number above this are near-singular *in float32*, the precision the
#: mixtures are fitted and stored in: a Cholesky solve's relative error is about ``cond * u``
#: (Higham 2002, "Accuracy and Stability of Numerical Algorithms", Section 10.1), and float32's
#: ``u = 2**-24 ~ 6e-8``, so at ``cond ~ 1e7`` no correct digit is left in densities and draws.
COND_MAX = 1e7

#: ``reg_covar`` assumed when a result's config does not record one (SIRLConfig's default, design.md
#: section 7).
DEFAULT_REG_COVAR = 1e-6


class Finding(NamedTuple):
    """One diagnostic warning: a stable ``code`` (see the module table), a human ``message``, and the
    ``threshold`` it was judged against (``None`` where there is none). Named ``Finding`` so as not to shadow
    the builtin ``Warning``; its JSON form (:meth:`as_dict`) keeps the keys ``code, message, threshold``."""

    code: str
    message: str
    threshold: float | None

    def as_dict(self) -> dict:
        return {"code": self.code, "message": self.message, "threshold": json_number(self.threshold)}


# --------------------------------------------------------------------------------------------- summary


def summary(tree: xr.DataTree, *, ci_prob: float | None = None, var_name: str = "W"):
    """ArviZ summary of the reward weights: a ``pandas.DataFrame``, one row per weight (``W[0]``, ...),
    columns ``mean, sd, eti{ci}_lb, eti{ci}_ub, ess_bulk, ess_tail, r_hat, mcse_mean, mcse_sd`` (the
    interval is ArviZ's default, an 89% equal-tailed interval, unless ``ci_prob`` is given). Values are
    not rounded. Undefined statistics (sd/ESS/R-hat of a single draw, R-hat of one chain) are NaN.
    """
    from arviz_stats import summary as az_summary

    post = posterior_group(tree)
    if var_name not in post.data_vars:
        raise ValueError(f"result has no posterior variable {var_name!r}")
    data = xr.DataTree.from_dict({"posterior": post[[var_name]]})
    with _warnings.catch_warnings():
        # constant or single draws: ArviZ computes 0/0 and returns NaN, which is the documented answer
        _warnings.simplefilter("ignore", RuntimeWarning)
        return az_summary(data, var_names=[var_name], ci_prob=ci_prob, round_to="none")


# ----------------------------------------------------------------------------------------------- check


def _fmt(value) -> str:
    return "undefined" if value is None or not np.isfinite(value) else f"{value:.4g}"


def _worst(labels, values, *, largest: bool) -> str:
    """``"<value> at <label>"`` for the worst value (NaN counts as worst)."""
    values = np.asarray(values, dtype=float)
    key = np.where(np.isnan(values), np.inf if largest else -np.inf, values)
    i = int(np.argmax(key) if largest else np.argmin(key))
    return f"{_fmt(values[i])} at {labels[i]}"


def _check_mcmc(tree: xr.DataTree) -> list[Finding]:
    out: list[Finding] = []
    post = posterior_group(tree)
    n_chains = int(post.sizes.get("chain", 1))
    if n_chains < MIN_CHAINS:
        out.append(
            Finding(
                "few_chains",
                f"{n_chains} chain(s); at least {MIN_CHAINS} are recommended to assess convergence "
                "(Vehtari et al. 2021)",
                MIN_CHAINS,
            )
        )
    table = summary(tree)
    labels = list(table.index)
    n_weights = len(labels)
    if n_chains >= 2:  # R-hat is undefined for one chain (reported as few_chains above)
        rhat = table["r_hat"].to_numpy(dtype=float)
        bad = ~(rhat <= RHAT_MAX)  # NaN (e.g. every chain constant) counts as failing
        if bad.any():
            out.append(
                Finding(
                    "rhat",
                    f"R-hat above {RHAT_MAX} for {int(bad.sum())} of {n_weights} weights "
                    f"(largest {_worst(labels, rhat, largest=True)}): the chains have not mixed",
                    RHAT_MAX,
                )
            )
    floor = ESS_MIN_PER_CHAIN * n_chains
    for column, kind in (("ess_bulk", "bulk"), ("ess_tail", "tail")):
        ess = table[column].to_numpy(dtype=float)
        bad = ~(ess >= floor)
        if bad.any():
            out.append(
                Finding(
                    column,
                    f"{kind} ESS below {floor} ({ESS_MIN_PER_CHAIN} per chain x {n_chains}) for "
                    f"{int(bad.sum())} of {n_weights} weights (smallest {_worst(labels, ess, largest=False)})",
                    float(floor),
                )
            )
    stats = result_group(tree, "sample_stats")
    if stats is not None and "diverging" in stats.data_vars:
        diverging = np.asarray(stats["diverging"].values)
        n_div = int(np.sum(diverging.astype(bool)))
        if n_div > MAX_DIVERGENCES:
            out.append(
                Finding(
                    "divergences",
                    f"{n_div} divergent transition(s) of {diverging.size}: estimates may be biased "
                    "(reparameterise or raise target_accept_prob)",
                    MAX_DIVERGENCES,
                )
            )
    return out


def _last(ds: xr.Dataset, name: str):
    if name not in ds.data_vars or ds[name].size == 0:
        return None
    return np.asarray(ds[name].values).reshape(-1)[-1]


def _check_mcem(tree: xr.DataTree, config: dict) -> list[Finding]:
    mcem = result_group(tree, "mcem")
    out: list[Finding] = []
    if mcem is None:
        return out
    eps_mcem = config.get("eps_mcem")
    converged = mcem.attrs.get("converged", tree.attrs.get("converged"))
    if converged is not None and not int(converged):
        n_iter = mcem.attrs.get("n_iterations", mcem.sizes.get("iteration", "?"))
        change = _last(mcem, "relative_change")
        out.append(
            Finding(
                "mcem_not_converged",
                f"MCEM stopped after {n_iter} iterations without meeting its stopping rule "
                f"(relative change {_fmt(change)} at the last iteration, threshold eps_mcem={_fmt(eps_mcem)}, "
                f"needed {config.get('n_consecutive', '?')} times in a row)",
                None if eps_mcem is None else float(eps_mcem),
            )
        )
    em_converged = _last(mcem, "em_converged")
    if em_converged is not None and not bool(em_converged):
        max_em = config.get("max_em_iter")
        out.append(
            Finding(
                "em_not_converged",
                f"the last iteration's EM stopped at {_last(mcem, 'em_iterations')} iterations without "
                f"converging (tolerance {_fmt(config.get('em_tol'))})",
                None if max_em is None else float(max_em),
            )
        )
    remedy = _remedy(config)
    n_nonfinite = np.asarray(mcem["n_nonfinite"].values) if "n_nonfinite" in mcem.data_vars else np.zeros(0)
    if np.sum(n_nonfinite) > 0:
        iters = np.flatnonzero(n_nonfinite > 0) + 1
        out.append(
            Finding(
                "nonfinite_samples",
                f"{int(np.sum(n_nonfinite))} non-finite first-stage sample(s) were dropped from EM "
                f"(iterations {_iterations(iters)}): the ascent diverged; {remedy}",
                0.0,
            )
        )
    n_falling = np.asarray(mcem["n_falling"].values) if "n_falling" in mcem.data_vars else np.zeros(0)
    if np.sum(n_falling) > 0:
        iters = np.flatnonzero(n_falling > 0) + 1
        n_samples = np.asarray(mcem["n_samples"].values) if "n_samples" in mcem.data_vars else None
        worst = int(np.argmax(n_falling))
        of = f" of {int(n_samples[worst])}" if n_samples is not None else ""
        out.append(
            Finding(
                "first_stage_diverging",
                f"log g fell during the m-step ascent of up to {int(n_falling[worst])}{of} samples (iteration "
                f"{worst + 1}; iterations {_iterations(iters)}): the learning rate is too large for the "
                f"gradient scale ({config.get('gradient_scale', 'sum')!r}); {remedy}",
                0.0,
            )
        )
    degenerate = np.asarray(mcem["em_degenerate"].values) if "em_degenerate" in mcem.data_vars else np.zeros(0)
    # the first iteration fits K components to N_0 = 10 draws: too few points per component is expected there
    if np.sum(degenerate[1:]) > 0:
        iters = np.flatnonzero(degenerate[1:] > 0) + 2
        out.append(
            Finding(
                "degenerate_component",
                f"EM refused the covariance update of a component (not positive definite in float32; it kept "
                f"its previous mean and covariance) at iterations {_iterations(iters)}: too few or too "
                "spread-out first-stage samples per component; consider fewer components, diagonal covariances "
                f"or a larger N_t; if the samples diverge, {remedy}",
                0.0,
            )
        )
    return out


def _iterations(iters: np.ndarray, limit: int = 10) -> str:
    return f"{', '.join(map(str, iters[:limit]))}{' ...' if len(iters) > limit else ''}"


def _remedy(config: dict) -> str:
    """What to try against a diverging ascent, for the gradient scale the result was fitted on (results
    written before the option existed were on the sum scale)."""
    if config.get("gradient_scale", "sum") == "sum":
        return "use --gradient-scale mean (a step on the average per-demonstration log-likelihood) or a smaller --lr"
    return "use a smaller --lr"


def _check_mixture(tree: xr.DataTree, config: dict) -> list[Finding]:
    mix = result_group(tree, "mixture")
    out: list[Finding] = []
    if mix is None or not {"weights", "covariances"} <= set(mix.data_vars):
        return out
    weights = np.asarray(mix["weights"].values, dtype=np.float64)
    cov = np.asarray(mix["covariances"].values, dtype=np.float64)
    mcem = result_group(tree, "mcem")
    n_empty_last = _last(mcem, "n_empty") if mcem is not None else None
    n_last = _last(mcem, "n_samples") if mcem is not None else None
    reg_covar = float(config.get("reg_covar", DEFAULT_REG_COVAR))

    empty = set()
    if n_last is not None:
        empty = set(np.flatnonzero(weights * float(n_last) < EMPTY_COMPONENT_THRESHOLD).tolist())
    if (n_empty_last is not None and int(n_empty_last) > 0) or empty:
        which = f" (components {sorted(empty)})" if empty else ""
        count = max(len(empty), int(n_empty_last or 0))
        out.append(
            Finding(
                "empty_component",
                f"{count} empty mixture component(s){which}: effective sample count below "
                f"{EMPTY_COMPONENT_THRESHOLD} at the last EM step (their mean and covariance are stale); "
                "consider fewer components",
                EMPTY_COMPONENT_THRESHOLD,
            )
        )

    light = np.flatnonzero(weights < COMPONENT_WEIGHT_MIN)
    if light.size:
        out.append(
            Finding(
                "collapsed_component",
                f"component(s) {light.tolist()} have weight below {COMPONENT_WEIGHT_MIN} "
                f"(smallest {_fmt(weights.min())}): they carry almost no mass",
                COMPONENT_WEIGHT_MIN,
            )
        )
    finite = np.all(np.isfinite(cov.reshape(cov.shape[0], -1)), axis=1)
    eig = np.full(cov.shape[:2], np.nan)
    if finite.any():
        eig[finite] = np.linalg.eigvalsh(0.5 * (cov[finite] + np.swapaxes(cov[finite], -1, -2)))
    smallest, largest = eig.min(axis=1), eig.max(axis=1)
    floor = COLLAPSE_EIG_FACTOR * reg_covar
    thin = np.flatnonzero(finite & (smallest < floor))
    if thin.size:
        out.append(
            Finding(
                "collapsed_component",
                f"component(s) {thin.tolist()} have a covariance eigenvalue below {COLLAPSE_EIG_FACTOR:g} x "
                f"reg_covar = {floor:.3g} (smallest {_fmt(smallest[thin].min())}): the first-stage samples it "
                "holds have (almost) no spread along some direction of W, so it has collapsed onto a subspace",
                floor,
            )
        )
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(smallest > 0, largest / smallest, np.inf)
    singular = np.flatnonzero(finite & (cond > COND_MAX))
    if singular.size:
        not_pd = [int(k) for k in singular if not smallest[k] > 0]
        extra = f"; not positive definite: {not_pd}" if not_pd else ""
        out.append(
            Finding(
                "near_singular_covariance",
                f"component(s) {singular.tolist()} have a covariance condition number above {COND_MAX:.0e} "
                f"(largest {_fmt(cond[singular].max())}){extra}: float32 densities and draws are unreliable",
                COND_MAX,
            )
        )
    return out


def _check_optimization(tree: xr.DataTree, config: dict) -> list[Finding]:
    opt = result_group(tree, "optimization")
    if opt is None:
        return []
    if "objective" in opt.data_vars:  # GPIRL's L-BFGS restarts
        return _check_lbfgs(opt, config)
    out = []
    ll = np.asarray(opt["log_likelihood"].values, dtype=float) if "log_likelihood" in opt.data_vars else np.zeros(0)
    if ll.size >= 2 and np.isfinite(ll[0]) and not ll[-1] >= ll[0] - 1e-4 * abs(ll[0]) - 1e-6:
        out.append(
            Finding(
                "optimizer_diverging",
                f"the log-likelihood fell from {_fmt(ll[0])} to {_fmt(ll[-1])} over {ll.size} epochs (gradient "
                f"scale {config.get('gradient_scale', 'sum')!r}): the steps are too large; {_remedy(config)}",
                None,
            )
        )
    if "converged" not in opt.attrs or int(opt.attrs["converged"]):
        return out
    grad = _last(opt, "grad_norm")
    tol = config.get("grad_tol")
    return [
        *out,
        Finding(
            "optimizer_not_converged",
            f"the optimiser stopped after {opt.sizes.get('epoch', '?')} epochs with gradient norm "
            f"{_fmt(grad)} per demo step, above grad_tol={_fmt(tol)}: more epochs or a larger rate",
            None if tol is None else float(tol),
        ),
    ]


def _check_lbfgs(opt: xr.Dataset, config: dict) -> list[Finding]:
    """``lbfgs_not_converged`` and ``restarts_disagree`` of a GPIRL fit (the thresholds are in its attrs)."""
    out = []
    best = int(opt.attrs.get("best_restart", 0))
    if not int(opt.attrs.get("converged", 1)):
        grad = float(opt["grad_norm"].values[best][int(opt["n_iterations"].values[best]) - 1])
        out.append(
            Finding(
                "lbfgs_not_converged",
                f"the kept L-BFGS restart stopped after {int(opt['n_iterations'].values[best])} iterates with "
                f"gradient norm {_fmt(grad)} (grad_tol={_fmt(config.get('grad_tol'))}, rel_tol="
                f"{_fmt(config.get('rel_tol'))}): raise max_iterations",
                config.get("grad_tol"),
            )
        )
    n_restarts = int(opt.sizes.get("restart", 1))
    agreeing = int(opt.attrs.get("restarts_agreeing", n_restarts))
    if n_restarts > 1 and agreeing < 2:
        out.append(
            Finding(
                "restarts_disagree",
                f"no other of {n_restarts} restarts ended within {opt.attrs.get('agreement_rtol')} (relative) of the "
                f"best objective (spread of the final objectives {_fmt(opt.attrs.get('objective_spread'))}): the "
                "objective has several optima; more restarts may find a better one",
                opt.attrs.get("agreement_rtol"),
            )
        )
    return out


def _check_finite(tree: xr.DataTree) -> list[Finding]:
    bad = []
    for group in ("posterior", "mixture", "optimization"):
        ds = result_group(tree, group)
        if ds is None:
            continue
        if group == "optimization" and "objective" in ds.data_vars:  # GPIRL: traces are NaN past their ends
            ds = ds[["final_objective"]].isel(restart=[int(ds.attrs.get("best_restart", 0))])
        for name, da in ds.data_vars.items():
            if np.issubdtype(da.dtype, np.number) and not np.all(np.isfinite(da.values)):
                bad.append(f"{group}/{name} ({int(np.sum(~np.isfinite(da.values)))} of {da.size})")
    if not bad:
        return []
    return [Finding("nonfinite_values", f"NaN or infinite values in {', '.join(bad)}", None)]


def check(tree: xr.DataTree) -> list[Finding]:
    """Every diagnostic that applies to ``tree`` (see the module docstring); an empty list when healthy."""
    config = result_config(tree)
    out = _check_finite(tree)
    if is_mcmc(tree):
        out += _check_mcmc(tree)
    out += _check_mcem(tree, config)
    out += _check_mixture(tree, config)
    out += _check_optimization(tree, config)
    out += _check_svi(tree)
    return out


def _check_svi(tree: xr.DataTree) -> list[Finding]:
    """``elbo_not_converged`` and ``svi_single_restart_mode`` of a BIRL fit by SVI."""
    elbo = result_group(tree, "elbo")
    if tree.attrs.get("inference") != "svi" or elbo is None:
        return []
    # the thresholds the fit used are stored with it (psirl.irl.birl_svi.ELBO_REL_TOL, RESTART_AGREEMENT_NATS)
    rel_tol, agreement = elbo.attrs.get("rel_tol"), elbo.attrs.get("agreement_nats")
    out = []
    change = elbo.attrs.get("rel_change")
    if not elbo.attrs.get("converged", 0):
        out.append(
            Finding(
                "elbo_not_converged",
                f"the ELBO's relative change over the last window is {_fmt(change)} (threshold {rel_tol}, its "
                f"noise {_fmt(elbo.attrs.get('rel_noise'))}): "
                "raise svi_steps or lower svi_learning_rate",
                rel_tol,
            )
        )
    n_restarts = int(elbo.sizes.get("restart", 1))
    agreeing = int(tree.attrs.get("restarts_agreeing", n_restarts))
    if n_restarts > 1 and agreeing < 2:
        out.append(
            Finding(
                "svi_single_restart_mode",
                f"only the kept restart of {n_restarts} reached the best ELBO (none within "
                f"{agreement} nats): the log density has several modes; more restarts may find a better one",
                agreement,
            )
        )
    return out
