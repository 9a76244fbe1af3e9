"""Bayesian IRL by variational inference: NumPyro's SVI with an automatic guide, on the BIRL model itself.

The posterior is the same NumPyro model NUTS samples (default :func:`psirl.models.birl.model`); SVI fits a
guide ``q(W)`` by maximising the ELBO ``E_q[log p(W, O) - log q(W)]`` (``Trace_ELBO``, one particle) with
optax's Adam, its rate decayed (cosine) from ``svi_learning_rate`` to :data:`LEARNING_RATE_FLOOR` of it.
Guides (:data:`psirl.irl.birl.GUIDES`): ``AutoNormal`` (mean-field Gaussian, default),
``AutoLowRankMultivariateNormal`` and ``AutoDelta`` (a point mass: SVI then finds the MAP).

The result is an **approximation** of the posterior: a mean-field guide underestimates spread and ignores
correlations, and the ELBO is maximised locally.

Restarts (docs/design.md, BIRL by SVI)
--------------------------------------
With a hard-max ``Q`` the log density is piecewise smooth and has more than one local maximum: on the
paper's world a minor mode at a mean log density of about -151.5 (the main one: -143.8), and Adam started
there stays there. A fit therefore runs ``svi_restarts`` restarts, each from its own draw from the prior
(``init_to_sample``), for ``svi_screen_steps`` steps; the restart with the best ELBO (averaged over the last
:data:`ELBO_WINDOW` steps) goes on to ``svi_steps`` steps, and the others stop. Every restart's screening
ELBO is recorded, with how many came within :data:`RESTART_AGREEMENT_NATS` of the best
(``restarts_agreeing``). Screening costs ``(restarts - 1) x screen_steps`` gradient evaluations instead of
``(restarts - 1) x steps``: on 16,384 states one evaluation takes about a tenth of a second, and the basin a
restart ends in is settled within the first hundred steps.

Convergence: the ELBO is flagged as not converged when the mean of its last :data:`ELBO_WINDOW` steps
differs from the mean of the window before by more than :data:`ELBO_REL_TOL` of its magnitude and by more
than :data:`ELBO_NOISE_Z` standard errors of the difference (a one-particle ELBO is noisy: on a 5x5 world
with an ELBO near -60 the window means wander by about 0.1 nats, 2e-3 of the magnitude).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import optax
from jax.flatten_util import ravel_pytree
from numpyro.distributions.transforms import biject_to
from numpyro.infer import SVI, Trace_ELBO, init_to_sample
from numpyro.infer.autoguide import AutoDelta, AutoLowRankMultivariateNormal, AutoNormal
from numpyro.infer.util import log_density

from psirl.irl.birl_config import BIRLConfig
from psirl.mdp import Demos, TabularMDP
from psirl.planning import planning_iterations

__all__ = [
    "ELBO_WINDOW",
    "ELBO_REL_TOL",
    "RESTART_AGREEMENT_NATS",
    "SVIResult",
    "make_guide",
    "ELBO_NOISE_Z",
    "elbo_change",
    "elbo_converged",
    "fit_birl_svi",
]

#: Steps over which the ELBO is averaged: to rank restarts, and for the convergence check.
ELBO_WINDOW = 100

#: The ELBO is flagged as not converged when the means of its last two windows differ by more than this
#: fraction of their magnitude (``|mean_last - mean_prev| / max(|mean_last|, 1)``) and by more than its
#: noise (:data:`ELBO_NOISE_Z`).
ELBO_REL_TOL = 1e-3

#: A window-to-window change within this many standard errors of the difference is the one-particle ELBO's
#: own noise, not a trend (about a 0.3% false-alarm rate for independent steps).
ELBO_NOISE_Z = 3.0

#: A restart agrees with the kept one when its screening ELBO is within this many nats of the best.
RESTART_AGREEMENT_NATS = 1.0

#: The learning rate decays (cosine) from ``svi_learning_rate`` to this fraction of it at ``svi_steps``.
LEARNING_RATE_FLOOR = 0.1

_GUIDES = {"normal": AutoNormal, "lowrank": AutoLowRankMultivariateNormal, "delta": AutoDelta}

#: Steps per compiled chunk of the optimisation (progress is reported between chunks).
_CHUNK = 50


class SVIResult(NamedTuple):
    """An SVI fit of the BIRL posterior (the kept restart).

    ``W[chain=1, draw, weight]``: draws from the guide (one for ``AutoDelta``); ``log_likelihood[1, draw,
    demo]``: each demo's log-likelihood under each draw (the model's ``actions`` site, padded steps left
    out); ``lp[1, draw]``: the model's log density at each draw; ``params``: the guide's parameters;
    ``elbo[step]``: the kept restart's ELBO trace (its screening steps included); ``restart_elbo[restart]``:
    each restart's ELBO at the end of screening (window mean); ``elbo_screen[restart, step]``: every
    restart's screening trace; ``kept``: the index of the kept restart; ``n_iter``: value-iteration backups
    per log-density evaluation; ``wall_time``: seconds (compilation included).
    """

    W: np.ndarray
    log_likelihood: np.ndarray
    lp: np.ndarray
    params: dict
    elbo: np.ndarray
    restart_elbo: np.ndarray
    elbo_screen: np.ndarray
    kept: int
    config: dict
    n_iter: int
    wall_time: float


def make_guide(model: Callable, guide: str):
    """The automatic guide named ``guide`` for ``model``, started from a prior draw (``init_to_sample``)."""
    if guide not in _GUIDES:
        raise ValueError(f"unknown guide {guide!r}; expected one of {', '.join(_GUIDES)}")
    return _GUIDES[guide](model, init_loc_fn=init_to_sample)


def _window_mean(trace: np.ndarray) -> float:
    return float(np.mean(trace[-ELBO_WINDOW:]))


def elbo_change(elbo) -> tuple[float | None, float | None]:
    """``(rel_change, rel_noise)`` of an ELBO trace over its last two :data:`ELBO_WINDOW` windows.

    ``rel_change = |mean_last - mean_prev| / max(|mean_last|, 1)``; ``rel_noise`` is
    :data:`ELBO_NOISE_Z` standard errors of that difference (from the two windows' sample variances) on the
    same scale. Both are ``None`` when the trace is shorter than two windows.
    """
    elbo = np.asarray(elbo, dtype=float)
    if elbo.size < 2 * ELBO_WINDOW:
        return None, None
    last, prev = elbo[-ELBO_WINDOW:], elbo[-2 * ELBO_WINDOW : -ELBO_WINDOW]
    scale = max(abs(last.mean()), 1.0)
    se = np.sqrt((last.var(ddof=1) + prev.var(ddof=1)) / ELBO_WINDOW)
    return float(abs(last.mean() - prev.mean()) / scale), float(ELBO_NOISE_Z * se / scale)


def elbo_converged(elbo) -> bool:
    """Whether the ELBO's last window moved by at most :data:`ELBO_REL_TOL` of its magnitude, or by no more
    than its own noise (:func:`elbo_change`); ``False`` for a trace shorter than two windows."""
    change, noise = elbo_change(elbo)
    return change is not None and change <= max(ELBO_REL_TOL, noise)


def _chunks(total: int):
    """Lengths of the compiled chunks covering ``total`` steps (at most two distinct lengths)."""
    full, rest = divmod(total, _CHUNK)
    return [_CHUNK] * full + ([rest] if rest else [])


def fit_birl_svi(
    key: jax.Array,
    mdp: TabularMDP,
    features,
    demos: Demos,
    *,
    model: Callable,
    config: BIRLConfig = BIRLConfig(inference="svi"),
    progress: bool = False,
) -> SVIResult:
    """Fit an automatic guide to the BIRL posterior by SVI (see the module docstring).

    Called by :func:`psirl.irl.birl.fit_birl` for ``inference="svi"`` (which validates the inputs); the same
    key gives the same result.

    Parameters
    ----------
    key : jax.Array
        Seeds the restarts' starts, the ELBO's draws and the posterior draws.
    mdp, features, demos
        The world (``features[s, d]``) and the padded demonstrations, validated.
    model : callable
        The NumPyro model ``model(mdp, features, demos, *, beta, prior, prior_scale, n_iter)`` with latent site
        ``"W"`` and observed site ``"actions"[demo, step]``, as for NUTS.
    config : BIRLConfig
        The posterior (``beta``, ``prior``, ``prior_scale``, ``planning_tol``) and SVI's settings: ``guide``,
        ``svi_steps``, ``svi_learning_rate``, ``svi_restarts``, ``svi_screen_steps``, ``svi_draws``.
    progress : bool
        A line on stderr per restart screened and every few hundred steps of the kept restart (ELBO so far).
    """
    if not isinstance(config, BIRLConfig):
        raise TypeError(f"config must be a BIRLConfig, got {type(config).__name__}")
    if config.inference != "svi":
        raise ValueError(f"fit_birl_svi runs inference='svi', got {config.inference!r}")
    t0 = time.perf_counter()
    n_iter = planning_iterations(mdp.discount, config.planning_tol)
    bound = functools.partial(
        model, beta=config.beta, prior=config.prior, prior_scale=config.prior_scale, n_iter=n_iter
    )
    guide = make_guide(bound, config.guide)
    # a cosine decay to a tenth over the kept restart's steps: large steps while the restarts screen, small
    # ones at the end, where a constant rate leaves the one-particle ELBO's noise in the parameters
    schedule = optax.cosine_decay_schedule(config.svi_learning_rate, config.svi_steps, alpha=LEARNING_RATE_FLOOR)
    svi = SVI(bound, guide, optax.adam(schedule), Trace_ELBO())
    args = (mdp, jnp.asarray(features), demos)

    def say(message: str) -> None:
        if progress:
            print(f"[birl] svi: {message} ({time.perf_counter() - t0:.1f}s)", file=sys.stderr, flush=True)

    @functools.partial(jax.jit, static_argnames="length")
    def advance(state, args, length: int):
        def body(s, _):
            s, loss = svi.update(s, *args)
            return s, loss

        return jax.lax.scan(body, state, None, length=length)

    def run(state, steps: int, label: str):
        losses = []
        done = 0
        for length in _chunks(steps):
            state, loss = advance(state, args, length=length)
            losses.append(np.asarray(loss))
            done += length
            if progress and (done % 500 == 0 or done == steps):
                say(f"{label}: step {done}/{steps}, ELBO {-_window_mean(np.concatenate(losses)):.2f}")
        return state, -np.concatenate(losses)

    key_restarts, key_draws = jax.random.split(key)
    restart_keys = jax.random.split(key_restarts, config.svi_restarts)
    screen = min(config.svi_screen_steps, config.svi_steps) if config.svi_restarts > 1 else config.svi_steps
    say(f"{config.guide} guide, {config.svi_restarts} restart(s) x {screen} steps, then {config.svi_steps} steps")
    states, traces = [], []
    for r in range(config.svi_restarts):
        key_start, key_init = jax.random.split(restart_keys[r])
        start = _prior_start(bound, key_start, args)
        state = svi.init(key_init, *args, init_params=_start_params(config.guide, start))
        state, trace = run(state, screen, f"restart {r + 1}/{config.svi_restarts}")
        states.append(state)
        traces.append(trace)
        say(f"restart {r + 1}/{config.svi_restarts} screened: ELBO {_window_mean(trace):.2f}")
    restart_elbo = np.array([_window_mean(t) for t in traces])
    if not np.isfinite(restart_elbo).any():
        raise FloatingPointError("SVI: every restart's ELBO is non-finite; try a smaller svi_learning_rate")
    kept = int(np.nanargmax(np.where(np.isfinite(restart_elbo), restart_elbo, -np.inf)))
    state, elbo = states[kept], traces[kept]
    if config.svi_steps > screen:
        state, rest = run(state, config.svi_steps - screen, f"restart {kept + 1} (kept)")
        elbo = np.concatenate([elbo, rest])
    params = svi.get_params(state)
    n_draws = 1 if config.guide == "delta" else config.svi_draws
    w = guide.sample_posterior(key_draws, params, sample_shape=(n_draws,))["W"]
    log_lik, lp = jax.block_until_ready(_pointwise(bound, args, w))  # the wall time includes them
    wall = time.perf_counter() - t0
    say(f"kept restart {kept + 1}: ELBO {_window_mean(elbo):.2f}; {n_draws} draws")
    return SVIResult(
        W=np.asarray(w)[None],
        log_likelihood=np.asarray(log_lik)[None],
        lp=np.asarray(lp)[None],
        params={k: np.asarray(v) for k, v in params.items()},
        elbo=elbo,
        restart_elbo=restart_elbo,
        elbo_screen=np.stack(traces),
        kept=kept,
        config=dataclasses.asdict(config),
        n_iter=n_iter,
        wall_time=wall,
    )


@functools.partial(jax.jit, static_argnums=0)
def _prior_start(model, key, args) -> dict:
    """A draw from the prior of every latent site, in the unconstrained space (``init_to_sample``'s start;
    NumPyro's guides fix their start at their first ``init``, so each restart gets its own here)."""
    tr = numpyro.handlers.trace(numpyro.handlers.seed(model, key)).get_trace(*args)
    return {
        name: biject_to(site["fn"].support).inv(site["value"])
        for name, site in tr.items()
        if site["type"] == "sample" and not site["is_observed"]
    }


def _start_params(guide: str, start: dict) -> dict:
    """The guide parameters that put its location at ``start`` (unconstrained values by site)."""
    if guide == "lowrank":  # AutoContinuous: one flat location over the latent sites (ravel_pytree's order)
        return {"auto_loc": ravel_pytree(start)[0]}
    return {f"{name}_auto_loc": value for name, value in start.items()}


@functools.partial(jax.jit, static_argnums=0)
def _pointwise(model, args, w):
    """Per-draw, per-demo log-likelihood ``[draw, demo]`` and log density ``[draw]`` of the model."""
    mask = args[2].mask

    def one(wd):
        lp, trace = log_density(model, args, {}, {"W": wd})
        site = trace["actions"]
        steps = site["fn"].log_prob(site["value"])
        return jnp.sum(jnp.where(mask, steps, 0.0), axis=-1), lp

    # one draw at a time (lax.map): a vmapped planning core is slow on XLA:CPU (see psirl.irl.birl)
    return jax.lax.map(one, w)
