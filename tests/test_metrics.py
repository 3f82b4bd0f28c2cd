"""Tests for smdnets.metrics on hand-computed maps (expected numbers worked out by hand)."""

import math
import sys

import numpy as np
import pytest
import torch

from smdnets.boundaries import boundary_mask
from smdnets.metrics import (
    aggregate,
    bad,
    d1_kitti,
    epe,
    epe_and_bad,
    paper_metrics,
    soft_edge_error,
)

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


def test_epe_and_bad_hand_computed():
    mean, rates = epe_and_bad(PRED, GT)  # errors 2, 1, 1, 3 over 12 pixels
    assert mean.item() == pytest.approx(7 / 12)
    torch.testing.assert_close(rates, torch.tensor([100 * 2 / 12, 100 / 12, 0.0]))
    ok = torch.ones_like(GT, dtype=torch.bool)
    ok[2, 2] = False  # drop the 3 px error: 4 px over 11 pixels, nothing above 2 px
    mean, rates = epe_and_bad(PRED, GT, thresholds=(0.5, 2.0), valid_mask=ok)
    assert mean.item() == pytest.approx(4 / 11)
    torch.testing.assert_close(rates, torch.tensor([100 * 3 / 11, 0.0]))
    with pytest.raises(ValueError, match="thresholds"):
        epe_and_bad(PRED, GT, thresholds=())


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


# ------------------------------------------- masked reductions vs simple gather references


def _random_case(shape, seed, dtype=np.float32):
    """Random GT with NaN/inf GT, a random valid mask and a few NaN predictions."""
    rng = np.random.default_rng(seed)
    gt = (rng.integers(0, 6, shape) * 2.0 + rng.random(shape) * 0.5).astype(dtype)
    pred = (gt + rng.normal(0, 2.0, shape)).astype(dtype)
    gt[rng.random(shape) < 0.05] = np.nan
    gt[rng.random(shape) < 0.02] = np.inf
    pred[rng.random(shape) < 0.01] = np.nan  # at valid pixels these propagate (model bug)
    valid = rng.random(shape) > 0.15
    return pred, gt, valid


def _ref_valid(gt, valid):
    return np.isfinite(gt) & valid


@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (40, 53), (3, 17, 21)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_epe_bad_d1_match_gather_reference(shape, dtype):
    pred, gt, valid = _random_case(shape, sum(shape), dtype)
    pred = np.where(np.isnan(pred), gt, pred)  # no NaN pred here: finite means to compare
    v = _ref_valid(gt, valid)
    err = np.abs(pred[v].astype(np.float64) - gt[v])
    n = v.sum()
    got = epe(pred, gt, valid).item()
    if n == 0:
        assert math.isnan(got)
    else:
        assert got == pytest.approx(err.mean(), rel=1e-6, abs=1e-7)
    assert epe(pred, gt, valid, reduction="sum").item() == pytest.approx(err.sum(), rel=1e-6)
    none = epe(pred, gt, valid, reduction="none")
    np.testing.assert_allclose(none.numpy(), np.abs(pred[v] - gt[v]), rtol=0, atol=0)
    for t in (0.5, 1.0, 2.0, 3.0):
        assert bad(pred, gt, t, valid, reduction="sum").item() == int((err > t).sum())
        want = 100.0 * (err > t).sum() / n if n else math.nan
        assert bad(pred, gt, t, valid).item() == pytest.approx(want, rel=1e-6, nan_ok=True)
        assert torch.equal(bad(pred, gt, t, valid, reduction="none"), torch.from_numpy(err > t))
    out = (err > 3) & (err > 0.05 * np.abs(gt[v]))
    want = 100.0 * out.sum() / n if n else math.nan
    assert d1_kitti(pred, gt, valid).item() == pytest.approx(want, rel=1e-6, nan_ok=True)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_all_metrics_equal_previous_implementation(seed):
    """The rewrite returns the previous values (bench_reference keeps the previous code)."""
    from smdnets.bench import reference as ref

    pred, gt, valid = _random_case((37, 61), seed)
    p, g, v = (torch.from_numpy(a) for a in (pred, gt, valid))
    for red in ("mean", "sum", "none"):
        a, b = epe(p, g, v, reduction=red), ref.epe(p, g, v, reduction=red)
        torch.testing.assert_close(a, b, rtol=1e-6, atol=0, equal_nan=True)
        for t in (1.0, 2.0):
            assert torch.equal(bad(p, g, t, v, reduction=red), ref.bad(p, g, t, v, reduction=red))
        for k in (1, 3, 5):
            for center in (True, False):
                kw = dict(reduction=red, require_valid_center=center)
                a = soft_edge_error(p, g, k, v, **kw)
                b = ref.soft_edge_error(p, g, k, v, **kw)
                torch.testing.assert_close(a, b, rtol=1e-6, atol=0, equal_nan=True)
    assert torch.equal(d1_kitti(p, g, v), ref.d1_kitti(p, g, v))
    edges = torch.from_numpy(np.random.default_rng(seed).random(gt.shape) > 0.7)
    for e in (None, edges):
        new, old = paper_metrics(p, g, v, e, d1=True), ref.paper_metrics(p, g, v, e, d1=True)
        assert list(new) == list(old)
        assert new == pytest.approx(old, rel=1e-6, nan_ok=True)
    # batch rows, and the torch code path (pred requiring grad) gives the same numbers
    gb, pb, vb = (torch.stack([x, x.flip(0)]) for x in (g, p, v))
    rows, old = paper_metrics(pb, gb, vb), ref.paper_metrics(pb, gb, vb)
    assert [r == pytest.approx(o, rel=1e-6, nan_ok=True) for r, o in zip(rows, old)] == [1, 1]
    pg = p.clone().requires_grad_()
    for k in (3, 5):
        torch.testing.assert_close(soft_edge_error(pg, g, k, v, reduction="none").detach(),
                                   soft_edge_error(p, g, k, v, reduction="none"),
                                   equal_nan=True)  # fmt: skip
    torch.testing.assert_close(epe(pg, g, v).detach(), epe(p, g, v), rtol=1e-6, atol=0,
                               equal_nan=True)  # fmt: skip


