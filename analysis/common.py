"""What every experiment shares: the paper's setting, the methods at their budgets, per-fit metrics, statistics.

- :class:`Setting`: the world and the demonstrations (defaults: the paper's, design.md section 10).
- :class:`Budget`: how long each method runs. Baselines have two budgets, the paper's (``maxent``,
  ``deepmaxent``: 20 epochs of plain gradient ascent at rate 0.01) and a long run towards convergence
  (``maxent_long``, ``deepmaxent_long``: Adam); SIRL and DSIRL run every paper default to the MCEM rule or
  ``Budget.sirl.max_iterations``; BIRL samples by NUTS (``Budget.birl``).
- :class:`BIRLSamplers`: a run's compiled BIRL programs, one per config and shapes.
- :func:`fit_method`: one method on one world; returns a :class:`MethodFit` with the result DataTree, the
  headline reward, functions that map *new* features to rewards (for transfer) and a row of metrics.
- :func:`trial_key`: seeds derive from the config, the trial's position and the method's name, never from
  execution order or from which other methods run.
- :func:`mean_se`: mean, standard error and a 95% t-interval.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import math
import os
import re
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl.irl.birl import BIRLConfig
from psirl.irl.mcem import SIRLConfig

#: The paper's reported EVDs (Fig. 1) for MaxEnt, DeepMaxEnt, SIRL, DSIRL. Their aggregate is not stated.
PAPER_EVD = {"maxent": 48.9, "deepmaxent": 31.1, "sirl": 33.7, "dsirl": 11.3}

#: Every method, in report order, with its label.
METHOD_LABELS = {
    "maxent": "MaxEnt (paper budget)",
    "maxent_long": "MaxEnt (long run)",
    "deepmaxent": "Deep MaxEnt (paper budget)",
    "deepmaxent_long": "Deep MaxEnt (long run)",
    "sirl": "SIRL (mixture mean)",
    "dsirl": "DSIRL (mixture mean)",
    "birl": "BIRL (posterior mean)",
}
ALL_METHODS = tuple(METHOD_LABELS)
#: Methods whose result is a distribution over W (EVD over draws, covariance magnitudes).
DISTRIBUTIONAL = ("sirl", "dsirl", "birl")

#: The per-fit metrics that are aggregated over trials.
METRICS = ("evd_mean", "evd_sum", "evd_l2", "reward_correlation", "misprediction", "wall_time")


@dataclasses.dataclass(frozen=True)
class Setting:
    """World and demonstrations. Defaults: the paper's setting (10x10 objectworld, 25 objects, 2 colours,
    continuous features, gamma 0.9 (the preset's), 20 optimal demos of length 5)."""

    grid_size: int = 10
    n_objects: int = 25
    n_colours: int = 2
    features: str = "continuous"
    n_demos: int = 20
    demo_length: int = 5


@dataclasses.dataclass(frozen=True)
class Budget:
    """How long each method runs (see the module docstring).

    ``sirl`` is the MCEM config SIRL runs (:class:`psirl.irl.mcem.SIRLConfig`; its defaults are the
    library's) and DSIRL runs with its model's own settings on top (:data:`psirl.models.dsirl.CONFIG`: diagonal
    covariances); ``birl`` is BIRL's :class:`psirl.irl.birl.BIRLConfig`. An experiment shortens them with
    configs of its own, e.g. ``Budget(sirl=SIRLConfig(max_iterations=8))``. ``gradient_scale`` is the
    likelihood scale every gradient-based method ascends (MaxEnt, Deep MaxEnt, the SIRL/DSIRL first stage):
    ``"mean"`` (default, ``(1/|O|) log g``) or ``"sum"`` (design.md section 6); it is the one place the scale
    is set: it flows into ``sirl`` (whose own ``gradient_scale`` is replaced by it).
    """

    long_epochs: int = 2000
    long_lr: float = 0.05
    deep_long_lr: float = 0.005
    sirl: SIRLConfig = SIRLConfig()
    birl: BIRLConfig = BIRLConfig()
    #: EVD over draws uses at most this many draws (evenly spaced) per fit.
    evd_draws: int = 1000
    gradient_scale: str = SIRLConfig.gradient_scale

    def __post_init__(self):
        from psirl.likelihood import check_gradient_scale

        check_gradient_scale(self.gradient_scale)
        if not isinstance(self.sirl, SIRLConfig):
            raise TypeError(f"Budget.sirl must be a SIRLConfig, got {type(self.sirl).__name__}")
        if not isinstance(self.birl, BIRLConfig):
            raise TypeError(f"Budget.birl must be a BIRLConfig, got {type(self.birl).__name__}")
        if self.sirl.gradient_scale != self.gradient_scale:
            object.__setattr__(self, "sirl", dataclasses.replace(self.sirl, gradient_scale=self.gradient_scale))

    def mcem_config(self, name: str) -> SIRLConfig:
        """The config method ``name`` (``"sirl"`` or ``"dsirl"``) runs: :attr:`sirl` with the settings in which
        the method's model module's ``CONFIG`` differs from the library's defaults (DSIRL: its covariance type)."""
        import psirl.models.dsirl as deep_sirl
        import psirl.models.sirl as linear_sirl

        module = {"sirl": linear_sirl, "dsirl": deep_sirl}[name]
        library = SIRLConfig()
        own = {
            f.name: getattr(module.CONFIG, f.name)
            for f in dataclasses.fields(SIRLConfig)
            if getattr(module.CONFIG, f.name) != getattr(library, f.name)
        }
        return dataclasses.replace(self.sirl, **own)


class BIRLSamplers:
    """The BIRL samplers of one experiment run: one compiled MCMC program (:class:`psirl.irl.birl.BIRLSampler`)
    per model, config and shapes, reused by every BIRL fit of the run's trials and worlds in this process.

    Owned by the run, passed to :func:`fit_method`; not module state. Compiled programs do not cross
    processes: a copy sent to another process (the ``process`` or ``ray`` executor) starts empty and fills
    there.
    """

    def __init__(self):
        self._samplers: dict = {}

    def __reduce__(self):
        return (BIRLSamplers, ())

    def __len__(self) -> int:
        return len(self._samplers)

    def get(self, model, config: BIRLConfig, mdp, features, demos):
        """The sampler for a fit of ``model`` with ``config`` on ``(mdp, features, demos)`` (built on first use)."""
        from psirl.irl.birl import BIRLSampler, program_signature

        key = (model, config, program_signature(config, mdp, features, demos))
        if key not in self._samplers:
            self._samplers[key] = BIRLSampler(model, config)
        return self._samplers[key]


class MethodFit(NamedTuple):
    """One method's fit on one world.

    ``model`` is the reward model (``psirl.rewards.RewardModel``) over flat parameter vectors; ``params[P]``
    the headline parameters (the point estimate, the mixture mean, the posterior mean); ``draws[n, P]`` the
    draws of a distributional method (else ``None``); ``mixture`` SIRL/DSIRL's fitted mixture (else ``None``).
    :meth:`rewards_of` applies any parameters to any features, e.g. a new world's (transfer).
    """

    tree: Any
    reward: np.ndarray
    model: Any
    params: np.ndarray
    draws: np.ndarray | None
    mixture: Any
    row: dict

    def rewards_of(self, params, features) -> np.ndarray:
        """Rewards ``r[b, s]`` of parameter vectors ``params[B, P]`` on ``features[S, D]``."""
        from psirl import rewards

        flat = jnp.asarray(params)
        return np.asarray(
            rewards.batched_apply(self.model, rewards.unraveler(self.model), jnp.asarray(features), flat)
        ).T

    def reward_on(self, features) -> np.ndarray:
        """The headline reward ``r[s]`` on ``features``."""
        return self.rewards_of(self.params[None], features)[0]

    def draws_on(self, features) -> np.ndarray:
        """The draws' rewards ``r[n, s]`` on ``features`` (distributional methods only)."""
        return self.rewards_of(self.draws, features)


def name_word(name: str) -> int:
    """A stable 32-bit identifier of a name: the first four bytes of its sha256 (little-endian)."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:4], "little")


def trial_key(seed: int, *path: int | str) -> jax.Array:
    """The key of a trial: ``seed`` folded with each element of ``path`` (e.g. ``(trial,)``,
    ``(trial, "sirl")`` or ``(point, trial)``); a string, such as a method name, is folded as its
    :func:`name_word`, so a method's key does not depend on which other methods run or in what order. The
    same config gives the same keys under any executor and order."""
    key = jax.random.key(int(seed))
    for i in path:
        key = jax.random.fold_in(key, name_word(i) if isinstance(i, str) else int(i))
    return key


def make_world(key: jax.Array, setting: Setting):
    """An objectworld of ``setting`` from ``key``."""
    from psirl.envs import objectworld

    return objectworld(
        key,
        grid_size=setting.grid_size,
        n_objects=setting.n_objects,
        n_colours=setting.n_colours,
        features=setting.features,
    )


def make_trial(key: jax.Array, setting: Setting):
    """``(world, demos)``: a random world and optimal demonstrations in it (keys split from ``key``)."""
    from psirl.demos import optimal_policy, sample_demos

    k_world, k_demos = jax.random.split(key)
    world = make_world(k_world, setting)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(k_demos, world.mdp, policy, n=setting.n_demos, length=setting.demo_length)
    return world, demos


def reward_model(name: str, n_features: int):
    """The reward model of method ``name``: linear (MaxEnt, SIRL, BIRL) or the shared MLP (Deep MaxEnt,
    DSIRL; :data:`psirl.rewards.DEFAULT_HIDDEN`). Only ``apply`` is used here, so the init scale is moot."""
    import psirl.models.dsirl as deep_sirl
    import psirl.models.sirl as linear_sirl

    deep = name in ("deepmaxent", "deepmaxent_long", "dsirl")
    return (deep_sirl if deep else linear_sirl).reward_model(n_features)


def _point(name: str, key, world, demos, budget: Budget) -> MethodFit:
    from psirl.io import point_fit_datatree
    from psirl.irl.maxent import PointFitConfig, fit_deep_maxent, fit_maxent

    deep = name.startswith("deep")
    if name.endswith("_long"):
        lr = budget.deep_long_lr if deep else budget.long_lr
        config = PointFitConfig(
            epochs=budget.long_epochs, optimizer="adam", learning_rate=lr, gradient_scale=budget.gradient_scale
        )
    else:
        config = PointFitConfig(gradient_scale=budget.gradient_scale)
    result = (fit_deep_maxent if deep else fit_maxent)(key, world.mdp, world.features, demos, config=config)
    model = reward_model(name, world.features.shape[1])
    if model.name != result.reward_model:
        raise RuntimeError(f"{name} fitted a {result.reward_model} reward, expected {model.name}")
    row = {"converged": bool(result.converged)}
    return MethodFit(
        point_fit_datatree(result, demos, mdp=world.mdp),
        np.asarray(result.reward),
        model,
        np.asarray(result.params),
        None,
        None,
        row,
    )


def _spaced(n_total: int, n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n_total - 1, min(n, n_total)).astype(int))


def _mcem(name: str, key, world, demos, budget: Budget, evd_of, progress: bool = False) -> MethodFit:
    import psirl.models.dsirl as deep_sirl
    import psirl.models.sirl as linear_sirl
    from psirl.io import sirl_datatree
    from psirl.irl.sirl import mixture_mean

    module = deep_sirl if name == "dsirl" else linear_sirl
    config = budget.mcem_config(name)
    stage = module.first_stage(world.mdp, world.features, demos)
    result = module.fit(
        key,
        world.mdp,
        world.features,
        demos,
        config=config,
        evd_fn=lambda w: evd_of(stage.reward(w[None])).mean[0],
        progress=progress,
    )
    tree = sirl_datatree(result, stage, demos, method=name, mdp=world.mdp)
    heaviest = int(np.argmax(np.asarray(result.mixture.weights)))
    top = evd_of(jnp.asarray(tree["mixture"]["component_reward"].values[heaviest])[:, None])
    diag = np.diagonal(np.asarray(result.mixture.covariances), axis1=1, axis2=2)
    row = {
        "converged": bool(result.converged),
        "iterations": int(result.state.iteration),
        "final_n": int(result.history["n_samples"][-1]),
        "last_relative_change": float(result.history["relative_change"][-1]),
        "evd_mean_heaviest_component": float(top.mean[0]),
        # the paper's "covariances ... limited up to 5.53 and 1.36 on each coordinate": the largest diagonal
        # entry of any component's covariance; also the weight-averaged mean diagonal entry
        "cov_diag_max": float(diag.max()),
        "cov_diag_mean": float(np.sum(np.asarray(result.mixture.weights)[:, None] * diag) / diag.shape[1]),
    }
    draws = np.asarray(result.draws)
    return MethodFit(
        tree,
        np.asarray(tree["mixture"]["mean_reward"].values),
        reward_model(name, world.features.shape[1]),
        np.asarray(mixture_mean(result.mixture)),
        draws[_spaced(len(draws), budget.evd_draws)],
        result.mixture,
        row,
    )


def _birl(key, world, demos, budget: Budget, progress: bool = False, samplers: BIRLSamplers | None = None):
    from psirl.irl.birl import fit_birl
    from psirl.irl.birl_io import birl_datatree, is_svi, mcmc_diagnostics, svi_diagnostics
    from psirl.models.birl import model as birl_model

    config = budget.birl
    mcmc = config.inference != "svi"  # SVI runs without a compiled sampler
    sampler = None
    if samplers is not None and mcmc:
        sampler = samplers.get(birl_model, config, world.mdp, world.features, demos)
    result = fit_birl(
        key, world.mdp, world.features, demos, model=birl_model, config=config, progress=progress, sampler=sampler
    )
    tree = birl_datatree(result, demos, world.features)
    w = np.asarray(result.W).reshape(-1, np.asarray(result.W).shape[-1])
    mean_w = w.mean(axis=0)
    var = w.var(axis=0, ddof=1) if len(w) > 1 else np.zeros_like(mean_w)
    row = {
        **(svi_diagnostics(tree) if is_svi(tree) else mcmc_diagnostics(tree)),
        "converged": bool(tree.attrs.get("converged", 0)),
        "cov_diag_max": float(var.max()),
        "cov_diag_mean": float(var.mean()),
    }
    model = reward_model("birl", w.shape[1])
    fit = MethodFit(tree, None, model, mean_w, w[_spaced(len(w), budget.evd_draws)], None, row)
    return fit._replace(reward=fit.reward_on(world.features))


def fit_method(
    name: str,
    key: jax.Array,
    world,
    demos,
    budget: Budget,
    *,
    progress: bool = False,
    samplers: BIRLSamplers | None = None,
) -> MethodFit:
    """Fit method ``name`` (one of :data:`ALL_METHODS`) and evaluate it on ``world``'s true reward.

    The row holds :func:`psirl.metrics.evaluate_reward` of the headline reward (mixture mean for SIRL/DSIRL,
    posterior mean for BIRL), ``wall_time`` (seconds, compilation included), ``converged``, and for
    distributional methods ``evd_mean_draws`` / ``evd_l2_draws`` (EVD averaged over draws) and
    ``cov_diag_max`` / ``cov_diag_mean``; the diagnostics' warning codes are under ``warnings``. With
    ``progress``, long methods report as they go on stderr (SIRL/DSIRL: a line per MCEM iteration; BIRL:
    its sampling progress). ``samplers`` (BIRL only): the run's :class:`BIRLSamplers`, so that BIRL fits of
    one config on worlds of one shape compile once; without it each BIRL fit compiles its own (same draws).
    """
    from psirl.diagnostics import check
    from psirl.metrics import evaluate_reward, evd_function, evd_of_rewards

    if name not in METHOD_LABELS:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(ALL_METHODS)}")
    evd_of = evd_function(world.mdp, world.true_reward)  # V* once per fit, shared by every EVD below
    t0 = time.perf_counter()
    if name in ("sirl", "dsirl"):
        fit = _mcem(name, key, world, demos, budget, evd_of, progress)
    elif name == "birl":
        fit = _birl(key, world, demos, budget, progress, samplers)
    else:
        fit = _point(name, key, world, demos, budget)
    wall = time.perf_counter() - t0
    row = {"method": name, "wall_time": wall, **evaluate_reward(world.mdp, world.true_reward, fit.reward), **fit.row}
    if fit.draws is not None:
        over_draws = evd_of_rewards(evd_of, fit.draws_on(world.features))
        row["evd_mean_draws"] = float(np.mean(over_draws.mean))
        row["evd_l2_draws"] = float(np.mean(over_draws.l2))
    row["warnings"] = sorted({w.code for w in check(fit.tree)})
    return fit._replace(row=row)


def policy_and_value(mdp, reward) -> tuple[np.ndarray, np.ndarray]:
    """An optimal policy ``pi[s]`` (action index) and the optimal value ``V*[s]`` of ``reward`` (exact)."""
    from psirl.metrics import optimal_values

    v, actions = optimal_values(mdp, jnp.asarray(reward, dtype=mdp.probs.dtype))
    return np.asarray(actions), np.asarray(v)


# ------------------------------------------------------------------------------------------- statistics


def mean_se(values) -> dict:
    """Mean, standard error (sd / sqrt(n), ddof=1) and a 95% t-interval; s.e. and interval are NaN for one
    value. Non-finite inputs raise (a NaN must not vanish into an average)."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    if x.size == 0:
        raise ValueError("mean_se of no values")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"mean_se got non-finite values: {x.tolist()}")
    n = len(x)
    mean = float(x.mean())
    if n < 2:
        return {"mean": mean, "se": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": n}
    se = float(x.std(ddof=1) / math.sqrt(n))
    half = float(stats.t.ppf(0.975, n - 1)) * se
    return {"mean": mean, "se": se, "lo": mean - half, "hi": mean + half, "n": n}


def fmt(stat: dict, digits: int = 3) -> str:
    """``mean ± se`` (just the mean when there is one value)."""
    if math.isnan(stat["se"]):
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['se']:.{digits}f}"


