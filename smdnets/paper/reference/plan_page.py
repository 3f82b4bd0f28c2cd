"""The reference plan as the status page states it: progress, spot check, pilot, certificates."""

from __future__ import annotations

import json

import pandas as pd

from smdnets.engine import experiments
from smdnets.paper.reference.acceptance import certificates
from smdnets.paper.reference.committed import (
    complete_seeds,
    interim,
    load,
    plan,
    progress,
    results_dir,
    shard_for,
)
from smdnets.paper.reference.spot_check import spot_check_line
from smdnets.paper.stats import sizing

__all__ = ["forecast_outcome", "pilot_agreement", "plan_markdown"]


def plan_markdown(profile: str, *, runs_dir=None) -> str:
    """Markdown for the status page: the frozen plan, how much of it is committed, the seeds a
    build reads, this build's spot-check (``<runs>/spot_check-<profile>.json``) and the
    certificates of later code."""
    frozen = plan(profile)
    if frozen is None:
        return (
            f"Profile `{profile}` has no frozen reference plan "
            f"(`book/results/{profile}/plan.json`): this build trained what it "
            "shows."
        )
    k, n = progress(profile)
    done = complete_seeds(profile)
    pairs = ", ".join(f"{v} {s}" for s, v in frozen.get("test_pairs", {}).items())
    lines = [
        f"**The reference plan** (`book/results/{profile}/plan.json`, frozen at "
        f"`{frozen['frozen_at'][:10]}` on {frozen['date'][:10]} before any of its shards "
        f"trained): seeds {frozen['seeds'][0]}-{frozen['seeds'][-1]}, {pairs} synthetic "
        f"pairs, {n} shards. **{k} of {n} shards committed**"
        + (f"; complete seeds {list(done)}, which this build reads." if done else ".")
        + (
            ""
            if k == n
            else " Until every shard is committed, every verdict of the book is "
            f"marked *interim ({k} of {n} shards)*."
        ),
    ]
    record = experiments.runs_root(runs_dir) / f"spot_check-{profile}.json"
    if record.is_file():
        result = json.loads(record.read_text())
        lines.append(
            f"**This build's spot-check** (the shard this commit's hash chooses, "
            f"retrained from scratch in {result.get('seconds', 0):.0f} s): "
            f"{spot_check_line(result)}."
        )
    else:
        lines.append("This build retrained no shard (no spot-check record in its run store).")
    pilot_csv = results_dir(profile) / "pilot" / "rows.csv"
    if pilot_csv.is_file():
        agree = pilot_agreement(profile, pd.read_csv(pilot_csv))
        if agree["total"]:
            seeds = sorted({int(n.rsplit("seed", 1)[1]) for n in agree["shards"]})
            line = (
                f"**The pilot's numbers recomputed from the shards** (the pilot build, "
                f"`pilot/`, trained seeds 0-2 on 40 test pairs at another time on another "
                f"machine; the committed shards of seeds {seeds} hold those pairs as their "
                f"first 40): **{agree['identical']} of {agree['total']} numbers identical**, "
                f"from {len(agree['shards'])} shards."
            )
            if agree["differ"]:
                line += " Different: " + "; ".join(agree["differ"][:5]) + "."
            lines.append(line)
    certs = certificates(profile)
    if certs:
        items = [
            f"`{c['commit'][:10]}` ({c['shard']}, {c['identical']} of {c['total']} numbers)"
            for c in certs
        ]
        lines.append(
            "Code after the freeze, certified by a shard retrained bit for bit: "
            + "; ".join(items)
            + "."
        )
    return "\n\n".join(lines)


def pilot_agreement(profile: str, pilot_rows: pd.DataFrame, *, pairs: int = 40) -> dict:
    """Every number of the pilot build recomputed from the committed shards: the shards of
    the pilot's seeds hold its test pairs as their first ``pairs`` (frames are seeded per
    index), so aggregating their first ``pairs`` per-image rows must give the pilot's numbers
    to the last bit, a retrain at another time on another machine. Real-data evaluations
    (the same shipped pairs) compare as they are.

    Args:
        profile: the plan's profile.
        pilot_rows: the pilot's ``rows.csv``
            (:data:`smdnets.paper.reference.result_files.ROW_COLUMNS`).
        pairs: the pilot's synthetic test pairs per split.
    Returns:
        ``{"identical", "total", "differ" (up to 20 lines), "shards"}``: the numbers whose
        shard is committed, how many are identical, and the shards they came from.
    """
    from smdnets.metrics import aggregate

    same, total, differ, used = 0, 0, [], set()
    cache: dict = {}
    planned = {s["name"] for s in (plan(profile) or {}).get("shards", [])}
    for rec in pilot_rows.to_dict("records"):
        name = f"{rec['preset']}/seed{int(rec['seed'])}"  # a training of its own (KITTI)
        if name not in planned:  # an evaluation of another preset's training (BF, SM, ...)
            config = experiments.resolve(rec["preset"], profile, {"optim.seed": int(rec["seed"])})
            name = shard_for(config, profile)
        shard = load(profile, name) if name else None
        if shard is None:
            continue
        key = rec["evaluation_key"]
        entry = shard["evaluations"].get(key)
        if entry is None:
            continue
        split = key.split("/")[0]
        if ":" in split:  # real data: the same pairs
            value = entry["metrics"].get(rec["metric"])
        else:
            if (name, key) not in cache:
                frame = pd.DataFrame(entry["per_image"])
                first = frame[frame["name"].astype(str) < f"{split}/{pairs:05d}"]
                cache[name, key] = aggregate(first.drop(columns=["name"]).to_dict("records"))
            value = cache[name, key].get(rec["metric"])
        total += 1
        used.add(name)
        ok = value == rec["value"] or (value != value and rec["value"] != rec["value"])
        same += bool(ok)
        if not ok and len(differ) < 20:
            differ.append(
                f"{rec['preset']} seed {rec['seed']} {key} {rec['metric']}: "
                f"{value!r} vs {rec['value']!r}"
            )
    return {"identical": same, "total": total, "differ": differ, "shards": sorted(used)}


def forecast_outcome(
    profile: str, checks: pd.DataFrame, *, pilot: pd.DataFrame
) -> tuple[pd.DataFrame, str]:
    """The frozen plan's forecast beside what this build decided
    (:func:`smdnets.paper.stats.sizing.plan_outcome`), and its summary line, marked interim
    while shards are missing.

    Args:
        profile: the plan's profile.
        checks: this build's ``checks.csv``.
        pilot: the pilot's ``checks.csv``, whose spread sized the plan.
    Returns:
        (one line per check, markdown). Without a frozen plan the sizing is recomputed from
        ``pilot`` (a preview: nothing was promised before the build).
    """
    frozen = plan(profile) or {}
    planned = frozen.get("sizing", {}).get("checks")
    planned = sizing.size_plan(pilot) if planned is None else pd.DataFrame(planned)
    outcome = sizing.plan_outcome(planned, pilot, checks)
    text = sizing.outcome_summary(outcome, tag=interim(profile))
    if not frozen:
        text += " (No frozen plan for this profile: the sizing is the pilot's, recomputed.)"
    return outcome, text
