"""Every import points down the layers (issue 13): a module may import its own layer and the
layers under it, never one above.

    config  <  planning.coarse  <  planning.control  <  planning.study  <  drivers
            <  daemon (all but the CLI)  <  ident  <  daemon.cli

Imports inside functions count as much as those at the top: a lazy import is still a
dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ["config", "planning.coarse", "planning.control", "planning.study", "drivers",
          "daemon", "ident", "daemon.cli"]
#: modules that sit in a layer their folder does not say
PLACED = {"daemon.__main__": "daemon.cli", "planning": "planning.coarse"}
FOLDERS = {"config": "config", "planning": "planning", "drivers": "drivers",
           "daemon": "daemon", "ident": "ident"}


def layer_of(module: str) -> int:
    """The layer of a dotted module name below ``shovel.`` (the longest matching prefix)."""
    for name, layer in PLACED.items():
        if module == name:
            return LAYERS.index(layer)
    best = None
    for i, name in enumerate(LAYERS):
        if module == name or module.startswith(name + "."):
            if best is None or len(name) > len(LAYERS[best]):
                best = i
    assert best is not None, f"module shovel.{module} is in no layer"
    return best


def modules() -> list[tuple[str, Path]]:
    out = []
    for folder in FOLDERS.values():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append((".".join(parts), path))
    return out


def imported(path: Path, module: str) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(["shovel", *base] + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            # ``from shovel.planning import study`` imports the module planning.study
            found += [(node.lineno, f"{name}.{a.name}") for a in node.names]
    return [(n, m[len("shovel."):]) for n, m in found if m.startswith("shovel.")]


@pytest.mark.parametrize("module,path", modules(), ids=[m for m, _ in modules()])
def test_imports_point_down(module, path):
    mine = layer_of(module)
    up = [f"{path.relative_to(ROOT)}:{line} imports shovel.{target}"
          for line, target in imported(path, module)
          if layer_of(target) > mine]
    assert not up, "\n".join(up)
