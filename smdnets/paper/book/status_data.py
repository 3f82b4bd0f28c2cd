"""Reproduction status: the ten claims of the paper (:data:`CLAIMS`) for one profile.

Tables 1-4 come from :func:`smdnets.paper.tables.synthetic.reproduce`, Tables 5 and 7 from
:mod:`smdnets.paper.tables.real`, Fig. 5 from a measured peak-memory table (:func:`fig5_claim`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pandas as pd

from smdnets.engine import experiments
from smdnets.paper.tables.seeds import resolve_seeds
from smdnets.paper.tables.synthetic import PROFILE_NOTES, TABLE_ROWS, reproduce

__all__ = [
    "CLAIMS",
    "CLAIM_NUMBER",
    "FIG5_BENCH_CSV",
    "checks_table",
    "claim_checks",
    "claims_table",
    "fig5_claim",
    "fig5_csv_candidates",
    "paper_claims",
    "paper_effects",
    "reproduced_frames",
    "status",
    "status_by_claim",
    "status_claims",
    "status_summary",
]

#: The number (in :data:`CLAIMS`) of the claim each check id belongs to.
CLAIM_NUMBER = {
    "table1.see": 1,
    "table1.unimodal_epe": 2,
    "table1.bimodal_epe": 2,
    "table2.dda": 3,
    "table2.rho10": 3,
    "table2.rho0_epe": 3,
    "table3.gt_resolution": 4,
    "table4.ours": 5,
    "table4.post_see": 5,
    "table4.post_epe": 5,
    "table5.see": 6,
    "table7.see": 6,
    "fig5.memory": 7,
    "fig1.flying": 8,
    "fig2.bleeding": 9,
    "fig3.uncertainty": 10,
}

#: Fallback Fig. 5 measurements when the Fig. 5 notebook has not written its table: the
#: ``smdnets bench`` predict table committed with the book (``make bench`` refreshes it; relative
#: to the source repository, when there is one).
FIG5_BENCH_CSV = "book/bench/predict.csv"


def fig5_csv_candidates(*, profile: str, runs_dir=None) -> list[Path]:
    """Where the Fig. 5 peak-memory table may be, first existing wins: the table that
    ``notebooks/fig5_ultra_resolution.ipynb`` writes (``<runs_dir>/fig5_memory_<profile>.csv``,
    :func:`smdnets.paper.figures.fig5_resolution.fig5_memory_path`), then :data:`FIG5_BENCH_CSV`."""
    from smdnets.paper.book.repository import source_root

    out = [experiments.runs_root(runs_dir) / f"fig5_memory_{profile}.csv"]
    if (repo := source_root()) is not None:
        out.append(repo / FIG5_BENCH_CSV)
    return out


def fig5_claim(csv=None, *, profile: str = "cpu", runs_dir=None):
    """The Fig. 5 constant-memory claim from a measured table, or "not measured in this build".

    Args:
        csv: the table; None = the first of :func:`fig5_csv_candidates` that exists. It has a
            ``scale`` column and a peak-memory column (``peak_anon_mib``, ``peak_mib`` or
            ``peak_bytes``); with a ``method`` column only the SMD rows count (``SMD`` / ``smd``).
        profile, runs_dir: where the Fig. 5 notebook of that profile wrote its table.
    """
    from smdnets.paper.tables.claims import claim_constant_memory, missing_claim

    text = "Memory does not grow with output resolution."
    paths = (
        [Path(csv)] if csv is not None else fig5_csv_candidates(profile=profile, runs_dir=runs_dir)
    )
    found = next((p for p in paths if p.is_file()), None)
    if found is None:
        return missing_claim("fig5.memory", text, "not measured in this build")
    df = pd.read_csv(found)
    if "method" in df:
        df = df[df["method"].astype(str).str.lower() == "smd"]
    # the claim is about SMDNet.predict as users call it: its default chunk, not a sweep
    from smdnets.query import DEFAULT_CHUNK, DEFAULT_CHUNK_BYTES

    default = None
    if "chunk_bytes" in df:  # bench tables: chunks sized by a byte budget
        df, default = df[df["chunk_bytes"] == DEFAULT_CHUNK_BYTES], f"{DEFAULT_CHUNK_BYTES} bytes"
    elif "chunk" in df:  # older tables: a fixed point count
        df, default = df[df["chunk"] == DEFAULT_CHUNK], f"{DEFAULT_CHUNK} points"
    if default is not None and df.empty:
        return missing_claim(
            "fig5.memory", text, f"{found.name}: no SMD rows at the default chunk {default}"
        )
    column = next((c for c in ("peak_anon_mib", "peak_mib", "peak_bytes") if c in df), None)
    if column is None or "scale" not in df or df[column].isna().all():
        return missing_claim("fig5.memory", text, f"{found.name}: no scale / peak-memory columns")
    df = df.dropna(subset=[column])
    peaks = {float(k): float(v) for k, v in df.groupby("scale")[column].median().items()}
    claim = claim_constant_memory(peaks)
    from smdnets.paper.book.repository import source_root

    repo = source_root()
    rel = found.relative_to(repo) if repo is not None and found.is_relative_to(repo) else found
    return replace(claim, note=f"{claim.note}; from {rel}")


def _real_frames(profile: str, seeds, runs_dir, data_root=None) -> dict:
    """{table5/table7: reproduced frame, or the reason it is missing (str)}."""
    from smdnets.paper.tables import real as real_tables

    out = {}
    for table, plan_of in (
        ("table5", real_tables.table5_plan),
        ("table7", real_tables.table7_plan),
    ):
        try:
            plan = plan_of(profile=profile, data_root=data_root, runs_dir=runs_dir, seed=seeds[0])
            frame = real_tables.reproduce_real(
                plan, profile=profile, seeds=seeds, runs_dir=runs_dir
            )
        except (FileNotFoundError, ValueError) as err:  # real data absent or unusable
            out[table] = str(err)
            continue
        frame.attrs["source"] = plan.data.get("source", "")
        out[table] = frame
    return out


def reproduced_frames(*, profile: str, seeds=None, runs_dir=None, data_root=None) -> dict:
    """{table: the reproduced long frame} of Tables 1-4
    (:func:`smdnets.paper.tables.synthetic.reproduce`, cached runs; trains what is missing) and
    Tables 5 and 7 (:mod:`smdnets.paper.tables.real` on ``data_root``; a str instead of a frame says
    why the real data is missing)."""
    seeds = resolve_seeds(seeds, profile)
    frames = {t: reproduce(t, profile=profile, seeds=seeds, runs_dir=runs_dir) for t in TABLE_ROWS}
    return {**frames, **_real_frames(profile, seeds, runs_dir, data_root)}


def _claims_of_frames(frames: dict) -> tuple[list, list]:
    from smdnets.paper.tables.claims import claims_for, claims_real, missing_claim

    claims, sources = [], []
    for table, frame in frames.items():
        if isinstance(frame, str):
            text = "Ours improves SEE over the original backbone on real data."
            found = [missing_claim(f"{table}.see", text, frame)]
        elif table in TABLE_ROWS:
            found = claims_for(table, frame)
        else:
            n = int(frame["n_images"].min()) if "n_images" in frame and len(frame) else 0
            note = f"{n} pairs; {frame.attrs.get('source', '')}"
            found = [replace(c, note=note) for c in claims_real(frame, table)]
        claims += found
        sources += [table.replace("table", "Table ")] * len(found)
    return claims, sources


def status_claims(
    *,
    profile: str,
    seeds=None,
    runs_dir=None,
    data_root=None,
    fig5_csv=None,
    figures=True,
    frames=None,
):
    """Every claim of :data:`CLAIMS` checked on the reproduced numbers of ``profile``.

    Tables 1-5 and 7 from :func:`reproduced_frames` (or the ``frames`` it returned, to reuse
    them), Fig. 5 from :func:`fig5_claim`, Figs. 1-3 from :mod:`smdnets.paper.figures.claims`
    (``figures=False`` leaves them out).

    Returns:
        (claims, sources): :class:`smdnets.paper.tables.claims.Claim` objects and their paper
        source.
    """
    seeds = resolve_seeds(seeds, profile)
    if frames is None:
        frames = reproduced_frames(
            profile=profile, seeds=seeds, runs_dir=runs_dir, data_root=data_root
        )
    claims, sources = _claims_of_frames(frames)
    claims.append(fig5_claim(fig5_csv, profile=profile, runs_dir=runs_dir))
    sources.append("Fig. 5")
    if figures:
        from smdnets.paper.figures.claims import figure_claims

        found = figure_claims(profile=profile, seeds=seeds, runs_dir=runs_dir)
        claims += found
        sources += [f"Fig. {c.id[3]}" for c in found]
    return claims, sources


def status(
    *, profile: str, seeds=None, runs_dir=None, data_root=None, fig5_csv=None
) -> pd.DataFrame:
    """Every claim of :data:`CLAIMS` for ``profile``: its verdict (held / not held /
    inconclusive / missing) and evidence (see :func:`status_claims`).

    Returns:
        DataFrame with columns claim # (:data:`CLAIMS`), source, id, claim, held, evidence.
    """
    claims, sources = status_claims(
        profile=profile, seeds=seeds, runs_dir=runs_dir, data_root=data_root, fig5_csv=fig5_csv
    )
    return claims_table(claims, sources)


def claims_table(claims, sources) -> pd.DataFrame:
    """The frame of :func:`status` from :func:`status_claims`' output."""
    from smdnets.paper.tables.claims import claims_frame

    frame = claims_frame(claims)
    frame.insert(0, "source", list(sources))
    frame.insert(0, "claim #", [CLAIM_NUMBER.get(c.id, 0) for c in claims])
    return frame


