"""Resumable, checksum-verified, atomic downloads and safe archive extraction.

:func:`download` streams ``url`` into ``<dest>.part``; if that file exists (an interrupted run)
it asks the server for the remaining bytes with an HTTP ``Range`` request and appends them
(a server that ignores ``Range`` answers 200 and the download restarts from zero). When the
transfer is complete the SHA-256 is checked (if given) and ``.part`` is renamed to ``dest``
with :func:`os.replace`, so ``dest`` never holds a partial or corrupt file. A dropped
connection is retried (resuming) ``retries`` times before the error is raised; the ``.part``
file is kept, so a later call resumes too.
"""

from __future__ import annotations

import hashlib
import http.client
import os
import shutil
import tarfile
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from pathlib import Path, PurePosixPath

from tqdm import tqdm  # text bars everywhere: tqdm.auto warns in kernels without ipywidgets

from smdnets.files import atomic_write_text

__all__ = [
    "CHUNK",
    "download",
    "extract",
    "fetch",
    "sha256sum",
]

CHUNK = 1 << 20


def sha256sum(path: str | os.PathLike, chunk: int = CHUNK) -> str:
    """Hex SHA-256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


class _Incomplete(Exception):
    """The connection closed before the announced number of bytes arrived."""


def _manual_hint(url: str, dest: Path) -> str:
    return f"download manually from {url} and place it at {dest}"


def _fetch(url: str, part: Path, *, resume: bool, progress: bool, timeout: float) -> None:
    """One HTTP attempt: append to ``part`` from its current size (or restart)."""
    offset = part.stat().st_size if (resume and part.exists()) else 0
    headers = {"User-Agent": "smdnets-downloader"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
    req = urllib.request.Request(url, headers=headers)
    try:
        resp = urllib.request.urlopen(req, timeout=timeout)
    except urllib.error.HTTPError as err:
        if err.code == 416 and offset:  # nothing left to send: .part already holds everything
            total = err.headers.get("Content-Range", "").rpartition("/")[2]
            if total.isdigit() and int(total) == offset:
                return
            part.unlink()  # .part is longer than the remote file or inconsistent: restart
            return _fetch(url, part, resume=False, progress=progress, timeout=timeout)
        raise
    with resp:
        if offset and resp.status != 206:
            offset = 0  # the server ignored Range and sends the whole file
        length = resp.headers.get("Content-Length")
        remaining = int(length) if length is not None and length.isdigit() else None
        total = None if remaining is None else offset + remaining
        got = 0
        with (
            open(part, "ab" if offset else "wb") as f,
            tqdm(
                total=total,
                initial=offset,
                unit="B",
                unit_scale=True,
                desc=part.name[: -len(".part")],
                disable=not progress,
            ) as bar,
        ):
            while block := resp.read(CHUNK):
                f.write(block)
                got += len(block)
                bar.update(len(block))
        if remaining is not None and got < remaining:
            raise _Incomplete(f"connection closed after {offset + got} of {total} bytes")


def download(
    url: str,
    dest: str | os.PathLike,
    *,
    sha256: str | None = None,
    resume: bool = True,
    progress: bool = True,
    timeout: float = 60.0,
    retries: int = 3,
    overwrite: bool = False,
) -> Path:
    """Download ``url`` to ``dest`` (resumable, verified, atomic); return ``dest``.

    Args:
        url: http(s) or file URL.
        dest: final file path; its folder is created.
        sha256: expected hex digest; None skips verification.
        resume: continue an existing ``<dest>.part`` with a Range request.
        progress: show a tqdm progress bar.
        timeout: socket timeout per request (s).
        retries: extra attempts (each resuming) after a dropped connection.
        overwrite: download even if ``dest`` exists (otherwise an existing ``dest`` is kept,
            after checking ``sha256`` when given).
    Raises:
        RuntimeError: the host is unreachable or the server answers with an error (the message
            says how to download manually), or the transfer kept failing.
        ValueError: checksum mismatch (the partial file is deleted, ``dest`` not created).
    """
    dest = Path(dest)
    part = dest.with_name(dest.name + ".part")
    if dest.exists() and not overwrite:
        if sha256 is None or sha256sum(dest) == sha256.lower():
            return dest
        raise ValueError(
            f"{dest} exists but its SHA-256 differs from {sha256}; delete it or pass overwrite=True"
        )
    dest.parent.mkdir(parents=True, exist_ok=True)
    host = urllib.parse.urlsplit(url).netloc or url
    for attempt in range(retries + 1):
        try:
            _fetch(url, part, resume=resume or attempt > 0, progress=progress, timeout=timeout)
            break
        except urllib.error.HTTPError as err:
            raise RuntimeError(
                f"{url}: server answered HTTP {err.code} {err.reason}; {_manual_hint(url, dest)}"
            ) from err
        except urllib.error.URLError as err:
            raise RuntimeError(
                f"cannot reach {host}: {err.reason}; {_manual_hint(url, dest)}"
            ) from err
        except (_Incomplete, http.client.HTTPException, OSError) as err:
            if attempt == retries:
                raise RuntimeError(
                    f"download of {url} failed after {retries + 1} attempts ({err}); the partial "
                    f"file {part} is kept and the next call resumes it; or "
                    f"{_manual_hint(url, dest)}"
                ) from err
            time.sleep(min(2.0**attempt, 30.0) * 0.1)
    if sha256 is not None:
        digest = sha256sum(part)
        if digest != sha256.lower():
            part.unlink()
            raise ValueError(
                f"checksum mismatch for {url}: expected SHA-256 {sha256}, got {digest}; the "
                f"corrupt download was deleted and {dest} was not created"
            )
    os.replace(part, dest)
    return dest


def _safe_target(dest: Path, name: str) -> Path:
    """``dest / name`` after refusing absolute names and ``..`` components."""
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or (p.parts and ":" in p.parts[0]):
        raise ValueError(f"refusing unsafe archive member {name!r} (absolute or outside dest)")
    return dest.joinpath(*p.parts)


def _extract_member(target: Path, is_dir: bool, open_member) -> bool:
    """Write one archive member to ``target`` (a folder is only created); True for a file."""
    if is_dir:
        target.mkdir(parents=True, exist_ok=True)
        return False
    target.parent.mkdir(parents=True, exist_ok=True)
    with open_member() as src, open(target, "wb") as dst:
        shutil.copyfileobj(src, dst, CHUNK)
    return True


def extract(archive: str | os.PathLike, dest: str | os.PathLike, *, members=None) -> list[Path]:
    """Extract a zip or tar(.gz/.bz2/.xz) archive into ``dest`` safely; return the files written.

    Args:
        archive: the archive file.
        dest: target folder (created).
        members: optional predicate ``name -> bool`` selecting members (e.g. only
            ``training/instance/`` of KITTI's semantics archive).
    Raises:
        ValueError: an unsafe member (absolute path, ``..``, link or device) or unknown format.
    """
    archive, dest = Path(archive), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as zf:
            infos = [i for i in zf.infolist() if members is None or members(i.filename)]
            targets = [(_safe_target(dest, i.filename), i) for i in infos]  # check all first
            for target, info in targets:
                if _extract_member(target, info.is_dir(), lambda info=info: zf.open(info)):
                    written.append(target)
    elif tarfile.is_tarfile(archive):
        with tarfile.open(archive) as tf:
            infos = [i for i in tf.getmembers() if members is None or members(i.name)]
            for info in infos:
                _safe_target(dest, info.name)
                if not (info.isfile() or info.isdir()):
                    raise ValueError(f"refusing archive member {info.name!r}: not a regular file")
            for info in infos:
                target = _safe_target(dest, info.name)
                if _extract_member(target, info.isdir(), lambda info=info: tf.extractfile(info)):
                    written.append(target)
    else:
        raise ValueError(f"{archive}: not a zip or tar archive")
    return written


def fetch(
    url: str,
    archive_dir: str | os.PathLike,
    dest: str | os.PathLike | None,
    *,
    sha256: str | None = None,
    members=None,
    keep_archive: bool = True,
    progress: bool = True,
) -> Path:
    """Download ``url`` into ``archive_dir`` and (if ``dest``) extract it there, once.

    A marker file ``<dest>/.<archive name>.extracted`` makes repeated calls no-ops, so a data
    script can be rerun after an interruption. Returns ``dest`` (or the archive path).
    """
    name = Path(urllib.parse.urlsplit(url).path).name
    archive = Path(archive_dir) / name
    if dest is None:
        return download(url, archive, sha256=sha256, progress=progress)
    dest = Path(dest)
    marker = dest / f".{name}.extracted"
    if marker.exists():
        return dest
    download(url, archive, sha256=sha256, progress=progress)
    files = extract(archive, dest, members=members)
    atomic_write_text(marker, f"{url}\n{len(files)} files\n")
    if not keep_archive:
        archive.unlink()
    return dest
