"""Intentions experiment: demos from several experts; does each method recover every expert's reward?

No counterpart in the paper, whose demos all come from one expert. Per world (the paper's setting: 10x10
objectworld, 25 objects, 2 colours, continuous features) and per number of true intents ``K_true`` in
:attr:`IntentionsConfig.intents`: the world gets ``K_true`` true rewards (:func:`psirl.intents.with_intents`; rule
intents by default: intent 0 is the preset's rule, the others the rule with the colour roles permuted or
re-weighted; ``intent_kind="linear"`` for linear ones), ``K_true x setting.n_demos`` optimal demos are drawn from
the experts with equal intent weights (:func:`psirl.demos.sample_intent_demos`) and split into train and held-out
parts (:func:`psirl.demos.split_demos`). Trial ``t`` uses the same layout for every ``K_true`` (its intents are
the first ``K_true`` of the largest ``K``'s), so the curves differ by the number of experts, not by the world.
A run too long for one sitting runs in parts over ``K_true`` (``--intents 1``, ``--intents 2``, ...: the same
layouts, as :attr:`IntentionsConfig.layout_intents` keeps the whole run's), joined by ``--merge DIRS``
(:func:`merge`) into the report the whole run would write.

Methods, each fitted on the train part (``METHODS``): SIRL with ``K = K_true`` and with the paper's ``K = 3``, each
at the paper's eps (0.95) and at a small eps (:attr:`IntentionsConfig.small_eps`, 0.3); DSIRL (its defaults);
EM-MLIRL with ``K = K_true`` (:mod:`psirl.irl.emirl`); MaxEnt with the library's converging default (one reward,
the paired baseline); BIRL (one reward, its posterior mean).

Why eps = 0.3: SIRL's first stage fits each Monte Carlo sample on a random subset of ``ceil(eps n)`` demos drawn
without regard to intent. At eps 0.95 every subset is nearly the pooled demos (with 45 train demos of two
intents, 43 per subset: each intent's share is 0.5 ± 0.02), so every first-stage ``W^m`` lands near the pooled
solution and the second stage's EM has no spread between intents to find. At 0.3 (14 demos per subset) the share
varies about seven times as much (0.5 ± 0.11) while each subset still holds several demos of each intent (the
maxent form on one or two demos often has no maximum, design.md section 7). Smaller eps is the cheapest change
within the paper's method that could let the mixture separate intents; SIRL's defaults are not changed.

Metrics per fit (rows of ``summary.json``):

- **matched EVD** (:func:`psirl.metrics.matched_evd`): each intent's EVD (mean over states) under the component
  assigned to it by minimum total EVD (the Hungarian algorithm); the components are the component means' rewards
  (SIRL, DSIRL: every component, whatever its weight), EM-MLIRL's K rewards, or the one reward of MaxEnt and BIRL
  (then judged against every intent). With ``K_true = 1`` the same rule gives the component with the lowest EVD;
  ``evd_headline`` is the EVD of the method's headline reward (mixture mean, posterior mean) beside it.
- **NMI and ARI** (:func:`psirl.metrics.clustering_agreement`) of each demo's most responsible component against
  its true intent, on the training demos (the ``responsibilities`` group of the fit: over draws for SIRL/DSIRL)
  and on the held-out demos (:func:`psirl.responsibilities.tree_responsibilities`), for methods with components
  and ``K_true >= 2``.
- **held-out log predictive density per step** (:mod:`psirl.heldout`): each method's action predictive on the
  held-out demos. For SIRL, DSIRL and BIRL it averages the demo's likelihood over the fit's reward draws; a SIRL
  or DSIRL fit's draws come from its mixture, so this is the alpha-weighted mixture predictive
  ``log sum_k alpha_k E_{W ~ N(mu_k, Sigma_k)} p(a | s, W)``, by Monte Carlo. For EM-MLIRL it is the exact
  ``log sum_k alpha_k p(a | s, W_k)`` (its result's draws are its K components, which
  :func:`psirl.heldout.evaluate_heldout` weights by alpha: :func:`psirl.heldout.draw_weights`).
- **K by held-out likelihood**: SIRL at the paper's eps (and EM-MLIRL) fitted with each K in
  :attr:`IntentionsConfig.select_components` on the train part, the K with the largest held-out lpd per step kept
  (the rule of ``psirl fit sirl --components 1,2,3,4 --select heldout --heldout test.nc``): how often is it
  ``K_true``?

Every (``K_true``, trial, fit) is a resumable task (:mod:`psirl.analysis.tasks`). Outputs under ``out``:
``worlds/trial{t}_K{k}.nc`` (with ``true_rewards[intent, state]``), ``demos/trial{t}_K{k}_{train,test}.nc`` (with
``intent[demo]``), ``figures/*.png``, ``summary.json``, ``report.*``; fits are not kept (a full run has over 600;
their metrics and diagnostics are in the rows).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from psirl.analysis import driver
from psirl.analysis.executor import Executor, InProcess
from psirl.analysis.intentions_config import (
    BASELINE,
    FULL,
    METHODS,
    QUICK,
    WORLD_ATTEMPTS,
    IntentionsConfig,
    check_config,
)
from psirl.analysis.intentions_report import write_outputs
from psirl.analysis.methods import BIRLSamplers, fit_method, make_world, trial_key
from psirl.analysis.staging import prepare_output, with_staged_output
from psirl.analysis.tasks import TaskStore, run_task


class Task(NamedTuple):
    config: IntentionsConfig
    trial: int
    progress: bool
    #: the run's BIRL samplers (one compiled program per config and shapes)
    samplers: BIRLSamplers | None = None
    #: where finished (K_true, trial, fit) tasks are kept (:mod:`psirl.analysis.tasks`)
    store: TaskStore | None = None


# ------------------------------------------------------------------------------------------- worlds


def make_worlds(config: IntentionsConfig, trial: int) -> tuple[dict, int]:
    """``({K: world with K intents}, attempt)``: one layout per trial (redrawn, up to :data:`WORLD_ATTEMPTS`
    times, until it has ``max(intents)`` intents with different optimal policies), with the first K intents."""
    from psirl.intents import INTENT_STREAM, with_intents

    top = config.top_intents
    last = None
    for attempt in range(WORLD_ATTEMPTS):
        key = trial_key(config.seed, trial, "world", attempt)
        base = make_world(key, config.setting)
        intent_key = trial_key(config.seed, trial, "world", attempt, INTENT_STREAM)
        try:
            with_intents(intent_key, base, top, kind=config.intent_kind)
        except ValueError as err:
            last = err
            continue
        return {k: with_intents(intent_key, base, k, kind=config.intent_kind) for k in config.intents}, attempt
    raise ValueError(f"trial {trial}: no layout with {top} intents in {WORLD_ATTEMPTS} attempts ({last})")


def make_demos(config: IntentionsConfig, trial: int, k: int, world):
    """``(train, test, train_intent, test_intent)``: ``k x setting.n_demos`` optimal demos from the ``k`` experts
    (equal weights), split by :func:`psirl.demos.split_demos`."""
    from psirl.demos import intent_policies, sample_intent_demos, split_demos
    from psirl.intents import intent_rewards

    policies = intent_policies(world.mdp, intent_rewards(world))
    demos, intent = sample_intent_demos(
        trial_key(config.seed, trial, "K", k, "demos"),
        world.mdp,
        policies,
        [1.0 / k] * k,
        n=k * config.setting.n_demos,
        length=config.setting.demo_length,
    )
    train, test, i_train, i_test = split_demos(
        trial_key(config.seed, trial, "K", k, "split"), demos, config.test_fraction
    )
    return train, test, intent[i_train], intent[i_test]


# ------------------------------------------------------------------------------------------- metrics


def matched(mdp, true_rewards, component_rewards) -> dict:
    """Matched EVD (:func:`psirl.metrics.matched_evd`) as plain data; with one intent, the component with the
    lowest EVD under it (what the assignment gives for one row)."""
    from psirl.metrics import evd_function, matched_evd

    truth, comps = np.asarray(true_rewards), np.asarray(component_rewards)
    if truth.shape[0] >= 2:
        m = matched_evd(mdp, truth, comps)
        evds, assignment = m.evd, m.assignment
    else:
        import jax.numpy as jnp

        cost = np.asarray(evd_function(mdp, jnp.asarray(truth[0]))(jnp.asarray(comps.T)).mean, dtype=np.float64)
        assignment = np.array([int(np.argmin(cost))])
        evds = cost[assignment]
    return {
        "matched_evd": [float(v) for v in evds],
        "matched_evd_mean": float(np.mean(evds)),
        "matched_component": [int(v) for v in assignment],
    }


def _clustering(intent, resp, suffix: str) -> dict:
    from psirl.metrics import clustering_agreement

    agreement = clustering_agreement(intent, resp)
    return {f"nmi{suffix}": agreement["nmi"], f"ari{suffix}": agreement["ari"]}


def _warning_codes(tree) -> list[str]:
    from psirl.checks import check

    return sorted({w.code for w in check(tree)})


class Data(NamedTuple):
    """One (K_true, trial): the world, the train and held-out demos and their intents."""

    k_true: int
    trial: int
    world: object
    train: object
    test: object
    train_intent: np.ndarray
    test_intent: np.ndarray


def score_fit(data: Data, tree, components, weights, *, heldout: dict, resp_train=None, resp_test=None) -> dict:
    """The metrics of one fit: matched EVD, headline EVD, held-out predictive, NMI / ARI (with components and
    K_true >= 2), the components' weights and how many the training demos use."""
    from psirl.heldout import representative_reward
    from psirl.intents import intent_rewards
    from psirl.metrics import evd

    world = data.world
    row = matched(world.mdp, intent_rewards(world), components)
    headline = representative_reward(tree)
    row["evd_headline"] = float(np.mean([float(evd(world.mdp, r, headline).mean) for r in intent_rewards(world)]))
    row.update({k: heldout[k] for k in ("lpd_per_step", "lpd_per_step_se", "action_agreement", "visitation_tv")})
    w = np.asarray(weights, dtype=np.float64)
    row["weights"] = [float(v) for v in w]
    row["n_components"] = int(len(w))
    row["components_above_5pct"] = int(np.sum(w >= 0.05))
    if resp_train is not None:
        row["components_used"] = int(len(np.unique(np.argmax(resp_train, axis=1))))
        if data.k_true >= 2:
            row.update(_clustering(data.train_intent, resp_train, ""))
            row.update(_clustering(data.test_intent, resp_test, "_heldout"))
    return row


