"""Config composition: a preset row in a profile, and the profile a session uses.

:func:`~smdnets.engine.config.compose` is the one place a config is built from the tables of
:mod:`smdnets.engine.presets`: the profile's defaults (scale: widths, crops, points, steps),
then the preset row's keys (what a paper row varies), then the profile's KITTI fine-tuning keys
for rows that train on KITTI 2015, then the keys of one run.
:func:`~smdnets.engine.config.get_preset` names a preset,
:func:`~smdnets.engine.config.resolve_profile` picks the profile from an argument or
``$SMDNETS_PROFILE``, :func:`~smdnets.engine.config.predict_method` says how a run of a config
predicts.
"""

from __future__ import annotations

import difflib
from typing import Any

from smdnets.engine.config.coercion import override
from smdnets.engine.config.schema import ExperimentConfig
from smdnets.engine.predictors import PREDICT_METHOD
from smdnets.engine.presets import KITTI_FT, PRESETS, PROFILES

__all__ = ["compose", "get_preset", "predict_method", "resolve_profile"]


def _lookup(name: str, table: dict[str, Any], what: str) -> Any:
    if name not in table:
        close = difflib.get_close_matches(str(name), list(table), n=5, cutoff=0.4)
        rest = [k for k in table if k not in close]
        raise ValueError(f"unknown {what} {name!r}; valid {what}s are {close + rest}")
    return table[name]


def get_preset(name: str, profile: str = "cpu") -> ExperimentConfig:
    """The config of preset ``name`` in ``profile``.

    ``name`` is a paper row (:func:`smdnets.engine.presets.list_presets`); ``profile`` one of
    :data:`smdnets.engine.presets.PROFILES`.
    """
    _lookup(profile, PROFILES, "profile")  # an unknown profile is named before the preset
    return compose(name, profile, _lookup(name, PRESETS, "preset"))


def compose(
    name: str, profile: str, row: dict[str, Any], extra: dict[str, Any] | None = None
) -> ExperimentConfig:
    """The one way a config is composed: ``profile``'s defaults, then the ``row``'s keys (a
    preset's, :data:`smdnets.engine.presets.PRESETS`), then the profile's KITTI fine-tuning
    keys (:data:`smdnets.engine.presets.KITTI_FT`) when the row trains on ``kitti2015``, then
    ``extra`` (seed, steps, data root of one run). ``name`` is stored as ``preset``.
    """
    changes = {"preset": name, "profile": profile, **_lookup(profile, PROFILES, "profile"), **row}
    if changes.get("data.dataset") == "kitti2015":
        changes.update(KITTI_FT[profile])
    return override(ExperimentConfig(), {**changes, **(extra or {})})


def predict_method(config: ExperimentConfig) -> str:
    """How a run of ``config`` predicts: ``smd`` (the head) or ``original`` (the backbone's
    own disparity, also for ``ce`` runs); the ``method`` of
    :func:`smdnets.engine.predictors.build_predictor`."""
    return PREDICT_METHOD[config.model.method]


def resolve_profile(profile: str | None = None) -> str:
    """The profile to use: ``profile``, else ``$SMDNETS_PROFILE``, else ``"cpu"``.

    Notebooks call this on their ``profile`` parameter, so ``papermill -p profile tiny`` and
    ``SMDNETS_PROFILE=tiny`` both work and an explicit parameter wins.
    """
    import os

    name = profile if profile is not None else (os.environ.get("SMDNETS_PROFILE") or "cpu")
    if name not in PROFILES:
        source = "the argument" if profile is not None else "$SMDNETS_PROFILE"
        raise ValueError(f"unknown profile {name!r} (from {source}); valid: {list(PROFILES)}")
    return name
