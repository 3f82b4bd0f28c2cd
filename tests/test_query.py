"""Tests for smdnets.query: the pixel-centre convention, bilinear sampling, dense prediction."""

import numpy as np
import pytest
import torch

from smdnets.mixture import MixtureParams
from smdnets.query import (
    dense_coords,
    normalized_to_pixel,
    pixel_to_normalized,
    predict_dense,
    sample_features,
)


def test_normalized_conversion_hand_values():
    c = torch.tensor([[0.0, 0.0], [32.0, 16.0], [16.0, 8.0], [0.5, 0.5]])
    u = pixel_to_normalized(c, (16, 32))
    torch.testing.assert_close(
        u, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [-1 + 1 / 32, -1 + 1 / 16]])
    )
    torch.testing.assert_close(normalized_to_pixel(u, (16, 32)), c)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_feature_pixel_centres_return_values_at_every_stride(dtype):
    """A (h, w) map on a 16x32 image: its pixel (i, j) centre is ((j+.5) s, (i+.5) s)."""
    torch.manual_seed(0)
    maps = [torch.randn(2, c, 16 // s, 32 // s, dtype=dtype) for c, s in ((3, 4), (2, 2), (1, 1))]
    for fm, s in zip(maps, (4, 2, 1)):
        h, w = fm.shape[-2:]
        ii, jj = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        coords = torch.stack([(jj + 0.5) * s, (ii + 0.5) * s], -1).reshape(1, -1, 2)
        got = sample_features(fm, coords.to(dtype).expand(2, -1, -1), (16, 32))
        want = fm.flatten(2).transpose(1, 2)  # (B, h*w, C) row-major
        tol = 1e-6 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(got, want, atol=tol, rtol=0)
    # All maps at once: concatenated in order, (B, N, sum C).
    coords = torch.tensor([[[2.0, 2.0], [30.0, 14.0]]], dtype=dtype).expand(2, -1, -1)
    both = sample_features(maps, coords, (16, 32))
    assert both.shape == (2, 2, 6)
    torch.testing.assert_close(both[0, 0, :3], maps[0][0, :, 0, 0])
    torch.testing.assert_close(both[1, 1, :3], maps[0][1, :, 3, 7])


def test_linear_interpolation_midway_and_border():
    fm = torch.tensor([[1.0, 3.0, 7.0], [5.0, 11.0, 13.0]]).reshape(1, 1, 2, 3)  # on a 4x6 image
    coords = torch.tensor(
        [
            [
                [2.0, 1.0],  # midway between centres (1, 1) and (3, 1): (1 + 3) / 2
                [2.0, 2.0],  # centre of the 4 pixels: (1 + 3 + 5 + 11) / 4
                [1.5, 1.0],  # 1/4 of the way: 1 + 0.25 * 2
                [0.0, 0.0],  # image corner: border value
                [6.0, 4.0],  # opposite corner: border value
            ]
        ]
    )
    got = sample_features(fm, coords, (4, 6)).squeeze()
    torch.testing.assert_close(got, torch.tensor([2.0, 5.0, 1.5, 1.0, 13.0]))


def test_coords_batch_broadcast():
    fm = torch.randn(3, 2, 4, 4)
    c = torch.rand(1, 5, 2) * 4
    torch.testing.assert_close(
        sample_features(fm, c, (4, 4)), sample_features(fm, c.expand(3, -1, -1), (4, 4))
    )


def test_gradcheck_wrt_maps_and_coords():
    torch.manual_seed(1)
    maps = [
        torch.randn(1, 2, 4, 8, dtype=torch.float64, requires_grad=True),
        torch.randn(1, 3, 8, 16, dtype=torch.float64, requires_grad=True),
    ]
    # Interior points away from pixel-centre lines (where bilinear weights have kinks).
    coords = torch.tensor(
        [[[3.1, 2.3], [9.7, 5.2], [20.3, 11.1], [27.4, 6.6]]], dtype=torch.float64
    ).requires_grad_(True)

    def fn(a, b, c):
        return sample_features([a, b], c, (16, 32))

    assert torch.autograd.gradcheck(fn, (*maps, coords))


def test_coords_outside_image_raise():
    fm = torch.randn(1, 1, 4, 8)
    for bad in ([8.5, 1.0], [-0.1, 1.0], [1.0, 4.2], [float("nan"), 1.0]):
        with pytest.raises(ValueError, match="inside the image"):
            sample_features(fm, torch.tensor([[bad]]), (4, 8))
    # Within the tolerance eps (1e-3 px) is accepted and treated as the border.
    out = sample_features(fm, torch.tensor([[[8.0005, -0.0005]]]), (4, 8))
    torch.testing.assert_close(out.squeeze(), fm[0, 0, 0, 7])
    with pytest.raises(ValueError, match=r"\(B, N, 2\)"):
        sample_features(fm, torch.zeros(1, 3), (4, 8))
    with pytest.raises(ValueError, match="image_size"):
        sample_features(fm, torch.zeros(1, 1, 2), (0, 8))


def test_dense_coords_hand_cases():
    c = dense_coords((2, 3), (4, 6))
    want = torch.tensor([[1.0, 1.0], [3.0, 1.0], [5.0, 1.0], [1.0, 3.0], [3.0, 3.0], [5.0, 3.0]])
    torch.testing.assert_close(c, want)
    # Non-integer factor: 3x2 output over a 2x2 image.
    c = dense_coords((3, 2), (2, 2), dtype=torch.float64)
    y = torch.tensor([1 / 3, 1.0, 5 / 3], dtype=torch.float64)
    want = torch.stack([torch.tensor([0.5, 1.5]).repeat(3).double(), y.repeat_interleave(2)], -1)
    torch.testing.assert_close(c, want)
    # Default image_size = out_size: plain pixel centres.
    torch.testing.assert_close(dense_coords((1, 2)), torch.tensor([[0.5, 0.5], [1.5, 0.5]]))


def _features_query(fm, image_size):
    def query(coords):
        f = sample_features(fm, coords, image_size)
        return {"a": f[..., 0] * 2 + 1, "b": torch.sin(f[..., 1]) + coords[..., 0]}

    return query


@pytest.mark.parametrize("chunk", [1, 7, 500, 1961, 10**6])
def test_predict_dense_chunked_equals_unchunked(chunk):
    torch.manual_seed(2)
    fm = torch.randn(1, 2, 5, 9)
    query = _features_query(fm, (10, 18))
    out_size = (37, 53)  # 1961 points: a prime-ish count no chunk divides; factor 3.7 / 2.94
    ref = query(dense_coords(out_size, (10, 18)).unsqueeze(0))
    got = predict_dense(query, out_size, (10, 18), chunk=chunk)
    assert set(got) == {"a", "b"}
    for k in ("a", "b"):
        assert got[k].shape == (1, *out_size)
        assert torch.equal(got[k].reshape(1, -1), ref[k]), k  # bitwise


def test_predict_dense_mixture_params_and_batch():
    def query(coords):
        x = coords[..., 0].expand(2, -1)
        return MixtureParams(mu1=x, b1=x + 1)

    got = predict_dense(query, (3, 4), (6, 8), chunk=5)
    assert isinstance(got, MixtureParams) and got.mu1.shape == (2, 3, 4)
    torch.testing.assert_close(got.mu1[1, 2], torch.tensor([1.0, 3.0, 5.0, 7.0]))
    torch.testing.assert_close(got.b1, got.mu1 + 1)
    assert got.mu2 is None


def test_predict_dense_writes_into_memmap(tmp_path):
    torch.manual_seed(3)
    fm = torch.randn(1, 2, 5, 9)
    query = _features_query(fm, (10, 18))
    out_size = (23, 41)
    mm = np.lib.format.open_memmap(tmp_path / "a.npy", mode="w+", dtype=np.float32, shape=out_size)
    res = predict_dense(query, out_size, (10, 18), chunk=100, outputs={"a": mm})
    assert set(res) == {"a"} and res["a"] is mm  # only the requested key is kept
    mm.flush()
    ref = predict_dense(query, out_size, (10, 18), chunk=10**6)["a"]
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), ref[0].numpy())
    # keys= adds a torch-allocated output beside the memmap.
    both = predict_dense(query, out_size, (10, 18), outputs={"a": mm}, keys=["a", "b"], chunk=64)
    assert isinstance(both["b"], torch.Tensor) and both["b"].shape == (1, *out_size)