# ------------------------------------------------------------------------------------------- fits

#: fit_method's row entries scored against ``world.true_reward`` (intent 0 only): not reported here.
_INTENT0_KEYS = ("evd_mean", "evd_sum", "evd_l2", "reward_correlation", "misprediction", "evd_mean_draws")


def _mcem_fit(config: IntentionsConfig, data: Data, name: str, components: int, eps: float) -> dict:
    """SIRL (``name="sirl"``) with ``components`` and ``eps``, or DSIRL with its defaults."""
    from psirl.heldout import evaluate_heldout
    from psirl.responsibilities import tree_responsibilities

    budget = config.budget
    if name == "sirl":
        sirl = dataclasses.replace(budget.sirl, n_components=int(components), eps=float(eps))
        budget = dataclasses.replace(budget, sirl=sirl)
    key = trial_key(config.seed, data.trial, "K", data.k_true, name, components, f"eps={eps:g}")
    fit = fit_method(name, key, data.world, data.train, budget)
    tree = fit.tree
    mix = tree["mixture"]

    def reward_of(params):
        return fit.rewards_of(np.asarray(params), data.world.features).T

    resp_test = tree_responsibilities(data.world.mdp, tree, data.test, reward_of)
    row = score_fit(
        data,
        tree,
        mix["component_reward"].values,
        mix["weights"].values,
        heldout=evaluate_heldout(data.world.mdp, tree, data.test),
        resp_train=tree["responsibilities"]["responsibilities"].values,
        resp_test=resp_test.over_draws,
    )
    kept = {k: v for k, v in fit.row.items() if k not in _INTENT0_KEYS and not k.startswith("evd_")}
    return {**kept, **row, "eps": float(eps)}


