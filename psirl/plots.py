"""Figures for result DataTrees (matplotlib; PNG files).

Every function returns the ``matplotlib.figure.Figure`` and, given ``path``, writes it there as PNG. Figures
are built with ``matplotlib.figure.Figure`` (no pyplot state, any backend; saving uses Agg), except the
trace plot, which ArviZ draws through pyplot: that figure is closed in pyplot after drawing so that repeated
calls do not accumulate open figures (the returned object stays usable).

- :func:`plot_trace`: MCMC chains of the reward weights (``arviz_plots.plot_trace_dist``: marginal densities
  per chain and traces, divergences marked).
- :func:`plot_mcem`: the MCEM history per iteration: relative change of Theta with the ``eps_mcem`` line
  (log scale), mean first-stage log-likelihood, ``N_t``, and the mixture-mean EVD when it was recorded.
- :func:`plot_optimization`: a point fit's log-likelihood and gradient norm per epoch.
- :func:`plot_mixture`: component means with +-1 sd bars per weight, and each component's covariance as a
  heat map.
- :func:`plot_reward`: a reward map on the N x N grid (state ``s = x + N y`` is drawn at column ``x``, row
  ``y``, origin lower-left so ``y`` grows upward), optionally the true reward beside it (each panel with
  its own colour scale).
- :func:`write_plots`: the PNGs that apply to a result, into a folder (``psirl diagnose --plots DIR``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from psirl.results import result_config, weight_draws

__all__ = [
    "plot_trace",
    "plot_mcem",
    "plot_optimization",
    "plot_mixture",
    "plot_reward",
    "plot_reward_panels",
    "plot_policy",
    "plot_recovery",
    "grid_image",
    "result_reward",
    "write_plots",
]

#: Trace plots show at most this many weights (the first ones): a DSIRL network has hundreds.
MAX_TRACE_WEIGHTS = 12
#: Mixture plots show at most this many weights.
MAX_MIXTURE_WEIGHTS = 40


def _save(fig: Figure, path) -> Figure:
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png", dpi=100)
    return fig


def _group(tree: xr.DataTree, name: str) -> xr.Dataset:
    if name not in tree.children:
        raise ValueError(f"result has no {name} group")
    return tree[name].to_dataset()


# ------------------------------------------------------------------------------------------------ trace


def plot_trace(tree: xr.DataTree, path=None, *, max_weights: int = MAX_TRACE_WEIGHTS) -> Figure:
    """Per-weight density (one line per chain) and trace of ``posterior/W`` via ArviZ; divergent draws
    (``sample_stats/diverging``) are marked. Only the first ``max_weights`` weights are drawn."""
    import arviz_plots as azp
    import matplotlib.pyplot as plt

    w = weight_draws(tree)[:, :, :max_weights]
    n_chains, n_draws, n_weights = w.shape
    if n_draws < 2:
        raise ValueError("a trace plot needs more than one draw per chain (point fits have one)")
    coords = {"chain": np.arange(n_chains), "draw": np.arange(n_draws)}
    groups = {
        "posterior": xr.Dataset(
            {"W": (("chain", "draw", "weight"), w)}, coords={**coords, "weight": np.arange(n_weights)}
        )
    }
    if "sample_stats" in tree.children and "diverging" in tree["sample_stats"].data_vars:
        diverging = tree["sample_stats"]["diverging"].transpose("chain", "draw").values.astype(bool)
        groups["sample_stats"] = xr.Dataset({"diverging": (("chain", "draw"), diverging)}, coords=coords)
    pc = azp.plot_trace_dist(xr.DataTree.from_dict(groups), var_names=["W"], compact=False, backend="matplotlib")
    fig = pc.get_viz("figure")
    fig.suptitle(f"{tree.attrs.get('method', '')}: traces of W ({n_chains} chains x {n_draws} draws)")
    plt.close(fig)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------- MCEM


def plot_mcem(tree: xr.DataTree, path=None) -> Figure:
    """MCEM convergence per iteration (four panels; the EVD panel says so when no EVD was recorded)."""
    mcem = _group(tree, "mcem")
    config = result_config(tree)
    t = np.arange(1, mcem.sizes["iteration"] + 1)
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True)

    ax = axes[0, 0]
    change = np.asarray(mcem["relative_change"].values, dtype=float)
    positive = np.where(change > 0, change, np.nan)
    ax.semilogy(t, positive, "o-", label="max relative change of Theta")
    eps = config.get("eps_mcem")
    if eps is not None:
        ax.axhline(eps, color="C3", linestyle="--", label=f"eps_mcem = {eps:g}")
    ax.set_ylabel("relative change (log)")
    ax.set_title("stopping statistic")
    ax.legend(loc="best", fontsize="small")

    ax = axes[0, 1]
    ax.plot(t, mcem["mean_log_likelihood"].values, "o-")
    ax.set_ylabel("mean log g(O_i | W_i^m)")
    ax.set_title("first-stage log-likelihood")

    ax = axes[1, 0]
    ax.plot(t, mcem["n_samples"].values, "o-")
    ax.set_yscale("log", base=2)
    ax.set_ylabel("N_t")
    ax.set_title("Monte Carlo sample size")

    ax = axes[1, 1]
    evd = np.asarray(mcem["evd_mixture_mean"].values, dtype=float) if "evd_mixture_mean" in mcem else None
    if evd is not None and np.any(np.isfinite(evd)):
        ax.plot(t, evd, "o-")
        ax.set_ylabel("EVD")
    else:
        ax.text(0.5, 0.5, "no EVD recorded\n(no true reward)", ha="center", va="center", transform=ax.transAxes)
    ax.set_title("EVD of the mixture mean")
    for ax in axes[1]:
        ax.set_xlabel("MCEM iteration")
    state = "converged" if int(mcem.attrs.get("converged", 0)) else "not converged"
    fig.suptitle(f"{tree.attrs.get('method', 'sirl')}: MCEM, {len(t)} iterations, {state}")
    return _save(fig, path)


def plot_optimization(tree: xr.DataTree, path=None) -> Figure:
    """A point fit's log-likelihood and gradient norm (per demo step, log scale) per epoch; for GPIRL the
    objective and its gradient norm per L-BFGS iteration, one line per restart (the kept one solid)."""
    opt = _group(tree, "optimization")
    if "objective" in opt.data_vars:
        return _plot_lbfgs(tree, opt, path)
    epochs = np.arange(1, opt.sizes["epoch"] + 1)
    fig = Figure(figsize=(10, 3.8), layout="constrained")
    ax_ll, ax_g = fig.subplots(1, 2)
    ax_ll.plot(epochs, opt["log_likelihood"].values)
    ax_ll.set_xlabel("epoch")
    ax_ll.set_ylabel("log-likelihood")
    ax_g.semilogy(epochs, opt["grad_norm"].values)
    tol = result_config(tree).get("grad_tol")
    if tol is not None:
        ax_g.axhline(tol, color="C3", linestyle="--", label=f"grad_tol = {tol:g}")
        ax_g.legend(loc="best", fontsize="small")
    ax_g.set_xlabel("epoch")
    ax_g.set_ylabel("gradient norm per demo step")
    state = "converged" if int(opt.attrs.get("converged", 0)) else "not converged"
    fig.suptitle(f"{tree.attrs.get('method', '')}: optimisation, {state}")
    return _save(fig, path)


def _plot_lbfgs(tree: xr.DataTree, opt, path) -> Figure:
    fig = Figure(figsize=(10, 3.8), layout="constrained")
    ax_j, ax_g = fig.subplots(1, 2)
    best = int(opt.attrs.get("best_restart", 0))
    for r in range(opt.sizes["restart"]):
        style = {"linestyle": "-" if r == best else ":", "label": f"restart {r}" + (" (kept)" if r == best else "")}
        ax_j.plot(opt["objective"].values[r], **style)
        ax_g.semilogy(opt["grad_norm"].values[r], **style)
    ax_j.set_xlabel("L-BFGS iteration")
    ax_j.set_ylabel("objective J")
    ax_j.legend(loc="best", fontsize="small")
    ax_g.set_xlabel("L-BFGS iteration")
    ax_g.set_ylabel("gradient norm")
    state = "converged" if int(opt.attrs.get("converged", 0)) else "not converged"
    fig.suptitle(f"{tree.attrs.get('method', '')}: L-BFGS, {state}")
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------- mixture


def plot_mixture(tree: xr.DataTree, path=None, *, max_weights: int = MAX_MIXTURE_WEIGHTS) -> Figure:
    """Top: each component's mean with +-1 sd (the square root of its covariance diagonal) per weight,
    labelled with its weight alpha_k. Bottom: each component's covariance matrix (symmetric colour scale)."""
    mix = _group(tree, "mixture")
    alpha = np.asarray(mix["weights"].values)
    means = np.asarray(mix["means"].values)[:, :max_weights]
    cov = np.asarray(mix["covariances"].values)[:, :max_weights, :max_weights]
    n_comp, n_w = means.shape
    sd = np.sqrt(np.clip(np.diagonal(cov, axis1=-2, axis2=-1), 0, None))

    fig = Figure(figsize=(max(8, 3.2 * n_comp), 7.5), layout="constrained")
    grid = fig.add_gridspec(2, n_comp, height_ratios=[1, 1.1])
    ax = fig.add_subplot(grid[0, :])
    offsets = (np.arange(n_comp) - (n_comp - 1) / 2) * (0.6 / max(n_comp, 1))
    for k in range(n_comp):
        ax.errorbar(
            np.arange(n_w) + offsets[k], means[k], yerr=sd[k], fmt="o", capsize=3, label=f"k={k}, alpha={alpha[k]:.3g}"
        )
    ax.axhline(0, color="0.7", linewidth=0.8)
    ax.set_xticks(np.arange(n_w))
    ax.set_xlabel("weight index")
    ax.set_ylabel("mu_k +- sd")
    ax.set_title("component means")
    ax.legend(loc="best", fontsize="small")
    for k in range(n_comp):
        ax_k = fig.add_subplot(grid[1, k])
        vmax = float(np.max(np.abs(cov[k]))) or 1.0
        image = ax_k.imshow(cov[k], cmap="RdBu_r", vmin=-vmax, vmax=vmax, interpolation="nearest")
        ax_k.set_title(f"Sigma_{k}")
        ax_k.set_xlabel("weight")
        ax_k.set_ylabel("weight")
        fig.colorbar(image, ax=ax_k, shrink=0.8)
    shown = "" if n_w == mix.sizes.get("weight", n_w) else f" (first {n_w} weights)"
    fig.suptitle(f"{tree.attrs.get('method', 'sirl')}: mixture, K={n_comp}{shown}")
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------- reward