def fmt_ci(stat: dict, digits: int = 3) -> str:
    """``[lo, hi]`` of the 95% interval, or an en dash when there is one value."""
    if math.isnan(stat["se"]):
        return "–"
    return f"[{stat['lo']:.{digits}f}, {stat['hi']:.{digits}f}]"


def summarise(rows: list[dict], keys=METRICS, by: str = "method") -> dict:
    """``{group: {key: mean_se}}`` over rows grouped by ``by`` (first-seen order); keys a group lacks are
    skipped."""
    groups = list(dict.fromkeys(r[by] for r in rows))
    out = {}
    for g in groups:
        sub = [r for r in rows if r[by] == g]
        out[g] = {k: mean_se([r[k] for r in sub]) for k in keys if all(k in r for r in sub)}
    return out


def progress_printer(enabled: bool, prefix: str):
    """A ``print``-like function writing ``[prefix] ...`` lines to stderr, or doing nothing."""

    def say(message: str) -> None:
        if enabled:
            print(f"[{prefix}] {message}", file=sys.stderr, flush=True)

    return say


def fairness_text(budget: Budget, methods=ALL_METHODS) -> list[str]:
    """The fairness statement (for the methods run) and the EVD-aggregate statement every report carries."""
    parts = ["**Fairness.** Every method sees the same worlds and the same demonstrations."]
    if any(m in methods for m in ("maxent", "maxent_long", "deepmaxent", "deepmaxent_long", "sirl", "dsirl")):
        scale = (
            "the average per-demonstration log-likelihood (1/|O|) log g (gradient scale 'mean')"
            if budget.gradient_scale == "mean"
            else "the summed log-likelihood log g over the demonstrations (gradient scale 'sum')"
        )
        parts.append(
            f"Every gradient-based method (MaxEnt, Deep MaxEnt, the SIRL/DSIRL first stage) ascends {scale}, so "
            "a learning rate means the same step for each of them."
        )
    baselines = [m for m in ("maxent", "maxent_long", "deepmaxent", "deepmaxent_long") if m in methods]
    if baselines:
        parts.append(
            f"Baselines: {', '.join(METHOD_LABELS[m] for m in baselines)}. 'Paper budget' is the paper's 20 epochs "
            "of plain gradient ascent at rate 0.01; 'long run' is a run towards convergence (Adam, "
            f"{budget.long_epochs} epochs, rate {budget.long_lr} for MaxEnt, {budget.deep_long_lr} for Deep MaxEnt)."
        )
        if budget.gradient_scale == "mean" and any(m in methods for m in ("maxent", "deepmaxent")):
            parts.append(
                "On the mean scale the paper's budget (20 steps of 0.01 on the per-demonstration log-likelihood) "
                "moves a baseline little from its random start: read the paper-budget rows as what that budget "
                "buys and the long-run rows as where the likelihood leads."
            )
    if any(m in methods for m in ("sirl", "dsirl")):
        parts.append(
            "SIRL and DSIRL use every paper default and stop by the MCEM rule or after "
            f"{budget.sirl.max_iterations} iterations (N_t capped at {budget.sirl.n_max}, eps {budget.sirl.eps} "
            "unless swept); their headline EVD is that of the mixture mean, as in the paper."
        )
    if "birl" in methods and budget.birl.inference == "svi":
        parts.append(
            f"BIRL fits a variational approximation by SVI ({budget.birl.guide} guide, "
            f"{budget.birl.svi_restarts} restarts, {budget.birl.svi_steps} steps, {budget.birl.svi_draws} draws); "
            "its headline is the approximate posterior-mean reward."
        )
    elif "birl" in methods:
        parts.append(
            f"BIRL draws {budget.birl.num_chains} chains x {budget.birl.num_samples} by "
            f"{budget.birl.inference.upper()} after {budget.birl.num_warmup} warm-up steps; its headline is the "
            "posterior-mean reward."
        )
    if any(m in methods for m in ("deepmaxent", "deepmaxent_long")):
        parts.append(
            "Deep MaxEnt's likelihood has no maximum for a flexible reward on stochastic dynamics, so its long "
            "run is a long run, not a converged one."
        )
    return [
        " ".join(parts),
        "**EVD aggregate.** `EVD mean` is Levine's definition (mean over states of V* - V^pi under the true "
        "reward, design.md section 9), `EVD sum` the sum over states, `EVD L2` the Euclidean norm. The paper "
        "reports 48.9 / 31.1 / 33.7 / 11.3 (MaxEnt / DeepMaxEnt / SIRL / DSIRL) without naming its aggregate; "
        "their scale fits `EVD L2`. They come from other worlds and other code, so they are printed beside "
        "ours for orientation only: no number here is a reproduction of them.",
    ]


