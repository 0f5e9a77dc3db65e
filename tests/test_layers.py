"""The code's layering: neither the Rust crate's modules nor the Python package's import one another
in a circle (counting imports inside functions, not those for type checking alone), and no Python
module imports the package's `__init__` (each imports the module that defines what it uses)."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RUST = ROOT / "rust" / "src"
PACKAGE = ROOT / "python" / "koopfast"


def _code(path: Path) -> str:
    """The source without comments (doc links name items, they import nothing)."""
    return "\n".join(line.split("//", 1)[0] for line in path.read_text().splitlines())


def rust_imports() -> dict[str, set[str]]:
    """Module → the crate modules it uses (`crate::m`, and `super::m` inside the bindings folder).
    A module that is a folder (`mpc/`) is one node: the union of its files' imports."""
    folders = {p.parent.name: sorted(p.parent.glob("*.rs")) for p in RUST.glob("*/mod.rs") if p.parent.name != "python"}
    files = {p.stem: [p] for p in RUST.glob("*.rs") if p.stem != "lib"} | folders
    modules = set(files) | {"python"}
    graph: dict[str, set[str]] = {}
    for name, paths in files.items():
        used = set().union(*(re.findall(r"crate::(\w+)", _code(path)) for path in paths))
        graph[name] = used & modules - {name}
    bindings = {p.stem for p in (RUST / "python").glob("*.rs") if p.stem != "mod"}
    for path in (RUST / "python").glob("*.rs"):
        name = f"python::{path.stem}"
        code = _code(path)
        used = set(re.findall(r"crate::(\w+)", code)) & modules
        used |= {f"python::{m}" for m in set(re.findall(r"super::(\w+)", code)) & bindings}
        graph[name] = used - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A circle of imports in `graph`, as the list of modules along it, or None."""
    state: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return path[path.index(nxt) :] + [node, nxt] if nxt in path else [node, nxt]
            if nxt not in state and (cycle := visit(nxt, [*path, node])):
                return cycle
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node, [])):
            return cycle
    return None


def test_the_cycle_finder_finds_a_circle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) is not None
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_rust_crate_has_no_import_circle():
    graph = rust_imports()
    assert {"batch", "law", "rollout", "loops", "layers", "koopman", "mpc", "python::model"} <= set(graph)
    assert find_cycle(graph) is None, f"import circle: {' -> '.join(find_cycle(graph) or [])}"
    # The base of the loops uses nothing above it.
    assert not graph["batch"] & {"law", "rollout", "loops", "scoring"}
    assert "koopman" not in graph["layers"]


def _package_imports(path: Path):
    """(line, what) for each import in `path` that reaches the package's `__init__`."""
    tree = ast.parse(path.read_text())
    depth = len(path.relative_to(PACKAGE).parts) - 1  # folders below the package
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "koopfast":
                    yield node.lineno, "import koopfast"
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module == "koopfast":
                yield node.lineno, "from koopfast import ..."
            elif node.level == depth + 1 and node.module is None:
                # `from . import x` (or `from .. import x` one folder down) is fine for submodules only.
                for alias in node.names:
                    if not ((PACKAGE / alias.name).is_dir() or any(PACKAGE.glob(f"{alias.name}.*"))):
                        yield node.lineno, f"{'.' * node.level} import {alias.name}"


@pytest.mark.parametrize(
    "path",
    sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE),
    ids=lambda p: str(p.relative_to(PACKAGE)),
)
def test_no_module_imports_the_package_init(path):
    found = list(_package_imports(path))
    assert not found, f"{path.relative_to(ROOT)} imports the package __init__: {found}"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def python_imports() -> dict[str, set[str]]:
    """Module → the package's modules it imports, at module level or inside a function; imports
    under ``if TYPE_CHECKING:`` are left out (they never run), and so is one whose line follows a
    comment naming it an import circle on purpose (the comment says why)."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    modules = set(paths) | {_module_name(p).split(".")[0] + "._core" for p in PACKAGE.glob("_core*.so")}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        source = path.read_text()
        lines = source.splitlines()
        tree = ast.parse(source)
        skipped = {
            id(inner)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for inner in ast.walk(node)
        }
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        used: set[str] = set()
        for node in ast.walk(tree):
            if id(node) in skipped or not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            if "import circle" in lines[node.lineno - 2].lower() or "import circle" in lines[node.lineno - 3].lower():
                continue
            if isinstance(node, ast.Import):
                used |= {alias.name for alias in node.names}
                continue
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            source_module = ".".join([*base, *([node.module] if node.module else [])])
            # A submodule imported by name is an import of it; any other name is its module's.
            used |= {
                f"{source_module}.{a.name}" if f"{source_module}.{a.name}" in modules else source_module
                for a in node.names
            }
        graph[name] = used & set(paths) - {name}
    return graph


def test_the_python_package_has_no_import_circle():
    graph = python_imports()
    assert {"koopfast.data", "koopfast.learn.search", "koopfast.learn.ensemble"} <= set(graph)
    assert "koopfast.learn" in graph["koopfast.commands"]  # imports inside functions count too
    assert find_cycle(graph) is None, f"import circle: {' -> '.join(find_cycle(graph) or [])}"
