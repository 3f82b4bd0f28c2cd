"""Real-data tables (smdnets.paper.tables.real, real_data, kitti_submission): data roots, the
KITTI split / preparation / sparse edges, the Middlebury set-up, the plans' rows, the KITTI
submission writer, and (slow) the tiny end-to-end Tables 5 and 7 on the real samples."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from smdnets.boundaries import boundary_mask
from smdnets.data import create_dataset
from smdnets.data.io import read_disparity, write_kitti_png
from smdnets.engine import experiments
from smdnets.engine.builders import build_model
from smdnets.engine.checkpoint import save_checkpoint
from smdnets.engine.config import get_preset, to_dict
from smdnets.paper.book import repository
from smdnets.paper.tables import kitti_submission, real_data
from smdnets.paper.tables import real as real_tables
from smdnets.paper.tables.reported import paper_rows

REPO = Path(__file__).resolve().parents[1]


def fake_run(tmp_path, preset: str, profile: str = "tiny"):
    config = get_preset(preset, profile)
    torch.manual_seed(0)
    model = build_model(config).eval()
    run_dir = tmp_path / preset
    run_dir.mkdir(parents=True, exist_ok=True)
    save_checkpoint(run_dir / "checkpoint.pt", {"model": model.state_dict(),
                                                "config": to_dict(config)})  # fmt: skip
    return experiments.Run(dir=run_dir, config=config)


# ---------------------------------------------------------------------------------------------
# Data roots


def test_resolve_data_root_order(tmp_path, monkeypatch):
    monkeypatch.delenv("SMDNETS_DATA_ROOT", raising=False)
    root, how = real_data.resolve_data_root(tmp_path)
    assert root == tmp_path.resolve() and "data_root parameter" in how
    monkeypatch.setenv("SMDNETS_DATA_ROOT", str(tmp_path))
    assert real_data.resolve_data_root()[1].startswith("$SMDNETS_DATA_ROOT")
    monkeypatch.setenv("SMDNETS_DATA_ROOT", "")  # the Makefile passes an empty DATA_ROOT
    root, how = real_data.resolve_data_root()  # the samples shipped in the repository
    assert root == REPO / "data_scripts" / "samples" and "data_scripts/samples" in how
    # an installed wheel has no source tree, hence no samples: the error says what to pass
    monkeypatch.setattr(repository, "source_root", lambda: None)
    with pytest.raises(FileNotFoundError, match="data_root"):
        real_data.resolve_data_root()
    with pytest.raises(FileNotFoundError, match="not a directory"):
        real_data.resolve_data_root(tmp_path / "nope")


def test_dataset_root(realdata, tmp_path):
    assert real_data.dataset_root(realdata, "kitti2015") == realdata / "kitti2015"
    assert real_data.dataset_root(realdata, "middlebury") == realdata / "middlebury2014"
    kitti = realdata / "kitti2015"
    assert real_data.dataset_root(kitti, "kitti2015") == kitti  # the dataset folder itself
    with pytest.raises(FileNotFoundError, match="training/image_2"):
        real_data.dataset_root(tmp_path, "kitti2015")
    with pytest.raises(ValueError, match="valid"):
        real_data.dataset_root(realdata, "eth3d")


# ---------------------------------------------------------------------------------------------
# KITTI


def _fake_kitti(root, frames):
    for sub in ("image_2", "image_3", "disp_occ_0"):
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
        for f in frames:
            (root / "training" / sub / f"{f}_10.png").write_bytes(b"")
    return root


def test_kitti_split_holds_out_a_sample_frame(realdata):
    split = real_data.kitti_split(realdata / "kitti2015")
    assert (split.train, split.val, split.shipped) == (["000000"], ["000046"], False)
    assert "held-out 000046" in split.how


def test_kitti_split_uses_the_shipped_lists(tmp_path):
    from smdnets.data.kitti import shipped_split

    train, val = shipped_split("kitti2015_train"), shipped_split("kitti2015_val")
    assert len(train) == 160 and len(val) == 40 and not set(train) & set(val)
    root = _fake_kitti(tmp_path, train[:3] + val[:2])
    split = real_data.kitti_split(root)
    assert split.shipped and split.train == sorted(train[:3]) and split.val == sorted(val[:2])
    with pytest.raises(ValueError, match=">= 2 frames"):
        real_data.kitti_split(_fake_kitti(tmp_path / "one", train[:1]))


def test_kitti_crop_box():
    valid = np.zeros((375, 1242), dtype=bool)
    valid[142:] = True
    top, width = real_data.kitti_crop_box(valid, multiple=4, min_height=128)
    assert width == 1240 and (375 - top) % 4 == 0 and 139 <= top <= 142
    # a taller training crop keeps more rows (here all but the H % 4 top rows)
    top, _ = real_data.kitti_crop_box(valid, multiple=4, min_height=372)
    assert top == 3
    top, width = real_data.kitti_crop_box(valid, multiple=1, min_height=0)
    assert (top, width) == (142, 1242)


def test_prepare_kitti_root_crops_exactly(realdata, tmp_path):
    src = realdata / "kitti2015"
    dst = real_data.prepare_kitti_root(src, ["000000"], tmp_path / "prep", multiple=4,
                                        min_height=128)  # fmt: skip
    meta = json.loads((dst / ".complete").read_text())
    top, width = meta["boxes"]["000000"]
    assert sorted(p.name for p in (dst / "training" / "image_2").iterdir()) == ["000000_10.png"]
    d0, v0 = read_disparity(src / "training" / "disp_occ_0" / "000000_10.png")
    d1, v1 = read_disparity(dst / "training" / "disp_occ_0" / "000000_10.png")
    assert d1.shape[0] % 4 == 0 and d1.shape[1] % 4 == 0 and d1.shape[0] >= 128
    np.testing.assert_array_equal(d1, d0[top:, :width])
    np.testing.assert_array_equal(v1, v0[top:, :width])
    # the training pipeline's integer-factor crop now works at input_scale 0.25
    ds = create_dataset("kitti2015", dst, "all", input_scale=0.25)
    assert ds.frames == ["000000"] and ds[0].scale == 4.0
    assert real_data.prepare_kitti_root(src, ["000000"], dst) == dst  # reused when complete


def test_jump_edges_bridge_the_gaps_of_sparse_gt():
    disp = torch.zeros(9, 12)
    valid = torch.zeros(9, 12, dtype=bool)
    disp[:, :4], valid[:, :4] = 2.0, True  # background, then a 2-px gap without GT
    disp[:, 6:], valid[:, 6:] = 9.0, True  # foreground
    assert not boundary_mask(disp, threshold=1.0, valid=valid).any()  # 4-neighbours: nothing
    edges = real_data.jump_edges(disp, valid, threshold=1.0, window=7)
    cols = edges.any(0).nonzero().flatten().tolist()
    assert cols == [3, 6]  # within 3 px (half the window) of the other side, both sides
    wide = real_data.jump_edges(disp, valid, threshold=1.0, window=9)
    assert wide.any(0).nonzero().flatten().tolist() == [2, 3, 6, 7]
    assert not (edges & ~valid).any()
    assert not real_data.jump_edges(disp, valid, window=3).any()
    with pytest.raises(ValueError, match="odd"):
        real_data.jump_edges(disp, valid, window=4)


def test_sparse_jump_edges_transform_keeps_instance_edges(realdata):
    t = real_data.SparseJumpEdges()
    ds = create_dataset("kitti2015", realdata / "kitti2015", "val", frames=["000046"],
                        input_scale=0.25, transform=t)  # fmt: skip
    s = ds[0]
    assert s.edges is not None and 0 < int(s.edges.sum()) < int(s.valid.sum())
    assert repr(t) == "SparseJumpEdges(threshold=1, window=7)"
    marked = dataclasses.replace(s, edges=torch.zeros_like(s.valid))
    assert t(marked).edges.sum() == 0


def test_kitti_edge_source(realdata, tmp_path):
    assert "disparity jumps" in real_data.kitti_edge_source(realdata / "kitti2015", ["000046"])
    (tmp_path / "training" / "instance").mkdir(parents=True)
    (tmp_path / "training" / "instance" / "000046_10.png").write_bytes(b"")
    assert real_data.kitti_edge_source(tmp_path, ["000046"]).startswith("instance boundaries")
    assert "1 of 2" in real_data.kitti_edge_source(tmp_path, ["000046", "000000"])


# ---------------------------------------------------------------------------------------------
# Middlebury and the plans


def test_middlebury_setup(realdata):
    root = realdata / "middlebury2014"
    assert real_data.middlebury_setup(root, "tiny") == ("trainingQ", 0.25)
    assert real_data.middlebury_setup(root, "cpu") == ("trainingQ", 0.25)
    # paper prefers F at x0.25 (Q-size input); only Q ships in the samples: Q at x1
    assert real_data.middlebury_setup(root, "paper") == ("trainingQ", 1.0)


def _check_rows(plan, table):
    paper = paper_rows(table)
    keys = ["split", "mode", "backbone", "variant"]
    ours = {tuple(getattr(r, k) for k in keys) for r in plan.rows}
    theirs = set(paper[keys].itertuples(index=False, name=None))
    assert ours == theirs


def test_table7_plan(realdata, tmp_path):
    plan = real_tables.table7_plan(profile="tiny", data_root=realdata, runs_dir=tmp_path)
    _check_rows(plan, "table7")
    assert [r.preset for r in plan.rows] == ["psm-original", "psm-ce-sm", "psm-bimodal-dda10"]
    assert all(r.dataset == "middlebury" and r.eval_split == "trainingQ" for r in plan.rows)
    assert plan.rows[0].dataset_kw == {"root": str(realdata / "middlebury2014"),
                                       "input_scale": 0.25}  # fmt: skip
    assert plan.store is None and plan.overrides == {} and "8 scenes" in plan.data["split"]


def test_table5_plan_on_the_samples(realdata, tmp_path, monkeypatch):
    monkeypatch.setenv("SMDNETS_DATA", str(tmp_path / "data"))
    plan = real_tables.table5_plan(profile="tiny", data_root=realdata, runs_dir=tmp_path)
    _check_rows(plan, "table5")
    parents = ("psm-original", "psm-ce-sm", "psm-bimodal-dda10")
    assert [r.preset for r in plan.rows] == [f"{p}-kitti-ft" for p in parents]
    kw = plan.rows[0].dataset_kw
    assert kw["frames"] == ["000046"] and kw["input_scale"] == 0.25
    assert isinstance(kw["transform"], real_data.SparseJumpEdges)
    assert plan.overrides["data.train_split"] == "all"
    prepared = plan.overrides["data.root"]
    assert prepared.startswith(str(tmp_path / "data"))
    assert create_dataset("kitti2015", prepared, "all").frames == ["000000"]
    assert plan.store.parent == tmp_path.resolve() and plan.store.name.startswith("kitti2015-")
    assert plan.data["val_frames"] == ["000046"] and "disparity jumps" in plan.data["edges"]


# ---------------------------------------------------------------------------------------------
# Table 6


def test_paper_table6():
    t6 = kitti_submission.paper_table6()
    assert t6.shape == (6, 6) and list(t6.columns)[:3] == ["D1_all_bg", "D1_all_fg", "D1_all_all"]
    assert t6.loc[("psm", "+Ours"), "D1_all_all"] == 2.08


def test_write_kitti_submission_layout_and_units(realdata, tmp_path):
    run = fake_run(tmp_path, "psm-bimodal-dda10-kitti-ft")
    root = realdata / "kitti2015"
    with pytest.raises(FileNotFoundError, match="testing"):
        kitti_submission.write_kitti_submission(run, root, tmp_path / "sub")
    df = kitti_submission.write_kitti_submission(run, root, tmp_path / "sub", part="training",
                                           frames=["000046"])  # fmt: skip
    assert list(df["frame"]) == ["000046"]
    png = tmp_path / "sub" / "disp_0" / "000046_10.png"
    pred, ok = read_disparity(png)
    assert pred.shape == (375, 1242)
    # full-resolution px: max_disp (64 input px) x the 4.006 input factor, clipped to uint16/256
    assert 0 <= pred.max() <= 65535 / 256 and ok.all()
    d1 = kitti_submission.submission_d1(tmp_path / "sub", root)
    assert list(d1["frame"]) == ["000046"] and 0 <= d1["D1_all"].iloc[0] <= 100


def test_submission_d1_is_zero_for_the_gt(realdata, tmp_path):
    root = realdata / "kitti2015"
    gt, valid = read_disparity(root / "training" / "disp_occ_0" / "000046_10.png")
    write_kitti_png(tmp_path / "disp_0" / "000046_10.png", gt, valid)
    d1 = kitti_submission.submission_d1(tmp_path, root)
    assert d1["D1_all"].iloc[0] == 0 and d1["EPE"].iloc[0] < 1 / 256


# ---------------------------------------------------------------------------------------------
# End to end (trains tiny runs)


@pytest.mark.slow
def test_tables_5_and_7_tiny_end_to_end(realdata, tmp_path, monkeypatch):
    from smdnets.paper.tables.claims import claims_real
    from smdnets.paper.tables.reported import side_by_side

    monkeypatch.setenv("SMDNETS_DATA", str(tmp_path / "data"))
    common = {"optim.steps": 2, "optim.ckpt_every": 2, "optim.milestones": (1,)}
    plan = real_tables.table7_plan(profile="tiny", data_root=realdata, runs_dir=tmp_path)
    plan.overrides.update(common)
    plan.rows = [
        dataclasses.replace(r, dataset_kw={**r.dataset_kw, "scenes": ["Recycle"]})
        for r in plan.rows
    ]
    df = real_tables.reproduce_real(plan, profile="tiny", runs_dir=tmp_path)
    assert set(df["variant"]) == {"original", "+CE+SM", "+Ours"}
    assert (df["n_images"] == 1).all()
    wide = side_by_side(df, "table7")
    assert (
        wide[("SEE3_avg", "paper")].notna().all() and wide[("EPE_avg", "reproduced")].notna().all()
    )
    # the claim says exactly what the reproduced numbers say, whichever way they point
    claim = claims_real(df, "table7")[0]
    value = df.set_index(["metric", "variant"])["value"]
    expected = all(value[(k, "+Ours")] < value[(k, "original")] for k in ("SEE3_avg", "SEE5_avg"))
    assert claim.held is expected and f"{value[('SEE3_avg', '+Ours')]:.2f}" in claim.evidence
    # cached: same numbers; another scene list (same split key) is recomputed
    again = real_tables.reproduce_real(plan, profile="tiny", runs_dir=tmp_path)
    pd.testing.assert_frame_equal(df, again)
    plan.rows = [
        dataclasses.replace(r, dataset_kw={**r.dataset_kw, "scenes": ["Recycle", "ArtL"]})
        for r in plan.rows
    ]
    assert (
        real_tables.reproduce_real(plan, profile="tiny", runs_dir=tmp_path)["n_images"] == 2
    ).all()
    # Table 5: fine-tune (2 steps) on 000000 from the parents, validate on 000046
    plan5 = real_tables.table5_plan(profile="tiny", data_root=realdata, runs_dir=tmp_path)
    plan5.overrides.update(common)
    df5 = real_tables.reproduce_real(plan5, profile="tiny", runs_dir=tmp_path)
    assert (df5["n_images"] == 1).all() and np.isfinite(df5["value"]).all()
    runs = real_tables.plan_runs(plan5, profile="tiny", runs_dir=tmp_path)
    prov = real_tables.provenance_real(plan5, runs)
    assert (prov["evaluated pairs"] == "000046").all()
    # the config names the parent preset (not a path), so moving the store keeps every run key
    assert (prov["init_from"] == "psm-bimodal-dda10").any() and not prov["init_from"].str.contains(
        "/"
    ).any()
    moved = tmp_path.parent / f"{tmp_path.name}-moved"
    shutil.copytree(tmp_path, moved, symlinks=True)
    plan5m = real_tables.table5_plan(profile="tiny", data_root=realdata, runs_dir=moved)
    plan5m.overrides.update(common)
    runs_m = real_tables.plan_runs(plan5m, profile="tiny", runs_dir=moved)
    assert {v: r.dir.name for v, r in runs_m.items()} == {v: r.dir.name for v, r in runs.items()}
    assert all(moved in r.dir.parents for r in runs_m.values())
    # the default store (runs_dir None): parents are trained in it, never inside the KITTI
    # store, where every run is a fine-tuning
    monkeypatch.setenv("SMDNETS_RUNS", str(tmp_path.parent / f"{tmp_path.name}-default"))
    plan5d = real_tables.table5_plan(profile="tiny", data_root=realdata)
    plan5d.overrides.update(common)
    runs_d = real_tables.plan_runs(plan5d, profile="tiny")
    store = next(iter(runs_d.values())).dir.parent
    inits = [json.loads((d / "config.json").read_text())["optim"]["init_from"]
             for d in store.iterdir() if (d / "config.json").is_file()]  # fmt: skip
    assert len(inits) == len(runs_d) and all(inits)


def test_real_tables_re_exports_only_what_the_kitti_notebook_reaches():
    # notebooks/table5_6_kitti.ipynb calls realtables.<Table 6 name>; nothing else is re-exported
    for name in ("SUBMISSION_FOLDERS", "paper_table6", "submission_d1", "write_kitti_submission"):
        assert getattr(real_tables, name) is getattr(kitti_submission, name)
    assert not hasattr(real_tables, "jump_edges") and not hasattr(real_tables, "_parent_store")
    assert real_tables.SUBMISSION_FOLDERS == {
        "original": "psm_original", "+CE+SM": "psm_ce_sm", "+Ours": "psm_smd"
    }  # fmt: skip
    assert set(real_tables.__all__) == {
        "KITTI_SPLIT_LABEL", "MIDDLEBURY_SPLIT_LABEL", "RealPlan", "TABLE5_PRESETS",
        "TABLE7_PRESETS", "evaluate_real_row", "plan_runs", "plan_store", "profile_note",
        "provenance_real", "reproduce_real", "table5_plan", "table7_plan",
    }  # fmt: skip