def test_nan_prediction_rules_hand_computed():
    gt = torch.tensor([[1.0, 2.0, float("nan"), 4.0]])
    pred = torch.tensor([[1.5, float("nan"), 7.0, 9.0]])
    # valid: cols 0, 1, 3; the NaN prediction at col 1 propagates to the mean ...
    assert math.isnan(epe(pred, gt).item())
    # ... but is never "bad" (|NaN| > t is False): bad pixels {col 3 (error 5)} of 3 valid
    assert bad(pred, gt, 1.0).item() == pytest.approx(100 / 3)
    assert bad(pred, gt, 1.0, reduction="sum").item() == 1
    # the invalid col 2 has a finite error (5) that must not count
    ok = torch.tensor([[True, False, True, True]])
    assert epe(pred, gt, ok).item() == pytest.approx((0.5 + 5.0) / 2)
    assert epe(pred, gt, ok, reduction="sum").item() == pytest.approx(5.5)


def test_epe_and_see_stay_differentiable():
    pred = PRED.clone().requires_grad_()
    epe(pred, GT).backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0
    pred.grad = None
    soft_edge_error(pred, GT).backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0


def test_fused_blocks_boundaries_views_and_empty(monkeypatch):
    import smdnets.masked as masked

    pred, gt, valid = _random_case((2, 23, 31), 7)
    v = _ref_valid(gt, valid)
    err = np.abs(pred[v].astype(np.float64) - gt[v])
    for block in (1, 7, 64, 1 << 16):  # blocks that split rows, images and the NaN pixels
        monkeypatch.setattr(masked, "_BLOCK", block)
        assert math.isnan(epe(pred, gt, valid).item())  # NaN predictions propagate
        ok = ~np.isnan(pred)
        e2 = np.abs(pred[v & ok].astype(np.float64) - gt[v & ok])
        assert epe(pred, gt, valid & ok).item() == pytest.approx(e2.mean(), rel=1e-6)
        assert epe(pred, gt, valid & ok, reduction="sum").item() == pytest.approx(e2.sum(), 1e-6)
        mean, rates = epe_and_bad(pred, gt, (-1.0, 0.5, 2.0), valid & ok)
        assert mean.item() == pytest.approx(e2.mean(), rel=1e-6)
        want = [100.0, *(100 * (e2 > t).mean() for t in (0.5, 2.0))]  # -1: every valid pixel
        np.testing.assert_allclose(rates.numpy(), want, rtol=1e-6)
        assert math.isnan(epe_and_bad(pred, gt, valid_mask=valid)[0].item())
        for t in (0.5, 2.0):
            assert bad(pred, gt, t, valid, reduction="sum").item() == int((err > t).sum())
            assert bad(pred, gt, t, valid).item() == pytest.approx(100 * (err > t).mean(), 1e-6)
    # non-contiguous views (transposed) give the same numbers as contiguous copies
    pt, gtt, vt = (torch.from_numpy(a[0]).t() for a in (pred, gt, valid & ~np.isnan(pred)))
    assert epe(pt, gtt, vt).item() == epe(pt.contiguous(), gtt.contiguous(), vt.contiguous()).item()
    assert bad(pt, gtt, 1.0, vt).item() == bad(pt.contiguous(), gtt.contiguous(), 1.0, vt).item()
    empty = torch.zeros(0, 4)
    assert math.isnan(epe(empty, empty).item()) and epe(empty, empty, reduction="sum") == 0
    assert (
        math.isnan(bad(empty, empty, 1.0).item()) and bad(empty, empty, 1.0, reduction="sum") == 0
    )


