"""Roofline accounting (psirl.analysis.roofline): the counts from the algorithm against XLA's own cost
analysis of the same compiled pieces, and the bound's arithmetic by hand.

XLA's ``flops`` leave out the transcendentals (it counts them apart), and a discount of 1 folds away, as in
the counts. Its dot counts ``2K`` operations for a ``K``-term sum where the count has ``2K - 1``, so on the
einsum paths (small arrays) XLA counts up to one operation more per action and per successor pair: about 10
to 20% of a piece's total. The tolerance is :data:`FLOP_TOL`; on the written-out paths (large arrays) the
two agree within one operation per update.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psirl.analysis import roofline
from psirl.envs import objectworld
from psirl.planning import propagate, soft_backup_values, soft_policy

FLOP_TOL = 0.2  # relative


@pytest.fixture(scope="module", params=[(10, 64), (32, 256)], ids=["10x10-einsum", "32x32-written-out"])
def piece_inputs(request):
    n, block = request.param
    mdp = objectworld(jax.random.key(0), grid_size=n, n_objects=n * n // 4).mdp
    s = mdp.n_states
    a, j, i = roofline.table_sizes(mdp)
    r = jnp.ones((s, block))
    return mdp, block, (a, j, i), r, jnp.ones((s, a, block)) / a


def _per_update(cost: dict, mdp, block) -> tuple[float, float]:
    return cost["flops"] / (mdp.n_states * block), cost["transcendentals"] / (mdp.n_states * block)


def test_counts_match_xla_cost_analysis(piece_inputs):
    mdp, block, (a, j, i), r, mass = piece_inputs
    cases = [
        (roofline.backup_cost(a, j, block), roofline.xla_cost(lambda r: soft_backup_values(mdp, r, r), r)),
        (roofline.policy_cost(a, j, block), roofline.xla_cost(lambda r: soft_policy(mdp, r, r, r), r)),
        (roofline.propagate_cost(a, j, i, block), roofline.xla_cost(lambda m: propagate(mdp, r[:, None] * m), mass)),
    ]
    for ours, xla in cases:
        if not xla:
            pytest.skip("this backend reports no cost analysis")
        flops, trans = _per_update(xla, mdp, block)
        assert trans == pytest.approx(ours.transcendentals, abs=0.05)
        assert flops == pytest.approx(ours.flops - ours.transcendentals, rel=FLOP_TOL)


def test_first_stage_cost_is_its_pieces():
    a, j, i, b = 5, 5, 5, 32
    recompute = roofline.first_stage_cost(a, j, i, b, keep_policies=False)
    pieces = roofline.backup_cost(a, j, b) + roofline.policy_cost(a, j, b) + roofline.propagate_cost(a, j, i, b)
    assert recompute.flops == pieces.flops + 2 and recompute.transcendentals == 2 * a + 1
    kept = roofline.first_stage_cost(a, j, i, b, keep_policies=True)
    assert kept.bytes == recompute.bytes - 4 + 8 * a  # pi[S, A, B] written and read instead of V_t read back
    # by hand for A = J = I = 5: backup 5 (2*5 + 4) = 70, policy 5 (2*5 + 2) = 60, propagate 5 + 5*9 + 4 = 54
    assert (recompute.flops, pieces.flops) == (186, 184)


def test_roofline_arithmetic_by_hand():
    cost = roofline.Cost(flops=100.0, transcendentals=10.0, bytes=8.0, streamed=40.0)
    peak = roofline.Peak(flops_s=1e11, bytes_s=1e10, exp_s=1e9)
    out = roofline.roofline(cost, 1e8, 2.0, peak)
    compute = 1e8 * (90 / 1e11 + 10 / 1e9)  # 1.09 s
    memory = 1e8 * 8 / 1e10  # 0.08 s
    assert out["bound_s"] == pytest.approx(compute) and out["binding"] == "compute"
    assert out["fraction"] == pytest.approx(compute / 2.0)
    assert out["streamed_s"] == pytest.approx(1e8 * 40 / 1e10)
    memory_bound = roofline.roofline(cost._replace(bytes=200.0), 1e8, 2.0, peak)
    assert memory_bound["binding"] == "memory" and memory_bound["bound_s"] == pytest.approx(2.0)
    # stacks that fit the last-level cache never reach memory: only compute binds
    cached = roofline.roofline(cost._replace(bytes=200.0), 1e8, 2.0, peak, live_bytes=1.0)
    assert cached["stacks_in_cache"] and cached["bound_s"] == pytest.approx(compute)
    assert memory < compute


def test_machine_peak_is_positive_and_finite():
    peak = roofline.machine_peak(n=256, copy_mib=8, repeats=2)
    assert all(np.isfinite(v) and v > 0 for v in peak)
    assert roofline.last_level_cache() > 0
