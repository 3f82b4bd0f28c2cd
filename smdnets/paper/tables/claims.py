"""The paper's claims, each checked on the paper's own numbers or on the reproduced ones.

The claims of the tables (:data:`smdnets.paper.book.status_data.CLAIMS`) are predicates over a
long frame of numbers (:mod:`smdnets.paper.tables.reported`): each can be evaluated on the paper's
own numbers (they all hold there; the tests check that) and on the reproduced ones, where the
answer is reported as it comes out, never hidden."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from smdnets.paper.stats.verdicts import HELD, NOT_HELD, Check, combine, compare
from smdnets.paper.tables.reported import TABLES, resolve_table

__all__ = [
    "Claim",
    "checks_frame",
    "claim_constant_memory",
    "claims_for",
    "claims_frame",
    "claims_real",
    "claims_table1",
    "claims_table2",
    "claims_table3",
    "claims_table4",
    "missing_claim",
]


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, its checks and the verdict of :mod:`smdnets.paper.stats.verdicts`."""

    id: str
    text: str
    checks: tuple[Check, ...]
    note: str = ""

    @property
    def verdict(self) -> str:
        """``held`` | ``not held`` | ``inconclusive`` | ``missing`` (rule step 5)."""
        return combine(list(self.checks))

    @property
    def held(self) -> bool | None:
        """True (held), False (not held), None (inconclusive or missing)."""
        return {HELD: True, NOT_HELD: False}.get(self.verdict)

    @property
    def evidence(self) -> str:
        """Every check with its effect and interval: ``SEE3 ...: -12.0 % [-20, -4] -> held``."""
        text = "; ".join(c.describe() for c in self.checks) or "missing: no rows"
        return f"{text} ({self.note})" if self.note else text


def _value(df: pd.DataFrame, metric: str, **where: str):
    """The values of one row and metric: its ``(n_seeds, n_images)`` samples when the frame
    carries them (reproduced numbers), else the number (the paper's); None when missing."""
    sel = df[df["metric"] == metric]
    for column, value in where.items():
        sel = sel[sel[column] == value]
    if len(sel) == 0:
        return None
    if "samples" in sel.columns:
        samples = sel["samples"].iloc[0]
        if isinstance(samples, np.ndarray) and samples.size:
            return samples
    value = float(sel["value"].mean())
    return None if math.isnan(value) else value


def _groups(df: pd.DataFrame, columns: list[str]) -> list[dict]:
    return [
        dict(zip(columns, key)) for key in df[columns].drop_duplicates().itertuples(index=False)
    ]


def _claim(id: str, text: str, checks: list[Check], note: str = "") -> Claim:
    return Claim(id, text, tuple(checks), note)


def missing_claim(id: str, text: str, reason: str) -> Claim:
    """A claim that could not be checked, with the reason (e.g. the data is absent)."""
    return Claim(id, text, (compare(None, None, reason),))


def _less(a, b, label: str) -> Check:
    return compare(a, b, label, kind="less")


BIMODAL, UNIMODAL, L1 = "dim5 bimodal", "dim2 unimodal", "dim1 disparity (L1)"


def claims_table1(df: pd.DataFrame, *, epe_tolerance: float = 0.15) -> list[Claim]:
    """Table 1: bimodal has the lowest SEE; unimodal pays in EPE; bimodal EPE on par with L1.

    "On par" is read as: bimodal EPE at most ``epe_tolerance`` (relative) above L1's.
    """
    df = df[df["table"] == TABLES["table1"]] if "table" in df else df
    see, uni, par = [], [], []
    for g in _groups(df, ["mode", "backbone"]):
        tag = f"{g['mode']}/{g['backbone']}"
        for k in ("SEE3_avg", "SEE5_avg"):
            bim = _value(df, k, variant=BIMODAL, **g)
            for other in (L1, UNIMODAL):
                see.append(
                    _less(bim, _value(df, k, variant=other, **g), f"{tag} {k} bimodal vs {other}")
                )
        e_l1, e_uni = (
            _value(df, "EPE_avg", variant=L1, **g),
            _value(df, "EPE_avg", variant=UNIMODAL, **g),
        )
        uni.append(_less(e_l1, e_uni, f"{tag} EPE L1 vs unimodal"))
        e_bim = _value(df, "EPE_avg", variant=BIMODAL, **g)
        par.append(
            compare(e_bim, e_l1, f"{tag} EPE bimodal vs L1", kind="par", tolerance=epe_tolerance)
        )
    return [
        _claim("table1.see", "The bimodal head has the lowest SEE3 and SEE5 everywhere.", see),
        _claim("table1.unimodal_epe", "The unimodal head has a higher EPE than L1.", uni),
        _claim("table1.bimodal_epe", "The bimodal head's EPE is on par with L1 regression.", par),
    ]


