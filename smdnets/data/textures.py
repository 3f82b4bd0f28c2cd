"""Procedural textures, shapes and the active dot pattern of the synthetic benchmark.

Everything here is a pure, vectorized function of continuous coordinates, so a surface can be
sampled at any (sub-)pixel position in either view: that is what makes the synthetic right view
an exact inverse mapping of the left one (see :mod:`smdnets.data.synthetic`). Coordinates are in
pixels of the GT grid (half-pixel convention: pixel (i, j) covers [j, j+1) x [i, i+1)).

Randomness comes from an integer hash of lattice cells and a per-texture ``seed``, never from a
global RNG, so the same spec always gives the same values (byte-identical datasets by seed).

Families (``IN_DOMAIN_*`` for train/val/test, ``OOD_*`` for the out-of-domain split):
textures noise, stripes, blobs, checker, weak (low contrast) | dots, rings, wood, cells;
shapes polygon, ellipse, bar, ring, frame | star, crescent, cross, fence; plus ``all`` and
``halfplane`` for the background planes.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "IN_DOMAIN_SHAPES",
    "IN_DOMAIN_TEXTURES",
    "OOD_SHAPES",
    "OOD_TEXTURES",
    "dot_pattern",
    "fbm",
    "hash2",
    "sample_scene",
    "shape_inside",
    "texture_rgb",
    "texture_value",
    "value_noise",
]

IN_DOMAIN_TEXTURES = ("noise", "stripes", "blobs", "checker", "weak")
OOD_TEXTURES = ("dots", "rings", "wood", "cells")
IN_DOMAIN_SHAPES = ("polygon", "ellipse", "bar", "ring", "frame")
OOD_SHAPES = ("star", "crescent", "cross", "fence")

_M32 = 0xFFFFFFFF


_CX, _CY = np.uint32(0x27D4EB2D), np.uint32(0x165667B1)


def _finalize(h: np.ndarray) -> np.ndarray:
    """murmur3 finaliser of uint32 keys -> float32 in [0, 1) (good avalanche: no lattice
    correlations between neighbouring cells)."""
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _seed32(seed: int) -> np.uint32:
    return np.uint32((int(seed) * 0x9E3779B9 + 0x7F4A7C15) & _M32)


def _u32(i: np.ndarray) -> np.ndarray:
    return np.asarray(i).astype(np.int64).astype(np.uint32)  # negative indices wrap


def hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Uniform pseudo-random values in [0, 1) for integer lattice cells.

    Args:
        ix, iy: integer arrays (any shape, broadcastable), lattice indices (may be negative).
        seed: integer selecting an independent field.

    Returns:
        float32 array of the broadcast shape.
    """
    return _finalize((_u32(ix) * _CX) ^ (_u32(iy) * _CY) ^ _seed32(seed))


