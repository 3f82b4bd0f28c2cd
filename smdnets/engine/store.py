"""Checks of what the run store reads: each file is checked, and against a manifest of checksums.

A run directory (:mod:`smdnets.engine.experiments`) holds three kinds of file:

- **primary** (``config.json``, ``checkpoint.pt``): the run itself. One that fails its check is
  an error (:class:`StoreError`) that names the file and the fix: restore the file, or delete the
  run directory to retrain. Nothing can recompute it.
- **derived** (``summary.json``, ``metrics.json``, ``per_image.csv``, ``timings.json``,
  ``real_evals.json``, ``manifest.json``): caches. One that fails is a cache miss: the reader
  warns once with one line naming the file (:class:`StoreWarning`) and the result is
  recomputed (the evaluation runs again; ``summary.json`` is rebuilt from the checkpoint).
- **records** (``env.json``, ``train_log.csv``): how the run was trained. One that fails is
  reported (a warning when read, a problem in :func:`~smdnets.engine.verify.verify`); only
  retraining remakes it.

The checks: a JSON file parses to an object (``config.json`` to a valid config, and in
:func:`~smdnets.engine.verify.verify` one whose train hash is the directory's key); a CSV file
has its columns (``per_image.csv``: ``eval``, ``name`` and every metric column of each evaluation in
``metrics.json``, with the ``n_images`` rows it says); a checkpoint is a whole zip archive; and
each file that ``manifest.json`` lists has the size and sha256 recorded there. The manifest is
written atomically at the end of a run's training and after each evaluation, with the entries of
the files written then; a store written before manifests existed gets the other checks only.

The readers (:mod:`smdnets.engine.store_readers`) do not hold the run's lock: a check that
fails while another process holds it (its files may be mid-update) is retried for up to
:data:`RETRY_S` seconds, and under the lock once it is free, before it counts (:func:`retried`).
:func:`~smdnets.engine.verify.verify` checks a whole store (``smdnets store verify``);
``repair=True`` deletes the derived files that fail (never a primary file or a record).
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path

import pandas as pd

from smdnets.files import atomic_write_json

__all__ = [
    "DERIVED",
    "MANIFEST",
    "PRIMARY",
    "RECORDS",
    "StoreError",
    "StoreWarning",
    "kind",
    "load_checked",
    "locked",
    "retried",
    "UNVERIFIED_MISS",
    "read_manifest",
    "row_problems",
    "stamps",
    "write_manifest",
]

PRIMARY = ("config.json", "checkpoint.pt")
DERIVED = (
    "summary.json",
    "metrics.json",
    "per_image.csv",
    "timings.json",
    "real_evals.json",
    "eval_sources.json",
)
RECORDS = ("env.json", "train_log.csv")
MANIFEST = "manifest.json"
#: Files whose size and checksum the manifest records: those the engine writes
#: (``real_evals.json`` is written by the paper layer after the evaluation it describes).
LISTED = PRIMARY + RECORDS + DERIVED[:4]
#: Derived files that count only when the manifest records them: one that it does not (the
#: manifest deleted, the file copied in) is a cache miss, recomputed from the checkpoint.
UNVERIFIED_MISS = DERIVED[:4]
#: Files written by training (their manifest entries are updated at the end of a training).
TRAINING_FILES = ("config.json", "checkpoint.pt", "env.json", "train_log.csv", "summary.json")
#: Files written by an evaluation.
EVALUATION_FILES = ("metrics.json", "per_image.csv", "timings.json")
#: Keys of an evaluation in ``metrics.json`` that are counts of rows, not per-image columns.
ROW_COUNTS = ("n_images", "n_images_no_edges", "n_images_no_valid")
#: How long a reader retries a failed check while another process holds the run's lock.
RETRY_S = 2.0


class StoreError(ValueError):
    """A primary file of a run (config, checkpoint) fails its check: restore it or retrain."""


class StoreWarning(UserWarning):
    """A derived file or a record of a run fails its check (a cache miss, recomputed)."""


def kind(name: str) -> str:
    """``primary`` | ``derived`` | ``record`` for a file name of a run directory."""
    if name in PRIMARY:
        return "primary"
    return "record" if name in RECORDS else "derived"


# ---------------------------------------------------------------------------------------------
# The run's lock

_HELD: set[Path] = set()  # run directories whose lock this process holds


@contextmanager
def locked(run_dir: Path, *, wait: bool = True):
    """Hold an exclusive lock on ``run_dir`` (blocks while another process holds it).

    Args:
        run_dir: the run directory (created if missing).
        wait: False raises :class:`BlockingIOError` at once when another process holds it.
    """
    run_dir = Path(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        handle = open(run_dir / ".lock", "w")
    except OSError as err:  # permission, a file in place of a folder, read-only fs, disk full
        raise type(err)(
            err.errno,
            f"cannot write to the run store at {run_dir}: {err.strerror}; "
            "set --runs-dir or SMDNETS_RUNS to a writable directory",
        ) from err
    with handle:
        fcntl.flock(handle, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        _HELD.add(run_dir.resolve())
        try:
            yield
        finally:
            _HELD.discard(run_dir.resolve())
            fcntl.flock(handle, fcntl.LOCK_UN)


def retried(run_dir: Path, attempt):
    """``attempt() -> (value, problems)``, retried while a writer may be mid-update.

    With problems and the lock free, the check is repeated under the lock (then the files are
    as their last writer left them); while another process holds the lock it is repeated for up
    to :data:`RETRY_S` seconds. Inside this process's own lock the first answer stands.

    Args:
        run_dir: the run directory whose lock guards the files ``attempt`` reads.
        attempt: reads and checks them; returns (the value read, a list of problems).
    Returns:
        the (value, problems) of the last attempt.
    """
    value, problems = attempt()
    deadline = time.monotonic() + RETRY_S
    while problems and Path(run_dir).resolve() not in _HELD:
        try:
            with locked(run_dir, wait=False):
                return attempt()
        except BlockingIOError:
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
            value, problems = attempt()
        except OSError:  # a read-only store: the first answer stands
            break
    return value, problems


# ---------------------------------------------------------------------------------------------
# The manifest


def digest(path: Path, data: bytes | None = None) -> dict:
    """``{"size": bytes, "sha256": hex}`` of a file (of ``data``, its content when read)."""
    if data is not None:
        return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"size": path.stat().st_size, "sha256": h.hexdigest()}


def read_manifest(run_dir: Path) -> tuple[dict | None, str | None]:
    """(``{file: {size, sha256}}`` or None without a readable manifest, the problem if any)."""
    path = run_dir / MANIFEST
    try:
        data = json.loads(path.read_text())
        files = data["files"]
        if not all(isinstance(e, dict) and {"size", "sha256"} <= e.keys() for e in files.values()):
            raise ValueError("an entry lacks size or sha256")
        return files, None
    except FileNotFoundError:
        return None, None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        return None, f"{path} is unreadable ({_reason(err)}); the other files get no checksum check"


def stamps(run_dir: Path, names) -> dict[str, tuple[int, int] | None]:
    """``{name: (size, mtime_ns) or None}``: what :func:`write_manifest` compares with ``since``."""
    out = {}
    for name in names:
        try:
            st = (Path(run_dir) / name).stat()
            out[name] = (st.st_size, st.st_mtime_ns)
        except FileNotFoundError:
            out[name] = None
    return out


def write_manifest(run_dir: Path, names, *, since: dict | None = None) -> bool:
    """Record size and sha256 of ``names`` in ``run_dir/manifest.json`` (atomic; the entries of
    other files are kept, a missing file's entry goes). Call it holding the run's lock.

    Args:
        run_dir: the run directory.
        names: the files just written (e.g. :data:`TRAINING_FILES`, :data:`EVALUATION_FILES`).
        since: :func:`stamps` taken before the writing: a file listed already whose stamp is
            unchanged keeps its entry (a file changed behind the store's back is not blessed).
    Returns:
        whether the manifest changed (an unchanged one is not rewritten).
    """
    run_dir = Path(run_dir)
    old = read_manifest(run_dir)[0] or {}
    now = stamps(run_dir, names)
    files = dict(old)
    for name in names:
        if now[name] is None:
            files.pop(name, None)
        elif since is None or name not in old or since.get(name) != now[name]:
            files[name] = digest(run_dir / name)
    if files == old and (run_dir / MANIFEST).is_file():
        return False
    atomic_write_json(run_dir / MANIFEST, {"format": 1, "files": files}, remove_stale=True)
    return True


# ---------------------------------------------------------------------------------------------
# Checks of one file


def _reason(err: BaseException) -> str:
    text = str(err).splitlines()[0] if str(err) else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _parse(path: Path, data: bytes | None):
    """The content of a run file (dict, DataFrame, or None for a checkpoint) from ``data``, its
    bytes (None: a checkpoint read in place, its zip directory only); raises if bad."""
    name = path.name
    if name == "checkpoint.pt":
        source = path if data is None else io.BytesIO(data)
        with zipfile.ZipFile(source) as archive:  # a truncated file has no central directory
            if not archive.namelist():
                raise ValueError("an empty archive")
        return None
    if name.endswith(".csv"):
        frame = pd.read_csv(io.BytesIO(data))
        need = ["eval", "name"] if name == "per_image.csv" else _log_fields()
        missing = [c for c in need if c not in frame.columns]
        if missing:
            raise ValueError(f"no column {', '.join(missing)} (columns: {list(frame.columns)})")
        return frame
    data = json.loads(data)
    if not isinstance(data, dict):
        raise ValueError(f"a JSON {type(data).__name__}, not an object")
    if name == "config.json":
        from smdnets.engine.config import from_dict

        from_dict(data)
    elif name == "summary.json":
        missing = [k for k in ("train_hash", "step", "finished") if k not in data]
        if missing:
            raise ValueError(f"no key {', '.join(missing)}")
    elif name == "metrics.json":
        bad = [k for k, v in data.items() if not isinstance(v, dict) or "n_images" not in v]
        if bad:
            raise ValueError(f"evaluation {bad[0]!r} has no n_images")
    return data


def _log_fields() -> list[str]:
    from smdnets.engine.train_log import LOG_FIELDS

    return list(LOG_FIELDS)


def load_checked(run_dir: Path, name: str, manifest: dict | None):
    """(content or None, the problem or None) of one file; None, None when it is absent."""
    path = run_dir / name
    entry = (manifest or {}).get(name)
    try:
        # one read serves the parse and the checksum; a checkpoint without a manifest entry is
        # only opened (its zip directory), not read whole
        data = None if entry is None and name == "checkpoint.pt" else path.read_bytes()
        content = _parse(path, data)
    except FileNotFoundError:
        listed = manifest is not None and name in manifest and kind(name) != "derived"
        return None, (f"{path} is missing (manifest.json lists it)" if listed else None)
    except Exception as err:  # noqa: BLE001 - any parse failure is the file's problem
        return None, f"{path} is unreadable ({_reason(err)})"
    if entry is None and name in UNVERIFIED_MISS:
        # a result the manifest does not vouch for may have been changed behind the store's back
        return None, (
            f"{path} is not recorded in manifest.json (written outside the store, or "
            "the manifest was lost): unverified"
        )
    if entry is not None:
        found = digest(path, data)
        if found["size"] != entry["size"]:
            return None, (
                f"{path} has {found['size']} bytes, manifest.json says {entry['size']} "
                "(changed or truncated after it was written)"
            )
        if found["sha256"] != entry["sha256"]:
            return None, f"{path} does not match its sha256 in manifest.json (changed on disk)"
    return content, None


def row_problems(path: Path, metrics: dict, rows: pd.DataFrame | None) -> dict[str, str]:
    """{evaluation key: problem} for the evaluations of ``metrics`` that lack per-image rows."""
    out = {}
    for key, summary in metrics.items():
        columns = [] if rows is None else list(rows.columns)
        missing = [c for c in summary if c not in ROW_COUNTS and c not in columns]
        have = 0 if rows is None else int((rows["eval"] == key).sum())
        need = int(summary.get("n_images", 0))
        if rows is not None and missing and have:
            out[key] = f"{path} lacks the columns {', '.join(missing)} of evaluation {key}"
        elif have < need:
            out[key] = f"{path} holds {have} of the {need} rows of evaluation {key}"
    return out
