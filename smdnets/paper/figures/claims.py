"""The claims of Figs. 1-3, checked by the rule of the tables (:mod:`smdnets.paper.stats.verdicts`).

The figure notebooks show one test pair of one run; a verdict needs replicates, so each check
here collects per-seed, per-pair values over the first ``n_pairs`` test pairs of the runs of
every seed (the toy of Fig. 2 has no test pairs: one value per seed):

- Fig. 1 / 7 (:func:`fig1_claim`): SMD has fewer flying pixels than the original backbone, binocular
  (PSMNet) and active (HSMNet), counted on the GT boundary band
  (:func:`smdnets.pointcloud.flying_pixels` through
  :func:`smdnets.paper.figures.fig1_point_clouds.cloud_comparison`).
- Fig. 2 (:func:`fig2_claim`): on the 1D step toy (:mod:`smdnets.paper.figures.fig2_toy`) the
  mixture bleeds over a shorter interval than L1 regression.
- Fig. 3 (:func:`fig3_claim`): the entropy and the separation of the two modes are higher on
  the GT boundary band than elsewhere (:func:`smdnets.paper.figures.fig3_maps.map_statistics`).
"""

from __future__ import annotations

import numpy as np

from smdnets.paper.figures import fig1_point_clouds, fig3_maps
from smdnets.paper.figures import fig2_toy as toy
from smdnets.paper.figures.runs import load_runs
from smdnets.paper.stats.verdicts import compare
from smdnets.paper.tables.claims import Claim, missing_claim

__all__ = [
    "FIG1_PARAMS",
    "FIG3_PARAMS",
    "FIG_CLAIM_TEXT",
    "fig1_claim",
    "fig2_claim",
    "fig3_claim",
    "figure_claims",
    "flying_counts",
    "map_values",
]

FIG_CLAIM_TEXT = {
    "fig1.flying": "SMD has fewer flying pixels at object boundaries than the original backbone.",
    "fig2.bleeding": "The mixture bleeds over a shorter interval than L1 regression at a step.",
    "fig3.uncertainty": "Entropy and mode separation are higher on depth boundaries than "
    "elsewhere.",
}


def _pairs(run, n_pairs: int) -> list:
    """The first ``n_pairs`` test pairs of a run (fewer if its test split is smaller)."""
    from smdnets.engine.training_data import build_dataset

    data = build_dataset(run.config, None)
    return [data[i] for i in range(min(n_pairs, len(data)))]


#: The settings of the Fig. 1 / 7 and Fig. 3 per-pair values (the shards keep them).
FIG1_PARAMS = {"n_pairs": 4, "rel_tol": 0.05, "band": 3}
FIG3_PARAMS = {"n_pairs": 8, "band": 3}
_FIG3_STATS = ("entropy [nats]", "|mu1 - mu2| [px]")


def map_values(run, model, *, n_pairs: int = 8, band: int = 3) -> dict:
    """Fig. 3 statistics of one run on its first ``n_pairs`` test pairs: ``{statistic:
    {"band": [...], "elsewhere": [...]}}`` (one value per pair, band = the GT boundary band)."""
    out = {k: {"band": [], "elsewhere": []} for k in _FIG3_STATS}
    for sample in _pairs(run, n_pairs):
        stats = fig3_maps.map_statistics(
            fig3_maps.output_maps(model, sample, chunk=run.config.eval.chunk), sample, band=band
        )
        for k in out:
            out[k]["band"].append(float(stats.loc["boundary band", k]))
            out[k]["elsewhere"].append(float(stats.loc["elsewhere", k]))
    return out


def fig3_samples(*, profile: str, seeds, runs_dir=None, n_pairs: int = 8, band: int = 3) -> dict:
    """{statistic: (band, elsewhere)} arrays ``(n_seeds, n_pairs)`` of the Fig. 3 run.

    A seed whose committed shard holds these values at these settings is read from it
    (:func:`smdnets.paper.reference.committed.figure_entry`); the others are computed from the run.
    """
    from smdnets.paper.reference.committed import figure_entry

    params = {"n_pairs": n_pairs, "band": band}
    out = {k: ([], []) for k in _FIG3_STATS}
    for seed in seeds:
        entry = figure_entry("fig3", fig3_maps.FIG3_PRESET, seed, profile=profile, params=params)
        if entry is None:
            run = load_runs(
                {"SMD": fig3_maps.FIG3_PRESET}, profile=profile, seed=seed, runs_dir=runs_dir
            )["SMD"]
            entry = {"values": map_values(run, run.load_model(), **params)}
        for k in out:
            out[k][0].append(entry["values"][k]["band"])
            out[k][1].append(entry["values"][k]["elsewhere"])
    return {k: (np.array(b, dtype=float), np.array(e, dtype=float)) for k, (b, e) in out.items()}


def fig3_claim(samples: dict) -> Claim:
    """Fig. 3: elsewhere < boundary band for the entropy and for ``|mu1 - mu2|``."""
    checks = [
        compare(elsewhere, band, f"{name} elsewhere vs boundary band")
        for name, (band, elsewhere) in samples.items()
    ]
    return Claim("fig3.uncertainty", FIG_CLAIM_TEXT["fig3.uncertainty"], tuple(checks))


