"""Every dotted ``smdnets.x.y`` name cited in the docs resolves: docstrings of the package, the
README, the book's pages and the bench README (a name moved or renamed fails here)."""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NAME = re.compile(r"(?<![\w./-])smdnets(?:\.\w+)+")


def _docstrings(path: Path) -> str:
    tree = ast.parse(path.read_text())
    nodes = [tree, *ast.walk(tree)]
    kinds = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)
    return "\n".join(ast.get_docstring(n) or "" for n in nodes if isinstance(n, kinds))


def cited() -> dict[str, list[str]]:
    """{dotted name: [files citing it]}."""
    texts = {p: _docstrings(p) for p in sorted((ROOT / "smdnets").rglob("*.py"))}
    docs = [ROOT / "README.md", ROOT / "smdnets" / "bench" / "README.md"]
    texts |= {p: p.read_text() for p in docs + sorted((ROOT / "book").glob("*.md"))}
    out: dict[str, list[str]] = {}
    for path, text in texts.items():
        for name in NAME.findall(text):
            out.setdefault(name, []).append(str(path.relative_to(ROOT)))
    return out


def resolves(name: str) -> bool:
    """Whether ``name`` is a module of the package or an attribute of one (at any depth); a
    function or class must be cited where it is defined, not through a module importing it
    (a package's ``__init__`` may re-export: ``smdnets.backbones.create_backbone``)."""
    parts = name.split(".")
    if "__main__" in parts:  # importing it would run the command line
        return (ROOT / Path(*parts[:-1]) / "__main__.py").is_file()
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            owner, obj = obj, getattr(obj, attr)
            defined_in = getattr(obj, "__module__", None)
            reexports = hasattr(owner, "__path__")  # a package's __init__ is its public face
            if (
                inspect.ismodule(owner)
                and not reexports
                and (inspect.isroutine(obj) or inspect.isclass(obj))
            ):
                if defined_in != owner.__name__:
                    return False
        return True
    return False


def test_the_docs_cite_names():
    names = cited()
    assert len(names) > 50 and "smdnets.mixture.bimodal_log_prob" in names  # the README's table


def test_every_cited_name_resolves():
    missing = {n: sorted(set(f)) for n, f in cited().items() if not resolves(n)}
    assert not missing, "names that do not exist:\n" + "\n".join(
        f"  {n}  (in {', '.join(f)})" for n, f in sorted(missing.items())
    )


@pytest.mark.parametrize(
    "name", ["smdnets.nope", "smdnets.mixture.nope", "smdnets.sampling.dilate"]
)
def test_a_missing_name_is_caught(name):
    assert not resolves(name)
