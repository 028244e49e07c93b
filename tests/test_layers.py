"""The package's layers point down and its modules import no circle (every import, in functions too)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "sril_trl"

#: each layer may import its own and the ones after it in this list, never one before it
LAYERS = ["cli", "evaluation", "train", "train_setup", "train_config", "data", "modules", "transforms", "envs"]
#: leaves every layer may import: constants, errors, safe file writes; they import only each other
LEAVES = {"keys", "errors", "files"}


def _modules() -> dict[str, Path]:
    mods = {}
    for path in ROOT.rglob("*.py"):
        name = ".".join(path.relative_to(ROOT.parent).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = path
    return mods


def _imports(path: Path, mods: dict[str, Path]) -> set[str]:
    """The package modules ``path`` imports (``from pkg import submodule`` is an import of the submodule)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sril_trl"):
            subs = [f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in mods]
            found.update(subs)
            if len(subs) < len(node.names):
                found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("sril_trl"))
    return {m for m in found if m in mods}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(path, mods) - {name} for name, path in mods.items()}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_no_import_circle():
    graph = _graph()
    # package __init__ files re-export their submodules: an edge from a submodule to its own package is the
    # package's re-export, not a dependency, so it is left out
    def deps(m):
        return {d for d in graph[m] if not m.startswith(d + ".")}

    state, cycles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for d in deps(m):
            if state.get(d) == "open":
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == []


@pytest.mark.parametrize("layer", LAYERS)
def test_layers_point_down(layer):
    above = set(LAYERS[: LAYERS.index(layer)])
    wrong = sorted(f"{m} imports {d}" for m, ds in _graph().items() if _layer(m) == layer
                   for d in ds if _layer(d) in above)
    assert wrong == []


def test_the_leaves_import_only_leaves():
    wrong = sorted(f"{m} imports {d}" for m, ds in _graph().items() if _layer(m) in LEAVES
                   for d in ds if _layer(d) not in LEAVES)
    assert wrong == []


def test_the_cli_holds_no_library_code():
    # a cli module parses arguments and calls the library: its only classes are argparse's own, specialised
    classes = sorted(f"{p.name}: {n.name}" for p in (ROOT / "cli").glob("*.py")
                     for n in ast.walk(ast.parse(p.read_text())) if isinstance(n, ast.ClassDef)
                     and not all(ast.unparse(b).startswith("argparse.") for b in n.bases))
    assert classes == []
