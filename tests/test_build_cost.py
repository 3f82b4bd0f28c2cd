"""What a build cost and what N workers would take (smdnets.paper.build_cost): the scheduler's
longest-first rule by hand, and the phases read from a build record."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from smdnets.paper import build_cost

REPO = Path(__file__).resolve().parents[1]


def test_longest_first_by_hand():
    # 2 workers: 5 | 4, 3 -> 7, 3 -> 8, 2 -> 9, 2 -> 10, 1 -> 10
    assert build_cost.lpt_makespan([1, 2, 3, 4, 5, 3, 2], 2) == 10.0
    # LPT is not optimal: 3+3 | ... gives 7, the best split (3+3 | 2+2+2) 6
    assert build_cost.lpt_makespan([3, 3, 2, 2, 2], 2) == 7.0
    assert build_cost.lpt_makespan([3, 3, 2, 2, 2], 1) == 12.0
    assert build_cost.lpt_makespan([3, 3, 2, 2, 2], 64) == 3.0  # the longest job is the floor
    assert build_cost.lpt_makespan([], 4) == 0.0
    with pytest.raises(ValueError, match="workers must be >= 1"):
        build_cost.lpt_makespan([1.0], 0)


def _provenance():
    build = {
        "wall_s": 100.0,
        "make_wall_s": 130.0,
        "jobs": [{"s": s} for s in (40, 30, 20, 10)],
        "phases_s": {"trainings and evaluations": 55.0, "notebooks": 35.0, "html": 10.0},
    }
    return {"builds": [build, {"wall_s": 1.0}]}  # fmt: skip


def test_expected_wall_adds_the_serial_phases_to_the_replayed_jobs():
    one, two = (build_cost.expected_wall(_provenance(), n) for n in (1, 2))
    assert one == {"install": 30.0, "trainings and evaluations": 100.0, "notebooks": 35.0,
                   "html": 10.0, "total": 175.0}  # fmt: skip
    assert two["trainings and evaluations"] == 50.0 and two["total"] == 125.0
    table = build_cost.cost_table(_provenance(), workers=(1, 2, 8))
    assert table.loc[8, "trainings and evaluations"] == pytest.approx(40 / 60, abs=0.05)
    assert (table["longest job"] == round(40 / 60, 1)).all()
    phases = build_cost.phase_table(_provenance())
    assert list(phases["phase"]) == ["install", "trainings and evaluations", "notebooks", "html"]
    assert phases["share"].sum() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="no build record"):
        build_cost.expected_wall({}, 2)


def test_the_committed_tiny_build_replays_within_grahams_bounds():
    prov = json.loads((REPO / "book" / "results" / "tiny" / "provenance.json").read_text())
    jobs = [j["s"] for j in prov["builds"][0]["jobs"]]
    for n in build_cost.WORKERS:
        replay = build_cost.expected_wall(prov, n)["trainings and evaluations"]
        # any list schedule: at least the mean load and the longest job, at most their sum
        floor = max(sum(jobs) / n, max(jobs))
        assert floor - 1e-9 <= replay <= sum(jobs) / n + max(jobs) + 1e-9
