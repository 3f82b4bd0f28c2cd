"""Build the companion book: execute the notebooks with papermill, then run Jupyter Book.

``python -m smdnets.book_build --profile cpu`` is what ``make book`` calls. Every notebook named
in ``book/_toc.yml`` under ``book/notebooks/`` is executed from its source in ``notebooks/`` into
``book/notebooks/`` with the chosen profile injected as the ``profile`` parameter, so the book
always renders notebooks executed by this run (runs themselves are cached by
:mod:`smdnets.experiments`, which is what keeps a second build to minutes). The HTML build runs
with ``-W -n --keep-going`` so any warning, broken reference or failed page fails the build.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOC = REPO / "book" / "_toc.yml"
EXECUTED = REPO / "book" / "notebooks"
SOURCES = REPO / "notebooks"


def toc_notebooks(toc: Path = TOC) -> list[str]:
    """Names (without suffix) of the executed notebooks the table of contents refers to."""
    import yaml

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "file" and isinstance(value, str):
                    yield value
                else:
                    yield from walk(value)
        elif isinstance(node, list):
            for item in node:
                yield from walk(item)

    files = walk(yaml.safe_load(toc.read_text()))
    return [Path(f).name for f in files if Path(f).parent.as_posix() == "book/notebooks"]


def execute_notebooks(
    names: list[str], *, profile: str, out_dir: Path = EXECUTED, log=print
) -> dict[str, float]:
    """Execute ``notebooks/<name>.ipynb`` into ``out_dir`` with papermill; returns seconds each."""
    import papermill

    out_dir.mkdir(parents=True, exist_ok=True)
    timings = {}
    for name in names:
        src = SOURCES / f"{name}.ipynb"
        if not src.is_file():
            raise FileNotFoundError(f"book/_toc.yml lists {name} but {src} does not exist")
        dst = out_dir / f"{name}.ipynb"
        tmp = dst.with_suffix(".partial.ipynb")
        start = time.perf_counter()
        log(f"[book] executing {src.relative_to(REPO)} (profile={profile})")
        papermill.execute_notebook(
            str(src),
            str(tmp),
            parameters={"profile": profile},
            kernel_name="python3",
            cwd=str(REPO),
            progress_bar=False,
        )
        os.replace(tmp, dst)
        timings[name] = time.perf_counter() - start
        log(f"[book] {name}: {timings[name]:.1f} s")
    return timings


def build_html(*, builder: str = "html") -> None:
    """Run ``jupyter-book build`` over the repository with warnings as errors."""
    exe = Path(sys.executable).with_name("jupyter-book")
    cmd = [str(exe), "build", str(REPO), "--toc", str(TOC), "-W", "-n", "--keep-going"]
    cmd += ["--builder", builder]
    subprocess.run(cmd, check=True, cwd=REPO)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default=os.environ.get("SMDNETS_PROFILE", "cpu"))
    parser.add_argument("--execute-only", action="store_true", help="skip the HTML build")
    parser.add_argument("--html-only", action="store_true", help="skip notebook execution")
    parser.add_argument("--only", nargs="*", help="execute only these notebooks")
    args = parser.parse_args(argv)
    os.environ["SMDNETS_PROFILE"] = args.profile
    start = time.perf_counter()
    if not args.html_only:
        names = args.only or toc_notebooks()
        execute_notebooks(names, profile=args.profile)
    if not args.execute_only:
        build_html()
    print(f"[book] done in {time.perf_counter() - start:.0f} s (profile={args.profile})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
