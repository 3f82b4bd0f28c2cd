"""Tests for smdnets.metrics on hand-computed maps (expected numbers worked out by hand)."""

import math

import numpy as np
import pytest
import torch

from smdnets.metrics import aggregate, bad, d1_kitti, epe, paper_metrics, soft_edge_error
from smdnets.sampling import boundary_mask

# GT with a vertical edge between cols 1 and 2 (edge pixels: cols 1 and 2, 6 pixels)
GT = torch.tensor([[1.0, 1, 5, 5], [1, 1, 5, 5], [1, 1, 5, 5]])
PRED = torch.tensor([[1.0, 3, 5, 5], [1, 1, 4, 5], [1, 2, 2, 5]])
# |err| = [[0,2,0,0],[0,0,1,0],[0,1,3,0]]: sum 7 over 12 pixels


def test_epe_bad_hand_computed():
    assert epe(PRED, GT).item() == pytest.approx(7 / 12)
    assert epe(PRED, GT, reduction="sum").item() == pytest.approx(7.0)
    assert epe(PRED, GT, reduction="none").shape == (12,)
    assert bad(PRED, GT, 1.0).item() == pytest.approx(100 * 2 / 12)  # errors 2 and 3
    assert bad(PRED, GT, 2.0).item() == pytest.approx(100 * 1 / 12)  # error 3
    assert bad(PRED, GT, 3.0).item() == 0.0  # strict >
    assert bad(PRED, GT, 1.0, reduction="sum").item() == 2


def test_see_hand_computed():
    # every 3x3 window around an edge pixel holds GT values {1, 5}: SEE = min(|1-p|, |5-p|)
    # edge preds (row-major): (0,1)=3 (0,2)=5 (1,1)=1 (1,2)=4 (2,1)=2 (2,2)=2
    # SEE3 = [2, 0, 0, 1, 1, 1]
    see = soft_edge_error(PRED, GT, k=3, reduction="none")
    assert see.tolist() == [2.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    assert soft_edge_error(PRED, GT, k=3).item() == pytest.approx(5 / 6)
    assert soft_edge_error(PRED, GT, k=5).item() == pytest.approx(5 / 6)
    # k = 1 is the plain error on edges: [2, 0, 0, 1, 1, 3]
    assert soft_edge_error(PRED, GT, k=1).item() == pytest.approx(7 / 6)


def test_see_k1_equals_abs_error_on_edges():
    g = torch.Generator().manual_seed(0)
    gt = (torch.rand(30, 40, generator=g) * 4).round() * 3
    pred = gt + torch.randn(30, 40, generator=g)
    edges = boundary_mask(gt)
    assert edges.sum() > 100
    see1 = soft_edge_error(pred, gt, k=1, reduction="none")
    assert torch.equal(see1, (gt - pred).abs()[edges])


def test_see_window_restricted_to_valid_and_image():
    gt = torch.tensor([[1.0, 1, 5, 9]])
    pred = torch.tensor([[1.0, 9, 9, 5]])
    # all valid: edges cols 1, 2, 3; windows {1,1,5} vs 9 -> 4, {1,5,9} vs 9 -> 0,
    # {5, 9} (clipped at the border) vs 5 -> 0
    assert soft_edge_error(pred, gt, reduction="none").tolist() == [4.0, 0.0, 0.0]
    # col 3 invalid: its pairs do not count (edges cols 1, 2) and 9 leaves col 2's window
    valid = torch.tensor([[True, True, True, False]])
    assert soft_edge_error(pred, gt, valid_mask=valid, reduction="none").tolist() == [4.0, 4.0]
    gt_nan = gt.clone()
    gt_nan[0, 3] = float("nan")  # NaN GT == invalid
    assert soft_edge_error(pred, gt_nan, reduction="none").tolist() == [4.0, 4.0]


def _see_reference(pred, gt, valid, edges, k):
    r = k // 2
    out = []
    h, w = gt.shape
    for i in range(h):
        for j in range(w):
            if not (edges[i, j] and valid[i, j]):
                continue
            best = math.inf
            for y in range(max(0, i - r), min(h, i + r + 1)):
                for x in range(max(0, j - r), min(w, j + r + 1)):
                    if valid[y, x]:
                        best = min(best, abs(gt[y, x] - pred[i, j]))
            out.append(best)
    return out


@pytest.mark.parametrize("k", [3, 5])
def test_see_matches_loop_reference_with_given_edges_and_batch(k):
    rng = np.random.default_rng(k)
    gt = rng.integers(0, 4, (2, 12, 15)).astype(np.float64) * 2.5
    pred = gt + rng.normal(0, 1.5, gt.shape)
    valid = rng.random(gt.shape) > 0.2
    edges = rng.random(gt.shape) > 0.6  # e.g. instance boundaries, not GT jumps
    got = soft_edge_error(pred, gt, k=k, valid_mask=valid, edges=edges, reduction="none")
    ref = [v for b in range(2) for v in _see_reference(pred[b], gt[b], valid[b], edges[b], k)]
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), np.array(ref), rtol=0, atol=1e-12)


