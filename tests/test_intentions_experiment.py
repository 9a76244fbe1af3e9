"""The intentions experiment (issue 21) at a tiny size: its outputs exist and agree with its rows."""

import json
import math

import jax
import numpy as np
import pytest

from psirl.analysis import intentions, intentions_config
from psirl.analysis.methods import Budget, Setting
from psirl.io import load_demo_intents, load_world
from psirl.irl.emirl import EMIRLConfig
from psirl.irl.mcem import SIRLConfig

TINY = intentions.IntentionsConfig(
    setting=Setting(grid_size=5, n_objects=8, n_demos=6, demo_length=4),
    intents=(1, 2),
    budget=Budget(sirl=SIRLConfig(max_iterations=2, n0=16, growth=1, n_max=16, n_draws=50), evd_draws=5),  # one N_t
    emirl=EMIRLConfig(max_iterations=5, m_steps=5),
    methods=("sirl_ktrue", "emirl", "maxent_default"),
    select_methods=("sirl",),
    select_components=(1, 2),
    n_trials=2,
)

HEADINGS = (
    "Matched EVD",
    "Paired differences against MaxEnt",
    "Which demo follows which reward",
    "Held-out log predictive density",
    "Choosing K by held-out likelihood",
    "Runtimes and diagnostics",
    "Configuration",
)


