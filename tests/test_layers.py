"""The import graph is the architecture (docs/architecture.md): nets <- the recon library <-
pipelines <- the application (CLI and Python API), and research on top, never imported by them.

Read from the source with ``ast`` (every import, at module level or inside a function), so a lazy
import cannot hide an upward edge.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
APPLICATION = ("recon.api", "recon.cli", "recon.commands", "recon.__main__", "recon")  # "recon": __init__
LAYERS = ("nets", "library", "pipelines", "application", "research")  # each imports only from its left


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _layer(module: str) -> str | None:
    top = module.split(".")[0]
    if top == "nets":
        return "nets"
    if top == "pipelines":
        return "pipelines"
    if top == "research":
        return "research"
    if top == "recon":
        if module == "recon" or any(module == a or module.startswith(a + ".") for a in APPLICATION[:-1]):
            return "application"
        return "library"
    return None


def _imports(path: Path, known: set[str], name: str | None = None) -> set[str]:
    """Every project module an import in ``path`` names (absolute or relative; ``from pkg import
    module`` counts as the module, not as ``pkg``)."""
    tree = ast.parse(path.read_text())
    own = (name or _module_name(path)).split(".")
    package = own if path.name == "__init__.py" else own[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            modules = {f"{base}.{a.name}" for a in node.names} & known
            out.update(modules if modules else {base})
    return {m for m in out if m in known}


def _sources(*tops: str) -> list[Path]:
    return sorted(p for t in tops for p in (REPO / t).rglob("*.py") if "tests" not in p.relative_to(REPO).parts[:2]
                  or t == "nets")


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    files = _sources("nets", "recon", "pipelines", "research")
    known = {_module_name(p) for p in files}
    return {_module_name(p): _imports(p, known) - {_module_name(p)} for p in files}


def test_layers_import_only_downwards(graph):
    rank = {name: i for i, name in enumerate(LAYERS)}
    upward = []
    for module, deps in graph.items():
        for dep in deps:
            if rank[_layer(dep)] > rank[_layer(module)]:
                upward.append(f"{module} -> {dep}")
    assert not upward, "imports that point up the layers:\n" + "\n".join(sorted(upward))


def test_product_never_imports_research(graph):
    bad = [f"{m} -> {d}" for m, deps in graph.items() if _layer(m) != "research" for d in deps
           if _layer(d) == "research"]
    assert not bad


def test_no_import_cycles_between_modules(graph):
    """No cycle of module-level or lazy imports (packages' own __init__ re-exports aside)."""
    packages = {m for m in graph if any(o.startswith(m + ".") for o in graph)}

    def edges(m):
        return {d for d in graph.get(m, ()) if d in graph and d not in packages}

    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(m, stack):
        state[m] = 1
        for d in edges(m):
            if state.get(d) == 1:
                cycle.extend(stack[stack.index(d):] + [d])
                return True
            if state.get(d) is None and visit(d, stack + [d]):
                return True
        state[m] = 2
        return False

    for m in sorted(graph):
        if m not in packages and state.get(m) is None and visit(m, [m]):
            break
    assert not cycle, " -> ".join(cycle)


def test_the_layer_check_can_fail(tmp_path, graph):
    """The checker sees a lazy upward import: a library module importing pipelines in a function."""
    src = tmp_path / "probe.py"
    src.write_text("def f():\n    from pipelines.run_plan import make_plan\n    from recon import geometry\n")
    deps = _imports(src, set(graph), name="recon.probe")
    assert deps == {"pipelines.run_plan", "recon.geometry"} and _layer("recon.probe") == "library"


def test_the_architecture_page_names_every_package():
    page = (REPO / "docs" / "architecture.md").read_text()
    for pkg in sorted({p.parent for p in (REPO / "recon").rglob("__init__.py")} | {REPO / "pipelines", REPO / "nets"}):
        name = ".".join(pkg.relative_to(REPO).parts)
        assert f"`{name}" in page or f"{'/'.join(pkg.relative_to(REPO).parts)}/" in page, name