def claims_table2(df: pd.DataFrame, *, rhos=None, best_rho: int = 10) -> list[Claim]:
    """Table 2: DDA beats random on SEE; rho = 10 is best; rho = 0 has a higher EPE than 10.

    Args:
        df: long frame with the ``random`` and ``dda rho=<r>`` rows.
        rhos: the DDA rows' band widths; default :data:`smdnets.engine.presets.TABLE2_RHOS`,
            the one place they are set (presets, rows and these checks follow from it).
        best_rho: the paper's best setting.
    """
    from smdnets.engine.presets import TABLE2_RHOS

    df = df[df["table"] == TABLES["table2"]] if "table" in df else df
    rhos = sorted(TABLE2_RHOS if rhos is None else rhos)
    best, lowest = f"dda rho={best_rho}", f"dda rho={min(rhos)}"
    others = ["random", *(f"dda rho={r}" for r in rhos if r != best_rho)]
    beats = [
        _less(
            _value(df, "SEE3_avg", variant=best),
            _value(df, "SEE3_avg", variant="random"),
            f"SEE3 DDA{best_rho} vs random",
        )
    ]
    lowest_see = [
        _less(
            _value(df, k, variant=best),
            _value(df, k, variant=other),
            f"{k} rho{best_rho} vs {other}",
        )
        for k in ("SEE3_avg", "SEE5_avg")
        for other in others
    ]
    rho0 = [
        _less(
            _value(df, "EPE_avg", variant=best),
            _value(df, "EPE_avg", variant=lowest),
            f"EPE rho{best_rho} vs rho{lowest.split('=')[1]}",
        )
    ]
    return [
        _claim("table2.dda", "DDA sampling beats random sampling on SEE.", beats),
        _claim(
            "table2.rho10",
            f"rho = {best_rho} gives the lowest SEE of all sampling settings.",
            lowest_see,
        ),
        _claim(
            "table2.rho0_epe",
            f"rho = {lowest.split('=')[1]} has a higher EPE than rho = {best_rho}.",
            rho0,
        ),
    ]


def claims_table3(df: pd.DataFrame) -> list[Claim]:
    """Table 3: training on high-resolution GT beats low-resolution GT at both eval grids."""
    df = df[df["table"] == TABLES["table3"]] if "table" in df else df
    checks = []
    evals = sorted({v.split(" / ")[0] for v in df["variant"].unique()})
    trains = sorted(
        {v.split(" / ")[1] for v in df["variant"].unique()},
        key=lambda s: -int(s.split()[1].split("x")[0]),
    )
    if len(trains) == 2:
        hi, lo = trains
        for ev in evals:
            for k in ("SEE3_avg", "EPE_avg"):
                checks.append(
                    _less(
                        _value(df, k, variant=f"{ev} / {hi}"),
                        _value(df, k, variant=f"{ev} / {lo}"),
                        f"{ev} {k} high vs low GT",
                    )
                )
    return [
        _claim(
            "table3.gt_resolution",
            "Supervision with high-resolution GT beats low-resolution GT at both evaluation "
            "resolutions.",
            checks,
        )
    ]


