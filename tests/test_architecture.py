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


def _dynamic_target(node: ast.AST, package: str) -> str | None:
    """The module a call ``importlib.import_module(NAME[, PACKAGE])`` / ``import_module(...)`` /
    ``__import__(NAME)`` imports, where NAME is a string literal (a relative one resolved against ``package``, or
    against the literal PACKAGE given); "?" for such a call whose NAME is not a literal; None for any other node."""
    if not isinstance(node, ast.Call):
        return None
    func = node.func
    called = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    if called not in ("import_module", "__import__") or not node.args:
        return None
    first = node.args[0]
    if not (isinstance(first, ast.Constant) and isinstance(first.value, str)):
        return "?"
    target = first.value
    if target.startswith("."):
        anchor = package
        if len(node.args) > 1 and isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str):
            anchor = node.args[1].value
        level = len(target) - len(target.lstrip("."))
        base = anchor.split(".")[: len(anchor.split(".")) - level + 1]
        target = ".".join(base + ([target.lstrip(".")] if target.lstrip(".") else []))
    return target


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The nccflow modules ``name`` imports, wherever in the file (function bodies included), by ``import``
    statements and by ``importlib.import_module`` / ``__import__`` calls ("?" for a call whose module is computed,
    which the layer test cannot check)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        dynamic = _dynamic_target(node, package)
        if dynamic is not None:
            if dynamic == "?" or dynamic == "nccflow" or dynamic.startswith("nccflow."):
                found.add(dynamic)
            continue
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
            if target == "?":
                wrong.append(f"{name} -> a module computed at run time (import_module / __import__ of a non-literal "
                             "name), which this test cannot place in a layer")
            elif target == "nccflow" or layer(target) is None:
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


def test_dynamic_imports_count_as_imports(tmp_path):
    """``importlib.import_module`` and ``__import__`` inside a layer are seen, relative names resolved, so a planted
    upward or computed import fails the layer test."""
    planted = tmp_path / "planted.py"
    planted.write_text("import importlib\n\ndef f(name):\n    importlib.import_module('nccflow.cli.main')\n"
                       "    __import__('nccflow.training.trainer')\n    importlib.import_module('..inference.estimator',"
                       " 'nccflow.models')\n    import_module(name)\n")
    found = imports_of("nccflow.models.planted", planted, set(modules()))
    assert found == {"nccflow.cli.main", "nccflow.training.trainer", "nccflow.inference.estimator", "?"}
    relative = tmp_path / "relative.py"
    relative.write_text("from importlib import import_module\nimport_module('.choice', __package__)\n"
                        "import_module('..cli.main', package='nccflow.inference')\n")
    assert "nccflow.cli.main" in imports_of("nccflow.inference.relative", relative, set(modules()))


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


def _architecture_diagram() -> dict[str, list[str]]:
    """The modules docs/architecture.md's diagram names, by package."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    block = text[text.index("```") + 3:]
    block = block[: block.index("```")]
    named: dict[str, list[str]] = {}
    package = None
    for line in block.splitlines():
        head = line.split()[0] if line.strip() else ""
        if head in LAYERS:
            package, line = head, line.strip()[len(head):]
        elif not line.startswith("             ") or package is None:
            continue
        line = re.sub(r"\(.*?\)", "", line)  # "main (the nccflow command)"
        named[package] = named.get(package, []) + [n.strip() for n in line.split(",") if n.strip()]
    return named


def test_the_architecture_page_is_true_to_the_tree():
    """Every module docs/architecture.md names exists in its package, every module of the tree is named there, and
    each package's section names its modules."""
    named = _architecture_diagram()
    assert set(named) == set(LAYERS), sorted(set(LAYERS) ^ set(named))
    tree = {}
    for name in modules():
        parts = name.split(".")
        if len(parts) == 3 and parts[1] in LAYERS:
            tree.setdefault(parts[1], set()).add(parts[2])
    for package, names in named.items():
        missing = sorted(set(names) - tree.get(package, set()))
        assert not missing, f"docs/architecture.md names modules {package}/ does not have: {missing}"
        unnamed = sorted(tree.get(package, set()) - set(names))
        assert not unnamed, f"docs/architecture.md does not name these modules of {package}/: {unnamed}"
    text = (ROOT / "docs" / "architecture.md").read_text()
    for package, names in named.items():
        section = text[text.index(f"**`{package}/`**"):]
        section = section[: section.find("\n**`", 5) if "\n**`" in section[5:] else len(section)]
        for module in names:
            assert f"`{module}`" in section, f"the {package}/ section of docs/architecture.md does not describe {module}"