def paper_claims() -> list:
    """The claims of Tables 1-5 and 7 checked on the paper's own printed numbers."""
    from smdnets.paper.tables.claims import claims_for
    from smdnets.paper.tables.reported import TABLES, load_reported

    paper = load_reported()
    found = []
    for table in (*TABLE_ROWS, "table5", "table7"):
        found += claims_for(table, paper[paper["table"] == TABLES[table]])
    return found


def paper_effects(claims=None) -> dict[tuple[str, str], float]:
    """{(check id, check label): the paper's relative effect}, from :func:`paper_claims` (or the
    ``claims`` given, to reuse them)."""
    claims = paper_claims() if claims is None else claims
    return {(claim.id, c.label): c.effect for claim in claims for c in claim.checks}


def checks_table(claims) -> pd.DataFrame:
    """One row per check: claim #, id, check, verdict, the paper's effect, the reproduced effect
    and its 90 % interval (relative, %), seeds, images, tolerance and the seeds an inconclusive
    check would need at the observed spread."""
    from smdnets.paper.tables.claims import checks_frame

    frame = checks_frame(claims)
    paper = paper_effects()
    frame.insert(0, "claim #", [CLAIM_NUMBER.get(i, 0) for i in frame["id"]])
    frame.insert(
        4, "paper %", [100 * paper.get((i, c), float("nan")) for i, c in zip(frame.id, frame.check)]
    )
    for column in ("effect", "lo", "hi", "tolerance"):
        frame[column] = 100 * frame[column]
    return frame.rename(
        columns={"effect": "reproduced %", "lo": "lo %", "hi": "hi %", "tolerance": "tolerance %"}
    )