# ---------------------------------------------------------------------------------------------- outputs


def save_figure(fig, path) -> None:
    """Write a matplotlib figure as PNG atomically (a crash never leaves a truncated figure)."""
    from psirl.io import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))


def write_json(path, payload) -> None:
    """Write JSON atomically; NaN becomes null (JSON has no NaN)."""
    import json

    from psirl.io import atomic_write
    from psirl.jsonsafe import jsonsafe

    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(jsonsafe(payload), indent=1, allow_nan=False)))


def evd_table(summary: dict, methods, *, caption: str, paper: bool = True) -> dict:
    """A report table: per method, EVD mean / sum / L2 as mean ± s.e. and the 95% interval of EVD mean,
    reward correlation, misprediction, and (``paper``) the paper's reported figure."""
    columns = ["method", "EVD mean", "95% CI", "EVD sum", "EVD L2", "reward corr.", "mispredicted", "n"]
    if paper:
        columns.append("paper")
        caption += "; paper: the paper's reported EVD (aggregate unstated, not comparable)"
    rows = []
    for m in methods:
        if m not in summary:
            continue
        s = summary[m]
        row = [
            METHOD_LABELS.get(m, m),
            fmt(s["evd_mean"], 4),
            fmt_ci(s["evd_mean"], 4),
            fmt(s["evd_sum"], 2),
            fmt(s["evd_l2"], 3),
            fmt(s["reward_correlation"]),
            fmt(s["misprediction"]),
            str(s["evd_mean"]["n"]),
        ]
        if paper:
            row.append(str(PAPER_EVD[m]) if m in PAPER_EVD else "")
        rows.append(row)
    return {"type": "table", "caption": caption, "columns": columns, "rows": rows}


