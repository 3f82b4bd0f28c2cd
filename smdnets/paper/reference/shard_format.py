"""The file format of a result shard and the checks on it, with no other part of the book.

A shard (:mod:`smdnets.paper.reference.shards`) is one gzip-compressed JSON object, byte-identical
for equal content (:func:`shard_bytes`); :func:`read_shard` checks its sha256 against the manifest
and its version, :func:`shard_numbers` names every number a retrain must reproduce, and
:func:`training_path_hash` fingerprints the code that made it. Evaluation keys are stored
portable (:func:`portable_key`). This module imports nothing else of :mod:`smdnets.paper`, so
that the readers (:mod:`smdnets.paper.reference.committed`) and the writers
(:mod:`smdnets.paper.reference.shards`) share it without a cycle.
"""

from __future__ import annotations

import ast
import gzip
import hashlib
import json
import os
import re
from pathlib import Path

__all__ = [
    "SHARDS_ENV",
    "SHARD_VERSION",
    "TRAINING_PATH",
    "ShardError",
    "portable_key",
    "read_shard",
    "shard_bytes",
    "shard_numbers",
    "shards_enabled",
    "training_path_hash",
]

SHARD_VERSION = 1
#: ``off``: the book trains what it needs instead of reading the committed shards.
SHARDS_ENV = "SMDNETS_SHARDS"
#: The package files whose code decides a shard's numbers (training, evaluation, data, the
#: figure values), relative to the package folder; :func:`training_path_hash` covers them.
TRAINING_PATH = (
    "*.py",
    "backbones/*.py",
    "data/*.py",
    "engine/*.py",
    "engine/config/*.py",
    "resources/splits/*.txt",
    "paper/tables/real_data.py",
    "paper/figures/fig1_point_clouds.py",
    "paper/figures/fig3_maps.py",
    "paper/figures/runs.py",
)
#: Modules of :data:`TRAINING_PATH` that never run in a training or an evaluation.
_NOT_TRAINING = {
    "cli.py",
    "cli_parser.py",
    "cli_predict.py",
    "__main__.py",
    "engine/convert.py",
    "engine/official_arch.py",
    "engine/verify.py",
    "plotting.py",
}


class ShardError(ValueError):
    """A shard file that is missing, fails its checksum or does not belong to the plan."""


def shards_enabled() -> bool:
    """False when ``$SMDNETS_SHARDS`` is ``off`` (train instead of reading the shards)."""
    return os.environ.get(SHARDS_ENV, "").strip().lower() != "off"


def _code_digest(path: Path) -> bytes:
    """The file's code without docstrings, comments or formatting (its AST), or its bytes."""
    if path.suffix != ".py":
        return path.read_bytes()
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr):
            if isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, include_attributes=False).encode()


def training_path_hash(package: Path | None = None) -> str:
    """sha256 (16 hex digits) of the code of :data:`TRAINING_PATH` (docstrings, comments and
    formatting do not count): two commits with the same hash train and evaluate the same."""
    package = package or Path(__file__).resolve().parents[2]
    files = sorted({p for pattern in TRAINING_PATH for p in package.glob(pattern)})
    h = hashlib.sha256()
    for path in files:
        rel = path.relative_to(package).as_posix()
        if rel in _NOT_TRAINING:
            continue
        h.update(rel.encode() + b"\0" + hashlib.sha256(_code_digest(path)).digest())
    return h.hexdigest()[:16]


#: ``<dataset>:<split>:<hash of the dataset options>/...``: the options hold absolute paths.
_OPTIONS_HASH = re.compile(r"^([^:/]+:[^:/]+):[0-9a-f]{8}/")


def portable_key(key) -> str:
    """An evaluation key without its dataset-options hash (``kitti2015:val:9846e0b7/none/gt`` ->
    ``kitti2015:val/none/gt``): that hash covers the data root's absolute path, so the same
    evaluation in another clone has another one, and the reference must compare across clones."""
    return _OPTIONS_HASH.sub(r"\1/", str(key))


def shard_bytes(shard: dict) -> bytes:
    """The shard as gzip-compressed JSON, byte-identical for equal content (no time stamp)."""
    text = json.dumps(
        {k: v for k, v in shard.items() if not k.startswith("_")},
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=True,
    )
    return gzip.compress(text.encode(), compresslevel=9, mtime=0)


def read_shard(path: Path, *, sha256: str | None = None) -> dict:
    """The shard in ``path``; :class:`ShardError` naming the file when it is missing, fails its
    checksum (``sha256``, from the manifest) or is not a shard."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ShardError(
            f"shard {path} cannot be read ({err.strerror or err}); restore it "
            f"from git (git checkout -- {path}) or retrain it with smdnets "
            "reproduce"
        ) from None
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise ShardError(
            f"shard {path} fails its sha256 check in the manifest (changed or "
            f"corrupt); restore it from git (git checkout -- {path}) or retrain "
            "it with smdnets reproduce"
        )
    try:
        shard = json.loads(gzip.decompress(data))
    except (OSError, ValueError, EOFError) as err:
        raise ShardError(
            f"shard {path} is not a gzip-compressed JSON shard ({err}); restore "
            "it from git or retrain it with smdnets reproduce"
        ) from None
    if not isinstance(shard, dict) or shard.get("version") != SHARD_VERSION:
        raise ShardError(
            f"shard {path} has version {shard.get('version')!r}, this smdnets "
            f"reads {SHARD_VERSION}; retrain it with smdnets reproduce"
        )
    return shard


#: Train-log columns that measure time, not numbers (never compared).
_TIMED = {"time"}


def shard_numbers(shard: dict) -> dict[str, float]:
    """Every number of a shard that a retrain must reproduce bit for bit, by a readable name:
    the training curve (but its times), every metric and per-image value, the figure values."""
    out = {}
    for column, values in shard["train_log"].items():
        if column not in _TIMED:
            out.update({f"train_log/{column}/{i}": v for i, v in enumerate(values)})
    for key, entry in shard["evaluations"].items():
        out.update({f"{key}/{m}": v for m, v in entry["metrics"].items()})
        names = entry["per_image"].get("name", [])
        for column, values in entry["per_image"].items():
            if column != "name":
                out.update({f"{key}/{n}/{column}": v for n, v in zip(names, values)})
    for fig, entry in shard.get("figures", {}).items():
        for name, value in _flatten(entry, fig):
            out[name] = value
    return out


def _flatten(value, prefix):
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _flatten(v, f"{prefix}/{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _flatten(v, f"{prefix}/{i}")
    elif isinstance(value, int | float) and not isinstance(value, bool):
        yield prefix, value
