"""The house's rules: the parts of docs/whiteboard.json and the arrows that must never be, held against the
code's imports (every import, module-level or inside a function). A new import that breaks a rule fails
here with the file, the line and the rule's reason."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BOARD = json.loads((ROOT / "docs" / "whiteboard.json").read_text())


def _part_of(rel: str) -> str | None:
    """The part a file is on: a file named on a part wins over a folder (a package's settings.py is Base)."""
    for name, part in BOARD["parts"].items():
        if rel in part["is"]:
            return name
    for name, part in BOARD["parts"].items():
        for place in part["is"]:
            if place.endswith("/") and rel.startswith(place):
                return name
    return None


def _module_file(module: str) -> str | None:
    """mdk_mav.a.b -> mdk_mav/a/b.py or mdk_mav/a/b/__init__.py (relative to ROOT), None if not ours."""
    if not module.startswith("mdk_mav"):
        return None
    p = ROOT / Path(*module.split("."))
    if p.with_suffix(".py").is_file():
        return str(p.with_suffix(".py").relative_to(ROOT))
    if (p / "__init__.py").is_file():
        return str((p / "__init__.py").relative_to(ROOT))
    return None


def _imports(path: Path):
    """(line, imported file) for every import of this tree's modules in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                f = _module_file(a.name)
                if f:
                    yield node.lineno, f
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:  # `from mdk_mav.twin import batch` imports the module mdk_mav/twin/batch.py
                f = _module_file(f"{node.module}.{a.name}") or _module_file(node.module)
                if f:
                    yield node.lineno, f


def _sources():
    for p in sorted((ROOT / "mdk_mav").rglob("*.py")):
        yield p, str(p.relative_to(ROOT))


def test_every_package_file_is_on_a_part():
    loose = [rel for _, rel in _sources() if _part_of(rel) is None]
    assert not loose, f"files on no part of docs/whiteboard.json: {loose}"


@pytest.mark.parametrize("rule", BOARD["never"], ids=lambda r: f"{r[0]}->{r[1]}")
def test_never(rule):
    src, dst, why = rule
    broken = []
    for path, rel in _sources():
        if _part_of(rel) != src:
            continue
        for line, f in _imports(path):
            if _part_of(f) == dst:
                broken.append(f"{rel}:{line} imports {f}")
    assert not broken, f"never {src} -> {dst} ({why}): " + "; ".join(broken)


def test_no_circle_between_files():
    """No two files of the package import each other through a loop (what makes a change ripple)."""
    graph = {rel: {f for _, f in _imports(path) if f != rel} for path, rel in _sources()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if m.endswith("__init__.py"):
                continue  # a package's face: importing a sibling module runs it, it imports nothing back
            if state.get(m) == 1:
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(m):] + [m]))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def _is_settings(rel: str) -> bool:
    return rel.startswith("mdk_mav/settings/")


def test_settings_modules_are_leaves_on_base():
    """A section of mdk_mav/settings/ is Base, so any layer may import it - and
    so it may import nothing but the field helper, or a lower layer would reach a higher one through it."""
    found = [rel for _, rel in _sources() if _is_settings(rel)]
    assert "mdk_mav/settings/model.py" in found and "mdk_mav/settings/base.py" in found
    for path, rel in _sources():
        if not _is_settings(rel):
            continue
        assert _part_of(rel) == "Base", f"{rel} is not on Base in docs/whiteboard.json"
        imported = {f for _, f in _imports(path)}
        assert imported <= {"mdk_mav/settings/base.py"}, f"{rel} imports {sorted(imported)}"