#: The baseline of the paired comparisons: MaxEnt at the paper's budget.
PAIRED_BASELINE = "maxent"


def paired_differences(rows: list[dict], *, baseline: str = PAIRED_BASELINE, metric: str = "evd_mean", by="trial"):
    """Per method, the paired differences ``metric(method) - metric(baseline)`` over the worlds both were fitted
    on (rows matched by ``by``): :func:`mean_se` of them (mean, s.e., 95% t-interval, n), ``wins`` (worlds where
    the method's value is lower, i.e. better for an EVD) and ``differences`` themselves. Every method sees the
    same worlds, so the pairs remove the between-world spread that unpaired intervals carry. ``{}`` when the
    baseline was not run."""
    base = {r[by]: r[metric] for r in rows if r["method"] == baseline}
    if not base:
        return {}
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        if method == baseline:
            continue
        pairs = [(r[by], r[metric] - base[r[by]]) for r in rows if r["method"] == method and r[by] in base]
        if not pairs:
            continue
        diffs = [d for _, d in pairs]
        out[method] = {
            **mean_se(diffs),
            "wins": int(sum(d < 0 for d in diffs)),
            "differences": {str(k): float(d) for k, d in pairs},
        }
    return out


def paired_table(paired: dict, methods, *, baseline: str = PAIRED_BASELINE) -> dict:
    """A report table of :func:`paired_differences` (EVD mean): per method, mean ± s.e. of the per-world
    difference to the baseline, its 95% t-interval and wins / worlds."""
    label = METHOD_LABELS.get(baseline, baseline)
    rows = [
        [
            METHOD_LABELS.get(m, m),
            fmt(paired[m], 4),
            fmt_ci(paired[m], 4),
            f"{paired[m]['wins']}/{paired[m]['n']}",
        ]
        for m in methods
        if m in paired
    ]
    return {
        "type": "table",
        "caption": f"Paired differences in EVD mean against {label}, world by world: mean ± s.e. of (method − "
        f"{label}), its 95% t-interval, and the worlds where the method's EVD is lower (wins / worlds). Negative "
        "means better than the baseline.",
        "columns": ["method", f"EVD mean − {label}", "95% CI", "wins / worlds"],
        "rows": rows,
    }


