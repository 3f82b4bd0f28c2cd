"""Continuous query coordinates: bilinear feature lookup (psi, Eq. 2) and chunked dense prediction.

ONE coordinate convention is used throughout the package. A point is ``(x, y)`` in PIXELS of a
stated grid of size ``(H, W)``: pixel (row i, column j) covers ``[j, j+1) x [i, i+1)`` and its
centre is ``(j + 0.5, i + 0.5)``; the grid spans ``[0, W] x [0, H]``. The normalized coordinate
used by :func:`torch.nn.functional.grid_sample` is ``u = 2 x / W - 1`` (``v = 2 y / H - 1``)
with ``align_corners=False``. Every feature map covers the same image extent whatever its
resolution, so a point has the same normalized coordinate in all of them, and querying at the
centre of a feature pixel returns that pixel's value exactly. Points within half a feature pixel
of the border use ``padding_mode="border"`` (the border value). The paper writes the domain as
``[0, W-1]`` (Sec. 3.2); the half-pixel convention is used here because it makes maps of
different resolutions (input, features, 4x ground truth) align exactly: ``x_in = x_gt / f``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from smdnets.arrays import to_numpy
from smdnets.mixture import MixtureParams

__all__ = [
    "DEFAULT_CHUNK",
    "DEFAULT_CHUNK_BYTES",
    "check_coords",
    "chunk_points",
    "dense_coords",
    "normalized_to_pixel",
    "pixel_to_normalized",
    "predict_dense",
    "resolve_chunk",
    "sample_features",
]

_FIELDS = ("mu1", "b1", "mu2", "b2", "pi")


#: Query points per call of :func:`predict_dense` when neither ``chunk`` nor a per-point size
#: for ``chunk_bytes`` is given (a query function of unknown cost).
DEFAULT_CHUNK = 8192

#: Activation memory per head call, bytes (:meth:`smdnets.model.SMDNet.predict`,
#: ``smdnets predict --chunk-bytes``). The points per call follow from the head's widest layer
#: and dtype (:meth:`smdnets.head.SMDHead.bytes_per_point`, :func:`chunk_points`): 64 MiB is
#: 5,120 points of the paper head (1024, 512, 256, 128) on 96-d features in float32 and 19,968
#: of the cpu-profile head (256, 128, 64) on the tiny PSMNet's 32-d features. A fixed point
#: count cannot suit both: 65536 points of the paper head hold ~800 MiB of activations, while
#: 8192 points of the small head were measured 1.2x slower than 65536 (per-call overhead).
#: Figures: ``smdnets bench --only predict --only full_predict`` (the book's performance page).
DEFAULT_CHUNK_BYTES = 64 * 2**20


def chunk_points(bytes_per_point: int, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> int:
    """Points per chunk whose activations fit a memory budget.

    Args:
        bytes_per_point: activation bytes one query point needs at the widest layer (e.g.
            :meth:`smdnets.head.SMDHead.bytes_per_point`).
        chunk_bytes: the budget in bytes.

    Returns:
        ``max(1, chunk_bytes // bytes_per_point)``, rounded down to a multiple of 256 points
        when it is above 256 (whole SIMD/GEMM blocks).
    """
    for name, v in (("bytes_per_point", bytes_per_point), ("chunk_bytes", chunk_bytes)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{name} must be a positive int (bytes), got {v!r}")
    n = chunk_bytes // bytes_per_point
    return max(1, n - n % 256 if n > 256 else n)


def _size2(size: Sequence[int], name: str) -> tuple[int, int]:
    """Validate an (H, W) pair of positive ints."""
    try:
        h, w = (int(s) for s in size)
        ok = all(int(s) == s and s > 0 for s in size)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be (H, W) with two positive ints, got {size!r}")
    return h, w


def pixel_to_normalized(coords: Tensor, image_size: Sequence[int]) -> Tensor:
    """Map pixel coordinates to grid_sample's normalized [-1, 1] (align_corners=False).

    Args:
        coords: (..., 2) points (x, y) in pixels of the ``image_size`` grid.
        image_size: (H, W) of that grid.

    Returns:
        (..., 2) normalized (u, v) with u = 2 x / W - 1 and v = 2 y / H - 1.
    """
    h, w = _size2(image_size, "image_size")
    return coords * coords.new_tensor([2.0 / w, 2.0 / h]) - 1.0


def normalized_to_pixel(grid: Tensor, image_size: Sequence[int]) -> Tensor:
    """Inverse of :func:`pixel_to_normalized`: x = (u + 1) W / 2, y = (v + 1) H / 2 (pixels)."""
    h, w = _size2(image_size, "image_size")
    return (grid + 1.0) * grid.new_tensor([w / 2.0, h / 2.0])


def check_coords(coords: Tensor, image_size: Sequence[int], *, eps: float = 1e-3) -> None:
    """Raise ValueError unless all coords lie in [-eps, W + eps] x [-eps, H + eps] (finite).

    Args:
        coords: (..., 2) points (x, y) in pixels of ``image_size``.
        image_size: (H, W) of the grid; eps: tolerance in px.
    """
    h, w = _size2(image_size, "image_size")
    if not coords.numel():
        return
    x, y = coords[..., 0], coords[..., 1]
    inside = (x >= -eps) & (x <= w + eps) & (y >= -eps) & (y <= h + eps)
    if not bool(inside.all()):
        bad = coords[~inside][0].tolist()
        raise ValueError(
            f"coords must lie inside the image [0, {w}] x [0, {h}] px (x, y); got e.g. {bad} "
            f"(non-finite or outside); clamp or drop such points"
        )


def sample_features(
    feature_maps: Tensor | Sequence[Tensor],
    coords: Tensor,
    image_size: Sequence[int],
    *,
    eps: float = 1e-3,
    check: bool = True,
) -> Tensor:
    """Bilinearly interpolate feature maps at continuous points (psi of Eq. 2).

    Args:
        feature_maps: one map or a list of maps (B, C_i, H_i, W_i), each covering the whole
            ``image_size`` extent (any resolution, e.g. 1/4 of the input).
        coords: (B, N, 2) points (x, y) in pixels of ``image_size`` (input px); a batch of 1 is
            broadcast over the maps' batch.
        image_size: (H, W) of the grid the coords refer to (usually the network input size).
        eps: tolerance in px: coords must lie in [-eps, W + eps] x [-eps, H + eps].
        check: validate the coords range (a device sync); callers that already did may skip it.

    Returns:
        (B, N, sum C_i) features, maps concatenated in the order given; float32 for float16 /
        bfloat16 maps (sampled in float32 so that the coords keep sub-pixel precision).

    Raises:
        ValueError: coords outside the image (beyond ``eps``) or non-finite, or bad shapes.
    """
    maps = [feature_maps] if isinstance(feature_maps, Tensor) else list(feature_maps)
    if not maps:
        raise ValueError("feature_maps is empty; pass at least one (B, C, H, W) map")
    for k, fm in enumerate(maps):
        if not isinstance(fm, Tensor) or fm.ndim != 4 or not fm.is_floating_point():
            raise ValueError(
                f"feature_maps[{k}] must be a floating (B, C, H, W) tensor, got "
                f"{getattr(fm, 'shape', type(fm))}"
            )
    b = maps[0].shape[0]
    if any(fm.shape[0] != b for fm in maps):
        raise ValueError(f"feature maps disagree in batch size: {[fm.shape[0] for fm in maps]}")
    if not isinstance(coords, Tensor) or coords.ndim != 3 or coords.shape[-1] != 2:
        raise ValueError(
            f"coords must be a (B, N, 2) tensor of (x, y) px, got "
            f"{getattr(coords, 'shape', type(coords))}"
        )
    if coords.shape[0] not in (1, b):
        raise ValueError(f"coords batch {coords.shape[0]} does not match the maps' batch {b}")
    h, w = _size2(image_size, "image_size")
    if check:
        check_coords(coords, (h, w), eps=eps)
    grid = pixel_to_normalized(coords, (h, w)).unsqueeze(1)  # (B, 1, N, 2)
    if grid.shape[0] != b:
        grid = grid.expand(b, -1, -1, -1)
    out = []
    for fm in maps:
        # Half-precision maps (AMP) are sampled in float32: casting the grid to bf16 instead
        # would move points by up to ~1 px at 512 px width (8-bit mantissa on [-1, 1]).
        if fm.dtype in (torch.float16, torch.bfloat16):
            fm = fm.float()
        s = F.grid_sample(
            fm, grid.to(fm.dtype), mode="bilinear", padding_mode="border", align_corners=False
        )  # (B, C, 1, N)
        out.append(s.squeeze(2).transpose(1, 2))
    return out[0].contiguous() if len(out) == 1 else torch.cat(out, dim=-1)


def _grid_coords(start, stop, out_size, image_size, device, dtype) -> Tensor:
    """Centres of flat (row-major) out-grid indices [start, stop) in px of image_size: (n, 2)."""
    (ho, wo), (h, w) = out_size, image_size
    k = torch.arange(start, stop, device=device, dtype=torch.int64)
    i = torch.div(k, wo, rounding_mode="floor")
    j = k - i * wo
    # Same elementwise formula for every chunk, so chunked coords are bitwise the dense ones.
    x = (j.to(dtype) + 0.5) * (w / wo)
    y = (i.to(dtype) + 0.5) * (h / ho)
    return torch.stack([x, y], dim=-1)


def dense_coords(
    out_size: Sequence[int],
    image_size: Sequence[int] | None = None,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Pixel centres of an output grid, expressed in pixels of ``image_size``.

    Output pixel (i, j) of an (H_out, W_out) grid has centre
    ``x = (j + 0.5) W / W_out``, ``y = (i + 0.5) H / H_out`` in pixels of the (H, W) image, so
    any out_size (non-integer scale factors included) tiles exactly the image extent.

    Args:
        out_size: (H_out, W_out) of the output grid (output px).
        image_size: (H, W) the coords are expressed in (input px); default ``out_size``.
        device, dtype: of the returned tensor.

    Returns:
        (H_out * W_out, 2) coords (x, y), row-major (index = i * W_out + j).
    """
    out_size = _size2(out_size, "out_size")
    image_size = out_size if image_size is None else _size2(image_size, "image_size")
    return _grid_coords(0, out_size[0] * out_size[1], out_size, image_size, device, dtype)


def _as_dict(res) -> tuple[dict[str, Tensor], bool]:
    if isinstance(res, MixtureParams):
        return {f: getattr(res, f) for f in _FIELDS if getattr(res, f) is not None}, True
    if isinstance(res, Mapping):
        return dict(res), False
    raise TypeError(f"query_fn must return MixtureParams or a dict of tensors, got {type(res)}")


def _flat_view(arr, key: str, batch: int, out_size: tuple[int, int]):
    """(batch, H_out * W_out) view of a preallocated (H_out, W_out) or (B, H_out, W_out) array."""
    shapes = [(batch, *out_size)] + ([out_size] if batch == 1 else [])
    if tuple(arr.shape) not in shapes:
        raise ValueError(f"outputs[{key!r}] must have shape {shapes[0]}, got {tuple(arr.shape)}")
    if isinstance(arr, np.ndarray):
        if not arr.flags.c_contiguous or not arr.flags.writeable:
            raise ValueError(f"outputs[{key!r}] must be a writeable C-contiguous array")
        return arr.reshape(batch, -1)
    if isinstance(arr, Tensor):
        if not arr.is_contiguous():
            raise ValueError(f"outputs[{key!r}] must be a contiguous tensor")
        return arr.view(batch, -1)
    raise TypeError(f"outputs[{key!r}] must be a numpy array or a tensor, got {type(arr)}")


def resolve_chunk(chunk: int | None, chunk_bytes: int | None, bytes_per_point: int | None) -> int:
    """Points per call from an explicit ``chunk`` or a ``chunk_bytes`` budget (see
    :func:`predict_dense`); raises ValueError for bad values or both given."""
    if chunk is not None and chunk_bytes is not None:
        raise ValueError("give chunk (points per call) or chunk_bytes (bytes per call), not both")
    if chunk is not None:
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk <= 0:
            raise ValueError(f"chunk must be a positive int (points per call), got {chunk!r}")
        return chunk
    if bytes_per_point is None:
        if chunk_bytes is not None:
            raise ValueError("chunk_bytes needs bytes_per_point (activation bytes per point)")
        return DEFAULT_CHUNK
    budget = DEFAULT_CHUNK_BYTES if chunk_bytes is None else chunk_bytes
    return chunk_points(bytes_per_point, budget)


def predict_dense(
    query_fn: Callable[[Tensor], MixtureParams | Mapping[str, Tensor]],
    out_size: Sequence[int],
    image_size: Sequence[int] | None = None,
    *,
    chunk: int | None = None,
    chunk_bytes: int | None = None,
    bytes_per_point: int | None = None,
    outputs: Mapping[str, np.ndarray | Tensor] | None = None,
    keys: Sequence[str] | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    out: Mapping[str, np.ndarray | Tensor] | None = None,
) -> dict[str, np.ndarray | Tensor] | MixtureParams:
    """Evaluate ``query_fn`` on every pixel centre of an output grid, chunk by chunk.

    The grid's coords are made per chunk from its flat index range (never the full list), so
    memory is one chunk of activations plus the outputs; results equal an unchunked call.

    Args:
        query_fn: maps coords (1, n, 2) (x, y) in px of ``image_size`` to MixtureParams or a dict
            of (B, n) tensors.
        out_size: (H_out, W_out) output grid (output px); any size, non-integer factors allowed.
        image_size: (H, W) grid the coords are expressed in (input px); default ``out_size``.
        chunk: points per query_fn call; default: from ``chunk_bytes`` when
            ``bytes_per_point`` is given, else :data:`DEFAULT_CHUNK`. Give chunk or
            chunk_bytes, not both.
        chunk_bytes: activation budget per call in bytes (needs ``bytes_per_point``); default
            :data:`DEFAULT_CHUNK_BYTES` when ``bytes_per_point`` is given.
        bytes_per_point: activation bytes per point of query_fn (:func:`chunk_points`).
        outputs: preallocated arrays to write into, e.g. ``np.memmap``, each (H_out, W_out)
            (B = 1) or (B, H_out, W_out), C-contiguous; numpy arrays or tensors.
        keys: which results to keep; default the keys of ``outputs`` when given (others are
            dropped to bound memory), else all. Kept keys missing from ``outputs`` are allocated.
        device, dtype: of the coords passed to query_fn.
        out: alias of ``outputs``.

    Returns:
        The dict of outputs (B, H_out, W_out) (detached tensors unless preallocated). When
        query_fn returns MixtureParams and no ``outputs`` are given, a MixtureParams of them.
    """
    if out is not None:
        if outputs is not None:
            raise ValueError("pass outputs or its alias out, not both")
        outputs = out
    out_size = _size2(out_size, "out_size")
    image_size = out_size if image_size is None else _size2(image_size, "image_size")
    chunk = resolve_chunk(chunk, chunk_bytes, bytes_per_point)
    total = out_size[0] * out_size[1]
    flat: dict[str, np.ndarray | Tensor] = {}
    store: dict[str, np.ndarray | Tensor] = {}
    as_params = False
    first = True
    for start in range(0, total, chunk):
        stop = min(start + chunk, total)
        coords = _grid_coords(start, stop, out_size, image_size, device, dtype).unsqueeze(0)
        res, as_params = _as_dict(query_fn(coords))
        if first:  # fix keys and batch, allocate or check the outputs
            first = False
            store, flat = _allocate_outputs(res, keys, outputs, out_size)
        _write_chunk(flat, res, start, stop)
    if as_params and outputs is None and keys is None:
        return MixtureParams(**store)
    return store


def _allocate_outputs(res: dict, keys, outputs, out_size):
    """(store, flat) of :func:`predict_dense` after its first chunk ``res``: the kept keys, the
    (B, H_out, W_out) output of each (preallocated or new) and its flat (B, H_out * W_out) view."""
    if keys is not None:
        wanted = list(keys)
    elif outputs is not None:
        wanted = list(outputs)
    else:
        wanted = list(res)
    missing = [k for k in wanted if k not in res]
    if missing:
        raise ValueError(f"query_fn did not return {missing}; it returned {list(res)}")
    batch = res[wanted[0]].shape[0] if wanted else 1
    store: dict[str, np.ndarray | Tensor] = {}
    flat: dict[str, np.ndarray | Tensor] = {}
    for k in wanted:
        v = res[k]
        if outputs is not None and k in outputs:
            store[k] = outputs[k]
        else:
            store[k] = torch.empty((batch, *out_size), dtype=v.dtype, device=v.device)
        flat[k] = _flat_view(store[k], k, batch, out_size)
    return store, flat


def _write_chunk(flat: dict, res: dict, start: int, stop: int) -> None:
    """Copy one chunk's (B, n) results into the flat outputs at ``[start, stop)``."""
    for k, dst in flat.items():
        v = res[k]
        if not isinstance(v, Tensor) or tuple(v.shape) != (dst.shape[0], stop - start):
            raise ValueError(
                f"query_fn result {k!r} must be a (B, n) = ({dst.shape[0]}, {stop - start}) "
                f"tensor, got {getattr(v, 'shape', type(v))}"
            )
        if isinstance(dst, np.ndarray):
            dst[:, start:stop] = to_numpy(v)
        else:
            dst[:, start:stop] = v.detach()
