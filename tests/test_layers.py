"""The package's layers, read from the source (AST): who may import whom, and no cycles.

core (``smdnets.<module>``, ``backbones/``, ``data/``) imports only core; ``engine/`` imports
core and engine; ``bench/`` imports core, engine and bench; ``paper/`` imports core, engine and
paper; only the command line (``smdnets.cli``, its parser ``smdnets.cli_parser``, its
predict / export commands ``smdnets.cli_predict``, ``smdnets.__main__``) may import
everything. Function-level (lazy) imports count: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "smdnets"

ALLOWED = {
    "core": {"core"},
    "engine": {"core", "engine"},
    "bench": {"core", "engine", "bench"},
    "paper": {"core", "engine", "paper"},
    "cli": {"core", "engine", "bench", "paper", "cli"},
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer(module: str) -> str:
    parts = module.split(".")
    if module in ("smdnets.cli", "smdnets.cli_parser", "smdnets.cli_predict", "smdnets.__main__"):
        return "cli"
    if len(parts) > 1 and parts[1] in ("engine", "bench", "paper"):
        return parts[1]
    return "core"


def imports_of(path: Path) -> set[str]:
    """Modules of ``smdnets`` that ``path`` imports (absolute and relative, at any depth)."""
    module = module_name(path)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "smdnets"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "smdnets":
                continue
            found.add(target)
            # `from smdnets.engine import experiments` imports the submodule too
            found |= {f"{target}.{a.name}" for a in node.names if _is_module(f"{target}.{a.name}")}
    return found


def _is_module(name: str) -> bool:
    rel = Path(*name.split(".")[1:])
    return (PACKAGE / rel).with_suffix(".py").is_file() or (PACKAGE / rel / "__init__.py").is_file()


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports_of(p) for p in sorted(PACKAGE.rglob("*.py"))}


def test_the_graph_sees_the_packages_modules():
    g = graph()
    assert {"smdnets.mixture", "smdnets.engine.train", "smdnets.paper.book.status_data"} <= set(g)
    assert "smdnets.engine.config" in g["smdnets.engine.train"]  # a known edge is found
    assert layer("smdnets.backbones.psm") == "core" and layer("smdnets.bench.runner") == "bench"


@pytest.mark.parametrize("name", sorted(ALLOWED))
def test_layer_imports_only_what_it_may(name):
    bad = [
        f"{src} -> {dst}"
        for src, targets in graph().items()
        if layer(src) == name
        for dst in sorted(targets)
        if layer(dst) not in ALLOWED[name]
    ]
    assert not bad, f"{name} may import only {sorted(ALLOWED[name])}: " + "; ".join(bad)


def test_no_import_cycles():
    """No module reaches itself through imports (a submodule importing its own package's
    ``__init__``, the registry pattern of ``backbones``/``data``, is not a cycle of modules)."""
    g = graph()
    edges = {
        src: {d for d in dst if d in g and d != src and not src.startswith(d + ".")}
        for src, dst in g.items()
    }
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_a_planted_violation_is_caught(tmp_path, monkeypatch):
    """The checker itself: a core module importing the engine is reported."""
    fake = tmp_path / "smdnets"
    (fake / "engine").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "engine" / "__init__.py").write_text("")
    (fake / "engine" / "train.py").write_text("")
    (fake / "mixture.py").write_text("def f():\n    from smdnets.engine import train\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", fake)
    assert "smdnets.engine.train" in imports_of(fake / "mixture.py")
    with pytest.raises(AssertionError, match="mixture -> smdnets.engine"):
        test_layer_imports_only_what_it_may("core")


def test_every_module_is_in_the_api_reference():
    """book/api/*.md documents every module of every layer (a new module must be added to one
    of its pages)."""
    text = "".join(p.read_text() for p in sorted((PACKAGE.parent / "book" / "api").glob("*.md")))
    skip = {"smdnets", "smdnets.resources"}
    modules = [m for m in sorted(graph()) if m not in skip and not m.endswith("__main__")]
    missing = [m for m in modules if f"automodule:: {m}\n" not in text]
    assert not missing, f"add to a page of book/api/: {missing}"


def _code_of(path: Path) -> str:
    """The Python code of a module, or of a notebook's code cells (shell and magic lines out)."""
    if path.suffix != ".ipynb":
        return path.read_text()
    import json

    cells = json.loads(path.read_text())["cells"]
    code = ["".join(c["source"]) for c in cells if c["cell_type"] == "code"]
    lines = "\n".join(code).splitlines()
    return "\n".join(line for line in lines if not line.lstrip().startswith(("%", "!")))


def _imported_names(path: Path):
    """(line, module, name) of every ``from smdnets... import name`` in ``path``, lazy ones too."""
    for node in ast.walk(ast.parse(_code_of(path), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and not node.level and node.module:
            if node.module.split(".")[0] == "smdnets":
                for alias in node.names:
                    yield node.lineno, node.module, alias.name


def test_every_imported_name_exists():
    # A function-level import runs only when its function does: a renamed helper is found here,
    # not on the first machine that reaches that path (the GPU check had two such names), and
    # a notebook's import not only by the book build that runs it.
    import importlib

    repo = PACKAGE.parent
    paths = [
        *PACKAGE.rglob("*.py"),
        *(repo / "tests").glob("*.py"),
        *(repo / "data_scripts").glob("*.py"),
        *(repo / "notebooks").glob("*.ipynb"),
    ]
    missing = []
    for path in sorted(paths):
        for line, module, name in _imported_names(path):
            mod = importlib.import_module(module)
            if name != "*" and not hasattr(mod, name) and not _is_module(f"{module}.{name}"):
                missing.append(f"{path.relative_to(repo)}:{line}: {module}.{name}")
    assert not missing, "imports of names that do not exist:\n" + "\n".join(missing)


def _all_of(tree: ast.Module) -> list[str] | None:
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            return [e.value for e in node.value.elts]
    return None


def test_every_module_says_what_it_exports():
    """Every module has ``__all__``, and it lists only names the module has (defined there or
    imported into it): a reader knows its public surface without opening its functions."""
    problems = []
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text())
        names = _all_of(tree)
        if names is None:
            problems.append(f"{path.relative_to(PACKAGE.parent)}: no __all__")
            continue
        have = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                have.add(node.name)
            elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                have.add(node.id)
            elif isinstance(node, ast.alias):
                have.add((node.asname or node.name).split(".")[0])
        problems += [f"{path.relative_to(PACKAGE.parent)}: __all__ names {n!r}, which it lacks"
                     for n in names if n not in have]  # fmt: skip
    assert not problems, "\n".join(problems)


def test_no_module_imports_a_private_name_of_another():
    """A leading underscore means "only this module uses it": helpers shared between modules
    are public names (of a module that says it holds helpers), never imported privates."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and ((node.module or "").startswith("smdnets")
                                                     or node.level):  # fmt: skip
                found += [f"{path.relative_to(PACKAGE.parent)}: {node.module}.{a.name}"
                          for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]  # fmt: skip
    assert not found, "\n".join(found)