def runtime_table(summary: dict, methods) -> dict:
    rows = [
        [METHOD_LABELS.get(m, m), fmt(summary[m]["wall_time"], 2), fmt_ci(summary[m]["wall_time"], 2)]
        for m in methods
        if m in summary
    ]
    return {
        "type": "table",
        "caption": "Wall time per fit, seconds (compilation included; mean ± s.e.)",
        "columns": ["method", "wall s", "95% CI"],
        "rows": rows,
    }


def diagnostics_tables(rows: list[dict], *, key: str = "trial", per_fit: bool = True) -> list[dict]:
    """BIRL's R-hat / ESS / divergences and SIRL/DSIRL's MCEM convergence, one line per fit (``per_fit``)
    or one line per method, plus the diagnostics' warning codes per method."""

    def num(x, digits=3):
        return "–" if x is None else f"{x:.{digits}f}"

    blocks = []
    birl = [r for r in rows if r["method"] == "birl"]
    if birl:
        blocks.append(
            {
                "type": "table",
                "caption": "BIRL MCMC diagnostics (R-hat: rank-normalised split; ESS: worst weight)",
                "columns": [key, "R-hat max", "bulk ESS min", "tail ESS min", "divergences", "accept rate"],
                "rows": [
                    [
                        str(r[key]),
                        num(r["rhat_max"]),
                        num(r["ess_bulk_min"], 0),
                        num(r["ess_tail_min"], 0),
                        str(r["divergences"]),
                        num(r["acceptance_rate"]),
                    ]
                    for r in birl
                ],
            }
        )
    mcem = [r for r in rows if "iterations" in r]
    if mcem and not per_fit:
        grouped = {}
        for r in mcem:
            grouped.setdefault(r["method"], []).append(r)
        blocks.append(
            {
                "type": "table",
                "caption": "MCEM convergence per method (rule: relative change < eps_mcem = 1e-2, 3 consecutive times)",
                "columns": ["method", "converged / fits", "iterations (median)", "final N_t (max)"],
                "rows": [
                    [
                        METHOD_LABELS.get(m, m),
                        f"{sum(r['converged'] for r in g)}/{len(g)}",
                        f"{np.median([r['iterations'] for r in g]):g}",
                        str(max(r["final_n"] for r in g)),
                    ]
                    for m, g in grouped.items()
                ],
            }
        )
    elif mcem:
        blocks.append(
            {
                "type": "table",
                "caption": "MCEM convergence (rule: relative change < eps_mcem = 1e-2, 3 consecutive times)",
                "columns": [key, "method", "converged", "iterations", "final N_t", "last relative change"],
                "rows": [
                    [
                        str(r[key]),
                        METHOD_LABELS.get(r["method"], r["method"]),
                        "yes" if r["converged"] else "no",
                        str(r["iterations"]),
                        str(r["final_n"]),
                        f"{r['last_relative_change']:.3g}",
                    ]
                    for r in mcem
                ],
            }
        )
    methods = list(dict.fromkeys(r["method"] for r in rows))
    counts = []
    for m in methods:
        codes: dict[str, int] = {}
        for r in rows:
            if r["method"] == m:
                for c in r.get("warnings", []):
                    codes[c] = codes.get(c, 0) + 1
        n = sum(r["method"] == m for r in rows)
        counts.append(
            [METHOD_LABELS.get(m, m), ", ".join(f"{c} ({k}/{n})" for c, k in sorted(codes.items())) or "none"]
        )
    blocks.append(
        {
            "type": "table",
            "caption": "psirl.diagnostics warnings (code, fits raising it / fits)",
            "columns": ["method", "warnings"],
            "rows": counts,
        }
    )
    return blocks