def test_predict_dense_errors():
    def query(coords):
        return {"a": coords[..., 0]}

    with pytest.raises(ValueError, match="chunk"):
        predict_dense(query, (2, 2), chunk=0)
    with pytest.raises(ValueError, match="out_size"):
        predict_dense(query, (0, 2))
    with pytest.raises(ValueError, match="did not return"):
        predict_dense(query, (2, 2), keys=["z"])
    with pytest.raises(ValueError, match="shape"):
        predict_dense(query, (2, 2), outputs={"a": np.zeros((3, 2), np.float32)})
    with pytest.raises(TypeError, match="MixtureParams or a dict"):
        predict_dense(lambda c: c, (2, 2))


def test_chunk_bytes_sets_points_per_call():
    from smdnets.head import SMDHead
    from smdnets.query import DEFAULT_CHUNK, DEFAULT_CHUNK_BYTES, chunk_points, resolve_chunk

    paper = SMDHead(96, hidden=(1024, 512, 256, 128))
    cpu = SMDHead(32, hidden=(256, 128, 64))
    # widest layer of the paper head: x 96 + previous 1024 + concat 1120 + 2 x 512, float32
    assert paper.bytes_per_point() == 4 * (96 + 1024 + 1120 + 1024)
    assert paper.bytes_per_point(torch.float64) == 2 * paper.bytes_per_point()
    assert chunk_points(paper.bytes_per_point()) == 5120  # 64 MiB / 13056 B, multiple of 256
    assert chunk_points(cpu.bytes_per_point()) == 19968
    assert chunk_points(1000, 10) == 1 and chunk_points(10, 1000) == 100
    assert resolve_chunk(None, None, None) == DEFAULT_CHUNK
    assert resolve_chunk(77, None, 13056) == 77  # an explicit chunk wins
    assert resolve_chunk(None, None, 2**20) == DEFAULT_CHUNK_BYTES // 2**20
    for bad in ((5, 100, 10), (None, 100, None), (0, None, None), (None, 0, 8)):
        with pytest.raises(ValueError):
            resolve_chunk(*bad)


