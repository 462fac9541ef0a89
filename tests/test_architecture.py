"""The package's layers (docs/architecture.md): every module sits in one layer package, imports only its own
layer and those below it (lazy imports inside functions included), and no two modules import each other through
any chain. The README's layout table and docs/architecture.md name every module."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "nccflow"
# Lowest first: a module may import its own layer and the layers before it.
LAYERS = ("core", "losses", "models", "data", "evaluation", "inference", "training", "cli")
TOP_LEVEL = ("__init__", "__main__")  # the package root re-exports, __main__ runs the CLI


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The nccflow modules ``name`` imports, wherever in the file (function bodies included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # `from package import module` imports the module; `from module import name` the module itself
            targets = [f"{target}.{a.name}" if f"{target}.{a.name}" in known else target for a in node.names]
        else:
            continue
        found.update(t for t in targets if t == "nccflow" or t.startswith("nccflow."))
    return found - {name}


def layer(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(name, path, set(mods)) for name, path in mods.items()}


def test_every_module_sits_in_a_layer_package():
    stray = [n for n in modules() if layer(n) is None and n.split(".")[-1] not in TOP_LEVEL and n != "nccflow"]
    assert not stray, f"modules outside the layer packages {LAYERS}: {stray}"


def test_no_module_imports_a_higher_layer_or_the_package_root(graph):
    wrong = []
    for name, targets in graph.items():
        if layer(name) is None:
            continue
        for target in targets:
            if target == "nccflow" or layer(target) is None:
                wrong.append(f"{name} -> {target} (the package root re-exports for users; import the module)")
            elif LAYERS.index(layer(target)) > LAYERS.index(layer(name)):
                wrong.append(f"{name} ({layer(name)}) -> {target} ({layer(target)})")
    assert not wrong, "upward imports:\n" + "\n".join(sorted(wrong))


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_no_import_cycle(graph):
    # A package's __init__ imports its modules; a module that imports its own package (to reach a sibling) would
    # close a loop through it, so that counts as a cycle too.
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_the_readme_layout_and_the_architecture_page_name_every_module():
    readme = (ROOT / "README.md").read_text()
    table = readme[readme.index("## Layout"):]
    table = table[: table.index("\n## ", 4)]
    architecture = (ROOT / "docs" / "architecture.md").read_text()
    missing_table, missing_page = [], []
    for name in modules():
        parts = name.split(".")
        if len(parts) < 3 or parts[-1] == "__main__":
            continue
        row = next((line for line in table.splitlines() if f"`{parts[1]}/`" in line), "")
        if not re.search(rf"\b{re.escape(parts[-1])}\b", row):
            missing_table.append(name)
        if f"`{parts[1]}/`" not in architecture:
            missing_page.append(parts[1])
    assert not missing_table, f"modules the README's layout table does not name in their package's row: {missing_table}"
    assert not missing_page, f"packages docs/architecture.md does not describe: {sorted(set(missing_page))}"


def test_the_root_exports_resolve():
    import nccflow

    for name in nccflow.__all__:
        assert getattr(nccflow, name) is not None, name


def test_the_version_is_defined_once():
    import tomllib

    from nccflow.core.version import __version__

    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"] == __version__
