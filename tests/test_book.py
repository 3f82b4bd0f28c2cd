"""The book as a reader gets it: a tiny build with -W, every page present, no broken links."""

import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

from smdnets.book_build import toc_notebooks

REPO = Path(__file__).resolve().parents[1]


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        for key in ("href", "src"):
            if attrs.get(key) and tag in ("a", "img", "link", "script"):
                self.links.append(attrs[key])


def broken_links(html_dir: Path) -> list[str]:
    """Internal links and images of the built site that point at no file."""
    broken = []
    for page in html_dir.rglob("*.html"):
        if "_static" in page.parts:  # the theme's Jinja templates, not pages
            continue
        parser = _Links()
        parser.feed(page.read_text(errors="ignore"))
        for link in parser.links:
            url = urlparse(link)
            if url.scheme or url.netloc or not url.path:
                continue  # external, or a same-page anchor
            target = (page.parent / unquote(url.path)).resolve()
            if not target.exists():
                broken.append(f"{page.relative_to(html_dir)} -> {link}")
    return broken


def test_toc_lists_every_notebook_once():
    names = toc_notebooks()
    sources = sorted(p.stem for p in (REPO / "notebooks").glob("*.ipynb"))
    assert sorted(names) == sources
    assert len(set(names)) == len(names)


@pytest.mark.slow
def test_tiny_book_builds_with_warnings_as_errors(tmp_path):
    env = {**os.environ, "SMDNETS_PROFILE": "tiny"}
    env.setdefault("SMDNETS_RUNS", str(REPO / "runs"))
    env.setdefault("SMDNETS_DATA", str(REPO / "data"))
    work = tmp_path / "book"
    cmd = [sys.executable, "-m", "smdnets.book_build", "--profile", "tiny", "--workdir", str(work)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3000)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    html = work / "_build" / "html"
    for name in toc_notebooks():
        page = html / "book" / "notebooks" / f"{name}.html"
        assert page.is_file(), f"missing page {page}"
        text = page.read_text(errors="ignore")
        has_figure = re.search(r"<img[^>]+(src=\"data:image/png|src=\"[^\"]+\.png)", text)
        if name.startswith("fig"):
            assert has_figure, f"{name}: no figure rendered"
        assert "<table" in text or has_figure, f"{name}: neither a table nor a figure"
        assert "Traceback" not in text, f"{name}: an error is rendered"
    for page in ("intro", "method", "api"):
        assert (html / "book" / f"{page}.html").is_file()
    assert broken_links(html) == []


@pytest.mark.parametrize("name", toc_notebooks())
def test_papermill_reads_every_parameter(name):
    """`papermill --help-notebook` lists every parameter (an `=` inside a comment hides one)."""
    import ast

    import nbformat
    import papermill

    path = REPO / "notebooks" / f"{name}.ipynb"
    cells = [
        c
        for c in nbformat.read(path, as_version=4).cells
        if "parameters" in c.metadata.get("tags", [])
    ]
    assert len(cells) == 1, f"{name}: exactly one cell tagged 'parameters'"
    assigned = {
        t.id
        for node in ast.parse(cells[0].source).body
        if isinstance(node, ast.Assign)
        for t in node.targets
    }
    assert assigned and set(papermill.inspect_notebook(str(path))) == assigned
