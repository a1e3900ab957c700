"""The floors of ARCHITECTURE.md, enforced on the source: every module's imports (read from its
syntax tree, so a lazy import inside a function counts too) keep to what its floor may use.

- contracts (``dagcraft/{config,contracts,layout,nets,rollout,world,topics,codec,text}.py``): no
  role;
- no role (``services/<role>/``) imports another role;
- cores and drivers import no protobuf and no transport; only ``dagcraft/bus.py`` imports zenoh.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROLES = ("sim", "learner", "commander", "monitor")
CONTRACTS = ("config", "contracts", "layout", "nets", "rollout", "world", "topics", "codec", "text")
CORES = {
    "sim": ("core", "options", "planner", "shaping", "worker", "driver"),
    "learner": ("mappo", "gae", "progress", "driver"),
    "commander": (
        "core",
        "oracle",
        "llm",
        "hf",
        "prompts",
        "replies",
        "contract",
        "driver",
        "mixing/budget",
        "mixing/trigger",
        "mixing/report",
        "mixing/board",
    ),
}
PROTOBUF = ("google.protobuf", "dagcraft.proto", "dagcraft.codec")
TRANSPORT = ("zenoh", "dagcraft.bus", "dagcraft.service", "dagcraft.transport")


def imports(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute names (``from x import y`` gives x and x.y)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def under(names: set[str], prefixes: tuple[str, ...]) -> list[str]:
    return sorted(n for n in names if any(n == p or n.startswith(p + ".") for p in prefixes))


def role_files(role: str) -> list[Path]:
    return sorted((ROOT / "services" / role).rglob("*.py"))


@pytest.mark.parametrize("name", CONTRACTS)
def test_the_contracts_floor_imports_no_role(name):
    assert under(imports(ROOT / "dagcraft" / f"{name}.py"), ("dagcraft.services",)) == []


@pytest.mark.parametrize("role", ROLES)
def test_no_role_imports_another_role(role):
    others = tuple(f"dagcraft.services.{r}" for r in ROLES if r != role)
    for path in role_files(role):
        assert under(imports(path), others) == [], path.relative_to(ROOT)


@pytest.mark.parametrize(("role", "module"), [(r, m) for r, ms in CORES.items() for m in ms])
def test_cores_and_drivers_import_no_protobuf_and_no_transport(role, module):
    path = ROOT / "services" / role / f"{module}.py"
    assert path.is_file(), path
    found = imports(path)
    assert under(found, PROTOBUF) == [], path.relative_to(ROOT)
    assert under(found, TRANSPORT) == [], path.relative_to(ROOT)


def test_only_the_bus_imports_zenoh():
    users = [p.relative_to(ROOT) for folder in ("dagcraft", "services", "finetune", "scripts")
             for p in (ROOT / folder).rglob("*.py") if under(imports(p), ("zenoh",))]  # fmt: skip
    assert users == [Path("dagcraft/bus.py")]


def test_the_rules_see_a_violation(tmp_path):
    """The checker is not blind: a lazy cross-role import inside a function is found."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from dagcraft.services.learner.mappo import MAPPOLearner\n")
    assert under(imports(bad), ("dagcraft.services.learner",)) == [
        "dagcraft.services.learner.mappo", "dagcraft.services.learner.mappo.MAPPOLearner"]  # fmt: skip