def claims_table4(df: pd.DataFrame) -> list[Claim]:
    """Table 4: Ours has the lowest SEE; BF and SM improve SEE a little and cost EPE."""
    df = df[df["table"] == TABLES["table4"]] if "table" in df else df
    ours, post_see, post_epe = [], [], []
    for g in _groups(df, ["split", "backbone"]):
        tag = f"{g['split']}/{g['backbone']}"
        for other in ("original", "+BF", "+SM", "+CE+SM"):
            ours.append(
                _less(
                    _value(df, "SEE3_avg", variant="+Ours", **g),
                    _value(df, "SEE3_avg", variant=other, **g),
                    f"{tag} SEE3 Ours vs {other}",
                )
            )
        for post in ("+BF", "+SM"):
            post_see.append(
                _less(
                    _value(df, "SEE3_avg", variant=post, **g),
                    _value(df, "SEE3_avg", variant="original", **g),
                    f"{tag} SEE3 {post} vs original",
                )
            )
            post_epe.append(
                _less(
                    _value(df, "EPE_avg", variant="original", **g),
                    _value(df, "EPE_avg", variant=post, **g),
                    f"{tag} EPE original vs {post}",
                )
            )
    return [
        _claim(
            "table4.ours",
            "Ours has the lowest SEE3 for both backbones, in and out of domain.",
            ours,
        ),
        _claim("table4.post_see", "BF and SM improve SEE over the original backbone.", post_see),
        _claim("table4.post_epe", "BF and SM cost EPE over the original backbone.", post_epe),
    ]


def claims_real(df: pd.DataFrame, table: str) -> list[Claim]:
    """Tables 5 and 7: on real data Ours improves SEE over the original backbone."""
    table_id = resolve_table(table)
    df = df[df["table"] == table_id] if "table" in df else df
    checks = [
        _less(
            _value(df, k, variant="+Ours"),
            _value(df, k, variant="original"),
            f"{k} Ours vs original",
        )
        for k in ("SEE3_avg", "SEE5_avg")
    ]
    return [
        _claim(f"{table}.see", "Ours improves SEE over the original backbone on real data.", checks)
    ]


def claim_constant_memory(peaks: dict[float, float], *, tolerance: float = 0.15) -> Claim:
    """Fig. 5: peak memory at the largest output scale within ``tolerance`` of scale 1.

    Args:
        peaks: output scale factor -> peak memory (any unit), measured in one run.
    """
    text = "Memory does not grow with output resolution."
    if 1 not in peaks or len(peaks) < 2:
        return _claim("fig5.memory", text, [compare(None, None, "peak memory vs x1")])
    largest = max(peaks)
    check = compare(
        peaks[largest], peaks[1], f"peak at x{largest:g} vs x1", kind="par", tolerance=tolerance
    )
    return _claim("fig5.memory", text, [check], note="one measurement per scale, no interval")


def claims_frame(claims: list[Claim]) -> pd.DataFrame:
    """Claims as a table: id, claim, held (the verdict: 'held' / 'not held' / 'inconclusive' /
    'missing'), evidence (every check with its effect and 90 % interval)."""
    return pd.DataFrame(
        [{"id": c.id, "claim": c.text, "held": c.verdict, "evidence": c.evidence} for c in claims]
    )


def checks_frame(claims: list[Claim]) -> pd.DataFrame:
    """One row per check: id, check, verdict, effect, lo, hi (relative), seeds, images,
    tolerance, seeds needed (inconclusive checks)."""
    return pd.DataFrame(
        [
            {
                "id": c.id,
                "check": k.label,
                "verdict": k.verdict,
                "effect": k.effect,
                "lo": k.lo,
                "hi": k.hi,
                "seeds": k.n_seeds,
                "images": k.n_images,
                "tolerance": k.tolerance if k.kind == "par" else np.nan,
                "seeds needed": k.seeds_needed,
            }
            for c in claims
            for k in c.checks
        ]
    )


def claims_for(table: str, df: pd.DataFrame) -> list[Claim]:
    """The claims of one table (``table1`` .. ``table5``, ``table7``) checked on ``df``."""
    checks = {
        "table1": claims_table1,
        "table2": claims_table2,
        "table3": claims_table3,
        "table4": claims_table4,
    }
    if table in checks:
        return checks[table](df)
    if table in ("table5", "table7"):
        return claims_real(df, table)
    raise ValueError(f"no claims defined for {table!r}; valid: {[*checks, 'table5', 'table7']}")