def _emirl_fit(config: IntentionsConfig, data: Data, components: int) -> dict:
    from psirl.heldout import evaluate_heldout
    from psirl.irl.emirl import fit_emirl
    from psirl.irl.emirl_io import emirl_datatree
    from psirl.irl.maxent import ConvergenceWarning
    from psirl.responsibilities import point_responsibilities

    em = dataclasses.replace(config.emirl, n_components=int(components), gradient_scale=config.budget.gradient_scale)
    key = trial_key(config.seed, data.trial, "K", data.k_true, "emirl", components)
    t0 = time.perf_counter()
    with warnings.catch_warnings():  # convergence is recorded in the row
        warnings.simplefilter("ignore", ConvergenceWarning)
        result = fit_emirl(key, data.world.mdp, data.world.features, data.train, config=em)
    tree = emirl_datatree(result, data.train, mdp=data.world.mdp)
    wall = time.perf_counter() - t0
    row = score_fit(
        data,
        tree,
        result.rewards,
        result.weights,
        heldout=evaluate_heldout(data.world.mdp, tree, data.test),
        resp_train=result.responsibilities,
        resp_test=point_responsibilities(data.world.mdp, result.weights, result.rewards, data.test),
    )
    return {
        "wall_time": wall,
        "converged": bool(result.converged),
        "em_iterations": int(len(result.history["max_change"])),
        "warnings": _warning_codes(tree),
        **row,
    }


