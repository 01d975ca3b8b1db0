"""The package's import graph, read from the source (every import, module level or inside a function): no cycle,
no edge from ``roxdrive`` into ``datamodules/`` or ``callbacks/``, and no Lightning below ``roxdrive.stages``."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "roxdrive"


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
    for path in PACKAGE.rglob("*.py"):
        found = imports(path)
        assert not [m for m in found if m.split(".")[0] in ("datamodules", "callbacks")], path
        if "stages" not in path.relative_to(PACKAGE).parts:
            assert not [m for m in found if m.split(".")[0] == "lightning"], path
