"""The GPU check: one command that runs psirl on an accelerator and writes every figure to a JSON file.

Run: ``python -m psirl.analysis.device_check --out device.json``. It refuses to run without a GPU unless
``--allow-cpu`` is given; ``--quick`` runs the small parts only (10x10 worlds, short budgets), which is what
the test suite runs. Without ``--quick`` it is sized to finish in under 8 minutes on one GPU.

What it records:

- ``device``: JAX's backend, the devices and their kind, the versions, and the accelerator's memory
  statistics where the backend reports them.
- ``planning``: the planning core on the default device in float32 against references computed on the CPU
  in float64 (hard value iteration, finite-horizon soft value iteration, finite-horizon occupancy): the
  largest absolute and relative errors and the wall time of each on the device.
- ``fits``: a SIRL fit (MCEM) and a BIRL fit by SVI at 10x10 and 128x128 (``--quick``: 10x10 only, with
  smaller budgets): wall time, iterations or steps, and a check that the results are finite.
- ``first_stage``: the scale ladder's first-stage rows (objectworld N x N, N^2/4 objects, 20 demos; the
  paper's m = 20 steps): sample-state-horizon updates per second (``--quick``: the 10x10 row).

The JSON is written atomically once every part has run (a part that fails records its error and the check
exits 1).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["main", "run_check", "device_info"]

#: The ladder rows the full check times (grid side, demo length), as in ``python -m psirl.analysis.benchmark --scale``.
LADDER_ROWS = ((10, 5), (32, 16), (64, 32), (128, 64))

#: Largest relative error of float32 planning on the device against float64 on the CPU accepted as agreement
#: (float32 round-off over a few hundred backups).
PLANNING_REL_TOL = 1e-3


def device_info() -> dict:
    """The default backend, its devices, versions and (where reported) memory statistics."""
    import jaxlib
    import numpyro

    devices = jax.devices()
    info = {
        "backend": jax.default_backend(),
        "devices": [{"id": d.id, "platform": d.platform, "kind": getattr(d, "device_kind", "")} for d in devices],
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpyro": numpyro.__version__,
    }
    try:
        stats = devices[0].memory_stats()
    except Exception:  # noqa: BLE001 - a backend without memory statistics
        stats = None
    if stats:
        info["memory_stats"] = {k: int(v) for k, v in stats.items() if isinstance(v, int | np.integer)}
    return info


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _world(n: int, seed: int = 0):
    from psirl.envs import objectworld

    return objectworld(jax.random.key(seed), grid_size=n, n_objects=n * n // 4)


def _errors(device_value, reference) -> dict:
    a = np.asarray(device_value, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    abs_err = float(np.max(np.abs(a - b)))
    scale = float(np.max(np.abs(b))) or 1.0
    return {"max_abs_error": abs_err, "max_rel_error": abs_err / scale}


def check_planning(n: int, horizon: int = 8) -> dict:
    """Value iteration, soft value iteration and occupancy of one objectworld in float32 on the default
    device against float64 on the CPU."""
    from psirl.mdp import make_mdp
    from psirl.planning import occupancy, soft_value_iteration, value_iteration

    world = _world(n)
    m = world.mdp
    reward = np.asarray(world.true_reward, dtype=np.float64)
    start = np.asarray(m.init_dist, dtype=np.float64)

    def run(mdp, r, d):
        v, _ = value_iteration(mdp, r)
        plan = soft_value_iteration(mdp, r, horizon=horizon)
        visits = occupancy(mdp, plan.policy, d, horizon=horizon)
        return v, plan.values, visits

    cpu = jax.devices("cpu")[0]
    with jax.default_device(cpu), jax.enable_x64(True):
        mdp64 = make_mdp(m.successors, m.probs, float(m.discount), m.init_dist, dtype=jnp.float64)
        reference = run(mdp64, jnp.asarray(reward), jnp.asarray(start))
        reference = [np.asarray(x) for x in reference]
    fn = jax.jit(run)
    args = (m, jnp.asarray(reward, jnp.float32), jnp.asarray(start, jnp.float32))
    _, first = _timed(fn, *args)
    out, warm = _timed(fn, *args)
    rows = {}
    for name, got, ref in zip(("value_iteration", "soft_value_iteration", "occupancy"), out, reference, strict=True):
        rows[name] = _errors(got, ref)
    worst = max(r["max_rel_error"] for r in rows.values())
    return {
        "n_states": int(m.n_states),
        "horizon": horizon,
        **rows,
        "agree": bool(worst <= PLANNING_REL_TOL),
        "rel_tol": PLANNING_REL_TOL,
        "seconds_first": first,
        "seconds_warm": warm,
    }


def _demos(world, n: int = 20, length: int = 5):
    from psirl.demos import optimal_policy, sample_demos

    return sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=n, length=length)


def check_sirl(n: int, *, quick: bool) -> dict:
    """A SIRL fit (linear reward, the paper's first stage) on an N x N objectworld."""
    import psirl.models.sirl as linear_sirl
    from psirl.irl.sirl import SIRLConfig

    world = _world(n)
    demos = _demos(world, length=5 if n <= 10 else n // 2)
    config = SIRLConfig(n0=128, n_max=256, max_iterations=3) if quick else SIRLConfig(n0=512, max_iterations=5)
    t0 = time.perf_counter()
    result = linear_sirl.fit(jax.random.key(2), world.mdp, world.features, demos, config=config)
    means = np.asarray(result.mixture.means)
    return {
        "n_states": int(world.mdp.n_states),
        "seconds": time.perf_counter() - t0,
        "iterations": int(len(next(iter(result.history.values())))),
        "finite": bool(np.all(np.isfinite(means))),
        "config": {"n0": config.n0, "n_max": config.n_max, "max_iterations": config.max_iterations},
    }


def check_birl_svi(n: int, *, quick: bool) -> dict:
    """A BIRL fit by SVI on an N x N objectworld (20 demos of length 5, or N/2 beyond 10x10)."""
    import psirl.models.birl as birl_model
    from psirl.irl.birl import BIRLConfig, fit_birl

    world = _world(n)
    demos = _demos(world, length=5 if n <= 10 else n // 2)
    if quick:
        config = BIRLConfig(inference="svi", svi_restarts=2, svi_screen_steps=100, svi_steps=300, svi_draws=100)
    else:
        config = BIRLConfig(inference="svi")
    t0 = time.perf_counter()
    result = fit_birl(jax.random.key(3), world.mdp, world.features, demos, model=birl_model.model, config=config)
    seconds = time.perf_counter() - t0
    return {
        "n_states": int(world.mdp.n_states),
        "demo_length": int(demos.horizon),
        "seconds": seconds,
        "restarts": config.svi_restarts,
        "steps": config.svi_steps,
        "elbo_final": float(np.mean(result.elbo[-100:])),
        "finite": bool(np.all(np.isfinite(result.W))),
    }


def check_first_stage(n: int, length: int, *, m: int = 20) -> dict:
    """The scale ladder's first-stage row: updates per second of one round of concurrent blocks."""
    from psirl import mixture as gmm
    from psirl.analysis.benchmark.ladder import ladder_problem
    from psirl.irl.ascent import Ascent, block_map
    from psirl.irl.sirl import draw_subsets

    world, demos, stage = ladder_problem(n, length)
    ascent = Ascent(stage, m_steps=m, learning_rate=0.01)
    n_samples = ascent.block * ascent.workers
    mix = gmm.init_mixture(jax.random.key(0), n_components=3, n_features=stage.n_params)
    w = gmm.sample(jax.random.key(1), mix, n_samples)
    weights = draw_subsets(jax.random.key(2), demos.n_demos, n_samples, 19)
    with block_map(ascent) as pool_map:
        run = functools.partial(ascent, map_blocks=pool_map)
        _, first = _timed(run, w, weights)
        times = [_timed(run, w, weights)[1] for _ in range(3)]
    warm = float(np.median(times))
    updates = n_samples * m * world.mdp.n_states * length
    return {
        "N": n,
        "H": length,
        "block": int(ascent.block),
        "workers": int(ascent.workers),
        "updates_s": updates / warm,
        "seconds_warm": warm,
        "compile_s": max(0.0, first - warm),
    }


def run_check(*, quick: bool, progress: bool = True) -> tuple[dict, bool]:
    """Every part of the check: ``(report, ok)``; a part that raises records its error and makes ``ok`` false."""
    sizes = (10,) if quick else (10, 128)
    rows = LADDER_ROWS[:1] if quick else LADDER_ROWS
    parts = []
    for n in sizes:
        parts.append((f"planning/{n}x{n}", lambda n=n: check_planning(n)))
    for n in sizes:
        parts.append((f"fits/sirl/{n}x{n}", lambda n=n: check_sirl(n, quick=quick)))
        parts.append((f"fits/birl_svi/{n}x{n}", lambda n=n: check_birl_svi(n, quick=quick)))
    for n, length in rows:
        parts.append((f"first_stage/{n}x{n}/{length}", lambda n=n, length=length: check_first_stage(n, length)))
    report: dict = {"device": device_info(), "quick": quick}
    ok = True
    t_start = time.perf_counter()
    for name, run in parts:
        t0 = time.perf_counter()
        try:
            value = run()
        except Exception as err:  # noqa: BLE001 - every part runs; the report says which failed and why
            value = {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc(limit=5)}
            ok = False
        group, _, key = name.partition("/")
        report.setdefault(group, {})[key] = value
        if isinstance(value, dict) and value.get("agree") is False:
            ok = False
        if progress:
            status = "failed" if "error" in value else "done"
            elapsed = time.perf_counter() - t_start
            print(
                f"[device_check] {name}: {status} ({time.perf_counter() - t0:.1f}s, {elapsed:.0f}s in all)",
                file=sys.stderr,
                flush=True,
            )
    report["seconds"] = time.perf_counter() - t_start
    report["ok"] = ok
    return report, ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="the JSON file to write")
    parser.add_argument("--allow-cpu", action="store_true", help="run on the CPU when no GPU is found")
    parser.add_argument("--quick", action="store_true", help="the small parts only (10x10, short budgets)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    args = parser.parse_args(argv)
    backend = jax.default_backend()
    if backend == "cpu" and not args.allow_cpu:
        print(
            "device_check: no GPU found (JAX's backend is cpu); install jax[cuda12] on a GPU machine, or pass "
            "--allow-cpu to run the check on the CPU",
            file=sys.stderr,
        )
        return 2
    report, ok = run_check(quick=args.quick, progress=not args.quiet)
    from psirl.files import atomic_write

    text = json.dumps(report, indent=1, allow_nan=False, default=float)

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text + "\n")

    atomic_write(args.out, write)
    print(f"{args.out}: {'ok' if ok else 'FAILED'} on {backend} in {report['seconds']:.0f}s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
