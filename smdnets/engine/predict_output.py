"""What a prediction writes: its formats, the folder's marker, the staged write replacing it whole.

:func:`smdnets.engine.predict.predict_files` writes every file of one run into a temporary folder
beside its output folder (blocks reserved up front, so a full disk fails early), and that folder
replaces the output whole: an output holds all of one run's files or none of them.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = [
    "staged_output",
    "FORMATS",
    "OUTPUT_MARKER",
    "PREVIEW_PIXELS",
    "check_output_dir",
    "preallocate",
    "remove_dead_stages",
    "replace_dir",
    "write_formats",
]

PREVIEW_PIXELS = 4_000_000  # colour previews above this size are downsampled

#: Output formats of :func:`~smdnets.engine.predict.predict_files` besides the ``.npy`` maps.
FORMATS = ("pfm", "png", "kitti")
#: The file that marks a folder as the output of
#: :func:`~smdnets.engine.predict.predict_files` (it may replace it).
OUTPUT_MARKER = ".smdnets-predict"


def check_output_dir(out_dir: Path) -> None:
    """Refuse an output folder that holds files :func:`~smdnets.engine.predict.predict_files`
    did not write: a run replaces the whole folder, and must not delete anything else."""
    out_dir = Path(out_dir)
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file, not a folder")
    if (out_dir / OUTPUT_MARKER).is_file() or not any(out_dir.iterdir()):
        return
    raise ValueError(
        f"--out {out_dir} holds files smdnets predict did not write (no "
        f"{OUTPUT_MARKER}); a run replaces its output folder whole: choose a new "
        "or empty folder"
    )


def preallocate(path: Path) -> None:
    """Reserve a memory-mapped file's blocks now: on a full disk this fails with ENOSPC here,
    instead of a SIGBUS ("Bus error") when a page of the map is first written."""
    import os

    with open(path, "r+b") as f:
        size = os.fstat(f.fileno()).st_size
        if hasattr(os, "posix_fallocate") and size:
            os.posix_fallocate(f.fileno(), 0, size)


def remove_dead_stages(out_dir: Path) -> None:
    """Delete the temporary folders of earlier runs into ``out_dir`` that were killed (their
    process is gone): what a SIGKILL left is never mistaken for, nor kept beside, an output."""
    import os
    import shutil

    for stage in out_dir.parent.glob(f".{out_dir.name}.partial-*"):
        try:
            pid = int(stage.name.rsplit(".partial-", 1)[1].split("-")[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(stage, ignore_errors=True)
        except (ValueError, IndexError, PermissionError):
            continue


def replace_dir(stage: Path, out_dir: Path) -> None:
    """Put the finished ``stage`` folder where ``out_dir`` is (the old one goes whole)."""
    import os
    import shutil

    from smdnets.files import fsync_dir

    for path in stage.iterdir():
        with open(path, "rb") as f:
            os.fsync(f.fileno())
    old = None
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.rename(out_dir, old)
    os.rename(stage, out_dir)
    fsync_dir(out_dir.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def staged_output(out_dir: Path):
    """A fresh temporary folder beside ``out_dir``, which replaces ``out_dir`` whole when the
    block completes (:func:`replace_dir`) and is removed when it fails or is interrupted, so
    ``out_dir`` holds all of one run's files or none of them.

    Raises:
        OSError: ENOSPC, re-raised naming the device's folder and that nothing was written.
    """
    import errno
    import os
    import secrets
    import shutil

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_stages(out_dir)
    stage = out_dir.with_name(f".{out_dir.name}.partial-{os.getpid()}-{secrets.token_hex(3)}")
    try:
        stage.mkdir()
        yield stage
        replace_dir(stage, out_dir)
    except BaseException as exc:
        shutil.rmtree(stage, ignore_errors=True)
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            raise OSError(
                errno.ENOSPC,
                f"no space left on the device of {out_dir.parent} "
                f"while writing the prediction ({exc.filename or exc}); nothing was "
                f"written, {out_dir} is as it was",
            ) from exc
        raise


def write_formats(
    stage: Path, arrays: dict, *, formats, in_size, out_size, left, calib, focal, baseline
) -> list[str]:
    """Flush the ``.npy`` maps of ``arrays`` in ``stage`` and write the extra ``formats`` and the
    point cloud beside them; the names of the files written, in that order."""
    from smdnets.data.io import write_kitti_png, write_pfm
    from smdnets.plotting import colorize, save_png

    names = []
    for k, arr in arrays.items():
        arr.flush()
        names.append(f"{k}.npy")
        if "png" in formats:
            step = max(1, int(np.ceil(np.sqrt(arr.size / PREVIEW_PIXELS))))
            preview = np.asarray(arr[::step, ::step])
            cmap = "magma" if k == "disparity" else "viridis"
            names.append(save_png(stage / f"{k}.png", colorize(preview, cmap=cmap)).name)
    if "pfm" in formats:
        write_pfm(stage / "disparity.pfm", arrays["disparity"])
        names.append("disparity.pfm")
    if "kitti" in formats:
        factor = out_size[1] / in_size[1]  # input px -> output-grid px
        write_kitti_png(stage / "disparity_kitti.png", np.asarray(arrays["disparity"]) * factor)
        names.append("disparity_kitti.png")
    if calib is not None or focal is not None:
        ply = _point_cloud(
            stage, arrays["disparity"], left, out_size, in_size, calib, focal, baseline
        )
        names.append(ply.name)
    return names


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
