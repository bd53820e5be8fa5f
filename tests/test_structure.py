"""The package's import graph: acyclic, and the package's own imports at the top of each module."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "transcamp"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p) for p in PACKAGE.rglob("*.py")}


def package_imports(path: Path) -> tuple[set[str], list[str]]:
    """(transcamp modules imported anywhere in the file, those imported inside a function).

    ``from pkg import name`` imports the submodule ``pkg.name`` when there is one, else ``pkg``.
    """
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    local: list[str] = []
    nested = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
              for n in ast.walk(f)}
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        hits = [t for t in targets if t == "transcamp" or t.startswith("transcamp.")]
        found.update(hits)
        if hits and id(node) in nested:
            local.append(hits[0])
    return found, local


def graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    edges: dict[str, set[str]] = {}
    for name, path in files.items():
        found, _ = package_imports(path)
        edges[name] = {t for t in found if t in files and t != name and t != "transcamp"}
    return edges


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (cycle := visit(m)):
                return cycle
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(edges):
        if n not in state and (cycle := visit(n)):
            return cycle
    return None


def test_find_cycle_detects_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_import_graph_is_acyclic():
    edges = graph()
    assert len(edges) > 40 and "transcamp.training.loop" in edges
    assert find_cycle(edges) is None, f"import cycle: {' -> '.join(find_cycle(edges))}"


# the exceptions: modules that import no torch themselves (`transcamp localize` predicts from a
# run's ONNX export without it, transcamp.exported) load the PyTorch modules they need only where
# the PyTorch path runs (docs/usage.md, `localize`, "Network")
DEFERRED = {"transcamp.localizer": {"transcamp.export"},
            "transcamp.embeddings": {"transcamp.model.backbones"},
            "transcamp.model.runtime": {"transcamp.model.backbones"},
            "transcamp.refine.pipeline": {"transcamp.model.retrieval"},
            "transcamp.runs": {"transcamp.model.build"}}


def test_package_imports_are_at_module_top():
    local = {module_name(p): set(package_imports(p)[1]) for p in PACKAGE.rglob("*.py")}
    assert {k: v for k, v in local.items() if v} == DEFERRED


def test_prediction_never_imports_training():
    edges = graph()
    reach: set[str] = set()
    todo = ["transcamp.predict", "transcamp.runs", "transcamp.evaluate", "transcamp.localize", "transcamp.export"]
    while todo:
        n = todo.pop()
        if n not in reach:
            reach.add(n)
            todo.extend(edges.get(n, ()))
    assert not {n for n in reach if n.startswith("transcamp.training")}


def test_the_version_is_declared_once_in_effect():
    """``transcamp --version`` (the package's ``__version__``) is pyproject.toml's version."""
    import tomllib

    import transcamp

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    assert transcamp.__version__ == project["version"]
