"""The rooms' layers (docs/architecture.md, "Who may import whom") as import-linter contracts
(pyproject.toml's ``[tool.importlinter]``), checked on the tree the zip holds (``build.py
--lint-imports``): they hold today, they break on a planted upward import and on a planted lazy
one (an import inside a function), and the room graph they imply has no cycle. Each lint runs
in about a second; the planted ones stage a tree each (slow)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import build

CORE_ROOMS = ("worker", "optim", "guidance", "mesh", "document", "render", "geometry", "models", "config")


def test_the_import_contracts_hold():
    result = build.lint_imports()
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def planted(tmp_path: Path, room: str, name: str, text: str) -> Path:
    """The zip's tree staged under ``tmp_path`` with one module more: ``room/name.py`` holding ``text``."""
    package = build.stage(tmp_path)
    (package / room / f"{name}.py").write_text(text)
    return package.parent


@pytest.mark.slow
@pytest.mark.parametrize(
    ("room", "text"),
    [
        ("core/config", "from ..optim import loop  # upward: config is below optim\n"),
        (
            "core/config",
            "def later():\n    from ..worker import service  # upward, lazily\n\n    return service\n",
        ),
        ("core/document", "from ..mesh import loading  # sideways: mesh and document are independent\n"),
        ("operators", "from ..ui import panel  # upward: ui is above operators\n"),
        ("bake", "def draw():\n    from ..blender_data import objects\n"),
    ],
    ids=["upward", "lazy-upward", "sideways", "extension-upward", "extension-lazy"],
)
def test_a_planted_import_against_the_layers_breaks_a_contract(tmp_path, room, text):
    result = build.lint_imports(planted(tmp_path, room, "planted", text))
    assert result.returncode != 0, result.stdout
    assert "planted" in result.stdout and "BROKEN" in result.stdout, result.stdout


@pytest.mark.slow
def test_a_planted_lazy_torch_import_on_blenders_side_breaks_a_contract(tmp_path):
    text = "def draw():\n    import torch  # Blender's own Python has no torch\n\n    return torch\n"
    result = build.lint_imports(planted(tmp_path, "ui", "planted", text))
    assert result.returncode != 0 and "planted" in result.stdout, result.stdout


ROOM_GRAPH = """
import graphlib, grimp

def room(module):
    parts = module.split(".")[1:]
    if parts[:1] == ["core"]:
        return "core." + parts[1] if len(parts) > 2 or parts[1] in CORE_ROOMS else "core"
    return parts[0] if parts else "doodle4d"

graph = grimp.build_graph("doodle4d", cache_dir=None)
edges = {}
for module in graph.modules:
    for imported in graph.find_modules_directly_imported_by(module):
        a, b = room(module), room(imported)
        if a != b and "doodle4d" not in (a, b):
            edges.setdefault(a, set()).add(b)
print("room graph (importer -> imported):")
for name in sorted(edges):
    print(f"  {name} -> {', '.join(sorted(edges[name]))}")
order = list(graphlib.TopologicalSorter(edges).static_order())  # CycleError on a cycle
print("bottom to top: " + " < ".join(order))
"""


@pytest.mark.slow
def test_the_room_graph_is_acyclic(tmp_path):
    """Every import between rooms, lazy ones too (grimp's graph, import-linter's), printed as the
    room graph (``pytest -s``); a topological order of the rooms exists."""
    tree = build.stage(tmp_path).parent
    code = f"CORE_ROOMS = {CORE_ROOMS!r}\n" + ROOM_GRAPH
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
        capture_output=True, text=True,
    )  # fmt: skip
    print(result.stdout)
    assert result.returncode == 0, result.stderr
    order = result.stdout.split("bottom to top: ")[1].strip().split(" < ")
    assert {"core.config", "core.worker", "operators", "ui", "blender_data", "bake", "backend"} <= set(order)