#: The ten claims of the paper checked by :func:`status`, by number.
CLAIMS = {
    1: "Table 1: the bimodal head has the lowest SEE (k = 3 and 5) for every backbone and mode.",
    2: "Table 1: the unimodal head pays in EPE; the bimodal head's EPE is on par with L1.",
    3: "Table 2: DDA beats random sampling on SEE; rho = 10 is best; rho = 0 is worse on EPE.",
    4: "Table 3: high-resolution GT supervision beats low-resolution GT at both eval grids.",
    5: "Table 4: Ours has the lowest SEE for both backbones, in and out of domain; BF and SM "
    "improve SEE a little and cost EPE.",
    6: "Tables 5 and 7: on real data Ours improves SEE over the original backbone.",
    7: "Figure 5: memory does not grow with output resolution.",
    8: "Figures 1 and 7: SMD has fewer flying pixels at object boundaries than the original "
    "backbone (binocular and active).",
    9: "Figure 2: at a depth step the mixture bleeds over a shorter interval than L1 regression.",
    10: "Figure 3: entropy and mode separation are higher on depth boundaries than elsewhere.",
}


def claim_checks() -> pd.DataFrame:
    """Every claim of :data:`CLAIMS` with its checks, evaluated on the paper's own numbers.

    This is what the status page lists before any reproduced result: the wording of each claim,
    the checks it is made of and what each compares, with the paper's values (every check holds
    on them; ``tests/test_claims.py`` asserts it). Fig. 5 has no printed numbers: its check is
    stated in words.

    Returns:
        DataFrame with columns claim #, claim, check id, check, on the paper's numbers.
    """
    from smdnets.paper.tables.claims import claim_constant_memory

    found = paper_claims()
    memory = claim_constant_memory({1.0: 1.0, 16.0: 1.0})
    records = [
        {
            "claim #": CLAIM_NUMBER[c.id],
            "claim": CLAIMS[CLAIM_NUMBER[c.id]],
            "check id": c.id,
            "check": c.text,
            "on the paper's numbers": c.evidence,
        }
        for c in found
    ]
    records.append(
        {
            "claim #": 7,
            "claim": CLAIMS[7],
            "check id": memory.id,
            "check": memory.text,
            "on the paper's numbers": "peak memory at x16 / x1 <= 1.15 (Fig. 5 plots "
            "memory, it prints no number)",
        }
    )
    from smdnets.paper.figures.claims import FIG_CLAIM_TEXT

    in_words = {
        "fig1.flying": "flying pixels of SMD < original on the boundary band, per test pair "
        "and seed, binocular (PSM) and active (HSM)",
        "fig2.bleeding": "bleeding width of the bimodal head < L1 on the 1D step toy, per seed",
        "fig3.uncertainty": "entropy and |mu1 - mu2| elsewhere < on the boundary band, per test "
        "pair and seed",
    }
    for cid, words in in_words.items():
        number = CLAIM_NUMBER[cid]
        records.append(
            {
                "claim #": number,
                "claim": CLAIMS[number],
                "check id": cid,
                "check": FIG_CLAIM_TEXT[cid],
                "on the paper's numbers": f"{words} (the figure prints no number)",
            }
        )
    return pd.DataFrame(records).sort_values("claim #", kind="stable").reset_index(drop=True)