def _maxent_fit(config: IntentionsConfig, data: Data) -> dict:
    from psirl.heldout import evaluate_heldout
    from psirl.irl.maxent import ConvergenceWarning, PointFitConfig, fit_maxent
    from psirl.irl.point_io import point_fit_datatree

    key = trial_key(config.seed, data.trial, "K", data.k_true, BASELINE)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        result = fit_maxent(
            key,
            data.world.mdp,
            data.world.features,
            data.train,
            config=PointFitConfig(gradient_scale=config.budget.gradient_scale),
        )
    tree = point_fit_datatree(result, data.train, mdp=data.world.mdp)
    wall = time.perf_counter() - t0
    row = score_fit(
        data, tree, np.asarray(result.reward)[None], [1.0], heldout=evaluate_heldout(data.world.mdp, tree, data.test)
    )
    return {
        "wall_time": wall,
        "converged": bool(result.converged),
        "steps": int(len(result.grad_norm)),
        "warnings": _warning_codes(tree),
        **row,
    }


def _birl_fit(config: IntentionsConfig, data: Data, samplers) -> dict:
    from psirl.heldout import evaluate_heldout

    key = trial_key(config.seed, data.trial, "K", data.k_true, "birl")
    fit = fit_method("birl", key, data.world, data.train, config.budget, samplers=samplers)
    row = score_fit(
        data, fit.tree, fit.reward[None], [1.0], heldout=evaluate_heldout(data.world.mdp, fit.tree, data.test)
    )
    kept = {k: v for k, v in fit.row.items() if k not in _INTENT0_KEYS and not k.startswith("evd_")}
    return {**kept, **row}


def fits_of(config: IntentionsConfig, k_true: int) -> dict[str, tuple]:
    """``{task name: (kind, components, eps)}``: the fits one (K_true, trial) needs (each once: the methods' and
    the K selection's fits share tasks)."""
    paper, small = config.budget.sirl.eps, config.small_eps
    fits: dict[str, tuple] = {}

    def sirl(c, eps):
        fits[f"sirl-c{c}-eps{eps:g}"] = ("sirl", int(c), float(eps))

    roles = {
        "sirl_ktrue": (k_true, paper),
        "sirl_k3": (config.paper_components, paper),
        "sirl_ktrue_small_eps": (k_true, small),
        "sirl_k3_small_eps": (config.paper_components, small),
    }
    for m in config.methods:
        if m in roles:
            sirl(*roles[m])
        elif m == "emirl":
            fits[f"emirl-c{k_true}"] = ("emirl", k_true, None)
        else:
            fits[m] = (m, None, None)
    for m in config.select_methods:
        for c in config.select_components:
            if m == "sirl":
                sirl(c, paper)
            else:
                fits[f"emirl-c{c}"] = ("emirl", int(c), None)
    return fits


