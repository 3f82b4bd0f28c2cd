"""The status page's forest plot and compact tables (smdnets.paper.book.status_page)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from smdnets.paper.book import status_page
from smdnets.paper.reference import result_files
from smdnets.paper.stats.verdicts import Check
from smdnets.paper.tables.claims import Claim


def _claims():
    strong = Check("psm SEE3 bimodal vs L1", "held", -0.30, -0.40, -0.20, n_seeds=2, n_images=40)
    weak = Check("psm SEE5 bimodal vs L1", "held", -0.05, -0.09, -0.01, n_seeds=2, n_images=40)
    unsure = Check("rho 10 vs rho 20 " + "x" * 200, "inconclusive", -0.01, -0.05, 0.03)
    par = Check("EPE bimodal vs L1", "not held", 0.3, 0.2, 0.4, kind="par", tolerance=0.15)
    return [Claim("table1.see", "SEE", (weak, strong)), Claim("table2.rho10", "rho", (unsure,)),
            Claim("table1.bimodal_epe", "par", (par,))]  # fmt: skip


def test_claim_lines_pick_the_strongest_evidence_and_stay_short():
    lines = status_page.claim_lines(_claims())
    lines.index = range(1, 11)  # claim numbers
    assert len(lines) == 10
    one = lines.loc[1]
    # the check farthest from 0 in half-widths: -30 % [-40, -20] (3 half-widths) beats -5 %
    assert one["verdict"] == "held" and one["held"] == 2
    assert one["strongest evidence"] == "psm SEE3 bimodal vs L1: -30.0 % [-40.0, -20.0] held"
    assert lines.loc[2, "verdict"] == "not held" and lines.loc[3, "inconclusive"] == 1
    assert lines["strongest evidence"].str.len().max() <= status_page.EVIDENCE_CHARS
    assert lines.loc[5, "verdict"] == "missing"


def test_check_lines_and_forest_plot():
    checks = result_files.checks_records(
        _claims(), paper={("table1.see", "psm SEE3 bimodal vs L1"): -0.25}
    )
    table = status_page.check_lines(checks)
    assert len(table) == 4 and table.map(lambda v: len(str(v))).to_numpy().max() <= 90
    assert table["reproduced [90 % interval]"].iloc[1] == "-30.0 % [-40.0, -20.0]"
    assert table["paper"].iloc[1] == "-25.0 %" and table["paper"].iloc[0] == "-"
    fig = status_page.plot_forest(checks)
    ax = fig.axes[0]
    assert len(ax.get_yticks()) == 4
    # one interval line + one effect marker per check, + one paper tick, + one tolerance line
    assert len(ax.lines) == 4 * 2 + 1 + 1 + 1  # + the zero line
    xs = np.concatenate([ln.get_xdata() for ln in ax.lines])
    assert np.nanmax(np.abs(xs)) <= 100  # clipped at +-100 %
    assert isinstance(status_page.VERDICT_COLORS, dict) and pd.notna(checks["lo"]).all()
