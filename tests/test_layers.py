"""The import layers of DESIGN.md ("The house as it should read"), checked by parsing every
module's imports (ast; lazy imports inside functions count, ``if TYPE_CHECKING:`` blocks do not):
a module imports only from its own layer or the layers below it, never from one above."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "src" / "urbop"

# Higher imports lower. Peers on one layer (sim and record; control and vision) may import each other.
LAYERS: dict[str, int] = {
    "commands": 7, "cli": 7, "__main__": 7,
    "experiments": 6,
    "sim": 5, "record": 5,
    "robot": 4,
    "control": 3, "vision": 3,
    # the neutral loop layer and the output helpers every layer above may use
    # the live view (fed by the loops through callbacks; imports only config/errors)
    "loop": 2, "view": 2, "realtime": 2, "runio": 2, "outdir": 2, "video": 2, "plots": 2, "progress": 2,
    "config": 1, "errors": 1, "__init__": 1, "data": 1,
}
NAMES = {v: k for k, v in {"commands (CLI)": 7, "experiments": 6, "sim/record": 5, "robot": 4,
                            "control/vision": 3, "loop": 2, "config/errors": 1}.items()}


def _part(module: str) -> str:
    """The top-level part of ``urbop.x.y`` (``x``), or of the package itself (``__init__``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1] if len(parts) > 1 else parts
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, imported urbop module) for every run-time import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found: list[tuple[int, str]] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.orelse:
                    visit(sub)
                continue
            if isinstance(child, ast.Import):
                found.extend((child.lineno, a.name) for a in child.names if a.name.split(".")[0] == "urbop")
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = ".".join(package[: len(package) - child.level + 1])
                    mod = f"{base}.{child.module}" if child.module else base
                else:
                    mod = child.module or ""
                if mod.split(".")[0] == "urbop":
                    if mod == "urbop":      # `from urbop import cli`: the names are modules
                        found.extend((child.lineno, f"urbop.{a.name}") for a in child.names
                                     if a.name != "__version__")
                    else:
                        found.append((child.lineno, mod))
            visit(child)

    visit(tree)
    return found


MODULES = sorted(p for p in PKG.rglob("*.py"))


def test_every_part_of_the_package_has_a_layer():
    parts = {_part(_module_name(p)) for p in MODULES}
    assert parts <= set(LAYERS), f"give these a layer in tests/test_layers.py: {sorted(parts - set(LAYERS))}"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PKG)))
def test_no_module_imports_a_layer_above_its_own(path):
    me = _module_name(path)
    mine = LAYERS[_part(me)]
    upward = [f"line {line}: {mod} (layer {NAMES[LAYERS[_part(mod)]]})"
              for line, mod in imports_of(path) if LAYERS.get(_part(mod), 0) > mine]
    assert not upward, f"{me} (layer {NAMES[mine]}) imports upward: " + "; ".join(upward)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The check itself: a lazy upward import inside a function is found, a TYPE_CHECKING one is not."""
    pkg = tmp_path / "urbop" / "robot"
    pkg.mkdir(parents=True)
    f = pkg / "bad.py"
    f.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from urbop.record.writer import X\n"
                 "def f():\n    from urbop.record import writer\n    from ..sim.rig import SimRig\n")
    global PKG
    old, PKG = PKG, tmp_path / "urbop"
    try:
        assert [m for _, m in imports_of(f)] == ["urbop.record", "urbop.sim.rig"]
    finally:
        PKG = old