def method_task(config: IntentionsConfig, k_true: int, method: str) -> str:
    """The task name of a method's fit (:func:`fits_of`)."""
    paper, small, k3 = config.budget.sirl.eps, config.small_eps, config.paper_components
    names = {
        "sirl_ktrue": f"sirl-c{k_true}-eps{paper:g}",
        "sirl_k3": f"sirl-c{k3}-eps{paper:g}",
        "sirl_ktrue_small_eps": f"sirl-c{k_true}-eps{small:g}",
        "sirl_k3_small_eps": f"sirl-c{k3}-eps{small:g}",
        "emirl": f"emirl-c{k_true}",
    }
    return names.get(method, method)


def selection_task(config: IntentionsConfig, method: str, components: int) -> str:
    """The task name of a K-selection candidate."""
    return f"sirl-c{components}-eps{config.budget.sirl.eps:g}" if method == "sirl" else f"emirl-c{components}"


def fit_one(task: Task, data: Data, name: str, kind: str, components, eps) -> tuple[dict, dict]:
    """One (K_true, trial, fit) task: the fit of ``kind`` and its row (no trees are kept)."""
    config = task.config
    if kind in ("sirl", "dsirl"):
        row = _mcem_fit(config, data, kind, components or 0, eps if eps is not None else config.budget.sirl.eps)
    elif kind == "emirl":
        row = _emirl_fit(config, data, components)
    elif kind == BASELINE:
        row = _maxent_fit(config, data)
    elif kind == "birl":
        row = _birl_fit(config, data, task.samplers)
    else:
        raise ValueError(f"unknown method {kind!r}; choose from {', '.join(METHODS)}")
    k, t = data.k_true, data.trial
    row = {"k_true": k, "trial": t, "fit": f"K={k} trial {t}", "task": name, **row}
    driver.progress_printer(task.progress, "intentions")(
        f"K_true={k} trial {t} {name:<16} matched EVD {row['matched_evd_mean']:.4f}  held-out "
        f"lpd/step {row['lpd_per_step']:.4f} ({row['wall_time']:.1f}s)"
    )
    return {"row": row}, {}


def run_trial(task: Task) -> dict:
    """One world: for each K_true, its demos and every fit (each a resumable task)."""
    config = task.config
    worlds, attempt = make_worlds(config, task.trial)
    out = {"trial": task.trial, "world_attempt": attempt, "worlds": {}, "demos": {}, "fits": {}}
    for k in config.intents:
        train, test, i_train, i_test = make_demos(config, task.trial, k, worlds[k])
        data = Data(k, task.trial, worlds[k], train, test, i_train, i_test)
        out["worlds"][k] = worlds[k]
        out["demos"][k] = (train, test, i_train, i_test)
        out["fits"][k] = {}
        for name, (kind, c, eps) in fits_of(config, k).items():
            compute = functools.partial(fit_one, task, data, name, kind, c, eps)
            out["fits"][k][name] = run_task(task.store, f"K{k}-trial{task.trial}-{name}", compute)["row"]
    return out


# ------------------------------------------------------------------------------------------- summary


def method_rows(config: IntentionsConfig, results: list[dict]) -> list[dict]:
    """One row per (K_true, trial, method): the method's fit's row with ``method`` set to the role."""
    rows = []
    for res in results:
        for k in config.intents:
            for m in config.methods:
                fit = res["fits"][k][method_task(config, k, m)]
                rows.append({**fit, "method": m})
    return rows


def selection_rows(config: IntentionsConfig, results: list[dict]) -> list[dict]:
    """Per (K_true, trial, selectable method): each candidate K's held-out lpd per step and the K kept (the
    largest; the first of equal ones)."""
    rows = []
    for res in results:
        for k in config.intents:
            for m in config.select_methods:
                lpd = [res["fits"][k][selection_task(config, m, c)]["lpd_per_step"] for c in config.select_components]
                chosen = int(config.select_components[int(np.argmax(lpd))])
                rows.append(
                    {
                        "k_true": k,
                        "trial": res["trial"],
                        "method": m,
                        "candidates": list(config.select_components),
                        "lpd_per_step": [float(v) for v in lpd],
                        "chosen": chosen,
                        "picked_k_true": chosen == k,
                    }
                )
    return rows


