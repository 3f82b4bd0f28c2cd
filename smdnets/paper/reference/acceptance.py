"""Accepting a shard into the plan: its rules, the certificates of later code, the one writer."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from smdnets.paper.reference.committed import (
    MANIFEST,
    PLAN,
    cached_json,
    plan,
    shard_file,
    shards_dir,
)
from smdnets.paper.reference.shard_format import ShardError, shard_bytes, training_path_hash

__all__ = [
    "CERTIFICATES",
    "acceptance",
    "add_shard",
    "certificates",
    "certified_hashes",
    "current_path_hash",
]

CERTIFICATES = "certificates.json"


def certificates(profile: str) -> list[dict]:
    """The committed certificates (``shards/certificates.json``): each a shard retrained from
    scratch by a later commit's code, with the number of its numbers identical to the
    committed shard."""
    folder = shards_dir(profile)
    path = None if folder is None else folder / CERTIFICATES
    if path is None or not path.is_file():
        return []
    return list(cached_json(path).get("certificates", []))


def certified_hashes(profile: str) -> set[str]:
    """Training-path hashes accepted besides the freeze's: each has a certificate of a shard
    retrained at it with every number identical (:func:`certificates`)."""
    return {
        c["path_hash"]
        for c in certificates(profile)
        if c.get("total") and c.get("identical") == c.get("total")
    }


def acceptance(shard: dict, *, profile: str) -> list[str]:
    """Why ``shard`` cannot join the plan of ``profile`` (empty when it can): it must be one
    of the plan's shards, trained on the reference numerics (AVX2 kernels, one thread, one
    process) by code whose training-path hash is the freeze's (or certified), and evaluated
    on the plan's test pairs."""
    from smdnets.engine.runtime import REFERENCE_NUMERICS

    frozen = plan(profile)
    if frozen is None:
        return [f"book/results/{profile}/{PLAN} does not exist: freeze a plan first"]
    problems = []
    spec = next((s for s in frozen["shards"] if s["name"] == shard.get("name")), None)
    if spec is None:
        return [f"{shard.get('name')} is not a shard of the plan"]
    if shard.get("train_hash") != spec["train_hash"]:
        problems.append(
            f"train hash {shard.get('train_hash')} is not the plan's {spec['train_hash']}"
        )
    env = shard.get("environment", {})
    if env.get("device", "cpu") != "cpu":
        problems.append(f"trained on {env.get('device')}, the plan is CPU")
    if env.get("cpu_capability") != REFERENCE_NUMERICS["cpu_capability"]:
        problems.append(
            f"trained with {env.get('cpu_capability')} CPU kernels, the plan's are "
            f"{REFERENCE_NUMERICS['cpu_capability']} (pin_cpu_isa)"
        )
    if env.get("threads") != REFERENCE_NUMERICS["threads"]:
        problems.append(
            f"trained with {env.get('threads')} threads, the plan's is "
            f"{REFERENCE_NUMERICS['threads']}"
        )
    ok_hashes = {frozen["path_hash"], *certified_hashes(profile)}
    if shard.get("path_hash") not in ok_hashes:
        problems.append(
            f"training-path hash {shard.get('path_hash')} is neither the "
            f"freeze's ({frozen['path_hash']}) nor certified by a bit-identical "
            "retrain"
        )
    wanted = sorted(spec["evaluations"])
    got = sorted(f"{t}:{k}" for k, e in shard.get("evaluations", {}).items() for t in e["tables"])
    if got != wanted:
        problems.append(f"evaluations {got} are not the plan's {wanted}")
    pairs = frozen.get("test_pairs", {})
    for key, entry in shard.get("evaluations", {}).items():
        split = key.split("/")[0]
        if split in pairs and int(entry["metrics"].get("n_images", -1)) != int(pairs[split]):
            problems.append(
                f"{key} has {entry['metrics'].get('n_images')} test pairs, the "
                f"plan {pairs[split]} (regenerate the synthetic data: delete its "
                "folder)"
            )
    if sorted(shard.get("figures", {})) != sorted(spec.get("figures", [])):
        problems.append(
            f"figure values {sorted(shard.get('figures', {}))} are not the "
            f"plan's {spec.get('figures')}"
        )
    return problems


def add_shard(profile: str, shard: dict, *, folder: Path | None = None, weights=None) -> Path:
    """Write ``shard`` (and, given, its model ``weights``) and its manifest entry.

    Writers in several processes (the Dask graph of :mod:`smdnets.paper.reference.cluster`) take
    turns on the manifest under a lock file (``shards/.manifest.lock``).

    Raises:
        ShardError: when :func:`acceptance` finds a problem (each one named).
    """
    from smdnets.files import atomic_write_bytes, atomic_write_json

    problems = acceptance(shard, profile=profile)
    if problems:
        raise ShardError(f"shard {shard.get('name')} is not accepted: " + "; ".join(problems))
    folder = folder or shards_dir(profile)
    data = shard_bytes(shard)
    rel = shard_file(shard["name"])
    path = atomic_write_bytes(folder / rel, data)
    entry = {
        "sha256": hashlib.sha256(data).hexdigest(),
        "bytes": len(data),
        "commit": shard["made"]["commit"],
        "path_hash": shard["path_hash"],
        "date": shard["made"]["date"],
        "job_s": shard["seconds"]["job"],
    }
    if weights is not None:
        import io

        import torch

        buf = io.BytesIO()
        torch.save(weights, buf)
        wrel = f"{shard['name']}.weights.pt"
        atomic_write_bytes(folder / wrel, buf.getvalue())
        entry["weights"] = {"file": wrel, "sha256": hashlib.sha256(buf.getvalue()).hexdigest()}
    import fcntl

    path_m = folder / MANIFEST
    with open(folder / ".manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # read, change and write the manifest as one step
        current = json.loads(path_m.read_text()) if path_m.is_file() else {"shards": {}}
        current["shards"][rel] = entry
        current["shards"] = dict(sorted(current["shards"].items()))
        atomic_write_json(path_m, current, indent=1)
    return path


def current_path_hash() -> str:
    """:func:`smdnets.paper.reference.shard_format.training_path_hash` of this checkout."""
    return training_path_hash()
