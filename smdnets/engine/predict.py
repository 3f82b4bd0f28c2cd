"""Run a trained model on your own stereo pair at any output resolution.

``smdnets predict left.png right.png --scale 4 --out result/`` calls :func:`predict_files`,
which predicts with the run's predictor (:func:`smdnets.engine.predictors.build_predictor`): for
an SMD run the backbone runs once on the input pair, the SMD head is queried chunk by chunk on
the output grid and every map is written straight into a memory-mapped ``.npy`` file, so memory
stays flat in the output size (16x the input pixels of a 0.5 Mpx pair is a 128 Mpx map, 512 MB
per map on disk, a few hundred MB of RAM). Disparities are in pixels of the *input* image, as
in the paper; multiply by the scale factor for output-grid pixels. What it writes and how (the
formats, the output folder's marker, the staged write) is :mod:`smdnets.engine.predict_output`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import torch

from smdnets.engine.predict_output import (
    FORMATS,
    OUTPUT_MARKER,
    check_output_dir,
    preallocate,
    staged_output,
    write_formats,
)
from smdnets.files import check_name

__all__ = [
    "DEFAULT_CHECKPOINT",
    "IMAGE_SUFFIXES",
    "check_predict_options",
    "find_pairs",
    "load_model_from_checkpoint",
    "predict_files",
    "predict_pairs",
    "shipped_checkpoint",
]

#: The small model shipped with the package (cpu profile, synthetic data): see its JSON sidecar.
DEFAULT_CHECKPOINT = "psm-bimodal-dda10-cpu.pt"


def shipped_checkpoint() -> Path:
    """Path of the checkpoint shipped in ``smdnets/resources/weights``."""
    path = Path(str(resources.files("smdnets.resources").joinpath("weights", DEFAULT_CHECKPOINT)))
    if not path.is_file():
        raise FileNotFoundError(
            f"the shipped checkpoint {path} is missing; pass --checkpoint runs/<run>/checkpoint.pt "
            "or rebuild it with 'python data_scripts/train_shipped_model.py'"
        )
    return path


def load_model_from_checkpoint(
    checkpoint: str | Path | None, device: str | torch.device = "cpu", *, config=None
):
    """(model in eval mode, its config) from a run's ``checkpoint.pt``.

    Args:
        checkpoint: the file (None: :func:`shipped_checkpoint`).
        device: where the model goes.
        config: the ExperimentConfig to build (None: the one stored in the checkpoint); the
            stored config must agree with it on the architecture keys
            (:func:`smdnets.engine.checkpoint.check_config`).
    """
    from smdnets.engine.builders import build_model
    from smdnets.engine.checkpoint import load_checkpoint, load_model_state
    from smdnets.engine.config import from_dict

    path = Path(checkpoint) if checkpoint else shipped_checkpoint()
    state = load_checkpoint(path, map_location=device, config=config)
    config = from_dict(state["config"]) if config is None else config
    model = build_model(config)
    load_model_state(model, state["model"])
    return model.to(device).eval(), config


def _load_pair(left_path, right_path, in_channels: int):
    from smdnets.data.io import read_image

    left, right = read_image(left_path), read_image(right_path)
    if left.shape != right.shape:
        raise ValueError(
            f"left and right images must have the same size, got {left.shape[:2]} ({left_path}) "
            f"and {right.shape[:2]} ({right_path}); rectify and crop them to one size"
        )

    def to_tensor(img):
        t = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)
        return t.mean(0, keepdim=True) if in_channels == 1 else t

    return to_tensor(left)[None], to_tensor(right)[None]


def check_predict_options(
    *, left, right, scale, out_size, calib, focal, baseline, chunk, chunk_bytes, precision
) -> None:
    """Every option of :func:`predict_files`, checked before any work (ValueError, or
    FileNotFoundError for a missing file, naming the option)."""
    import math

    for name, path in (("left", left), ("right", right), ("--calib", calib)):
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"{name} image/file not found: {path}")
    if out_size is None and not (scale is not None and math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    if out_size is not None and not (
        len(out_size) == 2 and all(isinstance(v, int) and v > 0 for v in out_size)
    ):
        raise ValueError(f"out_size must be two positive ints (H, W), got {out_size!r}")
    if (focal is None) != (baseline is None):
        raise ValueError("focal and baseline go together (or give calib)")
    for name, value in (("focal", focal), ("baseline", baseline)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    if calib is not None:
        from smdnets.data.io import read_calib

        cal = read_calib(calib)  # a calib.txt that does not parse fails here, not at the end
        if "cam0" not in cal or "baseline" not in cal:
            raise ValueError(f"--calib {calib} has no cam0 / baseline entries")
    for name, value in (("chunk", chunk), ("chunk_bytes", chunk_bytes)):
        if value is not None and not (isinstance(value, int) and value > 0):
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if precision not in ("float32", "bfloat16"):
        raise ValueError(f"precision must be float32 or bfloat16, got {precision!r}")


def predict_files(
    left,
    right,
    *,
    checkpoint=None,
    out_dir,
    scale: float | None = 1.0,
    out_size: tuple[int, int] | None = None,
    calib=None,
    focal: float | None = None,
    baseline: float | None = None,
    chunk: int | None = None,
    chunk_bytes: int | None = None,
    device: str = "cpu",
    precision: str = "float32",
    formats=("pfm", "png"),
    model=None,
    config=None,
) -> list[Path]:
    """Predict the disparity of one pair and write it to ``out_dir``.

    Writes ``disparity.npy`` (float32, input px, memory-mapped), ``disparity.pfm``,
    ``disparity.png`` (colour preview), ``entropy.npy`` / ``entropy.png`` for probabilistic
    heads and, with ``calib`` or ``focal`` + ``baseline``, ``points.ply``. Every option is
    checked before any work; the files are written into a temporary folder beside ``out_dir``
    that replaces it once complete, so ``out_dir`` holds all of one run's files or none of
    them (a failed or killed run leaves an earlier output as it was). A folder holding other
    files is refused (:func:`~smdnets.engine.predict_output.check_output_dir`).

    Args:
        left, right: image paths of one rectified pair (same size).
        checkpoint: ``checkpoint.pt`` of a run (default: the shipped model).
        out_dir: output directory (created or replaced).
        scale: output / input size factor (non-integer allowed); or
        out_size: explicit (H, W) output size in output px.
        calib: Middlebury / ETH3D ``calib.txt`` (focal, principal point, baseline, doffs).
        focal, baseline: focal length in input px and baseline, instead of ``calib``.
        chunk: query points per head call; default: from ``chunk_bytes``.
        chunk_bytes: activation bytes per head call (default
            :data:`smdnets.query.DEFAULT_CHUNK_BYTES`); give chunk or chunk_bytes, not both.
        device: ``cpu`` or ``cuda``.
        precision: ``"float32"`` or ``"bfloat16"`` (:mod:`smdnets.precision`).
        formats: besides the ``.npy`` maps: ``pfm`` (``disparity.pfm``), ``png`` (colour
            previews), ``kitti`` (``disparity_kitti.png``, KITTI's uint16 format, 256 x the
            disparity in px of the OUTPUT grid, i.e. the input-px disparity times the
            output / input width).
        model, config: an already loaded model and its config (:func:`predict_pairs` loads
            it once for many pairs); default: loaded from ``checkpoint``.

    Returns:
        The paths written (inside ``out_dir``).
    """
    from smdnets.engine.predictors import build_predictor
    from smdnets.engine.runtime import check_device

    check_predict_options(
        left=left,
        right=right,
        scale=scale,
        out_size=out_size,
        calib=calib,
        focal=focal,
        baseline=baseline,
        chunk=chunk,
        chunk_bytes=chunk_bytes,
        precision=precision,
    )
    formats = tuple(formats)
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown:
        raise ValueError(f"unknown output format(s) {unknown}; valid: {list(FORMATS)}")
    device = check_device(device)
    out_dir = Path(out_dir)
    check_output_dir(out_dir)
    if model is None:
        model, config = load_model_from_checkpoint(checkpoint, device)
    # the run's own method (an original-method run predicts with its backbone, as it evaluates)
    predictor = build_predictor(
        config, chunk=chunk, chunk_bytes=chunk_bytes, precision=precision, with_entropy=True
    )
    left_t, right_t = _load_pair(left, right, model.backbone.in_channels)
    right_t = None if config.model.mode == "monocular" else right_t
    h, w = left_t.shape[-2:]
    size = model.output_size((h, w), out_size, None if out_size else scale)
    with staged_output(out_dir) as stage:
        keys = ["disparity"] + (["entropy"] if config.model.output != "disparity" else [])
        arrays = {}
        for k in keys:
            path = stage / f"{k}.npy"
            arrays[k] = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=size)
            preallocate(path)
        predictor(
            model,
            left_t.to(device),
            None if right_t is None else right_t.to(device),
            out_size=size,
            outputs=arrays,
        )
        names = write_formats(
            stage,
            arrays,
            formats=formats,
            in_size=(h, w),
            out_size=size,
            left=left,
            calib=calib,
            focal=focal,
            baseline=baseline,
        )
        del arrays  # close the maps before the folder moves
        (stage / OUTPUT_MARKER).write_text(f"written by smdnets predict: {', '.join(names)}\n")
    return [out_dir / name for name in names]


def find_pairs(left, right) -> list[tuple[str, Path, Path]]:
    """``(name, left, right)`` of every pair that two paths name: two files (one pair), two
    folders (the images of the same file name in both), or two glob patterns (matched by file
    name); ValueError naming what does not match."""
    import glob

    left, right = str(left), str(right)

    def images(spec: str) -> dict[str, Path]:
        path = Path(spec)
        if path.is_dir():
            found = [p for p in sorted(path.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES]
        elif any(c in spec for c in "*?["):
            found = [Path(p) for p in sorted(glob.glob(spec))]
        else:
            return {}
        return {p.stem: p for p in found if p.is_file()}

    if Path(left).is_file() and Path(right).is_file():
        return [(Path(left).stem, Path(left), Path(right))]
    a, b = images(left), images(right)
    if not a or not b:
        raise ValueError(
            f"no stereo pairs in {left!r} and {right!r}: give two image files, two "
            "folders of images with the same names, or two glob patterns"
        )
    only = sorted(set(a) ^ set(b))
    if only:
        raise ValueError(
            f"{len(only)} image(s) have no partner of the same name in the other view: {only[:5]}"
        )
    return [(name, a[name], b[name]) for name in sorted(a)]


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


def predict_pairs(
    pairs, *, out_dir, checkpoint=None, device: str = "cpu", progress: bool = True, **options
) -> list[Path]:
    """:func:`predict_files` for many pairs with one loaded model: pair ``name`` goes to
    ``out_dir/<name>/`` (each folder written whole, as :func:`predict_files` does).

    Args:
        pairs: ``(name, left, right)`` of :func:`find_pairs`.
        out_dir: the folder of the per-pair folders (created).
        checkpoint, device: as for :func:`predict_files`.
        progress: a progress bar over the pairs.
        options: the other options of :func:`predict_files` (scale, formats, ...).
    Returns:
        Every path written.
    """
    from tqdm import tqdm

    from smdnets.engine.runtime import check_device

    names = [name for name, _, _ in pairs]
    for name in names:
        check_name(name, "pair name")  # each becomes a folder
    for name in names:
        check_output_dir(Path(out_dir) / name)  # all refused before any work
    model, config = load_model_from_checkpoint(checkpoint, check_device(device))
    written = []
    for name, left, right in tqdm(pairs, disable=not progress, desc="pairs", unit="pair"):
        written += predict_files(
            left,
            right,
            out_dir=Path(out_dir) / name,
            device=device,
            model=model,
            config=config,
            **options,
        )
    return written