def value_noise(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1]: hashed lattice values, smoothstep-interpolated (C1).

    Args:
        u, v: float arrays of the same shape, in lattice units (one cell = 1).
        seed: field selector.
    Returns:
        float32 array of the shape of u.
    """
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = (u - iu).astype(np.float32), (v - iv).astype(np.float32)
    su, sv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    # (i + 1) * C = i * C + C (mod 2**32): the four corner keys from two products
    hx0, hy0 = _u32(iu) * _CX, _u32(iv) * _CY ^ _seed32(seed)
    hx1, hy1 = hx0 + _CX, (_u32(iv) * _CY + _CY) ^ _seed32(seed)
    n00, n10 = _finalize(hx0 ^ hy0), _finalize(hx1 ^ hy0)
    n01, n11 = _finalize(hx0 ^ hy1), _finalize(hx1 ^ hy1)
    top = n00 + su * (n10 - n00)
    bottom = n01 + su * (n11 - n01)
    return top + sv * (bottom - top)


def fbm(u: np.ndarray, v: np.ndarray, seed: int, octaves: int = 4, gain: float = 0.5):
    """Multi-octave value noise, contrast-stretched to roughly fill [0, 1] (then clipped).

    Args:
        u, v: float arrays, in units of the COARSEST octave's cell; octave o has cells 2**-o.
        seed: field selector (each octave uses seed + o).
        octaves: number of octaves; gain: amplitude ratio between octaves.
    """
    total, norm, amp = np.zeros(np.shape(u), dtype=np.float32), 0.0, 1.0
    for o in range(octaves):
        total += amp * value_noise(u * 2.0**o, v * 2.0**o, seed + 7919 * o)
        norm += amp
        amp *= gain
    # the sum of octaves concentrates around 0.5; stretch so the texture has real contrast
    return np.clip(0.5 + 2.2 * (total / norm - 0.5), 0.0, 1.0)


def _local(x, y, cx, cy, angle, scale=1.0):
    """Rotate/translate/scale (x, y) into a local frame centred at (cx, cy) at ``angle`` rad."""
    c, s = np.cos(angle), np.sin(angle)
    dx, dy = x - cx, y - cy
    return (c * dx + s * dy) / scale, (-s * dx + c * dy) / scale


def _worley(u, v, seed):
    """Distance to the nearest hashed feature point (one per lattice cell, 3x3 search)."""
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    best = np.full(u.shape, 9.0)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            cu, cv = iu + du, iv + dv
            px = cu + hash2(cu, cv, seed)
            py = cv + hash2(cu, cv, seed + 1)
            best = np.minimum(best, np.hypot(u - px, v - py))
    return best


def texture_value(spec: dict, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Scalar texture t in [0, 1] of a surface at LEFT-view GT coordinates (x, y).

    Args:
        spec: dict with ``kind``, ``origin`` (x, y) GT px, ``angle`` rad, ``scale`` (GT px per
            texture unit), ``seed`` and kind-specific keys (``octaves``, ``sharp``, ``phase``).
        x, y: float64 arrays (same shape), left-view GT px of the surface points.
    """
    # float32 is ample for texture coordinates (< 1e-3 px at 4K) and twice as fast
    x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
    u, v = _local(x, y, spec["origin"][0], spec["origin"][1], spec["angle"], spec["scale"])
    kind, seed = spec["kind"], spec["seed"]
    octaves = spec.get("octaves", 4)
    if kind in ("noise", "weak"):
        return fbm(u, v, seed, octaves)
    if kind == "stripes":
        sharp = spec.get("sharp", 2.0)
        wave = np.tanh(sharp * np.sin(2 * np.pi * u + spec.get("phase", 0.0))) / np.tanh(sharp)
        # noise breaks the exact periodicity (a perfect grating is ambiguous for any matcher)
        return np.clip(0.5 + 0.4 * wave + 0.35 * (fbm(u / 3, v / 3, seed, 3) - 0.5), 0, 1)
    if kind == "blobs":
        n = fbm(u, v, seed, octaves)
        return 1.0 / (1.0 + np.exp(-spec.get("sharp", 12.0) * (n - 0.5)))
    if kind == "checker":
        chk = (np.floor(u) + np.floor(v)) % 2.0
        return 0.15 + 0.7 * chk + 0.3 * (fbm(u / 2, v / 2, seed, 3) - 0.5)
    if kind == "dots":
        iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        # soft disks kept inside their own cell (edge half-width 0.05) so t is continuous
        r = 0.15 + 0.15 * hash2(iu, iv, seed)
        px = iu + r + 0.05 + (0.9 - 2 * r) * hash2(iu, iv, seed + 1)
        py = iv + r + 0.05 + (0.9 - 2 * r) * hash2(iu, iv, seed + 2)
        return np.clip((r - np.hypot(u - px, v - py)) / 0.1 + 0.5, 0.0, 1.0)
    if kind == "rings":
        return 0.5 + 0.5 * np.sin(2 * np.pi * np.hypot(u, v) + spec.get("phase", 0.0))
    if kind == "wood":
        warp = 2.0 * fbm(u * 0.3, v * 0.3, seed, 3)
        return 0.5 + 0.5 * np.sin(2 * np.pi * (u + warp))
    if kind == "cells":
        return np.clip(_worley(u, v, seed) / 0.8, 0.0, 1.0)
    raise ValueError(
        f"unknown texture kind {kind!r}; expected one of {IN_DOMAIN_TEXTURES + OOD_TEXTURES}"
    )