def config_block(config) -> dict:
    import json

    return {"type": "code", "text": json.dumps(dataclasses.asdict(config), indent=1)}


#: What an experiment writes into its output folder (and so removes from it before a new run).
OUTPUT_FILES = ("report.json", "report.md", "report.html", "summary.json")
OUTPUT_FOLDERS = {"fits": "*.nc", "worlds": "*.nc", "demos": "*.nc", "figures": "*.png"}


def prepare_output(out) -> Path:
    """Create ``out`` and remove a previous run's outputs from it (the report, ``summary.json`` and the
    netCDF / PNG files of ``fits/``, ``worlds/``, ``figures/``); nothing else in ``out`` is touched.
    Experiments run inside :func:`staged_output`, so ``out`` here is their fresh staging folder and the
    previous results stay in place until the new ones are complete."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for path in _output_paths(out):
        path.unlink()
    return out


def _output_paths(out: Path) -> list[Path]:
    """The files of ``out`` that are an experiment's outputs (:data:`OUTPUT_FILES`, :data:`OUTPUT_FOLDERS`)."""
    found = [out / name for name in OUTPUT_FILES if (out / name).is_file()]
    for folder, pattern in OUTPUT_FOLDERS.items():
        found += sorted(p for p in (out / folder).glob(pattern) if p.is_file())
    return found


