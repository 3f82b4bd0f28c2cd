"""Readers and writers for stereo data files: disparities, images and calibration.

Disparity formats handled by :func:`read_disparity` (every reader returns ``(disp, valid)`` with
``disp`` float32 (H, W) in pixels of the file's own grid and ``valid`` bool (H, W)):

- ``.pfm`` (Middlebury 2014, ETH3D, SceneFlow): rows are stored BOTTOM-TO-TOP and are flipped
  here; ``+inf`` (and NaN) means "no ground truth". The third header line is a scale whose SIGN
  encodes the byte order (negative = little-endian); its magnitude (1/255 in MiddEval3 files) is
  NOT a disparity scale and is ignored: the stored floats are disparities in pixels.
  A colour PFM (``PF``) yields its first channel.
- KITTI ``.png``: uint16, disparity = value / 256, value 0 = invalid. A PNG that is not 16-bit
  is refused (KITTI GT must be 16-bit) unless an explicit ``scale`` is given (below).
- ``.npy`` (UnrealStereo4K): float array in pixels; inf/NaN invalid.
- Middlebury 2001-2006 8-bit ``.pgm``/``.png``: disparity = value / ``scale``, 0 = unknown.
  The scale is per dataset and must be passed: tsukuba ``disp3.pgm`` 16, venus ``disp2.pgm`` 8,
  2003 quarter-size cones/teddy ``disp2.png``/``disp6.png`` 4, full-size 2005/2006 ``disp1.png``
  1 (verified photometrically on the shipped samples, ``data_scripts/samples``: warping the
  right view with these scales reproduces the left view better than half or double the scale;
  see ``tests/test_datasets_real.py``).

All writers are atomic (:func:`smdnets.files.atomic_write_bytes`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from smdnets.files import atomic_write_bytes

__all__ = [
    "KITTI_MAX_DISP",
    "read_calib",
    "read_disparity",
    "read_image",
    "read_pfm",
    "write_kitti_png",
    "write_pfm",
]

KITTI_MAX_DISP = 65535 / 256.0  # largest disparity a KITTI uint16 PNG can store (px)


def _require_file(path: Path) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"file not found: {path}")


# --------------------------------------------------------------------------------------- PFM
def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file as float32, top row first.

    Returns:
        (H, W) for ``Pf`` files, (H, W, 3) for ``PF`` files; values as stored (inf kept).
    Raises:
        ValueError: bad header or truncated data (the message names the file).
    """
    path = Path(path)
    _require_file(path)
    with open(path, "rb") as f:
        raw = f.read()
    # The header is three whitespace-separated tokens after the magic; a single whitespace byte
    # separates the header from the binary data.
    m = re.match(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", raw)
    if m is None:
        raise ValueError(
            f"{path}: not a valid PFM file (expected a header 'Pf|PF <width> <height> <scale>', "
            f"got {raw[:40]!r})"
        )
    channels = 3 if m.group(1) == b"PF" else 1
    width, height = int(m.group(2)), int(m.group(3))
    try:
        header_scale = float(m.group(4))
    except ValueError as err:
        raise ValueError(f"{path}: malformed PFM scale field {m.group(4)!r}") from err
    # Sign of the scale = byte order; its magnitude is deliberately ignored (not a disparity scale).
    dtype = np.dtype("<f4") if header_scale < 0 else np.dtype(">f4")
    expected = width * height * channels * 4
    payload = raw[m.end() :]
    if len(payload) < expected:
        raise ValueError(
            f"{path}: truncated PFM data: header says {width}x{height}x{channels} float32 "
            f"({expected} bytes) but only {len(payload)} bytes follow the header"
        )
    data = np.frombuffer(payload[:expected], dtype=dtype).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(data.reshape(shape)[::-1])  # rows are stored bottom-to-top


def write_pfm(path: str | os.PathLike, disp: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Write a (H, W) disparity map (px) as a little-endian ``Pf`` PFM, atomically.

    Args:
        disp: (H, W) float array, pixels. Non-finite values are written as ``+inf``.
        valid: optional (H, W) bool; ``False`` pixels are written as ``+inf`` (no GT).
    """
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"write_pfm expects a (H, W) map, got shape {disp.shape}")
    out = disp.copy()
    out[~np.isfinite(out)] = np.inf
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != disp.shape:
            raise ValueError(f"valid has shape {valid.shape}, disparity {disp.shape}")
        out[~valid] = np.inf
    h, w = out.shape
    header = f"Pf\n{w} {h}\n-1.0\n".encode("ascii")
    body = np.ascontiguousarray(out[::-1]).astype("<f4").tobytes()
    atomic_write_bytes(path, header + body)


# ------------------------------------------------------------------------------------- KITTI
def write_kitti_png(
    path: str | os.PathLike, disp: np.ndarray, valid: np.ndarray | None = None
) -> None:
    """Write a disparity map (px) as a KITTI uint16 PNG (value = round(256 d), 0 = invalid).

    Valid disparities are clipped to [1/256, 65535/256] so that a valid 0 px stays valid.

    Args:
        disp: (H, W) float, pixels; non-finite = invalid.
        valid: optional (H, W) bool mask of valid pixels.
    """
    disp = np.asarray(disp, dtype=np.float64)
    if disp.ndim != 2:
        raise ValueError(f"write_kitti_png expects a (H, W) map, got shape {disp.shape}")
    ok = np.isfinite(disp)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if np.any(disp[ok] < 0):
        raise ValueError(f"{path}: KITTI PNGs cannot store negative disparities")
    if np.any(disp[ok] > KITTI_MAX_DISP):
        raise ValueError(f"{path}: disparities above {KITTI_MAX_DISP:.3f} px do not fit uint16/256")
    vals = np.zeros(disp.shape, dtype=np.uint16)
    vals[ok] = np.clip(np.rint(disp[ok] * 256.0), 1, 65535).astype(np.uint16)
    success, buf = cv2.imencode(".png", vals)
    if not success:
        raise ValueError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def _imread(path: Path) -> np.ndarray:
    _require_file(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot decode image (corrupt, truncated or unsupported)")
    return img


# -------------------------------------------------------------------------------- disparity
def read_disparity(
    path: str | os.PathLike, *, scale: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read a ground-truth disparity map in any supported format (see the module docstring).

    Args:
        path: ``.pfm``, ``.png`` (KITTI uint16, or 8-bit Middlebury with ``scale``), ``.pgm``
            (Middlebury 2001, needs ``scale``) or ``.npy``.
        scale: integer-coded formats only: disparity = value / scale, 0 = unknown. Required for
            ``.pgm`` and 8-bit PNG; when given for a PNG it replaces the KITTI factor 256.
    Returns:
        disp: float32 (H, W), pixels of the map's own grid; invalid pixels hold 0.
        valid: bool (H, W).
    Raises:
        FileNotFoundError: missing file. ValueError: corrupt file or wrong encoding.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".pfm":
        data = read_pfm(path)
        disp = data[..., 0] if data.ndim == 3 else data
        valid = np.isfinite(disp)
    elif ext == ".npy":
        _require_file(path)
        try:
            data = np.load(path, allow_pickle=False)
        except Exception as err:  # numpy raises several types for corrupt files
            raise ValueError(f"{path}: cannot read .npy disparity ({err})") from err
        if data.ndim == 3 and data.shape[-1] == 1:
            data = data[..., 0]
        if data.ndim != 2 or not np.issubdtype(data.dtype, np.number):
            raise ValueError(
                f"{path}: expected a numeric (H, W) array, got {data.dtype} {data.shape}"
            )
        disp = data.astype(np.float32)
        valid = np.isfinite(disp)
    elif ext in (".png", ".pgm"):
        img = _imread(path)
        if img.ndim != 2:
            raise ValueError(f"{path}: disparity image must have one channel, got {img.shape}")
        if scale is None:
            if ext == ".pgm":
                raise ValueError(
                    f"{path}: 8-bit Middlebury disparities need scale= (disparity = value/scale;"
                    " tsukuba disp3.pgm 16, venus disp2.pgm 8, 2003 quarter-size 4, 2005/6 full 1)"
                )
            if img.dtype != np.uint16:
                raise ValueError(
                    f"{path}: KITTI GT must be 16-bit (uint16, value/256), got {img.dtype}; for an "
                    "8-bit Middlebury disparity pass scale= (e.g. 4 for 2003 quarter-size)"
                )
            scale = 256.0
        if scale <= 0:
            raise ValueError(f"scale must be positive, got {scale}")
        valid = img > 0
        disp = img.astype(np.float32) / np.float32(scale)
    else:
        raise ValueError(f"{path}: unsupported disparity format {ext!r} (pfm, png, pgm, npy)")
    disp = np.where(valid, disp, np.float32(0.0)).astype(np.float32)
    return disp, valid


# ------------------------------------------------------------------------------------ images
def read_image(
    path: str | os.PathLike, *, grey: bool = False, shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Read an image as float32 in [0, 1], channels RGB.

    Args:
        path: PNG/JPEG/PPM/... (via OpenCV, BGR converted to RGB; RGBA drops alpha; 8- and 16-bit
            scaled by 255 / 65535), ``.npy`` (uint8 or float (H, W[, C]) array in RGB order, the
            fast format of ``data_scripts/convert_unrealstereo4k.py``) or ``.raw`` (the official
            SMD-Nets fast format: headerless uint8 BGR, needs ``shape``).
        grey: return (H, W, 1) (colour converted to luminance); otherwise grey images are
            repeated to 3 channels.
        shape: (H, W) of a ``.raw`` file.
    Returns:
        float32 (H, W, 3), or (H, W, 1) with ``grey=True``.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".npy":
        _require_file(path)
        try:
            img = np.load(path, allow_pickle=False)
        except Exception as err:
            raise ValueError(f"{path}: cannot read .npy image ({err})") from err
        bgr = False
    elif ext == ".raw":
        _require_file(path)
        if shape is None:
            raise ValueError(f"{path}: .raw images need shape=(H, W)")
        img = np.fromfile(path, dtype=np.uint8)
        h, w = shape
        if img.size == h * w * 3:
            img = img.reshape(h, w, 3)
        elif img.size == h * w:
            img = img.reshape(h, w)
        else:
            raise ValueError(f"{path}: {img.size} bytes do not match shape {h}x{w}x(1 or 3)")
        bgr = True
    else:
        img = _imread(path)
        bgr = True
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]  # drop alpha
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"{path}: unsupported image shape {img.shape}")
    if img.ndim == 3 and bgr:
        img = img[..., ::-1]  # BGR -> RGB (a view; the conversion below makes it contiguous)
    if img.dtype == np.uint8:
        out = np.multiply(img, np.float32(1.0 / 255.0), dtype=np.float32)
    elif img.dtype == np.uint16:
        out = np.multiply(img, np.float32(1.0 / 65535.0), dtype=np.float32)
    elif np.issubdtype(img.dtype, np.floating):
        out = np.clip(img.astype(np.float32), 0.0, 1.0)
    else:
        raise ValueError(f"{path}: unsupported image dtype {img.dtype}")
    if out.ndim == 2:
        out = out[..., None]
        return out if grey else np.repeat(out, 3, axis=2)
    if grey:
        # ITU-R BT.601 luma, as cv2.COLOR_RGB2GRAY
        out = out @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        return out[..., None]
    return out


# ------------------------------------------------------------------------------- calibration
_INT_KEYS = {"width", "height", "ndisp", "isint", "vmin", "vmax"}


def _parse_matrix(path: Path, key: str, text: str) -> np.ndarray:
    body = text.strip()
    if not (body.startswith("[") and body.endswith("]")):
        raise ValueError(f"{path}: {key} must look like '[a b c; d e f; g h i]', got {text!r}")
    rows = [r.split() for r in body[1:-1].split(";")]
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        raise ValueError(f"{path}: {key} must be 3x3, got {text!r}")
    try:
        mat = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: {key} has non-numeric entries: {text!r}") from err
    return mat


def read_calib(path: str | os.PathLike) -> dict:
    """Parse a Middlebury 2014 / ETH3D ``calib.txt`` (``key=value`` lines).

    Returns:
        dict with ``cam0``, ``cam1`` (3x3 float64 intrinsics, px), ``doffs`` (x-difference of
        principal points, px), ``baseline`` (as stored: mm for Middlebury), ``width``,
        ``height``, ``ndisp`` and, when present, ``isint``, ``vmin``, ``vmax`` (int), ``dyavg``,
        ``dymax`` (float); unknown keys are kept (float when numeric, else str).
        Depth (same unit as baseline) = baseline * f / (d + doffs), f = cam0[0, 0].
    """
    path = Path(path)
    _require_file(path)
    out: dict = {}
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "=" not in line:
            raise ValueError(f"{path}:{n}: expected 'key=value', got {line!r}")
        key, value = (s.strip() for s in line.split("=", 1))
        if key in ("cam0", "cam1"):
            out[key] = _parse_matrix(path, key, value)
            continue
        try:
            num = float(value)
        except ValueError:
            out[key] = value
            continue
        out[key] = int(num) if key in _INT_KEYS and num.is_integer() else num
    missing = [k for k in ("cam0", "cam1", "baseline", "width", "height") if k not in out]
    if missing:
        raise ValueError(f"{path}: calibration is missing {missing} (truncated or not calib.txt?)")
    return out