def test_predict_dense_chunk_bytes_equals_chunk():
    torch.manual_seed(2)
    fm = torch.randn(1, 2, 5, 9)
    query = _features_query(fm, (10, 18))
    calls = []

    def counted(coords):
        calls.append(coords.shape[1])
        return query(coords)

    got = predict_dense(counted, (37, 53), (10, 18), chunk_bytes=4096, bytes_per_point=8)
    assert calls[0] == 512 and len(calls) == 4  # 4096 B / 8 B per point, 1961 points
    ref = predict_dense(query, (37, 53), (10, 18), chunk=512)
    assert torch.equal(got["a"], ref["a"])


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_maps_keep_subpixel_coords(dtype):
    """AMP features: the coords must not be rounded to the map's dtype (bf16 moved them ~1 px)."""
    import math

    w, h = 512, 16
    x = torch.arange(w) + 0.5
    fm = torch.sin(2 * math.pi * x / 4.0).expand(1, 1, h, w).contiguous()  # period 4 px
    g = torch.Generator().manual_seed(0)
    coords = torch.stack([torch.rand(1000, generator=g) * w, torch.rand(1000, generator=g) * h], -1)
    ref = sample_features(fm, coords[None], (h, w))
    got = sample_features(fm.to(dtype), coords[None], (h, w))
    assert got.dtype == torch.float32
    # only the map's own rounding remains (bf16: 2^-8 relative), not a coordinate error
    assert float((got - ref).abs().max()) < 1e-2