def test_d1_kitti_hand_computed():
    gt = torch.tensor([[100.0, 100, 10, 10, 0]])
    pred = torch.tensor([[104.0, 106, 14, 10.4, 50]])
    valid = gt > 0
    # errors 4, 6, 4, 0.4; > 3 px: first three; > 5 % of gt (5, 5, 0.5): 6 and 4 -> 2 of 4
    assert d1_kitti(pred, gt, valid).item() == pytest.approx(50.0)


def test_paper_metrics_row_and_aggregate():
    row = paper_metrics(PRED, GT, d1=True)
    assert row["SEE3_avg"] == pytest.approx(5 / 6)
    assert row["SEE3_s1"] == pytest.approx(100 / 6)  # one SEE3 > 1 (the 2)
    assert row["SEE3_s2"] == 0.0
    assert row["EPE_avg"] == pytest.approx(7 / 12)
    assert row["EPE_s1"] == pytest.approx(100 * 2 / 12)
    assert row["EPE_s2"] == pytest.approx(100 * 1 / 12)
    assert row["EPE_s3"] == 0.0
    assert row["D1"] == 0.0
    assert row["n_edges"] == 6 and row["n_valid"] == 12
    flat = paper_metrics(torch.ones(3, 4) * 2.0, torch.ones(3, 4))  # no edge: SEE NaN
    assert math.isnan(flat["SEE3_avg"]) and flat["n_edges"] == 0 and flat["EPE_avg"] == 1.0
    empty = paper_metrics(PRED, torch.full((3, 4), float("nan")))
    assert math.isnan(empty["EPE_avg"]) and empty["n_valid"] == 0
    agg = aggregate([row, flat, empty, {"name": "x"}])
    assert agg["SEE3_avg"] == pytest.approx(5 / 6)  # nan-mean over the one image with edges
    assert agg["EPE_avg"] == pytest.approx((7 / 12 + 1.0) / 2)  # per-image means, then mean
    assert agg["n_images"] == 4 and agg["n_images_no_edges"] == 2
    assert agg["n_images_no_valid"] == 1 and agg["n_edges"] == 6


def test_paper_metrics_batch_and_numpy():
    rows = paper_metrics(np.stack([PRED.numpy()] * 2), np.stack([GT.numpy()] * 2))
    assert len(rows) == 2 and rows[1]["SEE3_avg"] == pytest.approx(5 / 6)


def test_empty_rules_and_errors():
    nan_gt = torch.full((2, 2), float("nan"))
    assert math.isnan(epe(torch.zeros(2, 2), nan_gt).item())
    assert epe(torch.zeros(2, 2), nan_gt, reduction="sum").item() == 0.0
    assert math.isnan(soft_edge_error(torch.zeros(2, 2), torch.zeros(2, 2)).item())
    with pytest.raises(ValueError, match="same shape"):
        epe(torch.zeros(2, 3), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="reduction"):
        epe(torch.zeros(2, 2), torch.zeros(2, 2), reduction="avg")
    with pytest.raises(ValueError, match="odd"):
        soft_edge_error(torch.zeros(2, 2), torch.zeros(2, 2), k=4)
    with pytest.raises(ValueError, match="valid_mask"):
        epe(torch.zeros(2, 2), torch.zeros(2, 2), valid_mask=torch.ones(3, 2, dtype=torch.bool))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    row = paper_metrics(PRED.cuda(), GT.cuda())
    assert row == pytest.approx(paper_metrics(PRED, GT))
