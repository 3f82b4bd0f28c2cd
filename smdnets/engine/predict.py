"""Run a trained model on your own stereo pair at any output resolution.

``smdnets predict left.png right.png --scale 4 --out result/`` calls :func:`predict_files`:
the backbone runs once on the input pair, the SMD head is queried chunk by chunk on the output
grid and every map is written straight into a memory-mapped ``.npy`` file, so memory stays flat
in the output size (16x the input pixels of a 0.5 Mpx pair is a 128 Mpx map, 512 MB per map on
disk, a few hundred MB of RAM). Disparities are in pixels of the *input* image, as in the paper;
multiply by the scale factor for output-grid pixels.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import torch

#: The small model shipped with the package (cpu profile, synthetic data): see its JSON sidecar.
DEFAULT_CHECKPOINT = "psm-bimodal-dda10-cpu.pt"
PREVIEW_PIXELS = 4_000_000  # colour previews above this size are downsampled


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
) -> list[Path]:
    """Predict the disparity of one pair and write it to ``out_dir``.

    Writes ``disparity.npy`` (float32, input px, memory-mapped), ``disparity.pfm``,
    ``disparity.png`` (colour preview), ``entropy.npy`` / ``entropy.png`` for probabilistic
    heads and, with ``calib`` or ``focal`` + ``baseline``, ``points.ply``.

    Args:
        left, right: image paths of one rectified pair (same size).
        checkpoint: ``checkpoint.pt`` of a run (default: the shipped model).
        out_dir: output directory (created).
        scale: output / input size factor (non-integer allowed); or
        out_size: explicit (H, W) output size in output px.
        calib: Middlebury / ETH3D ``calib.txt`` (focal, principal point, baseline, doffs).
        focal, baseline: focal length in input px and baseline, instead of ``calib``.
        chunk: query points per head call; default: from ``chunk_bytes``.
        chunk_bytes: activation bytes per head call (default
            :data:`smdnets.query.DEFAULT_CHUNK_BYTES`); give chunk or chunk_bytes, not both.
        device: ``cpu`` or ``cuda``.
        precision: ``"float32"`` or ``"bfloat16"`` (:mod:`smdnets.precision`).

    Returns:
        The paths written.
    """
    from smdnets.data.io import write_pfm
    from smdnets.plotting import colorize, save_png

    model, config = load_model_from_checkpoint(checkpoint, device)
    left_t, right_t = _load_pair(left, right, model.backbone.in_channels)
    right_t = None if config.model.mode == "monocular" else right_t
    h, w = left_t.shape[-2:]
    size = model.output_size((h, w), out_size, None if out_size else scale)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = ["disparity"] + (["entropy"] if config.model.output != "disparity" else [])
    arrays = {
        k: np.lib.format.open_memmap(out_dir / f"{k}.npy", mode="w+", dtype=np.float32, shape=size)
        for k in keys
    }
    model.predict(
        left_t.to(device),
        None if right_t is None else right_t.to(device),
        out_size=size,
        chunk=chunk,
        chunk_bytes=chunk_bytes,
        outputs=arrays,
        precision=precision,
    )
    written = []
    for k, arr in arrays.items():
        arr.flush()
        written.append(out_dir / f"{k}.npy")
        step = max(1, int(np.ceil(np.sqrt(arr.size / PREVIEW_PIXELS))))
        preview = np.asarray(arr[::step, ::step])
        written.append(
            save_png(
                out_dir / f"{k}.png",
                colorize(preview, cmap="magma" if k == "disparity" else "viridis"),
            )
        )
    write_pfm(out_dir / "disparity.pfm", arrays["disparity"])
    written.append(out_dir / "disparity.pfm")
    if calib is not None or focal is not None:
        written.append(
            _point_cloud(out_dir, arrays["disparity"], left, size, (h, w), calib, focal, baseline)
        )
    return written


def _point_cloud(out_dir, disp, left_path, size, input_size, calib, focal, baseline) -> Path:
    import cv2

    from smdnets.data.io import read_calib, read_image
    from smdnets.pointcloud import depth_to_points, disparity_to_depth, write_ply

    h, w = input_size
    s_y, s_x = size[0] / h, size[1] / w
    if calib is not None:
        cal = read_calib(calib)
        focal, baseline = float(cal["cam0"][0, 0]), float(cal["baseline"])
        cx, cy, doffs = (
            float(cal["cam0"][0, 2]),
            float(cal["cam0"][1, 2]),
            float(cal.get("doffs", 0.0)),
        )
    else:
        cx, cy, doffs = w / 2, h / 2, 0.0
    depth = disparity_to_depth(np.asarray(disp), focal=focal, baseline=baseline, doffs=doffs)
    points, index = depth_to_points(depth, focal=focal * s_x, cx=cx * s_x, cy=cy * s_y)
    image = cv2.resize(read_image(left_path), (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    colors = image.reshape(-1, 3)[index]
    return write_ply(out_dir / "points.ply", points, colors)