def flying_counts(run, model, *, n_pairs: int = 4, rel_tol=0.05, band: int = 3) -> list:
    """Flying pixels of one run's predictions on its first ``n_pairs`` test pairs (Figs. 1 /
    7; counted per model, :func:`smdnets.paper.figures.fig1_point_clouds.cloud_comparison`)."""
    out = []
    for sample in _pairs(run, n_pairs):
        table, _ = fig1_point_clouds.cloud_comparison(
            {"run": model}, {"run": run}, sample, rel_tol=rel_tol, band=band
        )
        out.append(float(table.set_index("method").loc["run", "flying"]))
    return out


def fig1_samples(
    *, profile: str, seeds, runs_dir=None, n_pairs: int = 4, rel_tol=0.05, band: int = 3
) -> dict:
    """{mode: (smd, original)} flying-pixel counts ``(n_seeds, n_pairs)`` (Figs. 1 and 7).

    A (preset, seed) whose committed shard holds the counts at these settings is read from it
    (:func:`smdnets.paper.reference.committed.figure_entry`); the others are counted on the run.
    """
    from smdnets.paper.reference.committed import figure_entry

    params = {"n_pairs": n_pairs, "rel_tol": rel_tol, "band": band}
    out = {}
    for mode, presets in fig1_point_clouds.CLOUD_PRESETS.items():
        counts = {"SMD": [], "original": []}
        for seed in seeds:
            for label in counts:
                entry = figure_entry("fig1", presets[label], seed, profile=profile, params=params)
                if entry is None:
                    run = load_runs(
                        {label: presets[label]}, profile=profile, seed=seed, runs_dir=runs_dir
                    )[label]
                    entry = {"flying": flying_counts(run, run.load_model(), **params)}
                counts[label].append(entry["flying"])
        out[mode] = (
            np.array(counts["SMD"], dtype=float),
            np.array(counts["original"], dtype=float),
        )
    return out


def fig1_claim(samples: dict) -> Claim:
    """Figs. 1 / 7: flying pixels of SMD < those of the original backbone, per mode."""
    checks = [
        compare(smd, orig, f"{mode} flying pixels SMD vs original")
        for mode, (smd, orig) in samples.items()
    ]
    return Claim("fig1.flying", FIG_CLAIM_TEXT["fig1.flying"], tuple(checks))


def fig2_samples(*, profile: str, seeds, tol: float = 1.0, settings: dict | None = None) -> dict:
    """Bleeding widths of the toy, one per seed: ``bimodal``, ``l1`` ``(n_seeds, 1)`` and
    ``cell`` (the evaluation grid step). ``settings``: of
    :func:`smdnets.paper.figures.fig2_toy.fit_toy` (default: the profile's
    :data:`smdnets.paper.figures.fig2_toy.TOY_PROFILES`)."""
    settings = dict(toy.TOY_PROFILES[profile] if settings is None else settings)
    fits = [
        (toy.fit_toy("bimodal", seed=s, **settings), toy.fit_toy("l1", seed=s, **settings))
        for s in seeds
    ]
    return {
        "bimodal": np.array([[b.bleeding_width(tol)] for b, _ in fits], dtype=float),
        "l1": np.array([[l1.bleeding_width(tol)] for _, l1 in fits], dtype=float),
        "cell": float(fits[0][0].grid_step),
    }


def fig2_claim(samples: dict) -> Claim:
    """Fig. 2: the mixture bleeds less than L1, and its mode jumps within 2 grid cells."""
    bimodal, l1, cell = samples["bimodal"], samples["l1"], samples["cell"]
    checks = (
        compare(bimodal, l1, "toy bleeding width bimodal vs L1"),
        compare(
            bimodal,
            np.full_like(bimodal, 2 * cell),
            "toy bleeding width bimodal vs 2 grid cells",
            kind="par",
            tolerance=0.0,
        ),
    )
    return Claim("fig2.bleeding", FIG_CLAIM_TEXT["fig2.bleeding"], checks)


def figure_claims(*, profile: str, seeds, runs_dir=None) -> list[Claim]:
    """The Figs. 1-3 claims for the status page (missing, with the reason, where a run fails)."""
    out = []
    for cid, build in (
        (
            "fig1.flying",
            lambda: fig1_claim(fig1_samples(profile=profile, seeds=seeds, runs_dir=runs_dir)),
        ),
        ("fig2.bleeding", lambda: fig2_claim(fig2_samples(profile=profile, seeds=seeds))),
        (
            "fig3.uncertainty",
            lambda: fig3_claim(fig3_samples(profile=profile, seeds=seeds, runs_dir=runs_dir)),
        ),
    ):
        try:
            out.append(build())
        except (FileNotFoundError, ValueError, KeyError) as err:
            out.append(missing_claim(cid, FIG_CLAIM_TEXT[cid], f"{type(err).__name__}: {err}"))
    return out
