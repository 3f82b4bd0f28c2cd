"""The landing page says what reproduced: a Sphinx extension that writes the one-row-per-claim
verdict table of this build into ``book/intro`` at build time.

The table is made from the check verdicts the status page writes into the run store
(``checks.csv`` of :func:`smdnets.paper.reference.result_files.store_dir`, one line per check),
counted and combined per claim as the status page's claim table does (:func:`by_claim`), so that it
shows the status page's own verdicts. Where the committed reference results of the default build
exist (``book/results/cpu/checks.csv``), their verdict stands beside each claim. ``_config.yml``
loads the extension; the marker line :data:`MARKER` in ``book/intro.md`` is replaced. It also
keeps every inline script of a page single (``_inline_scripts_once``, a Sphinx 7.4 bug).
"""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from smdnets.paper.book.page_blocks import markdown_table

__all__ = ["DEFAULT_PROFILE", "MARKER", "by_claim", "landing_markdown", "setup"]

#: The line of ``book/intro.md`` that the table replaces.
MARKER = "<!-- verdict-table -->"
#: The profile of the committed reference results.
DEFAULT_PROFILE = "cpu"
_KINDS = ("held", "not held", "inconclusive", "missing")
_DOC = "book/intro"
_STATUS = "notebooks/reproduction_status"


def by_claim(checks_csv: Path) -> pd.DataFrame | None:
    """One row per claim of :data:`smdnets.paper.book.status_data.CLAIMS` from a ``checks.csv``
    (None when absent): how many of its checks held / were not held / inconclusive / missing and its
    verdict, rule step 5 of :mod:`smdnets.paper.stats.verdicts` over all its checks, the counts and
    the verdict of the status page's own claim table
    (:func:`smdnets.paper.book.status_page.claim_lines`)."""
    from smdnets.paper.book.status_data import CLAIMS
    from smdnets.paper.stats.verdicts import Check, combine

    if not Path(checks_csv).is_file():
        return None
    checks = pd.read_csv(checks_csv)
    records = []
    for number, text in CLAIMS.items():
        group = checks[checks["claim"] == number]
        counts = {k: int((group["verdict"] == k).sum()) for k in _KINDS}
        found = [
            Check(label=str(lab), verdict=str(v))
            for lab, v in zip(group["label"], group["verdict"])
        ]
        verdict = combine(found) if found else "missing"
        records.append({"claim #": number, "claim": text, **counts, "verdict": verdict})
    return pd.DataFrame(records).set_index("claim #")


def landing_markdown(profile: str, *, runs_dir=None, reference: Path | None = None) -> str:
    """The markdown that replaces :data:`MARKER`: the committed reference's verdict per claim
    first (the default build's, read from its shards; "interim (k of N shards)" while its plan
    is incomplete), with its check counts, and a preview build's verdicts beside it, labelled
    as a preview, when this build is of another profile."""
    from smdnets.paper.reference.committed import label
    from smdnets.paper.reference.result_files import reference_dir, store_dir

    ours = by_claim(store_dir(profile, runs_dir) / "checks.csv")
    ref_dir = reference if reference is not None else reference_dir(DEFAULT_PROFILE)
    ref = by_claim(ref_dir / "checks.csv") if ref_dir is not None else None
    if profile == DEFAULT_PROFILE and ours is not None:
        ref, ours = ours, None  # this build is the reference: it read the committed shards
    link = f"{{doc}}`the reproduction status page <{_STATUS}>`"
    if ref is None and ours is None:
        return (
            f"*This build (profile `{profile}`) has not written its verdicts: the status page "
            f"was not executed.* See {link}."
        )
    main = ref if ref is not None else ours
    head = [
        "#",
        "claim",
        f"reference `{DEFAULT_PROFILE}`" if ref is not None else f"this build (`{profile}`)",
        "checks held / not held / inconclusive",
    ]
    if ref is not None and ours is not None:
        head.append(f"preview (`{profile}` build)")
    rows = []
    for number, row in main.iterrows():
        counts = f"{row['held']} / {row['not held']} / {row['inconclusive']}"
        if row["missing"]:
            counts += f" ({row['missing']} missing)"
        verdict = label(row["verdict"], DEFAULT_PROFILE) if ref is not None else row["verdict"]
        cells = [str(number), row["claim"], f"**{verdict}**", counts]
        if ref is not None and ours is not None:
            cells.append(ours.loc[number, "verdict"] if number in ours.index else "-")
        rows.append(cells)
    note = ""
    if ours is not None and ref is not None:
        note = (
            f" The last column is this `{profile}` build's own preview: a few training "
            "steps, its verdicts are noise."
        )
    return (
        f"The verdict of each claim of the paper, by the rule of {link} (a 90 % interval over "
        f"training seeds and test pairs).{note}\n\n"
        + markdown_table(pd.DataFrame(rows, columns=head))
    )


def _source_read(app, docname, source):
    if docname != _DOC or MARKER not in source[0]:
        return
    profile = os.environ.get("SMDNETS_PROFILE") or DEFAULT_PROFILE
    try:
        text = landing_markdown(profile)
    except Exception as err:  # the landing page must build; say why the table is absent
        text = f"*The verdict table could not be made: {type(err).__name__}: {err}*"
    source[0] = source[0].replace(MARKER, text)


def _always_reread(app, env, added, changed, removed):
    # the table comes from files outside the page: re-read it on every build
    return [_DOC] if _DOC in env.found_docs else []


def _inline_scripts_once(app, env, docnames):
    """Every inline ``<script>`` of the page once: Sphinx 7.4 keeps an inline script added after
    the builder started (``sphinx-thebe``'s ``const THEBE_JS_URL``, ``sphinx-togglebutton``'s
    selector) under the file name None and adds it again under ``''`` before writing, so every
    page declared the constant twice (a JavaScript error; fixed upstream in Sphinx PR 13402)."""
    try:
        from sphinx.builders.html._assets import _JavaScript
    except ImportError:  # another Sphinx: nothing to fix
        return
    files = getattr(app.builder, "_js_files", None)
    if not isinstance(files, list):
        return
    fixed = [
        _JavaScript("", priority=js.priority, **js.attributes)
        if isinstance(js, _JavaScript) and js.filename is None
        else js
        for js in files
    ]
    files[:] = list(dict.fromkeys(fixed))


def setup(app):
    """Sphinx entry point (``sphinx.extra_extensions`` in ``_config.yml``)."""
    app.connect("source-read", _source_read)
    app.connect("env-get-outdated", _always_reread)
    # after sphinx-thebe's own env-before-read-docs handler (default priority 500)
    app.connect("env-before-read-docs", _inline_scripts_once, priority=900)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