def test_fits_are_shared_between_methods_and_selection():
    fits = intentions.fits_of(intentions.FULL, 3)
    # K_true = 3 = the paper's K: one fit per (K, eps); the selection's K = 1..4 at eps 0.95 add K = 1, 2, 4
    assert sorted(n for n in fits if n.startswith("sirl")) == sorted(
        [f"sirl-c{c}-eps0.95" for c in (1, 2, 3, 4)] + ["sirl-c3-eps0.3"]
    )
    assert intentions.method_task(intentions.FULL, 3, "sirl_k3") == intentions.method_task(
        intentions.FULL, 3, "sirl_ktrue"
    )
    with pytest.raises(ValueError, match="paired baseline"):
        intentions.check_config(intentions.IntentionsConfig(methods=("sirl_ktrue",)))
    with pytest.raises(ValueError, match="intents"):
        intentions.check_config(intentions.IntentionsConfig(intents=(0, 2)))


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The tiny run over every K_true: ``(folder, payload)``."""
    folder = tmp_path_factory.mktemp("whole")
    return folder, intentions.run(TINY, folder)


def test_intentions_tiny(whole):
    tmp_path, payload = whole
    rows = payload["rows"]
    assert len(rows) == 2 * 2 * len(TINY.methods)  # worlds x K_true x methods
    for r in rows:
        assert len(r["matched_evd"]) == r["k_true"] and r["matched_evd_mean"] == pytest.approx(
            np.mean(r["matched_evd"])
        )
        assert math.isfinite(r["lpd_per_step"]) and r["lpd_per_step"] < 0
        with_components = r["method"] in intentions_config.WITH_COMPONENTS
        assert ("nmi" in r) == (with_components and r["k_true"] >= 2)
        if "nmi" in r:
            assert 0.0 <= r["nmi"] <= 1.0 + 1e-9 and r["ari"] <= 1.0 + 1e-9
        if r["method"] == "maxent_default":  # one reward, judged against every intent
            assert r["matched_component"] == [0] * r["k_true"]
    # the paired difference, world by world, recomputed from the rows
    for k in TINY.intents:
        base = {r["trial"]: r for r in rows if r["k_true"] == k and r["method"] == "maxent_default"}
        ours = {r["trial"]: r for r in rows if r["k_true"] == k and r["method"] == "emirl"}
        d_evd = [ours[t]["matched_evd_mean"] - base[t]["matched_evd_mean"] for t in (0, 1)]
        d_lpd = [ours[t]["lpd_per_step"] - base[t]["lpd_per_step"] for t in (0, 1)]
        got = payload["paired"][str(k)]
        assert got["matched_evd_mean"]["emirl"]["mean"] == pytest.approx(np.mean(d_evd))
        assert got["matched_evd_mean"]["emirl"]["wins"] == sum(d < 0 for d in d_evd)
        assert got["lpd_per_step"]["emirl"]["mean"] == pytest.approx(np.mean(d_lpd))
        assert got["lpd_per_step"]["emirl"]["wins"] == sum(d > 0 for d in d_lpd)  # higher lpd wins
        assert "maxent_default" not in got["matched_evd_mean"]
    # K selection: the largest held-out lpd among the candidates' own fits, and the count of K_true picked
    fits = {(f["k_true"], f["trial"], f["task"]): f for f in payload["all_fits"]}
    for sel in payload["selection"]:
        lpd = [fits[(sel["k_true"], sel["trial"], f"sirl-c{c}-eps0.95")]["lpd_per_step"] for c in (1, 2)]
        assert sel["lpd_per_step"] == pytest.approx(lpd)
        assert sel["chosen"] == (1, 2)[int(np.argmax(lpd))] and sel["picked_k_true"] == (sel["chosen"] == sel["k_true"])
    for k in TINY.intents:
        picked = sum(s["picked_k_true"] for s in payload["selection"] if s["k_true"] == k)
        assert payload["k_selection"][str(k)]["sirl"]["picked"] == picked
    # the K = K_true SIRL row is the selection's fit of that K
    for r in rows:
        if r["method"] == "sirl_ktrue":
            assert r["lpd_per_step"] == fits[(r["k_true"], r["trial"], f"sirl-c{r['k_true']}-eps0.95")]["lpd_per_step"]
    # outputs: worlds with their intents, demos with their labels, figures, the report
    world = load_world(tmp_path / "worlds" / "trial0_K2.nc")
    assert np.asarray(world.true_rewards).shape == (2, 25)
    assert load_world(tmp_path / "worlds" / "trial0_K1.nc").true_rewards is None
    intent = load_demo_intents(tmp_path / "demos" / "trial0_K2_train.nc")
    assert (
        set(np.unique(intent)) <= {0, 1}
        and len(intent) + len(load_demo_intents(tmp_path / "demos" / "trial0_K2_test.nc")) == 12
    )
    for name in ("matched_evd", "clustering", "heldout_lpd", "k_selection"):
        assert (tmp_path / "figures" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
    md = (tmp_path / "report.md").read_text()
    for heading in HEADINGS:
        assert f"## {heading}" in md, heading
    assert md.count("no counterpart in the paper") >= 4 and "MaxEnt (converging default)" in md
    report = json.loads((tmp_path / "report.json").read_text())
    assert sum(b["type"] == "figure" for b in report["blocks"]) == 4
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["config"]["intents"] == [1, 2] and len(saved["rows"]) == len(rows)


def test_worlds_share_their_layout_and_intents():
    worlds, _ = intentions.make_worlds(TINY, 0)
    one, two = worlds[1], worlds[2]
    assert np.array_equal(np.asarray(one.features), np.asarray(two.features))
    assert np.array_equal(np.asarray(two.true_rewards)[0], np.asarray(one.true_reward))
    key_free = intentions.make_worlds(TINY, 0)[0][2]  # the same config gives the same worlds
    assert np.array_equal(np.asarray(key_free.true_rewards), np.asarray(two.true_rewards))
    assert jax.numpy.asarray(two.true_rewards).shape == (2, 25)


def _without_timings(rows):
    return [{k: v for k, v in r.items() if k not in ("wall_time", "steps_per_second")} for r in rows]


def test_parts_over_k_true_merge_into_the_whole_run(whole, tmp_path):
    import argparse
    import dataclasses

    folder, payload = whole
    parts = []
    for k in (2, 1):  # in any order
        part = dataclasses.replace(TINY, intents=(k,), layout_intents=2)
        intentions.run(part, tmp_path / f"K{k}")
        parts.append(tmp_path / f"K{k}")
    merged = intentions.merge(TINY, parts, tmp_path / "merged")
    # the same worlds, demos and fits as the whole run: every row equal but its timings
    assert _without_timings(merged["rows"]) == _without_timings(payload["rows"])
    assert merged["selection"] == payload["selection"] and merged["k_selection"] == payload["k_selection"]
    assert merged["intents"] == payload["intents"] and merged["world_attempts"] == payload["world_attempts"]
    md = (tmp_path / "merged" / "report.md").read_text()
    assert "## Merged runs" in md and "## Provenance" in md and "(the merged runs together)" in md
    assert (tmp_path / "merged" / "worlds" / "trial1_K2.nc").is_file()
    assert sorted(p.name for p in (tmp_path / "merged" / "figures").glob("*.png")) == sorted(
        p.name for p in (folder / "figures").glob("*.png")
    )
    # a part run under another config, or parts that do not cover K_true once each, are refused
    with pytest.raises(ValueError, match="seed: 0 -> 1"):
        intentions.merge(dataclasses.replace(TINY, seed=1), parts, tmp_path / "bad")
    with pytest.raises(ValueError, match=r"do not cover \[1, 2\]"):
        intentions.merge(TINY, parts[:1], tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    # without layout_intents a K_true = 1 part would draw its own layouts: the merge refuses it
    intentions.run(dataclasses.replace(TINY, intents=(1,), n_trials=1), tmp_path / "own")
    with pytest.raises(ValueError, match="layout_intents"):
        intentions.merge(dataclasses.replace(TINY, n_trials=1), [tmp_path / "own", parts[0]], tmp_path / "bad")
    # the command line's --intents keeps the whole run's layouts
    args = argparse.Namespace(intent_kind=None, intents="1", merge=None)
    assert intentions._apply_options(args, TINY) == dataclasses.replace(TINY, intents=(1,), layout_intents=2)
    with pytest.raises(ValueError, match="choose from"):
        intentions._apply_options(argparse.Namespace(intent_kind=None, intents="3", merge=None), TINY)