def grid_image(reward, grid_size: int | None = None) -> np.ndarray:
    """``reward[s]`` as an ``[N, N]`` image with ``image[y, x] = reward[x + N y]`` (row y, column x)."""
    reward = np.asarray(reward, dtype=float).reshape(-1)
    if grid_size is None:
        grid_size = math.isqrt(reward.size)
    if grid_size * grid_size != reward.size:
        raise ValueError(f"{reward.size} states do not fill a {grid_size}x{grid_size} grid")
    return reward.reshape(grid_size, grid_size)


def result_reward(tree: xr.DataTree) -> tuple[np.ndarray, str]:
    """The reward map to show for a result and its label (:func:`psirl.results.headline_reward`, as
    ``psirl evaluate``)."""
    from psirl.results import headline_reward

    return headline_reward(tree)


def plot_reward(
    reward, path=None, *, grid_size: int | None = None, true_reward=None, title: str = "recovered reward"
) -> Figure:
    """Heat map of ``reward[s]`` on the grid (column x, row y, origin lower so y grows upward; colourbar).

    With ``true_reward``, a second panel shows it, with its own colour scale (IRL rewards are identified
    only up to shift and scale). ``grid_size`` defaults to the
    square root of the number of states. The first image of ``fig.axes[0]`` holds :func:`grid_image`.
    """
    panels = [(grid_image(reward, grid_size), title)]
    if true_reward is not None:
        panels.append((grid_image(true_reward, grid_size), "true reward"))
    fig = Figure(figsize=(4.8 * len(panels), 4.2), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (img, label) in zip(axes, panels, strict=True):
        image = ax.imshow(img, origin="lower", cmap="viridis", interpolation="nearest")
        ax.set_title(label)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        fig.colorbar(image, ax=ax, shrink=0.85, label="reward")
    return _save(fig, path)


def _heat(fig: Figure, ax, img: np.ndarray, title: str, label: str):
    image = ax.imshow(img, origin="lower", cmap="viridis", interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(image, ax=ax, shrink=0.8, label=label)
    return image


def plot_reward_panels(
    panels: list[tuple], path=None, *, grid_size: int | None = None, ncols: int = 4, label: str = "reward"
) -> Figure:
    """Several reward maps ``[(reward[S], title), ...]`` as heat maps (each with its own colour scale), in
    rows of ``ncols``; cell placement as :func:`plot_reward`. ``fig.axes`` holds the panels first, in order."""
    if not panels:
        raise ValueError("no panels to plot")
    ncols = max(1, min(ncols, len(panels)))
    nrows = math.ceil(len(panels) / ncols)
    fig = Figure(figsize=(3.3 * ncols, 2.9 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False).reshape(-1)
    for ax, (reward, title) in zip(axes, panels, strict=False):
        _heat(fig, ax, grid_image(reward, grid_size), title, label)
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    return _save(fig, path)


def plot_policy(ax, policy, grid_size: int | None = None, *, background=None) -> None:
    """Arrows of a deterministic policy ``policy[s]`` (grid action index: right, up, left, down, stay) at each
    cell ``(x, y)``; "stay" is a dot. ``background`` (a reward or value map) is drawn faintly beneath."""
    from psirl.envs.gridworld import ACTIONS

    policy = np.asarray(policy).reshape(-1).astype(int)
    n = math.isqrt(policy.size) if grid_size is None else int(grid_size)
    if n * n != policy.size:
        raise ValueError(f"{policy.size} states do not fill a {n}x{n} grid")
    if policy.min() < 0 or policy.max() >= len(ACTIONS):
        raise ValueError(f"policy actions must be in 0..{len(ACTIONS) - 1}")
    s = np.arange(policy.size)
    x, y = s % n, s // n
    if background is not None:
        ax.imshow(grid_image(background, n), origin="lower", cmap="Greys", alpha=0.35, interpolation="nearest")
    dx, dy = ACTIONS[policy, 0].astype(float), ACTIONS[policy, 1].astype(float)
    moving = (dx != 0) | (dy != 0)
    ax.quiver(
        x[moving],
        y[moving],
        dx[moving],
        dy[moving],
        angles="xy",
        scale_units="xy",
        scale=1.6,
        pivot="mid",
        width=0.012,
        color="#b2182b",
    )
    ax.plot(x[~moving], y[~moving], "o", color="#b2182b", markersize=3)
    ax.set_xlim(-0.5, n - 0.5)
    ax.set_ylim(-0.5, n - 0.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_recovery(rows: list[dict], path=None, *, grid_size: int | None = None) -> Figure:
    """The paper's Fig. 1 layout: one row per entry of ``rows`` (dicts with ``label``, ``reward[S]``,
    ``value[S]``, ``policy[S]``; usually the true reward first, then each method), columns: the reward, the
    optimal value of that reward, and its optimal policy as arrows. Axes run row-major in ``fig.axes`` order
    (colourbars are extra axes at the end)."""
    if not rows:
        raise ValueError("no rows to plot")
    fig = Figure(figsize=(10.5, 3.0 * len(rows)), layout="constrained")
    axes = fig.subplots(len(rows), 3, squeeze=False)
    for (ax_r, ax_v, ax_p), row in zip(axes, rows, strict=True):
        _heat(fig, ax_r, grid_image(row["reward"], grid_size), f"{row['label']}: reward", "reward")
        _heat(fig, ax_v, grid_image(row["value"], grid_size), "optimal value V*", "value")
        plot_policy(ax_p, row["policy"], grid_size, background=row["value"])
        ax_p.set_title("optimal policy", fontsize=9)
    return _save(fig, path)


# -------------------------------------------------------------------------------------------- per method


def write_plots(tree: xr.DataTree, directory, *, world=None) -> list[Path]:
    """Write the PNGs that apply to ``tree`` into ``directory`` and return their paths:

    ``trace.png`` (MCMC results, :func:`psirl.results.is_mcmc`), ``mcem.png`` (an ``mcem`` group),
    ``mixture.png`` (a ``mixture`` group), ``optimization.png`` (an ``optimization`` group) and
    ``reward.png`` (:func:`result_reward` on the grid; with ``world``, its grid size and the true reward
    beside; without, only when the number of states is a perfect square).
    """
    from psirl.results import is_mcmc

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []

    def emit(name, fig_fn):
        path = directory / name
        fig_fn(path)
        written.append(path)

    if is_mcmc(tree):
        emit("trace.png", lambda p: plot_trace(tree, p))
    if "mcem" in tree.children:
        emit("mcem.png", lambda p: plot_mcem(tree, p))
    if "mixture" in tree.children:
        emit("mixture.png", lambda p: plot_mixture(tree, p))
    if "optimization" in tree.children:
        emit("optimization.png", lambda p: plot_optimization(tree, p))
    if "rewards" in tree.children or "reward" in tree["posterior"].data_vars:
        reward, label = result_reward(tree)
        if world is not None:
            if reward.size != world.mdp.n_states:
                raise ValueError(f"result reward has {reward.size} states but the world has {world.mdp.n_states}")
            true, size = np.asarray(world.true_reward), int(world.grid_size)
        else:
            true, size = None, math.isqrt(reward.size)
        if size * size == reward.size:
            emit("reward.png", lambda p: plot_reward(reward, p, grid_size=size, true_reward=true, title=label))
    return written
