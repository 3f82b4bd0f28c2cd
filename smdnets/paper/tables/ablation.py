"""One SMD-head ablation variant beside the paper row closest to it (notebooks/ablation.ipynb).

:func:`ablation_config` builds the variant's config exactly as the presets are built (so a
variant that is a paper row shares its run with :mod:`smdnets.paper.tables.synthetic`),
:func:`closest_row` finds the paper row it is compared with and how it differs,
:func:`ablation_results` lays its metrics out like that row for
:func:`smdnets.paper.tables.reported.side_by_side`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from smdnets.paper.tables.reported import TABLES
from smdnets.paper.tables.synthetic import METRICS, PROFILE_NOTES, Row, rows

__all__ = [
    "PaperRow",
    "ablation_config",
    "ablation_results",
    "closest_row",
    "describe_ablation",
    "get_default_steps",
]


@dataclass(frozen=True)
class PaperRow:
    """The paper row closest to an ablation variant, and how the variant differs from it."""

    table: str
    split: str
    mode: str
    backbone: str
    variant: str
    preset: str
    differences: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        from smdnets.paper.tables.reported import TABLES as _T

        number = self.table.replace("table", "Table ")
        return f"{number} ({_T[self.table]}), row {self.backbone} {self.mode} {self.variant!r}"


#: Mismatch weights when looking for the closest paper row (larger = matters more).
_WEIGHTS = {"mode": 1000, "gt_resolution": 100, "backbone": 10, "output": 10, "sampling": 2}


def _setting(config) -> dict:
    return {
        "mode": config.model.mode,
        "backbone": config.model.backbone,
        "output": config.model.output,
        "sampling": config.sampling.method,
        "rho": config.sampling.rho,
        "gt_resolution": config.data.gt_resolution,
    }


def _candidates() -> list[tuple[str, Row]]:
    """Paper rows that an SMD-head ablation can be compared with, in order of preference."""
    out = [("table2", r) for r in rows("table2")]
    out += [("table1", r) for r in rows("table1")]
    out += [("table3", r) for r in rows("table3") if r.resolution == "gt"]
    out += [("table4", r) for r in rows("table4") if r.variant == "+Ours" and r.eval_split is None]
    return out


def closest_row(setting: dict, *, profile: str = "cpu") -> PaperRow:
    """The paper row whose training setting is closest to ``setting`` (see :data:`_WEIGHTS`).

    Args:
        setting: keys mode, backbone, output, sampling, rho, gt_resolution.
        profile: the profile whose presets give the rows' settings.
    """
    from smdnets.engine.config import get_preset

    best, best_score, best_setting = None, None, None
    for table, row in _candidates():
        theirs = _setting(get_preset(row.preset, profile))
        score = sum(w for k, w in _WEIGHTS.items() if setting[k] != theirs[k])
        if setting["sampling"] == theirs["sampling"] == "dda":
            score += abs(setting["rho"] - theirs["rho"]) / 1000
        if best_score is None or score < best_score:
            best, best_score, best_setting = (table, row), score, theirs
    table, row = best
    diffs = []
    for key in ("mode", "backbone", "output", "gt_resolution", "sampling"):
        if setting[key] != best_setting[key]:
            diffs.append(f"{key} {setting[key]!r} here, {best_setting[key]!r} in the paper row")
    if setting["sampling"] == best_setting["sampling"] == "dda" and (
        setting["rho"] != best_setting["rho"]
    ):
        diffs.append(f"rho {setting['rho']} here, {best_setting['rho']} in the paper row")
    return PaperRow(table, row.split, row.mode, row.backbone, row.variant, row.preset, tuple(diffs))


def ablation_config(
    *,
    backbone: str = "psm",
    output: str = "bimodal",
    sampling: str = "dda",
    rho: int = 10,
    gt_resolution: str = "high",
    mode: str = "binocular",
    profile: str | None = None,
    seed: int = 0,
    steps: int | None = None,
    data_root: str | None = None,
):
    """The config of one SMD-head variant and the paper row closest to it.

    The config is built exactly as the presets are (:func:`smdnets.engine.config.compose`), so
    a variant that is a paper row shares its run with the tables (same training hash).

    Args:
        backbone: ``unet`` | ``psm`` | ``hsm``.
        output: ``disparity`` (L1) | ``unimodal`` | ``bimodal``.
        sampling: ``random`` | ``dda`` (Sec. 3.3); ``rho`` is the DDA band width in px (unused
            by random sampling, which the presets store with rho = 10).
        gt_resolution: ``high`` (GT at 4x the input, the paper's) | ``low`` (GT at the input).
        mode: ``binocular`` | ``monocular`` | ``active`` (the input mode, ``model.mode``).
        profile: ``tiny`` | ``cpu`` | ``paper`` (None: ``$SMDNETS_PROFILE`` or cpu).
        seed: training seed; steps: training steps (None: the profile's).
        data_root: dataset root (None: the profile's default store).

    Returns:
        (ExperimentConfig, PaperRow).
    """
    from smdnets.backbones import MODES, list_backbones
    from smdnets.engine import config as C
    from smdnets.engine.presets import PRESETS, smd_row
    from smdnets.head import OUTPUT_DIMS

    profile = C.resolve_profile(profile)
    for name, value, valid in (
        ("backbone", backbone, tuple(list_backbones())),
        ("output", output, tuple(OUTPUT_DIMS)),
        ("sampling", sampling, C.SAMPLING_METHODS),
        ("gt_resolution", gt_resolution, C.GT_RESOLUTIONS),
        ("mode", mode, MODES),
    ):
        if value not in valid:
            raise ValueError(f"{name} must be one of {list(valid)}, got {value!r}")
    if isinstance(rho, bool) or not isinstance(rho, int | np.integer) or rho < 0:
        raise ValueError(f"rho must be an int >= 0 (px), got {rho!r}")
    rho = int(rho)
    changes = smd_row(backbone, output, f"dda{rho}" if sampling == "dda" else "random", mode)
    if gt_resolution != "high":
        changes["data.gt_resolution"] = gt_resolution
    name = next((k for k, v in PRESETS.items() if v == changes), None)
    if name is None:
        tag = f"dda{rho}" if sampling == "dda" else "random"
        name = f"ablation-{backbone}-{mode}-{output}-{tag}-{gt_resolution}-gt"
    extra = {"optim.seed": int(seed)}
    if steps is not None:
        extra["optim.steps"] = int(steps)
    if data_root is not None:
        extra["data.root"] = str(data_root)
    config = C.compose(name, profile, changes, extra)
    closest = closest_row(_setting(config), profile=profile)
    diffs = list(closest.differences)
    if sampling == "random" and rho != 10:
        diffs.append(f"rho={rho} is unused by random sampling (run stored with rho=10)")
    reference = get_default_steps(profile)
    if config.optim.steps != reference:
        diffs.append(f"{config.optim.steps} training steps here, the profile's {reference}")
    diffs.append(PROFILE_NOTES[profile])
    return config, replace(closest, differences=tuple(diffs))


def get_default_steps(profile: str) -> int:
    """Training steps of ``profile`` (every table row trains this long)."""
    from smdnets.engine.config import OptimConfig
    from smdnets.engine.presets import PROFILES

    return int(PROFILES[profile].get("optim.steps", OptimConfig().steps))


def ablation_results(run, closest: PaperRow) -> pd.DataFrame:
    """The metrics of an ablation run as a long frame keyed like its closest paper row.

    Ready for ``reported.side_by_side(frame, closest.table)``.
    """
    metrics = run.evaluate()
    table = TABLES[closest.table]
    return pd.DataFrame(
        [
            {
                "table": table,
                "split": closest.split,
                "mode": closest.mode,
                "backbone": closest.backbone,
                "variant": closest.variant,
                "metric": m,
                "value": float(metrics.get(m, np.nan)),
                "std": np.nan,
                "n": 1,
                "n_images": int(metrics.get("n_images", 0)),
                "preset": run.config.preset,
                "profile": run.config.profile,
            }
            for m in METRICS
        ]
    )


def describe_ablation(config, closest: PaperRow, results: pd.DataFrame | None = None) -> str:
    """Markdown: what the variant is, its data and seed, and how it differs from the paper row."""
    from smdnets.engine.training_data import data_root

    s = _setting(config)
    sampling = f"DDA rho={s['rho']}" if s["sampling"] == "dda" else "random"
    n = int(results["n_images"].min()) if results is not None and len(results) else "?"
    lines = [
        f"**Variant** `{config.preset}`: {s['backbone']} backbone, {s['mode']} mode, "
        f"{s['output']} head, {sampling} sampling, {s['gt_resolution']}-resolution GT, "
        f"{config.optim.steps} steps, seed {config.optim.seed}, profile `{config.profile}`.",
        f"**Data**: `{data_root(config).name}` ({config.data.dataset}), split "
        f"`{config.eval.split or config.data.test_split}`: {n} test pairs.",
        f"**Closest paper row**: {closest.label}.",
        "**Differences**:\n" + "\n".join(f"- {d}" for d in closest.differences),
    ]
    if config.profile == "tiny":
        lines.append("**The numbers are noise** in the tiny profile.")
    return "\n\n".join(lines)