_STAGING = re.compile(r"^\.(?P<name>.+)\.(?P<kind>partial|old)-(?P<pid>\d+)$")


def _remove_stale_staging(out: Path) -> None:
    """Remove staging / trash folders of ``out`` left by runs killed outright (their process is gone)."""
    from psirl.io import _pid_alive

    if not out.parent.is_dir():
        return
    for entry in out.parent.iterdir():
        match = _STAGING.match(entry.name)
        if match and match["name"] == out.name and entry.is_dir() and not _pid_alive(int(match["pid"])):
            shutil.rmtree(entry, ignore_errors=True)


@contextlib.contextmanager
def staged_output(out):
    """Build an experiment's outputs in a staging folder beside ``out``; swap them into ``out`` only when the
    body completes.

    Yields the staging folder (``.OUT.partial-PID`` in ``out``'s parent). On success, the previous run's
    outputs in ``out`` (:func:`_output_paths`) are moved aside and the new ones moved in, with SIGINT and
    SIGTERM held back for those few renames, then the old ones are deleted; files of ``out`` that are not
    outputs are kept. On any error or Ctrl-C in the body the staging folder is removed and ``out`` is
    exactly as before.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output folder {out} is a file")
    _remove_stale_staging(out)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    trash = out.parent / f".{out.name}.old-{os.getpid()}"
    with _signals_held():
        out.mkdir(parents=True, exist_ok=True)
        for path in _output_paths(out):
            target = trash / path.relative_to(out)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
        new = [p for p in sorted(stage.rglob("*")) if p.is_file()]
        # the report last: a report never describes files that are not there yet
        new.sort(key=lambda p: p.name in ("report.json", "report.md", "report.html"))
        for path in new:
            target = out / path.relative_to(stage)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
    shutil.rmtree(stage, ignore_errors=True)
    shutil.rmtree(trash, ignore_errors=True)


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT / SIGTERM back (delivered on exit) when on the main thread; else do nothing."""
    held = {signal.SIGINT, signal.SIGTERM}
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, held)


def writes_output(run):
    """Decorator of an experiment's ``run(config, out, ...)``: it writes into a :func:`staged_output` folder,
    swapped into ``out`` when ``run`` returns (an interrupted re-run leaves the previous results intact)."""

    @functools.wraps(run)
    def staged_run(config, out, *args, **kwargs):
        with staged_output(out) as stage:
            return run(config, stage, *args, **kwargs)

    return staged_run
