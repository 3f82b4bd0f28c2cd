"""The markdown report of a build's verdicts (smdnets.paper.reference.report)."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from smdnets.paper.reference import report
from smdnets.paper.stats.verdicts import t_quantile


def _checks(path):
    rows = [
        # claim 4 (Table 3): both checks held
        dict(claim=4, check_id="table3.gt_resolution", label="SEE3 high vs low | GT",
             kind="less", tolerance=0.0, verdict="held", effect=-0.2, lo=-0.3, hi=-0.1,
             n_seeds=4, n_images=190, paper_effect=-0.25, magnitude="contains the paper's effect",
             added=False, var_seed=0.004, var_images=0.0005),
        dict(claim=4, check_id="table3.gt_resolution", label="EPE high vs low",
             kind="less", tolerance=0.0, verdict="inconclusive", effect=-0.05, lo=-0.12, hi=0.02,
             n_seeds=4, n_images=190, paper_effect=-0.1, magnitude="contains the paper's effect",
             added=False, var_seed=0.002, var_images=0.0001),
    ]  # fmt: skip
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def test_markdown_table_escapes_pipes_and_prints_nan_as_a_dash():
    frame = pd.DataFrame({"a": [1.5, math.nan], "b": ["x|y", "z"]}, index=["r1", "r2"])
    assert report.markdown_table(frame).splitlines() == [
        "| a | b |",
        "|---|---|",
        "| 1.5 | x\\|y |",
        "| - | z |",
    ]
    assert report.markdown_table(frame, index=True).splitlines()[2] == "| r1 | 1.5 | x\\|y |"


def test_report_has_every_claim_every_check_and_the_forecast(tmp_path):
    checks = _checks(tmp_path / "checks.csv")
    text = report.report_markdown(checks, profile="tiny", pilot_csv=checks)
    assert text.startswith("# Verdicts of profile `tiny`\n")  # no plan: nothing is interim
    assert "2 checks of 10 claims" in text
    # claim 4 counts 1 held and 1 inconclusive: inconclusive; the other claims have no check
    assert (
        "| 4 | Table 3: high-resolution GT supervision beats low-resolution GT at both eval "
        "grids. | 1 | 0 | 1 | 0 | inconclusive |" in text
    )
    assert text.count("| 0 | 0 | 0 | 0 | missing |") == 9
    # every check, its interval in percent and the escaped label
    assert "| 1 | 4 | SEE3 high vs low \\| GT | -20.0 % [-30.0, -10.0] | -25.0 % | held |" in text
    assert "## The plan's forecast beside the outcome" in text
    # realized half-width over the pilot's forecast at 4 seeds and 190 of 190 pairs
    t3 = t_quantile(0.95, 3)
    ratios = [0.1 / (t3 * math.sqrt(0.004 / 4 + 0.0005)), 0.07 / (t3 * math.sqrt(0.002 / 4 + 1e-4))]
    assert f"a median {sum(ratios) / 2:.2f} times as wide" in text
    no_pilot = report.report_markdown(checks, profile="tiny", pilot_csv=tmp_path / "none.csv")
    assert "forecast" not in no_pilot


def test_report_cli_writes_the_file_and_names_a_missing_checks_csv(tmp_path, capsys):
    checks = _checks(tmp_path / "checks.csv")
    out = tmp_path / "report.md"
    assert report.main(["--profile", "tiny", "--checks", str(checks), "--out", str(out)]) == 0
    assert out.read_text().startswith("# Verdicts of profile `tiny`")
    with pytest.raises(SystemExit):
        report.main(["--profile", "tiny", "--checks", str(tmp_path / "absent.csv")])
    assert "absent.csv does not exist: give a build's checks.csv" in capsys.readouterr().err
