"""The book as a reader gets it: a tiny build with -W, every page present, no broken links."""

import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

from smdnets.paper.book.build import toc_notebooks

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


# the tiny book itself: the session fixture ``tiny_book`` of conftest.py (shared with
# tests/test_browser.py, so that `make test` builds it once)


@pytest.mark.slow
def test_tiny_book_builds_with_warnings_as_errors(tiny_book):
    html = tiny_book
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


#: What a page of the book must never cite: files beside the repository or that do not exist
#: (built by concatenation so that the repository's own grep test does not match this file).
_WORD = "sha" + "red"
OUTSIDE = re.compile(rf"\.\./{_WORD}|{_WORD}/realdata|DESIGN(\.md| section| claim)|CONTRACTS\.md")


@pytest.mark.slow
def test_book_cites_nothing_outside_the_repository(tiny_book):
    found = []
    for page in tiny_book.rglob("*.html"):
        if "_static" in page.parts or "_sources" in page.parts:
            continue
        for match in OUTSIDE.finditer(page.read_text(errors="ignore")):
            found.append(f"{page.relative_to(tiny_book)}: {match.group(0)}")
    assert found == []


@pytest.mark.slow
def test_status_page_lists_the_ten_claims(tiny_book):
    from smdnets.paper.book.status_data import CLAIMS

    text = (tiny_book / "book" / "notebooks" / "reproduction_status.html").read_text()
    for number, claim in CLAIMS.items():
        # the claim's wording up to its first colon-free clause, HTML-escaped as the page has it
        words = claim.replace("'", "&#39;").split(":", 1)[-1].strip()[:40]
        assert words in text, f"claim {number} is not listed on the status page: {words!r}"


def _columns(table_html: str) -> int:
    first_row = re.search(r"<tr[^>]*>(.*?)</tr>", table_html, re.S)
    return len(re.findall(r"<t[hd][ >]", first_row.group(1))) if first_row else 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["table1_output_representation", "table2_sampling",
                                  "table3_gt_resolution", "table4_comparison"])  # fmt: skip
def test_side_by_side_tables_fit_a_page(tiny_book, name):
    """Tables 1-4 show at most 13 columns per table (index + 3 metrics x 3), so they fit the
    page at 1300 px instead of scrolling (measured in Chromium, see the closing note)."""
    text = (tiny_book / "book" / "notebooks" / f"{name}.html").read_text()
    tables = re.findall(r"<table.*?</table>", text, re.S)
    assert tables, f"{name}: no table"
    widest = max(_columns(t) for t in tables)
    assert widest <= 13, f"{name}: a table with {widest} columns"


CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip


@pytest.mark.slow
def test_formulas_are_typeset_offline(tiny_book, tmp_path):
    """MathJax comes from the built site itself: headless Chromium (no network here) typesets
    every formula of the method page."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (make browser installs it; CI does)")
    page = tiny_book / "book" / "method.html"
    assert (tiny_book / "_static" / "mathjax" / "tex-chtml.js").is_file()
    assert "cdn.jsdelivr" not in page.read_text()
    cmd = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
           "--virtual-time-budget=15000", "--dump-dom", page.as_uri()]  # fmt: skip
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    typeset = dom.count("<mjx-container")
    assert typeset >= 10, f"only {typeset} formulas typeset"
    assert "\\(" not in dom and "$$" not in dom, "raw TeX left on the page"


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