@with_staged_output
def run(config: IntentionsConfig, out, *, executor: Executor | None = None, progress: bool = False) -> dict:
    from psirl.io import save_demos, save_world

    check_config(config)
    out = prepare_output(out)
    executor = executor or InProcess()
    say = driver.progress_printer(progress, "intentions")
    store = TaskStore.open(out, experiment="intentions", config=config)
    samplers = BIRLSamplers()
    tasks = [
        Task(config, t, progress and executor.name == "inprocess", samplers, store) for t in range(config.n_trials)
    ]
    total = config.n_trials * sum(len(fits_of(config, k)) for k in config.intents)
    results = executor.map(run_trial, tasks, on_done=driver.task_meter(say, store, total=total))
    for res in results:
        t = res["trial"]
        for k in config.intents:
            save_world(res["worlds"][k], out / "worlds" / f"trial{t}_K{k}.nc")
            train, test, i_train, i_test = res["demos"][k]
            save_demos(train, out / "demos" / f"trial{t}_K{k}_train.nc", intent=i_train)
            save_demos(test, out / "demos" / f"trial{t}_K{k}_test.nc", intent=i_test)
    payload = {
        "experiment": "intentions",
        "config": dataclasses.asdict(config),
        "world_attempts": {str(res["trial"]): res["world_attempt"] for res in results},
        "intents": {str(res["trial"]): intent_record(res["worlds"][max(config.intents)]) for res in results},
        "rows": method_rows(config, results),
        "selection": selection_rows(config, results),
        "all_fits": [r for res in results for k in config.intents for r in res["fits"][k].values()],
    }
    return write_outputs(config, out, payload)


def merge(config: IntentionsConfig, shards, out) -> dict:
    """One run's outputs from runs over parts of ``config.intents`` (``--intents K``), in ``out``.

    Each shard folder holds a finished run's ``summary.json`` and report; its config must be ``config`` with
    only its own ``intents`` (the same ``layout_intents``, so the same worlds), and the shards' ``K_true`` values
    must cover ``config.intents`` once each; else ``ValueError`` names what differs. The merged report lists the
    shards' commands, commits and wall times under Provenance. The fits' netCDF files are not merged (a shard
    keeps only worlds and demos; its fits are rows)."""
    from psirl.analysis.staging import provenance_blocks, read_provenance, staged_output
    from psirl.analysis.tasks import config_differences
    from psirl.jsonsafe import jsonsafe

    check_config(config)
    if config.layout_intents is None:
        config = dataclasses.replace(config, layout_intents=max(config.intents))
    loaded, covered = [], []
    for shard in map(Path, shards):
        path = shard / "summary.json"
        if not path.is_file():
            raise FileNotFoundError(f"{shard} holds no summary.json of a finished intentions run")
        payload = json.loads(path.read_text())
        if payload.get("experiment") != "intentions":
            raise ValueError(f"{shard} is a {payload.get('experiment')!r} run, not an intentions run")
        intents = tuple(int(k) for k in payload["config"]["intents"])
        # the part's config as its summary.json holds it (write_json: jsonsafe), against this config's
        expected = jsonsafe(dataclasses.asdict(dataclasses.replace(config, intents=intents)))
        problems = config_differences(payload["config"], expected)
        if problems:
            raise ValueError(f"{shard} was run under another config: " + "; ".join(problems))
        loaded.append((shard, intents, payload))
        covered += intents
    if sorted(covered) != sorted(config.intents):
        raise ValueError(f"the parts' K_true values {sorted(covered)} do not cover {list(config.intents)} once each")
    attempts = {json.dumps(p["world_attempts"], sort_keys=True) for _, _, p in loaded}
    if len(attempts) != 1:
        raise ValueError("the parts drew different layouts (world_attempts differ)")
    order = {k: i for i, k in enumerate(config.intents)}
    loaded.sort(key=lambda item: order[item[1][0]])
    top = max(loaded, key=lambda item: max(item[1]))[2]

    def joined(name):  # the whole run's order: by trial, then K_true (stable within one)
        return sorted((r for _, _, p in loaded for r in p[name]), key=lambda r: (r["trial"], order[r["k_true"]]))

    payload = {
        "experiment": "intentions",
        "world_attempts": top["world_attempts"],
        "intents": top["intents"],
        "rows": joined("rows"),
        "selection": joined("selection"),
        "all_fits": joined("all_fits"),
        "merged_from": [str(shard) for shard, _, _ in loaded],
    }
    rows, seconds = [], 0.0
    for shard, intents, _ in loaded:
        report = shard / "report.md"
        p = read_provenance(report) if report.is_file() else {}
        wall = p.get("wall time", "–")
        seconds += float(wall.split()[0]) if wall[:1].isdigit() else float("nan")
        rows.append(
            [", ".join(map(str, intents)), p.get("command", "–"), p.get("psirl", "–"), p.get("machine", "–"), wall]
        )
    blocks = [
        {"type": "heading", "text": "Merged runs", "level": 2},
        {
            "type": "table",
            "caption": "The runs over parts of K_true this report joins (psirl.analysis.intentions.merge)",
            "columns": ["K_true", "command", "psirl", "machine", "wall time"],
            "rows": rows,
        },
    ]
    with staged_output(out) as stage:
        for shard, _, _ in loaded:
            for sub in ("worlds", "demos"):
                for f in sorted((shard / sub).glob("*.nc")) if (shard / sub).is_dir() else []:
                    (stage / sub).mkdir(parents=True, exist_ok=True)
                    shutil.copy2(f, stage / sub / f.name)
        return write_outputs(
            config, stage, payload, blocks + provenance_blocks(f"{seconds:.0f} s (the merged runs together)")
        )