def status_by_claim(frame: pd.DataFrame) -> pd.DataFrame:
    """One line per claim of :data:`CLAIMS`: how many of its checks held / were not held / were
    inconclusive / missing, and the claim's verdict (rule step 5 of
    :mod:`smdnets.paper.stats.verdicts`; ``partly missing`` when some checks could not be
    evaluated).
    """
    kinds = ("held", "not held", "inconclusive", "missing")
    records = []
    for number, text in CLAIMS.items():
        held = frame.loc[frame["claim #"] == number, "held"]
        counts = {k: int((held == k).sum()) for k in kinds}
        if counts["not held"]:
            verdict = "not held"
        elif len(held) == 0 or counts["missing"] == len(held):
            verdict = "missing"
        elif counts["missing"]:
            verdict = "partly missing"
        elif counts["inconclusive"]:
            verdict = "inconclusive"
        else:
            verdict = "held"
        records.append({"claim #": number, "claim": text, **counts, "verdict": verdict})
    return pd.DataFrame(records).set_index("claim #")


def status_summary(frame: pd.DataFrame, *, profile: str, seeds=None) -> str:
    """Markdown: how many checks held, did not hold, were inconclusive or could not be checked,
    with the seeds and what the profile's numbers stand for.

    Args:
        frame: one line per check with a ``verdict`` column (``checks.csv``,
            :func:`smdnets.paper.reference.result_files.checks_records`), or the older one line per
            check group of :func:`claims_table` (column ``held``).
    """
    counts = frame["verdict" if "verdict" in frame.columns else "held"].value_counts()
    held, not_held, unsure, missing = (
        int(counts.get(k, 0)) for k in ("held", "not held", "inconclusive", "missing")
    )
    seeds = resolve_seeds(seeds, profile)
    from smdnets.paper.reference.committed import interim, plan, progress

    tag = interim(profile)
    frozen_seeds = (plan(profile) or {}).get("seeds")
    if tag:
        lead = (
            f"**Interim: {tag.removeprefix('interim ')[1:-1]} of the frozen plan are "
            "committed**; the reference verdicts are those of the complete plan, whatever they "
            "say. "
        )
    elif frozen_seeds and sorted(seeds) == sorted(frozen_seeds):
        lead = f"**The reference verdicts**: all {progress(profile)[1]} shards of the frozen plan. "
    else:
        lead = ""
    if len(seeds) == 1:
        lead += (
            "With one seed the intervals cover the test pairs only, not the spread over "
            "trainings: a decided check may change as seeds are added. "
        )
    return lead + (
        f"**Profile** `{profile}`, seeds {list(seeds)}: {held} of {len(frame)} checks held, "
        f"{not_held} did not hold, {unsure} were inconclusive (the 90 % interval straddles the "
        f"paper's side), {missing} could not be checked (numbers missing in this build).\n\n"
        f"{PROFILE_NOTES[profile]}"
    )
