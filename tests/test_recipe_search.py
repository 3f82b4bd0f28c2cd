"""The plateau search's rules (smdnets.paper.reference.recipe_search) on hand-made training logs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from smdnets.paper.reference import recipe_search as rs

ROUND1 = rs.ROUNDS["plateau-1"]


def _log(early: float, late: float) -> pd.DataFrame:
    steps = np.arange(10, ROUND1.steps + 1, 10)
    loss = np.where(steps <= 300, early, late).astype(float)
    return pd.DataFrame({"step": steps, "loss": loss})


def test_escaped_needs_the_late_loss_15_percent_below_the_early_one():
    ok, change = rs.escaped(_log(3.0, 2.4), steps=ROUND1.steps)
    assert ok and change == pytest.approx(-0.2)
    stayed, change = rs.escaped(_log(2.8, 2.7), steps=ROUND1.steps)
    assert not stayed and change == pytest.approx(2.7 / 2.8 - 1)
    # exactly the threshold counts
    assert rs.escaped(_log(3.0, 3.0 * (1 - rs.DROP)), steps=ROUND1.steps)[0]


def test_adopted_is_the_first_candidate_whose_every_case_escaped():
    rows = []
    for name, result in (("recipe 2", True), ("warm-up 10 %", False), ("lr 3e-4", True)):
        for i, (preset, seed) in enumerate(ROUND1.cases):
            rows.append({"candidate": name, "preset": preset, "seed": seed,
                         "escaped": result or i > 0})  # fmt: skip
    frame = pd.DataFrame(rows)
    # the baseline never counts; warm-up failed one case; lr 3e-4 escaped in all
    assert rs.adopted(frame, ROUND1) == "lr 3e-4"
    assert rs.adopted(frame[frame["candidate"] != "lr 3e-4"], ROUND1) is None
    fig = rs.plot_search(
        pd.concat(
            [
                _log(3, 2).assign(candidate=c, preset=p, seed=s)
                for c in ("recipe 2", "lr 3e-4")
                for p, s in ROUND1.cases
            ]
        ),  # fmt: skip
        frame,
    )
    assert len(fig.axes) == len(ROUND1.cases) and len(fig.axes[0].lines) == 2


def test_committed_rounds_are_reproduced_from_their_curves():
    """The rule (sixths of each candidate's run) gives every committed round's verdicts and
    outcome exactly; round 1's windows are the 150-300 / 750-900 steps it was run with."""
    from smdnets.paper.reference.result_files import reference_dir

    rounds = dict(rs.committed(reference_dir("cpu") / "recipe_search"))
    assert {"plateau-1", "plateau-2"} <= set(rounds)
    key = ["candidate", "preset", "seed"]
    for name, folder in rounds.items():
        search = rs.ROUNDS[name]
        curves, verdicts, saved = rs.load(folder)
        assert len(verdicts) == len(search.cases) * len(search.candidates)
        for _, row in verdicts.iterrows():
            sel = curves[(curves[key] == row[key].values).all(axis=1)]
            assert sel["step"].max() == rs.run_steps(search, row["candidate"])
        judged = verdicts[key].merge(rs.judge(curves, search), on=key, validate="one_to_one")
        assert judged["escaped"].tolist() == verdicts["escaped"].tolist()
        np.testing.assert_allclose(judged["change"], verdicts["change"], rtol=0, atol=1e-12)
        assert rs.adopted(verdicts, search) == saved["adopted"]
    assert rs.windows(900) == (150, 300, 750)


def test_round_two_candidates_keep_recipe_one_cost_and_a_shorter_run_is_judged_on_its_own():
    search = rs.ROUNDS["plateau-2"]
    assert search.baseline is None and search.base == {}
    for name, keys in search.candidates.items():
        images = keys.get("optim.batch_size", 4) * rs.run_steps(search, name)
        assert images == 4 * 1000, name  # every candidate sees recipe 1's 4000 crops
    assert rs.run_steps(search, "batch 8, 500 steps") == 500
    assert rs.windows(500) == (83, 166, 417)
    # a 500-step log that falls after its own second sixth escapes
    steps = np.arange(10, 501, 10)
    log = pd.DataFrame({"step": steps, "loss": np.where(steps <= 300, 5.0, 3.0)})
    assert rs.escaped(log, steps=500) == (True, pytest.approx(-0.4))
    frame = pd.DataFrame([{"candidate": c, "preset": p, "seed": s, "escaped": c == "no clipping"}
                          for c in search.candidates for p, s in search.cases])  # fmt: skip
    assert rs.adopted(frame, search) == "no clipping"


def test_round_three_compares_each_case_with_the_baseline_run_on_it():
    search = rs.ROUNDS["plateau-3"]
    assert search.against == "baseline" and search.baseline == "recipe 1"
    assert search.candidates["recipe 1"] == {} and search.cases == rs.ROUNDS["plateau-2"].cases
    steps = np.arange(10, 1001, 10)
    plateau = np.where(steps <= 500, 4.8, 4.6)  # never falls 15 %: stays
    early_escape = np.where(steps <= 100, 4.8, np.where(steps <= 500, 2.2, 2.0))  # -9 % only
    frames = []
    for name, loss in (("recipe 1", plateau), ("gwc 4 groups", early_escape)):
        for preset, seed in search.cases:
            frames.append(pd.DataFrame({"step": steps, "loss": loss, "candidate": name,
                                        "preset": preset, "seed": seed}))  # fmt: skip
    curves = pd.concat(frames)
    verdicts = rs.judge(curves, search)
    base = verdicts[verdicts["candidate"] == "recipe 1"]
    gwc = verdicts[verdicts["candidate"] == "gwc 4 groups"]
    # the baseline by its own early level; the candidate by the baseline's late level
    assert not base["escaped"].any()
    np.testing.assert_allclose(base["change"], 4.6 / 4.8 - 1, atol=1e-12)
    assert gwc["escaped"].all()
    np.testing.assert_allclose(gwc["change"], 2.0 / 4.6 - 1, atol=1e-12)
    assert (
        rs.escaped(curves[curves["candidate"] == "gwc 4 groups"].iloc[:100], steps=1000)[0] is False
    )
    assert rs.adopted(verdicts, search) == "gwc 4 groups"
    # 10 % below the baseline is not enough
    near = curves.assign(loss=np.where(curves["candidate"] == "recipe 1", curves["loss"],
                                       4.6 * 0.9))  # fmt: skip
    assert rs.adopted(rs.judge(near, search), search) is None
