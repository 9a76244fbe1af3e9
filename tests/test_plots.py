"""Report figures put each state's value in its cell: planted rewards and policies on a small grid."""

import numpy as np
import pytest

from psirl.envs.gridworld import ACTIONS
from psirl.plots import plot_policy, plot_recovery, plot_reward_panels

N = 4


def _planted(x, y, value=5.0):
    reward = np.zeros(N * N)
    reward[x + N * y] = value  # state s = x + N y
    return reward


def test_recovery_figure_cells_and_arrows():
    reward = _planted(3, 1)
    value = np.arange(N * N, dtype=float)  # value[s] = s: row y holds N y .. N y + N - 1
    policy = np.zeros(N * N, dtype=int)
    policy[2 + N * 0] = 1  # up at (2, 0)
    policy[0 + N * 3] = 4  # stay at (0, 3)
    fig = plot_recovery([{"label": "planted", "reward": reward, "value": value, "policy": policy}], grid_size=N)
    ax_reward, ax_value, ax_policy = fig.axes[:3]
    img = np.asarray(ax_reward.images[0].get_array())
    assert img[1, 3] == 5.0 and img.sum() == 5.0  # row y=1, column x=3
    assert ax_reward.images[0].origin == "lower"  # y grows upward
    vimg = np.asarray(ax_value.images[0].get_array())
    assert vimg[2, 1] == 2 * N + 1
    quiver = ax_policy.collections[0]
    offsets = np.asarray(quiver.get_offsets())
    u, v = np.asarray(quiver.U), np.asarray(quiver.V)
    arrows = {(int(x), int(y)): (du, dv) for (x, y), du, dv in zip(offsets, u, v, strict=True)}
    assert arrows[(2, 0)] == tuple(ACTIONS[1])  # the planted "up"
    assert arrows[(1, 2)] == tuple(ACTIONS[0])  # default action 0: right
    assert (0, 3) not in arrows  # "stay" is a dot, not an arrow
    dots = ax_policy.lines[0].get_xydata()
    assert dots.tolist() == [[0.0, 3.0]]


def test_reward_panels_cells_and_order():
    panels = [(_planted(0, 3), "a"), (_planted(2, 2, 7.0), "b"), (_planted(1, 0), "c")]
    fig = plot_reward_panels(panels, grid_size=N, ncols=2)
    titles = [ax.get_title() for ax in fig.axes[:3]]
    assert titles == ["a", "b", "c"]
    assert np.asarray(fig.axes[1].images[0].get_array())[2, 2] == 7.0
    assert np.asarray(fig.axes[0].images[0].get_array())[3, 0] == 5.0
    assert not fig.axes[3].get_visible()  # the unused fourth slot of the 2x2 layout


def test_bad_figure_input_is_named():
    from matplotlib.figure import Figure

    ax = Figure().subplots()
    with pytest.raises(ValueError, match="do not fill a 4x4 grid"):
        plot_policy(ax, np.zeros(15, dtype=int), N)
    with pytest.raises(ValueError, match="actions must be in 0..4"):
        plot_policy(ax, np.full(16, 5), N)
    with pytest.raises(ValueError, match="no panels"):
        plot_reward_panels([])
