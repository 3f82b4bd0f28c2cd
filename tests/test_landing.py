"""The landing page's verdict table, generated at build time from the status page's checks."""

from types import SimpleNamespace

import pandas as pd

from smdnets.paper.book import landing
from smdnets.paper.book.status_data import CLAIMS


def _checks(verdicts: dict) -> pd.DataFrame:
    """A checks.csv: {(claim #, check id): [verdict of each check]}."""
    rows = [
        {"claim": n, "check_id": cid, "label": f"{cid} {i}", "verdict": v}
        for (n, cid), vs in verdicts.items()
        for i, v in enumerate(vs)
    ]
    return pd.DataFrame(rows)


def test_by_claim_counts_and_combines_checks_by_rule_step_5(tmp_path):
    path = tmp_path / "checks.csv"
    _checks(
        {
            (1, "table1.see"): ["held", "inconclusive"],
            (2, "table1.unimodal_epe"): ["held"],
            (2, "table1.bimodal_epe"): ["not held", "held"],
        }
    ).to_csv(path, index=False)  # fmt: skip
    frame = landing.by_claim(path)
    # one "inconclusive" keeps claim 1 from holding; one "not held" decides claim 2
    assert frame.loc[1, "verdict"] == "inconclusive" and frame.loc[2, "verdict"] == "not held"
    assert frame.loc[2, ["held", "not held", "inconclusive"]].tolist() == [2, 1, 0]
    assert frame.loc[3, "verdict"] == "missing" and len(frame) == len(CLAIMS)
    assert landing.by_claim(tmp_path / "absent.csv") is None


def test_landing_markdown_this_build_and_the_reference(tmp_path, monkeypatch):
    """The reference's verdicts lead (bold); a preview build's stand in the last column."""
    from smdnets.paper.reference import committed

    monkeypatch.setenv(committed.RESULTS_ENV, str(tmp_path / "no-plan"))  # no interim label
    store = tmp_path / "runs" / "results-cpu"
    store.mkdir(parents=True)
    ids = {n: f"c{n}" for n in CLAIMS}
    _checks({(n, ids[n]): ["held"] for n in CLAIMS}).to_csv(store / "checks.csv", index=False)
    store = tmp_path / "runs" / "results-tiny"
    store.mkdir(parents=True)
    _checks({(n, ids[n]): ["held"] for n in CLAIMS}).to_csv(store / "checks.csv", index=False)
    ref = tmp_path / "ref"
    ref.mkdir()
    _checks({(1, "c1"): ["not held"]}).to_csv(ref / "checks.csv", index=False)
    text = landing.landing_markdown("tiny", runs_dir=tmp_path / "runs", reference=ref)
    table = [line for line in text.splitlines() if line.startswith("| ")]
    assert len(table) == 1 + len(CLAIMS)
    assert "reference `cpu`" in table[0] and table[0].endswith("preview (`tiny` build) |")
    assert "**not held**" in table[1] and table[1].endswith("| held |")
    assert "**missing**" in table[2]  # claim 2 absent from the reference
    assert "noise" in text and "notebooks/reproduction_status" in text
    # a build of the reference's own profile is the reference (it read the shards): one column
    text = landing.landing_markdown("cpu", runs_dir=tmp_path / "runs", reference=ref)
    assert "preview" not in text and "| # | claim | reference `cpu` |" in text


def test_landing_marks_interim_reference_verdicts(tmp_path, monkeypatch):
    from smdnets.paper.reference import committed

    monkeypatch.setattr(committed, "progress", lambda profile: (24, 192))
    ref = tmp_path / "ref"
    ref.mkdir()
    _checks({(1, "c1"): ["held"]}).to_csv(ref / "checks.csv", index=False)
    text = landing.landing_markdown("tiny", runs_dir=tmp_path / "none", reference=ref)
    assert "**held, interim (24 of 192 shards)**" in text


def test_landing_markdown_without_verdicts_says_so(tmp_path):
    text = landing.landing_markdown("tiny", runs_dir=tmp_path, reference=tmp_path / "none")
    assert "has not written its verdicts" in text and "|" not in text


def test_the_marker_is_replaced_in_the_intro_only(tmp_path, monkeypatch):
    monkeypatch.setenv("SMDNETS_PROFILE", "tiny")
    monkeypatch.setenv("SMDNETS_RUNS", str(tmp_path))
    source = [f"# Title\n\n{landing.MARKER}\n"]
    landing._source_read(SimpleNamespace(), "book/method", source)
    assert landing.MARKER in source[0]
    landing._source_read(SimpleNamespace(), "book/intro", source)
    assert landing.MARKER not in source[0] and "status page" in source[0]


def test_inline_scripts_are_written_once():
    """Sphinx 7.4 re-adds an inline script registered after the builder started under the file
    name '' beside its None copy; the extension leaves one of each."""
    from sphinx.builders.html._assets import _JavaScript

    files = [_JavaScript("a.js"), _JavaScript(None, priority=500, body="const X = 1")]
    app = SimpleNamespace(builder=SimpleNamespace(_js_files=files))
    landing._inline_scripts_once(app, None, [])
    again = _JavaScript("", priority=500, body="const X = 1")  # what prepare_writing adds
    if again not in files:  # as StandaloneHTMLBuilder.add_js_file does
        files.append(again)
    assert [js.filename for js in files] == ["a.js", ""]


def test_by_claim_counts_every_check_as_the_status_page_does(tmp_path):
    """Counts are of checks (one line of checks.csv each), as in the status page's claim table;
    the verdict is rule step 5 over all the claim's checks."""
    path = tmp_path / "checks.csv"
    _checks({(1, "a"): ["held", "inconclusive"], (1, "b"): ["held"]}).to_csv(path, index=False)
    table = landing.by_claim(path)
    first = table.loc[1]
    assert (first["held"], first["not held"], first["inconclusive"]) == (2, 0, 1)
    assert first["verdict"] == "inconclusive" and table.loc[2, "verdict"] == "missing"
