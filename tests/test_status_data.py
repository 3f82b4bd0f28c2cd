"""Reproduction status: the claim checks, the Fig. 5 memory claim and the summary."""

import pandas as pd
import pytest

from smdnets.paper.book import status_data
from smdnets.paper.tables import claims as table_claims
from smdnets.paper.tables import reported
from smdnets.paper.tables import synthetic as synthetic_tables


def test_claims_for_dispatches_and_rejects_unknown():
    df = reported.load_reported()
    assert [c.id for c in table_claims.claims_for("table3", df)] == ["table3.gt_resolution"]
    assert table_claims.claims_for("table7", df)[0].held is True
    with pytest.raises(ValueError, match="valid"):
        table_claims.claims_for("table6", df)


def test_fig5_claim_from_csv(tmp_path):
    flat = tmp_path / "flat.csv"
    pd.DataFrame(
        {"method": ["smd"] * 3 + ["original"] * 2, "scale": [1, 4, 16, 1, 4],
         "peak_anon_mib": [100.0, 104.0, 110.0, 100.0, 900.0]}
    ).to_csv(flat, index=False)  # fmt: skip
    claim = status_data.fig5_claim(flat)
    assert claim.held is True and "110.00 vs 100.00, +10.0 %" in claim.evidence
    grows = tmp_path / "grows.csv"
    pd.DataFrame({"scale": [1, 2], "peak_mib": [100.0, 300.0]}).to_csv(grows, index=False)
    assert status_data.fig5_claim(grows).held is False
    # the table the Fig. 5 notebook writes into the run store is found by profile
    pd.DataFrame(
        {"method": ["SMD", "SMD"], "scale": [1.0, 4.0], "peak_anon_mib": [50.0, 51.0]}
    ).to_csv(tmp_path / "fig5_memory_tiny.csv", index=False)
    found = status_data.fig5_claim(profile="tiny", runs_dir=tmp_path)
    assert found.held is True and "fig5_memory_tiny.csv" in found.evidence
    absent = status_data.fig5_claim(tmp_path / "nope.csv")
    assert absent.verdict == "missing" and absent.evidence == "missing: not measured in this build"


def test_fig5_claim_reads_the_default_chunk_bytes_rows(tmp_path):
    from smdnets.query import DEFAULT_CHUNK_BYTES

    bench = tmp_path / "predict.csv"
    pd.DataFrame(
        {"method": ["smd"] * 4, "scale": [1, 4, 1, 4], "chunk": [19968, 19968, 65536, 65536],
         "chunk_bytes": [DEFAULT_CHUNK_BYTES] * 2 + [float("nan")] * 2,
         "peak_anon_mib": [100.0, 101.0, 100.0, 400.0]}
    ).to_csv(bench, index=False)  # fmt: skip
    claim = status_data.fig5_claim(bench)
    assert claim.held is True and "101.00 vs 100.00" in claim.evidence
    pd.DataFrame(
        {"method": ["smd"], "scale": [1], "chunk": [65536], "chunk_bytes": [float("nan")],
         "peak_anon_mib": [1.0]}
    ).to_csv(bench, index=False)  # fmt: skip
    assert "default chunk" in status_data.fig5_claim(bench).evidence
    assert status_data.FIG5_BENCH_CSV == "book/bench/predict.csv"


def test_status_summary_counts():
    frame = pd.DataFrame({"held": ["held", "not held", "missing", "held", "inconclusive"]})
    text = status_data.status_summary(frame, profile="cpu", seeds=(0, 1, 2))
    assert "seeds [0, 1, 2]: 2 of 5 checks held, 1 did not hold, 1 were inconclusive" in text
    assert "1 could not be checked" in text
    assert synthetic_tables.PROFILE_NOTES["cpu"] in text
    # one line per check (checks.csv) counts the checks, not their groups
    checks = pd.DataFrame({"verdict": ["held"] * 3 + ["inconclusive"], "held": "not held"})
    assert "3 of 4 checks held, 0 did not hold, 1 were inconclusive" in status_data.status_summary(
        checks, profile="cpu", seeds=(0,)
    )


def test_status_summary_names_interim_and_reference_verdicts(monkeypatch):
    from smdnets.paper.reference import committed

    frame = pd.DataFrame({"verdict": ["held", "inconclusive"]})
    monkeypatch.setattr(committed, "plan", lambda profile: {"seeds": [0, 1, 2, 3]})
    monkeypatch.setattr(committed, "progress", lambda profile: (40, 96))
    text = status_data.status_summary(frame, profile="cpu", seeds=(0, 1))
    assert text.startswith("**Interim: 40 of 96 shards of the frozen plan are committed**")
    monkeypatch.setattr(committed, "progress", lambda profile: (96, 96))
    text = status_data.status_summary(frame, profile="cpu", seeds=(3, 2, 1, 0))
    assert text.startswith("**The reference verdicts**: all 96 shards of the frozen plan. ")
    # a build of fewer seeds than the plan's is not the reference, complete or not
    text = status_data.status_summary(frame, profile="cpu", seeds=(0, 1))
    assert text.startswith("**Profile** `cpu`, seeds [0, 1]: 1 of 2 checks held")
