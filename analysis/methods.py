"""The methods every experiment fits: the paper's setting, each method's budget, seeding and one fit.

- :class:`Setting`: the world and the demonstrations (defaults: the paper's, design.md section 10).
- :class:`Budget`: how long each method runs. Baselines have two budgets, the paper's (``maxent``,
  ``deepmaxent``: 20 epochs of plain gradient ascent at rate 0.01) and a long run towards convergence
  (``maxent_long``, ``deepmaxent_long``: Adam); on request also the library's converging defaults
  (``maxent_converged``, ``deepmaxent_converged``: Adam, stop at ``grad_tol``); SIRL and DSIRL run every
  paper default to the MCEM rule or ``Budget.sirl.max_iterations``; BIRL samples by NUTS (``Budget.birl``).
- :class:`BIRLSamplers`: a run's compiled BIRL programs, one per config and shapes.
- GPIRL (Levine et al. 2011) runs with :class:`psirl.irl.gpirl.GPIRLConfig`'s defaults (or the config an
  experiment passes), on request only (:data:`ON_REQUEST`); its reward moves to new features through its
  kernel (:meth:`MethodFit.reward_on`).
- :func:`fit_method`: one method on one world; returns a :class:`MethodFit` with the result DataTree, the
  headline reward, functions that map *new* features to rewards (for transfer) and a row of metrics.
- :func:`trial_key`: seeds derive from the config, the trial's position and the method's name, never from
  execution order or from which other methods run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl.irl.birl import BIRLConfig
from psirl.irl.mcem import SIRLConfig

#: Every method, in report order, with its label.
METHOD_LABELS = {
    "maxent": "MaxEnt (paper budget)",
    "maxent_long": "MaxEnt (long run)",
    "deepmaxent": "Deep MaxEnt (paper budget)",
    "deepmaxent_long": "Deep MaxEnt (long run)",
    "maxent_converged": "MaxEnt (converging default)",
    "deepmaxent_converged": "Deep MaxEnt (converging default)",
    "sirl": "SIRL (mixture mean)",
    "dsirl": "DSIRL (mixture mean)",
    "birl": "BIRL (posterior mean)",
    "gpirl": "GPIRL (GP mean)",
}
#: Methods an experiment runs only when asked (``--methods ...,gpirl``): the default lists stay as they were,
#: so the experiments' default results do not change. ``maxent_converged`` / ``deepmaxent_converged`` are the
#: library's converging defaults (:class:`psirl.irl.maxent.PointFitConfig`, stop at ``grad_tol``), the
#: baselines of the levine benchmark.
ON_REQUEST = ("gpirl", "maxent_converged", "deepmaxent_converged")
#: The methods the experiments run by default, in report order.
ALL_METHODS = tuple(m for m in METHOD_LABELS if m not in ON_REQUEST)
#: Every method an experiment's ``--methods`` accepts: the defaults, then those run on request.
SELECTABLE_METHODS = (*ALL_METHODS, *ON_REQUEST)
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


#: The fields of :class:`Setting` that describe the world (the others describe the demonstrations).
WORLD_FIELDS = ("grid_size", "n_objects", "n_colours", "features")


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

    return objectworld(key, **{name: getattr(setting, name) for name in WORLD_FIELDS})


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

    deep = name in ("deepmaxent", "deepmaxent_long", "deepmaxent_converged", "dsirl")
    return (deep_sirl if deep else linear_sirl).reward_model(n_features)


def converging_config(deep: bool, budget: Budget):
    """The library's converging default of MaxEnt (``deep=False``) or Deep MaxEnt (stop at ``grad_tol``, at most
    its cap; :class:`psirl.irl.maxent.PointFitConfig`, :data:`psirl.irl.maxent.DEEP_MAXENT_CONFIG`) on the
    budget's gradient scale."""
    from psirl.irl.maxent import DEEP_MAXENT_CONFIG, PointFitConfig

    return dataclasses.replace(DEEP_MAXENT_CONFIG if deep else PointFitConfig(), gradient_scale=budget.gradient_scale)


def _fit_point(name: str, key, world, demos, budget: Budget) -> MethodFit:
    from psirl.irl.maxent import ConvergenceWarning, PointFitConfig, fit_deep_maxent, fit_maxent
    from psirl.irl.point_io import point_fit_datatree

    deep = name.startswith("deep")
    if name.endswith("_converged"):  # the library's converging default: stop at grad_tol, at most its cap
        config = converging_config(deep, budget)
    elif name.endswith("_long"):  # a fixed number of Adam steps, every trial the same
        lr = budget.deep_long_lr if deep else budget.long_lr
        config = PointFitConfig(
            epochs=budget.long_epochs,
            optimizer="adam",
            learning_rate=lr,
            stop_at_grad_tol=False,
            gradient_scale=budget.gradient_scale,
        )
    else:
        config = PointFitConfig.paper(gradient_scale=budget.gradient_scale)
    with warnings.catch_warnings():  # the rows record convergence; the report's diagnostics table shows it
        warnings.simplefilter("ignore", ConvergenceWarning)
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


