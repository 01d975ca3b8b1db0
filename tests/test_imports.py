"""The package's import graph, read from the source (every import, module level or inside a function): no cycle,
no edge from ``roxdrive`` into ``datamodules/`` or ``callbacks/`` (``roxdrive.datamodules``, ``roxdrive.callbacks``)
but from the command-line layer (``__main__`` modules, which nothing imports), none hidden in a string either, and
no Lightning below ``roxdrive.stages``."""

import ast
import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "roxdrive"
#: the folders outside ``src/roxdrive`` that install into the package (pyproject.toml), by either name.
OUTSIDE = ("callbacks", "datamodules")
#: a string that names one of them as a module or class path (``datamodules.DrivingDataModule``)
OUTSIDE_PATH = re.compile(r"(roxdrive\.)?(callbacks|datamodules)(\.[A-Za-z_]\w*)*")
#: callables that import the module a string names
IMPORTERS = {"import_module", "__import__", "import_object", "locate", "find_spec", "import_string"}
#: the module that resolves the old top-level names (its job: it runs only when an old name is imported)
DEPRECATED_PATHS = PACKAGE / "deprecated_paths.py"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute names; ``from roxdrive import x`` names ``roxdrive.x`` when it is one)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def outside(module: str) -> bool:
    """Whether ``module`` lies in ``callbacks/`` or ``datamodules/`` (under its old or its installed name)."""
    parts = module.split(".")
    return parts[0] in OUTSIDE or (parts[0] == "roxdrive" and len(parts) > 1 and parts[1] in OUTSIDE)


def string_edges(source: str) -> list[str]:
    """The strings of ``source`` (docstrings aside) that name a module or class of ``callbacks/`` or
    ``datamodules/`` with a dot (``"datamodules.DrivingDataModule"``), or that an import call is given
    (``importlib.import_module("callbacks")``): an import the graph of import statements cannot see."""
    tree = ast.parse(source)
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
                  and node.body and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            if OUTSIDE_PATH.fullmatch(node.value) and "." in node.value:
                found.append(node.value)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            name = getattr(node.func, "attr", getattr(node.func, "id", None))
            if name in IMPORTERS and isinstance(node.args[0].value, str) and outside(node.args[0].value):
                found.append(node.args[0].value)
    return sorted(set(found))


def graph() -> dict[str, set[str]]:
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    edges = {}
    for name, path in modules.items():
        targets = set()
        for imported in imports(path):
            parts = imported.split(".")  # importing a.b.c runs a.b's __init__ too
            targets |= {".".join(parts[:i]) for i in range(1, len(parts) + 1)} & modules.keys()
        edges[name] = targets - {name, "roxdrive"} - {p for p in targets if name.startswith(p + ".")}
    return edges


def cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``edges`` (depth-first search), or None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(edges):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_package_has_no_import_cycle():
    edges = graph()
    assert "roxdrive.evaluation.__main__" in edges and "roxdrive.stages.grpo" in edges  # the graph is the package's
    assert cycle(edges) is None, " -> ".join(cycle(edges))
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]  # the search finds one


def test_no_hidden_edges_out_of_the_package_and_no_lightning_below_the_stages():
    modules = set(graph())
    command_lines = {m for m in modules if m.endswith(".__main__")}
    assert {"roxdrive.evaluation.__main__", "roxdrive.vocabulary.__main__"} <= command_lines
    for path in PACKAGE.rglob("*.py"):
        name, found = module_name(path), imports(path)
        assert not [m for m in found if m.split(".")[-1] == "__main__"], path  # nothing imports a command line
        if name not in command_lines:
            assert not [m for m in found if outside(m)], path
        if path != DEPRECATED_PATHS:
            assert string_edges(path.read_text()) == [], path
        if "stages" not in path.relative_to(PACKAGE).parts:
            assert not [m for m in found if m.split(".")[0] == "lightning"], path
    # the command lines do import the DataModule (by statement: the graph sees the edge)
    assert "roxdrive.datamodules" in imports(PACKAGE / "evaluation" / "__main__.py")


def test_the_string_scan_finds_a_class_path_edge_and_only_that():
    """The edge that ``roxdrive.batches`` had (``DATAMODULE = "datamodules.DrivingDataModule"``, built through
    importlib) and its variants are found; a trainer's ``"callbacks"`` key and a docstring are not."""
    old_batches = 'DATAMODULE = "datamodules.DrivingDataModule"\ncls = importlib.import_module(DATAMODULE)\n'
    assert string_edges(old_batches) == ["datamodules.DrivingDataModule"]
    assert string_edges('importlib.import_module("callbacks")\n__import__("roxdrive.datamodules")\n') == [
        "callbacks", "roxdrive.datamodules"]
    assert string_edges('x = {"class_path": "roxdrive.callbacks.avfe_filter.AVFEFilter"}\n') == [
        "roxdrive.callbacks.avfe_filter.AVFEFilter"]
    harmless = ('def f(config):\n    """Builds ``roxdrive.datamodules.DrivingDataModule``."""\n'
                '    return config["trainer"]["callbacks"], "see callbacks.AVFEFilter for the rule"\n')
    assert string_edges(harmless) == []
