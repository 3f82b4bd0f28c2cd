"""Experiment configuration: frozen dataclasses, named presets and the three profiles.

An :class:`ExperimentConfig` fully describes one training run and its evaluation. It is built
from a preset (a paper row, e.g. ``psm-bimodal-dda10`` = Table 2's DDA rho=10 row) in a profile
(``tiny``, ``cpu`` or ``paper``, see :data:`smdnets.engine.presets.PROFILES`)::

    cfg = get_preset("psm-bimodal-dda10", profile="cpu")
    cfg = override(cfg, {"sampling.rho": 20})            # or parse_set(["sampling.rho=20"])
    run_name = f"{cfg.preset}-{cfg.profile}-{config_hash(cfg)}"

Presets follow the EDM2 style: a flat table (:data:`smdnets.engine.presets.PRESETS`) of the few
keys in which a row differs from the profile's defaults (:data:`smdnets.engine.presets.PROFILES`);
:func:`compose` is the one place a config is built from them. Profiles set the
scale (model widths, crops, points, steps); presets set what a paper row varies (backbone,
output, sampling, GT resolution, baseline method, fine-tuning).
Every dataclass is frozen and validates itself; unknown keys raise a ValueError listing the valid
ones (closest matches first).

The names are defined by concept in four modules and imported from here:
:mod:`smdnets.engine.config.schema` (the sections and their checks),
:mod:`smdnets.engine.config.coercion` (dicts and ``--set`` strings to configs),
:mod:`smdnets.engine.config.composition` (presets in profiles) and
:mod:`smdnets.engine.config.hashing` (the canonical dict and the run key).
"""

from smdnets.engine.config.coercion import from_dict, override, parse_set
from smdnets.engine.config.composition import (
    compose,
    get_preset,
    predict_method,
    resolve_profile,
)
from smdnets.engine.config.hashing import (
    HASH_NEUTRAL_DEFAULTS,
    NON_RESULT_KEYS,
    config_hash,
    to_dict,
)
from smdnets.engine.config.schema import (
    GT_RESOLUTIONS,
    METHODS,
    SAMPLING_METHODS,
    SECTIONS,
    DataConfig,
    EvalConfig,
    ExperimentConfig,
    ModelConfig,
    OptimConfig,
    SamplingConfig,
    resolve_milestones,
    resolve_warmup,
)
from smdnets.engine.predictors import POSTPROCESS, PREDICT_METHOD

__all__ = [
    "GT_RESOLUTIONS",
    "HASH_NEUTRAL_DEFAULTS",
    "METHODS",
    "NON_RESULT_KEYS",
    "POSTPROCESS",
    "PREDICT_METHOD",
    "SAMPLING_METHODS",
    "SECTIONS",
    "DataConfig",
    "EvalConfig",
    "ExperimentConfig",
    "ModelConfig",
    "OptimConfig",
    "SamplingConfig",
    "compose",
    "config_hash",
    "from_dict",
    "get_preset",
    "override",
    "parse_set",
    "predict_method",
    "resolve_milestones",
    "resolve_profile",
    "resolve_warmup",
    "to_dict",
]