def _evenly_spaced(n_total: int, n: int) -> np.ndarray:
    """Up to ``n`` evenly spaced indices into ``range(n_total)`` (``np.linspace`` rounded down, repeats dropped)."""
    return np.unique(np.linspace(0, n_total - 1, min(n, n_total)).astype(int))


def _fit_mcem(name: str, key, world, demos, budget: Budget, evd_of, progress: bool = False) -> MethodFit:
    import psirl.models.dsirl as deep_sirl
    import psirl.models.sirl as linear_sirl
    from psirl.irl.sirl import mixture_mean
    from psirl.irl.sirl_io import sirl_datatree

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
        draws[_evenly_spaced(len(draws), budget.evd_draws)],
        result.mixture,
        row,
    )


def _fit_birl(key, world, demos, budget: Budget, progress: bool = False, samplers: BIRLSamplers | None = None):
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
    fit = MethodFit(tree, None, model, mean_w, w[_evenly_spaced(len(w), budget.evd_draws)], None, row)
    return fit._replace(reward=fit.reward_on(world.features))


def _fit_gpirl(key, world, demos, config=None) -> MethodFit:
    """GPIRL with ``config`` (default: :class:`psirl.irl.gpirl.GPIRLConfig`'s defaults); the reward model is the
    GP mean over the fit's inducing points, so :meth:`MethodFit.reward_on` gives ``K_{new,u} K_uu^{-1} u`` on a
    new world's features."""
    from psirl.irl.gpirl import GPIRLConfig, fit_gpirl, flatten_params, gp_reward_model
    from psirl.irl.gpirl_io import gpirl_datatree

    config = GPIRLConfig() if config is None else config
    result = fit_gpirl(key, world.mdp, world.features, demos, config=config)
    tree = gpirl_datatree(result, demos, mdp=world.mdp)
    model = gp_reward_model(result.inducing_features, noise=config.noise, jitter=config.jitter)
    opt = tree["optimization"]
    row = {
        "converged": bool(result.converged),
        "restarts_agreeing": int(opt.attrs["restarts_agreeing"]),
        "objective_spread": float(opt.attrs["objective_spread"]),
        "n_inducing": int(len(result.inducing)),
    }
    params = np.asarray(flatten_params(result.params))
    return MethodFit(tree, np.asarray(result.reward), model, params, None, None, row)


def fit_method(
    name: str,
    key: jax.Array,
    world,
    demos,
    budget: Budget,
    *,
    progress: bool = False,
    samplers: BIRLSamplers | None = None,
    gpirl=None,
) -> MethodFit:
    """Fit method ``name`` (one of :data:`METHOD_LABELS`) and evaluate it on ``world``'s true reward.

    The row holds :func:`psirl.metrics.evaluate_reward` of the headline reward (mixture mean for SIRL/DSIRL,
    posterior mean for BIRL), ``wall_time`` (seconds, compilation included), ``converged``, and for
    distributional methods ``evd_mean_draws`` / ``evd_l2_draws`` (EVD averaged over draws) and
    ``cov_diag_max`` / ``cov_diag_mean``; the diagnostics' warning codes are under ``warnings``. With
    ``progress``, long methods report as they go on stderr (SIRL/DSIRL: a line per MCEM iteration; BIRL:
    its sampling progress). ``samplers`` (BIRL only): the run's :class:`BIRLSamplers`, so that BIRL fits of
    one config on worlds of one shape compile once; without it each BIRL fit compiles its own (same draws).
    ``gpirl`` (GPIRL only): its :class:`psirl.irl.gpirl.GPIRLConfig` (default: the library's defaults).
    """
    from psirl.checks import check
    from psirl.metrics import evaluate_reward, evd_function, evd_of_rewards

    if name not in METHOD_LABELS:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHOD_LABELS)}")
    evd_of = evd_function(world.mdp, world.true_reward)  # V* once per fit, shared by every EVD below
    t0 = time.perf_counter()
    if name in ("sirl", "dsirl"):
        fit = _fit_mcem(name, key, world, demos, budget, evd_of, progress)
    elif name == "birl":
        fit = _fit_birl(key, world, demos, budget, progress, samplers)
    elif name == "gpirl":
        fit = _fit_gpirl(key, world, demos, gpirl)
    else:
        fit = _fit_point(name, key, world, demos, budget)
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