def test_torch_code_path_matches_numpy_path(monkeypatch):
    """CUDA tensors take the torch code path: run it on CPU by disabling the numpy views."""
    import smdnets.sampling as sampling

    pred, gt, valid = _random_case((29, 43), 11)
    p, g, v = (torch.from_numpy(a) for a in (pred, gt, valid))
    edges = torch.from_numpy(np.random.default_rng(2).random(gt.shape) > 0.8)
    fast = {
        "row": paper_metrics(p, g, v, d1=True),
        "row_e": paper_metrics(p, g, v, edges),
        "epe": [epe(p, g, v, reduction=r) for r in ("mean", "sum", "none")],
        "bad": [bad(p, g, 1.0, v, reduction=r) for r in ("mean", "sum", "none")],
        "epe_and_bad": epe_and_bad(p, g, (0.5, 1.0, 3.0), v),
        "d1": d1_kitti(p, g, v),
        "see": [
            soft_edge_error(p, g, k, v, reduction="none", require_valid_center=c)
            for k in (3, 5)
            for c in (True, False)
        ],  # fmt: skip
        "mask": boundary_mask(g, 1.0, v),
        "dda": sampling.dda_points(g, 500, valid=v, generator=torch.Generator().manual_seed(0)),
    }
    import smdnets.arrays as arrays

    # every module that calls the helper holds its own binding of it: patch each of them
    users = [m for name, m in sorted(sys.modules.items()) if name.startswith("smdnets.")
             and getattr(m, "cpu_view", None) is arrays.cpu_view]  # fmt: skip
    names = {m.__name__ for m in users}
    assert {"smdnets.boundaries", "smdnets.masked", "smdnets.metrics", "smdnets.sampling"} <= names
    calls = []
    for module in users:
        monkeypatch.setattr(module, "cpu_view", lambda t: calls.append(1))
    import smdnets.masked as masked

    assert masked.fused_stats(p, g, v) is None  # the torch path is the one under test
    assert paper_metrics(p, g, v, d1=True) == pytest.approx(fast["row"], rel=1e-6, nan_ok=True)
    assert paper_metrics(p, g, v, edges) == pytest.approx(fast["row_e"], rel=1e-6, nan_ok=True)
    for a, b in zip([epe(p, g, v, reduction=r) for r in ("mean", "sum", "none")], fast["epe"]):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=0, equal_nan=True)
    for a, b in zip([bad(p, g, 1.0, v, reduction=r) for r in ("mean", "sum", "none")], fast["bad"]):
        assert torch.equal(a.cpu(), b)
    for a, b in zip(epe_and_bad(p, g, (0.5, 1.0, 3.0), v), fast["epe_and_bad"]):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=0, equal_nan=True)
    assert torch.equal(d1_kitti(p, g, v), fast["d1"])
    see = [soft_edge_error(p, g, k, v, reduction="none", require_valid_center=c)
           for k in (3, 5) for c in (True, False)]  # fmt: skip
    for a, b in zip(see, fast["see"]):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)
    calls.clear()
    assert torch.equal(boundary_mask(g, 1.0, v), fast["mask"])
    assert calls  # boundary_mask asked for a view and took the torch path
    c, val = sampling.dda_points(g, 500, valid=v, generator=torch.Generator().manual_seed(0))
    ok = v & torch.isfinite(g)
    assert ok[c[:, 1].long(), c[:, 0].long()].all() and torch.isfinite(val).all()
