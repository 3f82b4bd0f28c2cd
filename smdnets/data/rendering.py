"""Two-view rendering of a layered scene: exact left and right views, disparities and layers.

A scene is a list of layers, each a plane in LEFT-view disparity ``d(x, y) = a x + b y + c``
(GT pixels) with a shape (coverage test) and a texture, both evaluated at left-view coordinates
(see :mod:`smdnets.data.textures`): the texture moves with its surface. The left view sees, at
each point, the covering layer of largest disparity (nearer wins). A right-view pixel (x_r, y)
sees layer k at the left abscissa solving ``x_l - d_k(x_l, y) = x_r``, i.e. in closed form
``x_l = (x_r + b y + c) / (1 - a)``; compositing by largest disparity there gives an exact
right view, right GT ``disp1 = d_k(x_l, y) > 0`` and exact occlusions.

Grids and units (half-pixel convention): GT pixel (i, j) covers [j, j+1) x [i, i+1). Images
are rendered at GT resolution (``supersample`` x ``supersample`` samples per GT pixel) and
box-downsampled by the integer ``gt_scale`` f into the network input, so input pixel j covers
GT pixels [f j, f j + f) and ``x_in = x_gt / f``.
"""

from __future__ import annotations

import numpy as np

from .textures import dot_pattern, shape_inside, texture_rgb

__all__ = ["box_downsample", "composite", "render_scene", "sample_grid", "shade"]


def composite(scene: dict, x: np.ndarray, y: np.ndarray, view: str = "left"):
    """Visible surface at view coordinates (x, y) in GT px (nearer = larger disparity wins).

    Returns: (disp, layer, x_left) with the shape of x: float64 disparity of the visible
    surface (GT px, > 0), int16 layer index, LEFT-view abscissa of the visible point.
    """
    shape = np.shape(x)
    x = np.asarray(x, np.float64).ravel()
    y = np.broadcast_to(np.asarray(y, np.float64), shape).ravel()
    best_d = np.full(x.shape, -np.inf)
    best_k = np.full(x.shape, -1, dtype=np.int16)
    best_xl = x.copy()
    for k, layer in enumerate(scene["layers"]):
        a, b, c = layer["plane"]
        spec = layer["shape"]
        xl = x if view == "left" else (x + b * y + c) / (1.0 - a)
        idx = np.arange(x.size)
        if "bound" in spec:  # only points inside the bounding box can be covered
            (cx, cy), r = spec["center"], spec["bound"]
            idx = np.flatnonzero((np.abs(xl - cx) <= r) & (np.abs(y - cy) <= r))
        xl, yy = xl[idx], y[idx]
        d = a * xl + b * yy + c
        hit = shape_inside(spec, xl, yy) & (d > best_d[idx])
        best_d[idx[hit]], best_k[idx[hit]], best_xl[idx[hit]] = d[hit], k, xl[hit]
    return best_d.reshape(shape), best_k.reshape(shape), best_xl.reshape(shape)


def shade(scene: dict, x, y, view="left", active=None, surface=None):
    """Colour of the visible surface: RGB (..., 3), or grey (..., 1) for the active mode.

    ``active`` = (pattern_seed, cell, width): the camera (left) sees albedo x (ambient + dots),
    dots = pattern at projector abscissa x - d, dark where the projector (right position) is
    occluded or out of its field of view [0, width). ``surface``: composite(...) at (x, y) if
    already computed.
    """
    d, k, xl = composite(scene, x, y, view) if surface is None else surface
    rgb = np.zeros(x.shape + (3,), np.float32)
    order = np.argsort(k, axis=None, kind="stable")
    ends = np.cumsum(np.bincount(k.ravel(), minlength=len(scene["layers"])))
    flat_rgb, flat_xl, flat_y = rgb.reshape(-1, 3), xl.ravel(), y.ravel()
    for i, layer in enumerate(scene["layers"]):  # texture each visible surface once
        idx = order[(ends[i - 1] if i else 0) : ends[i]]
        if len(idx):
            flat_rgb[idx] = texture_rgb(layer["texture"], flat_xl[idx], flat_y[idx])
    if active is None:
        return rgb
    seed, cell, width = active
    albedo = 0.4 + 0.6 * (rgb @ np.array([0.299, 0.587, 0.114], np.float32))
    kp = composite(scene, xp := x - d, y, "right")[1]  # surface the projector lights
    lit = (kp == k) & (xp >= 0) & (xp < width)
    dots = np.where(lit, dot_pattern(xp, y, seed, cell), 0.0)
    return (albedo * (0.25 + 0.75 * dots))[..., None]


def sample_grid(rows, W, ss):
    """Sample coordinates (rows*ss, W*ss) in GT px: centres of an ss x ss split of each pixel."""
    off = (np.arange(ss) + 0.5) / ss
    ys = (rows[:, None] + off[None, :]).reshape(-1)
    xs = (np.arange(W)[:, None] + off[None, :]).reshape(-1)
    return np.meshgrid(xs, ys)


def render_scene(scene: dict, supersample: int = 2, active=None, max_samples: int = 1 << 20):
    """Render both views and their GT at GT resolution (H, W), row band by row band.

    Args:
        scene: from :func:`smdnets.data.textures.sample_scene`. supersample: samples per GT
            pixel per axis (images).
        active: None, or (pattern_seed, cell GT px, projector width GT px) for the active
            mode. max_samples: bound on the samples held at once (memory).
    Returns: dict: ``image0``/``image1`` float32 (H, W, C) in [0, 1] (active: C = 1, image1 = the
        reference pattern), ``disp0``/``disp1`` float32 (H, W) GT px at pixel centres,
        ``layer0``/``layer1`` int16 (H, W) visible layer ids.
    """
    H, W = scene["size"]
    ss = int(supersample)
    C = 1 if active else 3
    blank = {
        "image": ((H, W, C), np.float32),
        "disp": ((H, W), np.float32),
        "layer": ((H, W), np.int16),
    }
    out = {f"{k}{v}": np.zeros(*spec) for k, spec in blank.items() for v in (0, 1)}
    band = max(1, max_samples // (W * ss * ss))
    for r0 in range(0, H, band):
        rows = np.arange(r0, min(H, r0 + band))
        xc, yc = np.meshgrid(np.arange(W) + 0.5, rows + 0.5)
        xs, ys = sample_grid(rows, W, ss)
        for v, view in enumerate(("left", "right")):
            surface = composite(scene, xc, yc, view)
            out[f"disp{v}"][rows], out[f"layer{v}"][rows] = surface[:2]
            if active and view == "right":
                img = dot_pattern(xs, ys, active[0], active[1])[..., None]
            else:  # with one sample per pixel the samples are the centres: reuse the composite
                img = shade(scene, xs, ys, view, active, surface if ss == 1 else None)
            out[f"image{v}"][rows] = img.reshape(len(rows), ss, W, ss, C).mean((1, 3))
    return out


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks: (H, W, ...) -> (H/f, W/f, ...); H, W multiples of f."""
    H, W = img.shape[:2]
    if H % factor or W % factor:
        raise ValueError(f"image {H}x{W} is not a multiple of the factor {factor}")
    return img.reshape(H // factor, factor, W // factor, factor, *img.shape[2:]).mean((1, 3))
