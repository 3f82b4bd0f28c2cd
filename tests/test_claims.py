"""The paper's numbers, their comparison with reproduced ones, and the claim checks."""

import pandas as pd
import pytest

from smdnets.paper.tables import claims as table_claims
from smdnets.paper.tables import reported


def test_reported_has_every_row():
    df = reported.load_reported()
    assert len(df) == 444
    assert set(reported.TABLES.values()) == set(df["table"])
    # one value hand-read from Table 2 of the paper: PSM, DDA rho=10, SEE3 Avg
    row = df[
        (df.table == "table2_sampling") & (df.variant == "dda rho=10") & (df.metric == "SEE3_avg")
    ]
    assert row["value"].item() == pytest.approx(1.13)


@pytest.mark.parametrize(
    "fn",
    [
        table_claims.claims_table1,
        table_claims.claims_table2,
        table_claims.claims_table3,
        table_claims.claims_table4,
        lambda df: table_claims.claims_real(df, "table5"),
        lambda df: table_claims.claims_real(df, "table7"),
    ],
)
def test_every_claim_holds_on_the_papers_numbers(fn):
    claims = fn(reported.load_reported())
    assert claims
    assert all(c.held is True for c in claims), [c for c in claims if c.held is not True]


def test_claim_fails_when_numbers_contradict_it():
    df = reported.paper_rows("table2").copy()
    mask = (df.variant == "random") & (df.metric == "SEE3_avg")
    df.loc[mask, "value"] = 0.5  # random now beats every DDA setting
    dda, rho10, _ = table_claims.claims_table2(df)
    assert dda.held is False and rho10.held is False
    assert "0.50" in dda.evidence


def test_missing_rows_are_reported_not_hidden():
    df = reported.paper_rows("table2")
    claims = table_claims.claims_table2(df[df.variant != "dda rho=0"])
    assert claims[2].held is None and "missing" in claims[2].evidence


def test_side_by_side_difference():
    rep = pd.DataFrame(
        [
            {
                "split": "in-domain",
                "mode": "binocular",
                "backbone": "psm",
                "variant": "random",
                "metric": "SEE3_avg",
                "value": 2.0,
            }
        ]
    )
    wide = reported.side_by_side(rep, "table2")
    row = wide.loc[("in-domain", "binocular", "psm", "random")]
    assert row[("SEE3_avg", "paper")] == pytest.approx(1.52)
    assert row[("SEE3_avg", "diff")] == pytest.approx(0.48)


def test_side_by_side_has_only_the_reproduced_rows_in_their_order():
    def record(mode, backbone, value):
        return {"split": "in-domain", "mode": mode, "backbone": backbone,
                "variant": "dim5 bimodal", "metric": "SEE3_avg", "value": value}  # fmt: skip

    rep = pd.DataFrame([record("binocular", "unet", 1.0), record("active", "hsm", 2.0),
                        record("binocular", "psm", 3.0)])  # fmt: skip
    wide = reported.side_by_side(rep, "table1")
    # no (active, psm) or (binocular, hsm) rows from the product of the index levels
    assert [i[1:3] for i in wide.index] == [("binocular", "unet"), ("active", "hsm"),
                                            ("binocular", "psm")]  # fmt: skip
    assert list(wide[("SEE3_avg", "reproduced")]) == [1.0, 2.0, 3.0]
    assert wide[("SEE3_avg", "paper")].notna().all()


def test_unknown_table_lists_valid_ones():
    with pytest.raises(ValueError, match="table1"):
        reported.paper_rows("table9")


def test_constant_memory_claim():
    assert table_claims.claim_constant_memory({1: 100.0, 16: 110.0}).held is True
    assert table_claims.claim_constant_memory({1: 100.0, 16: 200.0}).held is False