def texture_rgb(spec: dict, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """RGB colour (..., 3) in [0, 1]: ``color0 + t * (color1 - color0)`` (see texture_value)."""
    t = texture_value(spec, x, y)[..., None]
    c0, c1 = np.asarray(spec["color0"]), np.asarray(spec["color1"])
    return np.clip(c0 + t * (c1 - c0), 0.0, 1.0)


def _in_polygon(p, q, verts):
    """Even-odd point-in-polygon test, vectorized over points (loop over the few edges)."""
    inside = np.zeros(p.shape, dtype=bool)
    n = len(verts)
    for k in range(n):
        (x0, y0), (x1, y1) = verts[k], verts[(k + 1) % n]
        if y0 == y1:
            continue
        crosses = (q >= min(y0, y1)) & (q < max(y0, y1))
        xint = x0 + (q - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (p < xint)
    return inside


def shape_inside(spec: dict, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Boolean coverage of a shape at LEFT-view GT coordinates (x, y).

    Args:
        spec: dict with ``kind``, ``center`` (x, y) GT px, ``angle`` rad and kind-specific
            sizes in GT px: ellipse (rx, ry), polygon/star (verts, local), bar (half_len,
            half_width), ring (r_out, r_in, aspect), frame (outer, inner half-sizes),
            crescent (r, r_cut, offset), cross (half_len, half_width), fence (half_size, period,
            half_width).
        x, y: float64 arrays (same shape).
    """
    kind = spec["kind"]
    if kind == "all":
        return np.ones(x.shape, dtype=bool)
    p, q = _local(x, y, spec["center"][0], spec["center"][1], spec["angle"])
    if kind == "halfplane":
        return q >= 0.0
    if kind == "ellipse":
        return (p / spec["rx"]) ** 2 + (q / spec["ry"]) ** 2 <= 1.0
    if kind in ("polygon", "star"):
        return _in_polygon(p, q, spec["verts"])
    if kind == "bar":
        return (np.abs(p) <= spec["half_len"]) & (np.abs(q) <= spec["half_width"])
    if kind == "ring":
        r2 = p**2 + (q * spec["aspect"]) ** 2
        return (r2 <= spec["r_out"] ** 2) & (r2 >= spec["r_in"] ** 2)
    if kind == "frame":
        (ox, oy), (ix, iy) = spec["outer"], spec["inner"]
        outer = (np.abs(p) <= ox) & (np.abs(q) <= oy)
        return outer & ~((np.abs(p) < ix) & (np.abs(q) < iy))
    if kind == "crescent":
        disk = p**2 + q**2 <= spec["r"] ** 2
        return disk & ((p - spec["offset"]) ** 2 + q**2 > spec["r_cut"] ** 2)
    if kind == "cross":
        a, w = spec["half_len"], spec["half_width"]
        return ((np.abs(p) <= a) & (np.abs(q) <= w)) | ((np.abs(q) <= a) & (np.abs(p) <= w))
    if kind == "fence":
        (hx, hy), per, w = spec["half_size"], spec["period"], spec["half_width"]
        box = (np.abs(p) <= hx) & (np.abs(q) <= hy)
        wires = (np.abs((p + hx) % per - per / 2) >= per / 2 - w) | (
            np.abs((q + hy) % per - per / 2) >= per / 2 - w
        )
        return box & wires
    raise ValueError(
        f"unknown shape kind {kind!r}; expected one of "
        f"{('all', 'halfplane') + IN_DOMAIN_SHAPES + OOD_SHAPES}"
    )


def dot_pattern(x: np.ndarray, y: np.ndarray, seed: int, cell: float) -> np.ndarray:
    """Projector dot pattern in [0, 1] at projector coordinates (x, y) in GT px.

    One lattice cell of ``cell`` GT px holds a dot with probability 0.5; a dot is a soft disk
    lying entirely inside its cell, so the pattern is continuous and needs no neighbour search.

    Args:
        x, y: float64 arrays, projector (= reference image) GT px.
        seed: pattern seed (fixed per dataset root).
        cell: lattice spacing in GT px (2 input px by default: dots about 1 input px wide).
    """
    u, v = x / cell, y / cell
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    on = hash2(iu, iv, seed) < 0.5
    r = 0.22 + 0.1 * hash2(iu, iv, seed + 1)
    px = iu + r + 0.05 + (0.9 - 2 * r) * hash2(iu, iv, seed + 2)
    py = iv + r + 0.05 + (0.9 - 2 * r) * hash2(iu, iv, seed + 3)
    spot = np.clip((r - np.hypot(u - px, v - py)) / 0.1 + 0.5, 0.0, 1.0)
    return np.where(on, spot, 0.0)


# ---- scene sampling: which layers, planes, shapes and textures a scene has ----

_SHAPE_P = {"in": (0.25, 0.2, 0.25, 0.15, 0.15), "ood": (0.3, 0.25, 0.2, 0.25)}
_TEX_P = {"in": (0.3, 0.15, 0.2, 0.15, 0.2), "ood": (0.3, 0.2, 0.25, 0.25)}
# coarsest texture period in INPUT px (multiplied by f to get GT px)
_TEX_SCALE = {
    "noise": (4, 12),
    "weak": (4, 12),
    "stripes": (2.5, 8),
    "blobs": (4, 12),
    "checker": (1.5, 6),
    "dots": (2, 5),
    "rings": (2, 6),
    "wood": (3, 8),
    "cells": (2, 6),
}


def _plane(rng, cx, cy, ex, ey, lo, hi, slant=1.0):
    """A plane (a, b, c) with d in [lo, hi] on the box |x - cx| <= ex, |y - cy| <= ey."""
    dc = rng.uniform(lo, hi)
    span = slant * rng.uniform(0, 1) * min(dc - lo, hi - dc)
    w = rng.uniform(0, 1)
    a = rng.choice([-1, 1]) * span * w / ex
    b = rng.choice([-1, 1]) * span * (1 - w) / ey
    # |a| < 1 keeps the right-view inverse mapping x_l = (x_r + b y + c) / (1 - a) monotonic
    a = float(np.clip(a, -0.5, 0.5))
    return (a, float(b), float(dc - a * cx - b * cy))


def _texture(rng, domain, f, origin, kind=None):
    """A texture spec (see textures.texture_value) with colours; scales in GT px."""
    names = IN_DOMAIN_TEXTURES if domain == "in" else OOD_TEXTURES
    kind = kind or str(rng.choice(names, p=_TEX_P[domain]))
    c0 = rng.uniform(0.05, 0.95, 3)
    if kind == "weak":  # low-contrast surface: colours a few grey levels apart
        c1 = np.clip(c0 + rng.normal(0.0, 0.04, 3), 0, 1)
    else:
        c1 = rng.uniform(0.05, 0.95, 3)
        if np.abs(c1 - c0).max() < 0.3:
            c1 = np.where(c0 > 0.5, c0 - 0.4, c0 + 0.4)
    return {
        "kind": kind,
        "origin": (float(origin[0]), float(origin[1])),
        "angle": float(rng.uniform(0, np.pi)),
        "scale": float(f * rng.uniform(*_TEX_SCALE[kind])),
        "seed": int(rng.integers(1 << 30)),
        "octaves": int(rng.integers(3, 5)),
        "sharp": float(rng.uniform(1.5, 12)),
        "phase": float(rng.uniform(0, 2 * np.pi)),
        "color0": c0.tolist(),
        "color1": c1.tolist(),
    }


def _shape(rng, domain, f, H, W):
    """A foreground shape spec (see textures.shape_inside); sizes in GT px. Returns (spec, R)."""
    names = IN_DOMAIN_SHAPES if domain == "in" else OOD_SHAPES
    kind = str(rng.choice(names, p=_SHAPE_P[domain]))
    R = rng.uniform(0.08, 0.28) * min(H, W)
    center = (rng.uniform(-0.05, 1.05) * W, rng.uniform(0, 1) * H)
    s = {"kind": kind, "center": center, "angle": float(rng.uniform(0, np.pi))}
    if kind == "ellipse":
        s.update(rx=R, ry=R * rng.uniform(0.3, 1.0))
    elif kind == "polygon":
        n = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = R * rng.uniform(0.7, 1.0, n)
        s["verts"] = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1).tolist()
    elif kind == "bar":  # thin poles: widths from 0.4 input px (sub-input-pixel) to 3 px
        s.update(half_len=R * rng.uniform(1.5, 3.5), half_width=f * rng.uniform(0.2, 1.5))
        if rng.uniform() < 0.5:
            s["angle"] = float(np.pi / 2 + rng.uniform(-0.15, 0.15))
    elif kind == "ring":
        s.update(r_out=R, r_in=R * rng.uniform(0.4, 0.8), aspect=rng.uniform(1.0, 2.0))
    elif kind == "frame":
        ox, oy = R, R * rng.uniform(0.5, 1.0)
        t = rng.uniform(0.15, 0.4) * oy
        s.update(outer=(ox, oy), inner=(ox - t, oy - t))
    elif kind == "star":
        n = int(rng.integers(4, 8))
        ang = np.arange(2 * n) * np.pi / n
        rad = np.where(np.arange(2 * n) % 2 == 0, R, R * rng.uniform(0.3, 0.6))
        s["verts"] = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1).tolist()
    elif kind == "crescent":
        s.update(r=R, r_cut=R * rng.uniform(0.6, 0.9), offset=R * rng.uniform(0.3, 0.7))
    elif kind == "cross":
        s.update(half_len=R, half_width=R * rng.uniform(0.12, 0.3))
    elif kind == "fence":
        s.update(
            half_size=(R * 1.5, R),
            period=f * rng.uniform(4, 8),
            half_width=f * rng.uniform(0.3, 1.0),
        )
    # bounding radius around the centre (GT px): the renderer tests only points inside it
    long_side = {"bar": s.get("half_len"), "frame": R, "fence": 1.5 * R, "cross": R}
    s["bound"] = float(np.hypot(long_side.get(kind) or R, R if kind != "bar" else s["half_width"]))
    return s, R


def sample_scene(rng: np.random.Generator, config: dict, domain: str = "in") -> dict:
    """Draw a random layered scene.

    Args:
        rng: numpy Generator (seed it per frame for order-independent determinism).
        config: resolved config (see :func:`smdnets.data.synthetic.resolve_config`):
            ``gt_size`` (H, W), ``gt_scale`` f, ``disp_range`` / ``ood_disp_range`` in INPUT
            px, ``objects`` (min, max) count.
        domain: ``"in"`` (train/val/test families) or ``"ood"``.

    Returns:
        dict ``{"size": (H, W), "layers": [{"plane": (a, b, c), "shape": .., "texture": ..}]}``
        with planes in GT px (layer 0.. are background, then objects).
    """
    H, W = config["gt_size"]
    f = config["gt_scale"]
    lo, hi = np.asarray(config["disp_range" if domain == "in" else "ood_disp_range"]) * f
    bg_hi = lo + 0.3 * (hi - lo)
    layers = []
    mode = rng.choice(["single", "crease", "step"])
    everywhere = {"kind": "all"}
    wall = _plane(
        rng, W / 2, H / 2, W / 2, H / 2, lo, bg_hi if mode == "single" else lo + 0.6 * (bg_hi - lo)
    )
    layers.append({"plane": wall, "shape": everywhere})
    if mode == "crease":  # floor meeting the wall: max(wall, floor) has a crease, no jump
        yh = rng.uniform(0.3, 0.7) * H
        d_h = wall[0] * W / 2 + wall[1] * yh + wall[2]
        b = (bg_hi - d_h) / (H - yh)
        a = rng.uniform(-0.3, 0.3) * b
        layers.append({"plane": (a, b, d_h - a * W / 2 - b * yh), "shape": everywhere})
    elif mode == "step":  # a second background plane over a half-plane: a depth step
        step = _plane(rng, W / 2, H / 2, W / 2, H / 2, lo + 0.6 * (bg_hi - lo), bg_hi)
        center = (rng.uniform(0.2, 0.8) * W, H / 2)
        line = {"kind": "halfplane", "center": center, "angle": float(rng.uniform(0, 2 * np.pi))}
        layers.append({"plane": step, "shape": line})
    for layer in layers:
        layer["texture"] = _texture(rng, domain, f, (rng.uniform(0, W), rng.uniform(0, H)))
    for _ in range(int(rng.integers(config["objects"][0], config["objects"][1] + 1))):
        shape, R = _shape(rng, domain, f, H, W)
        cx, cy = shape["center"]
        plane = _plane(rng, cx, cy, R, R, bg_hi + 0.05 * (hi - lo), hi, slant=0.5)
        tex = _texture(rng, domain, f, (cx + rng.normal(0, R), cy + rng.normal(0, R)))
        layers.append({"plane": plane, "shape": shape, "texture": tex})
    return {"size": (H, W), "layers": layers}
