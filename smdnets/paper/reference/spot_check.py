"""The build's spot check: one committed shard retrained from scratch and compared, or certified."""

from __future__ import annotations

import time

from smdnets.paper.reference import acceptance, committed
from smdnets.paper.reference.shard_format import ShardError
from smdnets.paper.reference.shards import make_shard, plan_specs

__all__ = ["certify", "spot_check", "spot_check_choice", "spot_check_line"]


def _commit_env() -> dict:
    from smdnets.engine.experiments import environment

    return environment()


def spot_check_line(result: dict) -> str:
    """``shard <preset> seed <k> retrained here: N of N numbers identical to the committed
    shard`` (or which differ), from a spot-check's result
    (:func:`smdnets.paper.reference.spot_check.spot_check`)."""
    preset, seed = result["shard"].split("/seed")
    line = (
        f"shard {preset} seed {seed} retrained here: {result['identical']} of "
        f"{result['total']} numbers identical to the committed shard"
    )
    if result["identical"] != result["total"]:
        line += "; DIFFERENT: " + "; ".join(result["differ"][:5])
    return line


def spot_check_choice(profile: str, *, commit: str | None = None) -> str | None:
    """The committed shard a build retrains from scratch: rotating with the commit (the
    commit's hash, modulo the committed shards in plan order); None without shards."""
    frozen = committed.plan(profile) or {}
    have = committed.manifest(profile)
    names = [s["name"] for s in frozen.get("shards", []) if f"{s['name']}.json.gz" in have]
    if not names:
        return None
    commit = commit or _commit_env().get("git_sha") or "0"
    return names[int(commit[:8], 16) % len(names)]


def spot_check(profile: str, name: str, *, runs_dir, log=print) -> dict:
    """Retrain the committed shard ``name`` from scratch in ``runs_dir`` (an empty store of its
    own) and compare every number with it: ``{"shard", "identical", "total", "differ"
    (up to 20 "name: here vs committed"), "seconds", "commit", "path_hash"}``."""
    import time

    from smdnets.paper.reference.shard_format import shard_numbers

    frozen = committed.plan(profile)
    stored = committed.load(profile, name)
    if stored is None:
        raise ShardError(f"{name} is not a committed shard of the {profile} plan")
    seed = int(stored["seed"])
    specs = [
        s for s in plan_specs(profile=profile, seeds=[seed], runs_dir=runs_dir) if s.name == name
    ]
    if not specs or frozen is None:
        raise ShardError(f"{name} is not planned by this code")
    start = time.time()
    fresh = make_shard(specs[0], profile=profile, runs_dir=runs_dir)
    a, b = shard_numbers(fresh), shard_numbers(stored)
    same = [k for k in b if k in a and (a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]))]
    differ = [f"{k}: {a.get(k)!r} vs {b[k]!r}" for k in b if k not in set(same)]
    result = {
        "shard": name,
        "identical": len(same),
        "total": len(b),
        "differ": differ[:20],
        "seconds": round(time.time() - start, 1),
        "commit": _commit_env().get("git_sha"),
        "path_hash": fresh["path_hash"],
        "environment": fresh["environment"],
    }
    log(spot_check_line(result))
    return result


def certify(profile: str, name: str, *, runs_dir, log=print) -> dict:
    """Retrain the committed shard ``name`` with this checkout's code (:func:`spot_check`) and,
    when every number is identical, append a certificate of this training-path hash to
    ``shards/certificates.json``: shards trained with this code are then accepted as well.

    Raises:
        ShardError: a number differs (nothing is written; the differing numbers are named).
    """
    from smdnets.files import atomic_write_json

    result = spot_check(profile, name, runs_dir=runs_dir, log=log)
    if result["identical"] != result["total"]:
        raise ShardError("not certified: " + spot_check_line(result))
    path = committed.shards_dir(profile) / acceptance.CERTIFICATES
    certificates = [
        *acceptance.certificates(profile),
        {
            "path_hash": result["path_hash"],
            "commit": result["commit"],
            "shard": name,
            "identical": result["identical"],
            "total": result["total"],
            "seconds": result["seconds"],
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "cpu": result["environment"].get("cpu"),
            "cpu_capability": result["environment"].get("cpu_capability"),
            "threads": result["environment"].get("threads"),
        },
    ]
    atomic_write_json(path, {"certificates": certificates}, indent=1)
    return result
