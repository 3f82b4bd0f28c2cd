"""What a build cost and what N workers would take (smdnets.paper.reference.build_cost): the
scheduler's longest-first rule by hand, and the phases read from a build record."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from smdnets.paper.reference import build_cost, result_files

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


def test_scaled_jobs_repeat_trainings_per_seed_and_scale_evaluations_by_pairs():
    jobs = [{"preset": "a", "seed": 0, "s": 10.0}, {"preset": "a", "seed": 1, "s": 12.0},
            {"preset": "a", "seed": 0, "s": 2.0}, {"preset": "b", "seed": 0, "s": 5.0},
            {"preset": "a", "seed": 1, "s": 3.0}, {"preset": "b", "seed": 1, "s": 7.0}]  # fmt: skip
    prov = {"builds": [{"jobs": jobs, "phases_s": {"notebooks": 60.0, "html": 6.0}}],
            "seeds": [0, 1], "test_pairs": {"t.x": 40, "t.real": 8}}  # fmt: skip
    # seed 2 repeats seed 0's jobs; a (preset, seed)'s later jobs are evaluations: x 80 / 40
    got = build_cost.scaled_jobs(prov, seeds=3, pairs=80)
    assert sorted(got) == sorted([10.0, 4.0, 12.0, 6.0, 10.0, 4.0, 5.0, 7.0, 5.0])
    table = build_cost.plan_cost(prov, seeds=3, pairs=80, workers=(1, 2))
    # minutes, rounded to 0.1 by the table
    assert table.loc[1, "trainings and evaluations"] == pytest.approx(sum(got) / 60, abs=0.06)
    # two workers, longest first: 12 | 10, 10 | 7, 6 | 5, 5 | 4, 4 ends at 33 s (30 and 33)
    assert table.loc[2, "trainings and evaluations"] == pytest.approx(33 / 60, abs=0.06)
    assert table.loc[2, "total"] == pytest.approx((33 + 66) / 60, abs=0.06)
    with pytest.raises(ValueError, match="seeds and pairs must be >= 1"):
        build_cost.scaled_jobs(prov, seeds=0, pairs=40)


def test_plan_cost_at_the_recorded_sizes_is_the_cost_table():
    """The pilot build (the from-scratch 3-seed, 40-pair cpu build whose job times size the plan;
    the committed reference itself reads shards and trains nothing) resized to its own sizes
    costs what it cost."""
    pilot = result_files.reference_dir("cpu") / "pilot" / "provenance.json"
    prov = json.loads(pilot.read_text())
    assert prov["seeds"] == [0, 1, 2] and prov["builds"][0]["jobs"], "the pilot trained its runs"
    same = build_cost.plan_cost(prov, seeds=3, pairs=40)
    table = build_cost.cost_table(prov)
    for col in ("trainings and evaluations", "total"):
        np.testing.assert_allclose(same[col], table[col], atol=0.11)
    # one worker runs every job in turn: 8 / 3 of the trainings, evaluations x 8/3 x 190/40
    bigger = build_cost.plan_cost(prov, seeds=8, pairs=190, workers=(1,))
    train = "trainings and evaluations"
    assert bigger.loc[1, train] >= same.loc[1, train] * 8 / 3 - 0.1
