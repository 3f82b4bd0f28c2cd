"""The built tiny book in a real browser: Debian's chromium driven by Playwright.

Every page of the book at 1300x900 and 800x900: the page never scrolls sideways (wide tables
scroll in their own box), every image loaded, every formula typeset (no raw ``\\(`` outside
code), no JavaScript error on the console. Screenshots are optional artefacts, never a
condition: with ``SMDNETS_SCREENSHOTS=1`` each page's first screen goes to
``_build/screenshots/<page>-<width>.png`` (ignored by git), and a screenshot that times out on
a loaded machine is skipped with a note. Playwright's own browser download is never used:
chromium comes from apt (``make browser``).
"""

import os
import re
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCREENSHOTS = REPO / "_build" / "screenshots"
WIDTHS = (1300, 800)

#: The text a page shows outside code cells (raw TeX would show there).
_PROSE_JS = """() => {
  const body = document.body.cloneNode(true);
  const skip = 'pre, code, script, style, mjx-container, .MathJax';
  body.querySelectorAll(skip).forEach(e => e.remove());
  return body.innerText;
}"""

_IMAGES_JS = """() => Array.from(document.images).filter(i => i.getAttribute('src'))
  .map(i => ({src: i.getAttribute('src').slice(0, 80), ok: i.complete && i.naturalWidth > 0}))"""

_MATHJAX_JS = """async () => {
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) {
    await MathJax.startup.promise;
  }
  return document.querySelectorAll('mjx-container').length;
}"""


#: What the tables of a page show: every cell's text, and each table's width against the
#: width of the page's article (a table wider than it overflows sideways).
_TABLES_JS = """() => {
  const article = document.querySelector('main') || document.body;
  const limit = article.getBoundingClientRect().width;
  return {
    cells: Array.from(document.querySelectorAll('table td, table th'))
      .map(c => c.innerText.trim()),
    wide: Array.from(document.querySelectorAll('table'))
      .filter(t => t.getBoundingClientRect().width > limit + 2)
      .map(t => Math.round(t.getBoundingClientRect().width) + ' px > ' + Math.round(limit)),
    height: document.documentElement.scrollHeight,
  };
}"""
#: Tallest page allowed (px); the API pages are one per part of the package.
MAX_HEIGHT = {"api": 30_000}
DEFAULT_MAX_HEIGHT = 80_000
_REPR = re.compile(r"^\{'[^']*': ")


def _chromium() -> str | None:
    return (
        os.environ.get("SMDNETS_CHROMIUM")
        or shutil.which("chromium")
        or shutil.which("chromium-browser")
    )


def _pages(html: Path) -> list[Path]:
    return sorted(p for p in (html / "book").rglob("*.html") if "_static" not in p.parts)


@pytest.fixture(scope="module")
def browser():
    chromium = _chromium()
    if chromium is None:
        pytest.skip("chromium not installed (make browser installs Debian's): no browser test")
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


def check_page(browser, page_path: Path, width: int, shot: Path) -> list[str]:
    """What is wrong with one page at one width (empty: nothing); writes its screenshot."""
    problems: list[str] = []
    context = browser.new_context(viewport={"width": width, "height": 900})
    page = context.new_page()
    page.on(
        "console",
        lambda m: (
            problems.append(f"console {m.type}: {m.text[:200]}") if m.type == "error" else None
        ),
    )
    page.on("pageerror", lambda e: problems.append(f"page error: {str(e)[:200]}"))
    page.goto(page_path.as_uri(), wait_until="load")
    page.evaluate(_MATHJAX_JS)
    # lazy images load once they come near the viewport
    page.evaluate("() => window.scrollTo(0, document.body.scrollHeight)")
    page.wait_for_timeout(300)
    page.evaluate("() => window.scrollTo(0, 0)")
    page.wait_for_load_state("load")
    scroll, inner = page.evaluate("() => [document.documentElement.scrollWidth, window.innerWidth]")
    if scroll > inner:
        problems.append(f"page scrolls sideways: scrollWidth {scroll} > {inner}")
    bad = [i["src"] for i in page.evaluate(_IMAGES_JS) if not i["ok"]]
    if bad:
        problems.append(f"{len(bad)} image(s) not loaded: {bad[:3]}")
    prose = page.evaluate(_PROSE_JS)
    if "\\(" in prose or "$$" in prose:
        problems.append("raw TeX on the page (MathJax did not typeset it)")
    tables = page.evaluate(_TABLES_JS)
    cut = [c for c in tables["cells"] if c.endswith("...") or c.endswith("…")]
    if cut:
        problems.append(f"{len(cut)} table cell(s) cut short: {cut[:2]}")
    reprs = [c for c in tables["cells"] if _REPR.match(c)]
    if reprs:
        problems.append(f"{len(reprs)} table cell(s) show a Python dict: {reprs[:2]}")
    if tables["wide"]:
        problems.append(f"table(s) wider than the page: {tables['wide'][:3]}")
    name = page_path.stem
    limit = next((v for k, v in MAX_HEIGHT.items() if k in page_path.parts or name == k),
                 DEFAULT_MAX_HEIGHT)  # fmt: skip
    if tables["height"] > limit:
        problems.append(f"page is {tables['height']} px tall (at most {limit})")
    if os.environ.get("SMDNETS_SCREENSHOTS") == "1":  # an artefact for a reader, not a check
        shot.parent.mkdir(parents=True, exist_ok=True)
        try:
            page.screenshot(path=str(shot), full_page=False, timeout=60_000)
        except Exception as err:  # a loaded machine: the page's checks above still count
            print(f"screenshot of {shot.name} skipped: {type(err).__name__}")
    context.close()
    return problems


@pytest.mark.slow
@pytest.mark.parametrize("width", WIDTHS)
def test_every_page_reads_in_a_browser(browser, tiny_book, width):
    pages = _pages(tiny_book)
    assert len(pages) >= 15, f"only {len(pages)} pages under {tiny_book / 'book'}"
    found = {}
    for path in pages:
        name = path.relative_to(tiny_book / "book").with_suffix("").as_posix().replace("/", "-")
        problems = check_page(browser, path, width, SCREENSHOTS / f"{name}-{width}.png")
        if problems:
            found[name] = problems
    assert not found, f"at {width} px: {found}"
