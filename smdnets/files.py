"""Atomic file writes: the one implementation every writer in the package uses.

A file is written to a temporary name in the SAME folder (``.<name>.<pid>.<token>.tmp``),
flushed and fsynced, then :func:`os.replace`-d over the target, and the folder is fsynced. A
crash or SIGKILL at any moment leaves either the previous file or the new one, never a
half-written file; an exception while writing removes the temporary file and leaves the
previous version unchanged. The new file gets the mode a plain ``open(path, "w")`` would give
(``0o666`` less the umask).

An :class:`OSError` (no folder, no permission, disk full) is raised again with a message that
names the file and its folder; a writer that fails otherwise on a full disk (``torch.save``
says "unexpected pos") is reported as "no space left" too (:func:`no_space_left`).

Names that become paths (presets, profiles, splits, run names) are checked by
:func:`check_name`, and a path that must stay inside a folder by :func:`check_inside`.
"""

from __future__ import annotations

import errno
import json
import os
import re
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = [
    "NAME_PATTERN",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "check_inside",
    "check_name",
    "fsync_dir",
    "no_space_left",
]

#: A name that may become one path component: letters, digits, ``._+-``, not starting with a
#: dot or a dash (no ``/``, no ``..``, not hidden).
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


def check_name(value: str, what: str) -> str:
    """``value`` if it is a plain name (:data:`NAME_PATTERN`), else ValueError naming ``what``.

    Args:
        value: e.g. a preset, profile or split name.
        what: how the message calls it, e.g. ``"preset"``.
    """
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value) or ".." in value:
        raise ValueError(
            f"{what} {value!r} is not a plain name (letters, digits and ._+-, "
            "no path separators or '..'): names become file names"
        )
    return value


def check_inside(path: str | os.PathLike, root: str | os.PathLike, what: str) -> Path:
    """``path`` resolved, if it lies inside ``root``; ValueError naming ``what`` otherwise."""
    resolved, base = Path(path).resolve(), Path(root).resolve()
    if resolved != base and base not in resolved.parents:
        raise ValueError(f"{what} {path} resolves to {resolved}, outside {base}")
    return resolved


def no_space_left(folder: str | os.PathLike, need: int = 1 << 16) -> bool:
    """Whether the file system of ``folder`` has less than ``need`` bytes free."""
    try:
        return shutil.disk_usage(folder).free < need
    except OSError:
        return False


def _full_disk(path: Path, exc: BaseException) -> OSError:
    return OSError(
        errno.ENOSPC,
        f"no space left on the device of {path.parent} while writing "
        f"{path.name} ({type(exc).__name__}: {str(exc).strip()[:120]}); free some "
        "space and run again: the previous version of the file, if any, is "
        "unchanged",
    )


def fsync_dir(folder: str | os.PathLike) -> None:
    """fsync a folder so that a rename inside it is durable (a no-op where not possible)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _open_temporary(path: Path) -> tuple[int, Path]:
    """Create a new temporary file beside ``path`` (exclusive, mode 0o666 less the umask)."""
    while True:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue


def atomic_write(
    path: str | os.PathLike, write: Callable[[IO[bytes]], Any], *, remove_stale: bool = False
) -> Path:
    """Run ``write(fileobj)`` on a temporary binary file beside ``path``, then rename it over.

    Args:
        path: the target file; its folder is created if missing.
        write: called once with the open temporary file (binary mode).
        remove_stale: first delete temporary files of ``path`` that earlier writers left behind
            (a process killed mid-write leaves one). Only for writers of ``path`` that never
            run at the same time (a run directory under its lock): a concurrent writer's
            temporary file would be deleted under it.
    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if remove_stale:
            for stale in path.parent.glob(f".{path.name}.*.tmp"):
                stale.unlink(missing_ok=True)
        fd, tmp = _open_temporary(path)
    except OSError as exc:
        raise OSError(
            exc.errno,
            f"cannot write {path}: {exc.strerror}; check that the folder "
            f"{path.parent} exists, is writable and has free space",
        ) from exc
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        full = isinstance(exc, OSError) and exc.errno == errno.ENOSPC
        if full or (isinstance(exc, Exception) and no_space_left(path.parent)):
            raise _full_disk(path, exc) from exc
        if isinstance(exc, OSError):
            raise OSError(
                exc.errno,
                f"writing {path} failed: {exc.strerror or exc} (disk full or no "
                "permission?); the previous version of the file, if any, is unchanged",
            ) from exc
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, remove_stale: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`smdnets.files.atomic_write`)."""
    return atomic_write(path, lambda f: f.write(data), remove_stale=remove_stale)


def atomic_write_text(
    path: str | os.PathLike, text: str, *, encoding: str = "utf-8", remove_stale: bool = False
) -> Path:
    """Write ``text`` to ``path`` atomically, encoded (no newline translation)."""
    return atomic_write_bytes(path, text.encode(encoding), remove_stale=remove_stale)


def atomic_write_json(
    path: str | os.PathLike,
    obj: Any,
    *,
    indent: int = 2,
    sort_keys: bool = True,
    remove_stale: bool = False,
) -> Path:
    """Write ``obj`` as JSON (indented, sorted keys, ``default=str``, final newline) atomically."""
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, default=str) + "\n"
    return atomic_write_text(path, text, remove_stale=remove_stale)