def intent_record(world) -> dict:
    """A world's intents as :func:`psirl.intents.with_intents` recorded them (one rule intent: the preset's)."""
    settings = world.settings if isinstance(world.settings, dict) else {}
    return settings.get("intents", {"n_intents": 1, "kind": "rule", "rules": "the preset's"})


def _add_options(parser) -> None:
    from psirl.choices import INTENT_KINDS

    parser.add_argument(
        "--intent-kind",
        choices=INTENT_KINDS,
        default=None,
        help="rule (default): objectworld's rule with the colour roles permuted or re-weighted; linear: linear "
        "rewards in the features (psirl.intents)",
    )
    parser.add_argument(
        "--intents",
        default=None,
        help="comma-separated part of the K_true values (e.g. 1) to run on the whole run's worlds, so that a run "
        "too long for one sitting runs in parts; --merge joins them",
    )
    parser.add_argument(
        "--merge",
        default=None,
        metavar="DIRS",
        help="comma-separated folders of --intents runs of this config: write their joined report into --out "
        "instead of fitting",
    )


def _apply_options(args, config: IntentionsConfig) -> IntentionsConfig:
    if args.intent_kind:
        config = dataclasses.replace(config, intent_kind=args.intent_kind)
    if args.intents:
        try:
            part = tuple(int(k) for k in driver.split_commas(args.intents))
        except ValueError:
            raise ValueError(f"--intents takes comma-separated integers, got {args.intents!r}") from None
        unknown = [k for k in part if k not in config.intents]
        if unknown or not part:
            raise ValueError(f"--intents {args.intents}: choose from this run's K_true values {list(config.intents)}")
        config = dataclasses.replace(config, intents=part, layout_intents=config.top_intents)
    return config


class _Command(driver.ExperimentCommand):
    """The experiment's command line, with ``--merge`` (join ``--intents`` runs instead of fitting)."""

    def main_from_args(self, args) -> int:
        if not args.merge:
            return super().main_from_args(args)
        if args.intents:
            raise ValueError("--merge joins runs over parts of K_true; give it the whole run's options, not --intents")
        merge(self.config_from_args(args), [Path(d) for d in driver.split_commas(args.merge)], args.out)
        print((args.out / "report.md").read_text())
        print(f"results written to {args.out}/ (report.html, report.md, summary.json, figures/)")
        return 0


#: The command line: ``python -m psirl.analysis.intentions`` and ``psirl experiment intentions``.
COMMAND = _Command(
    __doc__,
    run,
    quick=QUICK,
    full=FULL,
    out="results/intentions",
    full_help="20 worlds, K_true in {1, 2, 3}, every method at full budget",
    methods=METHODS,
    extra_arguments=_add_options,
    apply_extra_arguments=_apply_options,
)


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
