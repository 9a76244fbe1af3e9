"""docs/design.md section 15, the equation map: each equation has one implementation, and a test.

The table names the public function of each equation and the test that checks it. The primitives of the
planning core and of the likelihood may only be called from the modules that implement the equations built on
them, so a second copy of an equation (a held-out score that runs its own backups, say) fails here.
"""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"psirl": ROOT / "psirl", "psirl.models": ROOT / "models", "psirl.analysis": ROOT / "analysis"}

#: primitive -> the library modules allowed to call it (benchmarks and the roofline time the primitives
#: themselves, so psirl.analysis may call any of them)
CALLERS = {
    "soft_backups": {"psirl.planning", "psirl.likelihood"},
    "soft_backup_values": {"psirl.planning"},
    "soft_policy": {"psirl.planning", "psirl.likelihood"},
    "optimal_q": {"psirl.planning", "psirl.likelihood"},
    "maxent_reward_gradient": {"psirl.irl.first_stage"},
    "maxent_log_g": {"psirl.irl.first_stage", "psirl.irl.gpirl"},
    "demo_log_likelihoods": {"psirl.likelihood", "psirl.heldout"},
    "boltzmann_log_likelihoods": {"psirl.heldout"},
    "boltzmann_logits": {"psirl.likelihood", "psirl.models.birl"},
    "vjp": {"psirl.irl.first_stage"},
}


def _map_rows() -> list[tuple[str, list[str], str]]:
    text = (ROOT / "docs" / "design.md").read_text()
    section = text.split("## 15. Equation map", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        if len(cells) == 3 and cells[1].startswith("`psirl."):
            rows.append((cells[0], re.findall(r"`(psirl\.[\w.]+)`", cells[1]), cells[2].strip("`")))
    return rows


def _modules():
    for package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            yield name, ast.parse(path.read_text())


def _called_names(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            names.add(f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else "")
    return names


def test_the_map_has_rows():
    assert len(_map_rows()) >= 15


@pytest.mark.parametrize("row", _map_rows(), ids=lambda r: r[0][:40])
def test_every_function_and_test_of_the_map_exists(row):
    _, functions, test = row
    assert functions, row
    for dotted in functions:
        module, _, name = dotted.rpartition(".")
        assert hasattr(importlib.import_module(module), name), dotted
    sources = "\n".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    assert re.search(rf"^def {re.escape(test)}\(", sources, re.M), f"no test named {test}"


def test_primitives_are_called_only_where_their_equations_live():
    offenders = []
    for module, tree in _modules():
        if module.startswith("psirl.analysis"):
            continue
        for name in _called_names(tree) & set(CALLERS):
            if module not in CALLERS[name]:
                offenders.append(f"{module} calls {name}")
    assert not offenders, "a second implementation? " + "; ".join(sorted(offenders))


def test_heldout_scores_call_the_likelihoods_that_define_them(monkeypatch):
    """The held-out scores are the likelihood module's (maxent family) and the BIRL model's functions: replacing
    those functions changes the scores."""
    import jax.numpy as jnp
    import numpy as np

    from psirl import heldout
    from psirl.envs import objectworld
    from psirl.mdp import make_demos

    world = objectworld(__import__("jax").random.key(0), grid_size=4, n_objects=3)
    demos = make_demos(np.zeros((2, 3), int), np.zeros((2, 3), int), np.ones((2, 3), bool))
    rewards = np.zeros((2, world.mdp.n_states), np.float32)
    calls = []

    def fake(mdp, reward, demos, **kwargs):
        calls.append(kwargs.get("form", "boltzmann"))
        shape = (demos.states.shape[0],) + tuple(jnp.shape(reward)[1:])
        return jnp.full(shape, 7.0)

    monkeypatch.setattr(heldout, "demo_log_likelihoods", fake)
    monkeypatch.setattr(heldout, "boltzmann_log_likelihoods", fake)
    heldout._maxent_family_block.clear_cache()
    heldout._boltzmann_block.clear_cache()
    try:
        assert np.all(heldout.maxent_log_likelihoods(world.mdp, rewards, demos) == 7.0)
        assert np.all(heldout.action_log_likelihoods(world.mdp, rewards, demos) == 7.0)
        assert np.all(heldout.action_log_likelihoods(world.mdp, rewards, demos, likelihood="boltzmann") == 7.0)
    finally:
        heldout._maxent_family_block.clear_cache()
        heldout._boltzmann_block.clear_cache()
    assert {"maxent", "causal", "boltzmann"} <= set(calls)
