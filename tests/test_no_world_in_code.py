"""No thesis world in code: the world file is the only place a world lives. No string literal
in the project's code (docstrings and comments aside) names an item, zone, subtask, option or
display name of ``worlds/thesis.yaml``; what a default needs is derived from the spec
(e.g. the Mixing Board's shaping-decay trigger is the world's bottleneck). The spec language's
own keywords (``enemy``, ``IDLE``) are not world names."""

from __future__ import annotations

import ast
import dataclasses
import itertools
from pathlib import Path

from dagcraft.config import TrainConfig
from dagcraft.world import load_world

ROOT = Path(__file__).resolve().parents[1]
SPEC = load_world()
KEYWORDS = {"enemy", "idle"}  # the world format's words, in every world
NAMES = {
    n.lower()
    for n in (
        *SPEC.items,
        *(z.name for z in SPEC.zones),
        *(s.name for s in SPEC.subtasks),
        *(o.name for o in SPEC.options),
        *SPEC.display_names.values(),
    )
} - KEYWORDS
#: Files allowed to name the thesis world, and why.
ALLOWED = {
    "dagcraft/render.py": "cosmetic: a zone's glyph and colour by keyword in its name "
    "('tree', 'ore', 'wood', ...), with a plain fallback for any other name",
    "dagcraft/bench_commander.py": "reads request files written before 'gold' became 'goal'",
}


def docstrings(tree: ast.AST) -> set[int]:
    """ids of the string constants that are docstrings (module, class, function, attribute)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if not isinstance(body, list):
            continue
        if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
            out.add(id(body[0].value))
        for a, b in itertools.pairwise(body):
            if isinstance(a, ast.AnnAssign | ast.Assign) and isinstance(b, ast.Expr):
                out.add(id(b.value))
    return out


def world_names_in(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = docstrings(tree)
    return [f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}" for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            and id(node) not in skip and node.value.lower() in NAMES]  # fmt: skip


def test_no_code_names_the_thesis_world():
    found = []
    for folder in ("dagcraft", "services", "finetune", "scripts"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if str(path.relative_to(ROOT)) not in ALLOWED:
                found += world_names_in(path)
    assert found == []


def test_no_config_default_names_the_thesis_world():
    def walk(obj, where):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                yield from walk(value, f"{where}{f.name}.")
            elif isinstance(value, str) and value.lower() in NAMES:
                yield f"{where}{f.name} = {value!r}"

    assert list(walk(TrainConfig(), "")) == []


def test_the_scan_sees_a_world_name():
    path = ROOT / "tests" / "_probe_world_name.py"
    try:
        path.write_text('"""A docstring may say wood."""\nTRIGGER = "bridge"\n')
        assert world_names_in(path) == ["tests/_probe_world_name.py:2: 'bridge'"]
    finally:
        path.unlink()
