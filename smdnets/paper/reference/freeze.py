"""Freezing the reference plan: ``book/results/<profile>/plan.json``, before any shard trains."""

from __future__ import annotations

import time

from smdnets.paper.reference import committed
from smdnets.paper.reference.acceptance import current_path_hash
from smdnets.paper.reference.shard_format import ShardError
from smdnets.paper.reference.shards import plan_specs

__all__ = ["freeze"]


def freeze(
    *,
    profile: str,
    seeds,
    test_pairs: dict,
    sizing: dict,
    runs_dir=None,
    require_clean: bool = True,
) -> dict:
    """Write ``book/results/<profile>/plan.json``: the plan, before any of its shards trains.

    Args:
        profile: the plan's profile.
        seeds: every seed of the plan.
        test_pairs: ``{split: pairs}`` the synthetic evaluations must have (e.g. test, ood).
        sizing: where the sizes came from (the sizing output, its source), stored as given.
        require_clean: refuse uncommitted changes under ``smdnets/`` (False: tests).
    Raises:
        ShardError: a plan exists already (a frozen plan is never rewritten), or the training
            path has uncommitted changes (the freeze names a commit).
    """
    import subprocess

    from smdnets.engine.experiments import environment
    from smdnets.engine.runtime import REFERENCE_NUMERICS
    from smdnets.files import atomic_write_json
    from smdnets.paper.book.repository import require_source_root

    path = committed.results_dir(profile) / committed.PLAN
    if path.exists():
        raise ShardError(f"{path} exists: a frozen plan is never rewritten")
    dirty = ""
    if require_clean:
        root = require_source_root("freezing a plan")
        cmd = ["git", "status", "--porcelain", "--", "smdnets"]
        dirty = subprocess.run(cmd, cwd=root, capture_output=True, text=True, check=True)
        dirty = dirty.stdout.strip()
    if dirty:
        raise ShardError(
            f"uncommitted changes under smdnets/ ({dirty.splitlines()[0]} "
            "...): commit them first, the plan names the commit it was frozen "
            "at"
        )
    specs = plan_specs(profile=profile, seeds=seeds, runs_dir=runs_dir)
    plan = {
        "profile": profile,
        "seeds": [int(s) for s in seeds],
        "test_pairs": test_pairs,
        "frozen_at": environment()["git_sha"],
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "path_hash": current_path_hash(),
        "numerics": REFERENCE_NUMERICS,
        "sizing": sizing,
        "shards": [s.describe(profile) for s in specs],
    }
    atomic_write_json(path, plan, indent=1)
    return plan
