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
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from smdnets.backbones.base import MODES, WIDTHS
from smdnets.engine.predictors import POSTPROCESS, PREDICT_METHOD  # the registry's names
from smdnets.engine.presets import KITTI_FT, PRESETS, PROFILES
from smdnets.files import check_name
from smdnets.head import OUTPUT_DIMS

# fmt: off
__all__ = ["DataConfig", "EvalConfig", "ExperimentConfig", "GT_RESOLUTIONS", "METHODS",
           "ModelConfig", "OptimConfig", "POSTPROCESS", "PREDICT_METHOD", "SAMPLING_METHODS",
           "SamplingConfig", "compose", "config_hash", "from_dict", "get_preset", "override",
           "parse_set", "predict_method", "resolve_milestones", "resolve_profile", "resolve_warmup",
           "to_dict"]
# fmt: on

METHODS = tuple(PREDICT_METHOD)  # the training methods
GT_RESOLUTIONS = ("high", "low")
SAMPLING_METHODS = ("random", "dda")


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


class _Section:
    """Validation shared by the config sections: enumerations and numeric bounds."""

    _choices: typing.ClassVar[dict[str, tuple[str, ...]]] = {}
    _positive: typing.ClassVar[tuple[str, ...]] = ()  # numbers > 0 (None allowed if Optional)
    _nonneg: typing.ClassVar[tuple[str, ...]] = ()  # numbers >= 0
    _ints: typing.ClassVar[tuple[str, ...]] = ()  # must be int (not bool)

    _names: typing.ClassVar[tuple[str, ...]] = ()  # strings that become path components

    def __post_init__(self) -> None:
        where = type(self).__name__.replace("Config", "").lower()
        for f in dataclasses.fields(self):  # NaN / inf pass every bound below unnoticed
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if any(isinstance(v, float) and not math.isfinite(v) for v in values):
                raise ValueError(f"{where}.{f.name} must be finite, got {value!r}")
        for name in self._names:
            if getattr(self, name) is not None:
                check_name(getattr(self, name), f"{where}.{name}")
        for name, choices in self._choices.items():
            if getattr(self, name) not in choices:
                raise ValueError(
                    f"{where}.{name} must be one of {list(choices)}, got {getattr(self, name)!r}"
                )
        for name in self._positive + self._nonneg:
            value = getattr(self, name)
            if value is None and name not in self._ints:
                continue
            bad = isinstance(value, bool) or not isinstance(value, int | float)
            bad = bad or (name in self._ints and not isinstance(value, int))
            bad = bad or value < 0 or (value == 0 and name in self._positive)
            if bad:
                kind = "an int" if name in self._ints else "a number"
                bound = "> 0" if name in self._positive else ">= 0"
                raise ValueError(f"{where}.{name} must be {kind} {bound}, got {value!r}")


@dataclass(frozen=True)
class ModelConfig(_Section):
    """Network: backbone + SMD head (Sec. 3.1) or a baseline method.

    ``method``: ``"smd"`` (SMD head trained on sampled points), ``"original"`` (the backbone's
    own regression, smooth-L1 / L1), ``"ce"`` (cost-volume cross-entropy, evaluated with SM).
    ``max_disp`` in input px is the backbone's cost-volume range and the head's mu range.
    ``scale_floor`` (input px) is the Laplacian scale floor of the head; None = head default
    (0.01 * max_disp, the official eps). ``scale_map``: ``"smooth"`` (the head's smooth floor,
    used for training here) or ``"clamp"`` (the official code's clamp, for converted weights).
    ``correlation_groups`` (PSMNet only): 0 = PSMNet's concatenation cost volume; G > 0 appends
    G group-wise correlation channels (GwcNet), an addition outside the published network.
    """

    backbone: str = "psm"
    width: str = "full"
    mode: str = "binocular"
    method: str = "smd"
    output: str = "bimodal"
    max_disp: int = 256
    head_hidden: tuple[int, ...] = (1024, 512, 256, 128)
    scale_floor: float | None = None
    scale_map: str = "smooth"
    correlation_groups: int = 0

    _choices = {"width": WIDTHS, "mode": MODES, "method": METHODS, "output": tuple(OUTPUT_DIMS),
                "scale_map": ("smooth", "clamp")}  # fmt: skip
    _positive, _nonneg = ("max_disp", "scale_floor"), ("correlation_groups",)
    _ints = ("max_disp", "correlation_groups")

    def __post_init__(self) -> None:
        super().__post_init__()
        from smdnets.backbones import list_backbones  # the registry decides, not a list here

        if self.backbone not in list_backbones():
            raise ValueError(
                f"model.backbone must be one of {list_backbones()} (registered with "
                f"smdnets.backbones.register_backbone), got {self.backbone!r}"
            )
        if self.correlation_groups and self.backbone != "psm":
            raise ValueError(
                "model.correlation_groups adds correlation channels to PSMNet's cost volume "
                f"only; set it to 0 for model.backbone={self.backbone!r}"
            )
        if not self.head_hidden or any(h <= 0 for h in self.head_hidden):
            raise ValueError(f"model.head_hidden must be positive ints, got {self.head_hidden!r}")
        if self.method != "smd" and self.output != "disparity":
            raise ValueError(
                f"model.method={self.method!r} regresses a disparity: set model.output='disparity'"
            )


@dataclass(frozen=True)
class DataConfig(_Section):
    """Training/test data. ``crop`` is (h, w) in INPUT px; the GT crop is ``crop * scale``.

    ``root`` None = the default store ``$SMDNETS_DATA/<dataset>-<profile>`` (or
    ``./data/<dataset>-<profile>``; synthetic data of a non-binocular ``model.mode`` add
    ``-<mode>``: the input mode is ``model.mode``, one name for model, data and rows).
    ``input_scale`` resizes the stored images relative to the GT size (0.25: 4K GT -> 960x540
    input; KITTI at 0.25 gives x4 GT in the tiny/cpu profiles). ``gt_resolution="low"``
    nearest-subsamples the GT to the input resolution before point sampling (Table 3).
    ``flip``: horizontal flip that swaps the views (needs right GT); ``vflip``: vertical flip;
    ``augment``: chromatic augmentation.
    """

    dataset: str = "synthetic"
    root: str | None = None
    train_split: str = "train"
    test_split: str = "test"
    crop: tuple[int, int] = (64, 128)
    input_scale: float = 1.0
    gt_resolution: str = "high"
    augment: bool = True
    flip: bool = True
    vflip: bool = True

    _choices = {"gt_resolution": GT_RESOLUTIONS}
    _positive = ("input_scale",)
    _names = ("dataset", "train_split", "test_split")

    def __post_init__(self) -> None:
        super().__post_init__()
        if any(c <= 0 for c in self.crop):
            raise ValueError(
                f"data.crop must be two positive ints (h, w) in input px, got {self.crop!r}"
            )


@dataclass(frozen=True)
class SamplingConfig(_Section):
    """Training point sampling (Sec. 3.3): ``random`` or ``dda`` (rho x rho dilated boundaries).

    ``n_points`` per crop; ``threshold`` (input px) is the disparity jump that marks a boundary.
    """

    method: str = "dda"
    n_points: int = 50_000
    rho: int = 10
    threshold: float = 1.0

    _choices = {"method": SAMPLING_METHODS}
    _positive, _nonneg, _ints = ("n_points", "threshold"), ("rho",), ("n_points", "rho")


@dataclass(frozen=True)
class OptimConfig(_Section):
    """Optimisation: Adam + MultiStepLR (x ``gamma`` at each milestone) + gradient clipping.

    ``milestones``: a float in (0, 1) is a fraction of ``steps``, an int >= 1 a step
    (see :func:`resolve_milestones`). ``grad_clip`` 0 disables clipping (the norm is still
    logged). ``batch_size`` is the GLOBAL batch (split across DDP ranks). ``init_from``: a preset
    name (its run in the same profile) or a checkpoint path whose model weights initialise this
    run (KITTI fine-tuning). ``amp``: mixed precision on CUDA (bf16 where supported).
    ``cpu_amp``: bfloat16 autocast of the backbone on CPU (oneDNN AMX / AVX512-BF16 kernels,
    about 2x faster per full-width PSMNet step on such CPUs, ``smdnets bench --only
    full_train``; the head, sampling and loss stay float32); off by
    default because it changes the trained weights (bfloat16 rounding), unlike ``amp`` on CUDA
    it is not the paper's recipe (:func:`smdnets.precision.native_bf16` says whether a CPU has
    native bfloat16).
    ``num_workers`` does not change results (every item is seeded by its draw index).
    ``tensorboard``: also log loss, lr, gradient norm and seconds per step to
    ``<run>/tensorboard`` (needs the optional ``tensorboard`` package; results unchanged).
    """

    lr: float = 1e-4
    batch_size: int = 4
    steps: int = 1500
    milestones: tuple[float, ...] = (0.75, 0.875)
    gamma: float = 0.1
    warmup: float = 0.0
    grad_clip: float = 1.0
    weight_decay: float = 0.0
    num_workers: int = 0
    seed: int = 0
    amp: bool = True
    cpu_amp: bool = False
    log_every: int = 10
    ckpt_every: int = 250
    init_from: str | None = None
    tensorboard: bool = False

    _positive = ("lr", "batch_size", "steps", "gamma", "log_every", "ckpt_every")
    _nonneg = ("grad_clip", "weight_decay", "num_workers", "seed", "warmup")
    _ints = ("batch_size", "steps", "log_every", "ckpt_every", "num_workers", "seed")

    def __post_init__(self) -> None:
        super().__post_init__()
        resolve_milestones(self)
        resolve_warmup(self)


@dataclass(frozen=True)
class EvalConfig(_Section):
    """Evaluation: ``split`` None = ``data.test_split``; ``postprocess`` of the original output
    (``bf`` weighted median, ``sm`` single-modal); ``max_images`` None = all; ``chunk`` = query
    points per dense-prediction chunk."""

    split: str | None = None
    postprocess: str = "none"
    max_images: int | None = None
    chunk: int = 8192  # query points per head call (smdnets.query.DEFAULT_CHUNK)

    _choices = {"postprocess": POSTPROCESS}
    _positive, _ints = ("max_images", "chunk"), ("chunk",)
    _names = ("split",)


@dataclass(frozen=True)
class ExperimentConfig:
    """One run: the preset and profile it came from, and its five sections."""

    preset: str | None = None
    profile: str = "cpu"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        # both become path components (run folders, data folders): names, known profiles
        if self.preset is not None:
            check_name(self.preset, "preset")
        if self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; valid: {list(PROFILES)}")
        if self.model.mode != "binocular" and self.data.flip:
            # A left-right swap turns a monocular/active sample into a different input.
            raise ValueError(
                f"data.flip (left-right swap) is invalid for model.mode={self.model.mode!r}; "
                "set data.flip=false"
            )


def resolve_warmup(optim: OptimConfig) -> int:
    """Warm-up length in steps: a float in (0, 1) is a fraction of ``optim.steps``, else steps."""
    w = optim.warmup
    if isinstance(w, float) and 0 < w < 1:
        return round(w * optim.steps)
    if w >= 0 and w == int(w):
        return int(w)
    raise ValueError(f"optim.warmup is a fraction in (0, 1) or a whole number of steps, got {w!r}")


def resolve_milestones(optim: OptimConfig) -> list[int]:
    """Milestones as sorted step indices: floats in (0, 1) are fractions of ``optim.steps``."""
    out = []
    for m in optim.milestones:
        if isinstance(m, float) and 0 < m < 1:
            out.append(round(m * optim.steps))
        elif not isinstance(m, bool) and isinstance(m, int | float) and m >= 1 and m == int(m):
            out.append(int(m))
        else:
            raise ValueError(
                f"optim.milestones entries are fractions in (0, 1) or integer steps >= 1, got {m!r}"
            )
    return sorted(out)


# ---------------------------------------------------------------------------------------------
# (De)serialization

_SECTIONS = {"model": ModelConfig, "data": DataConfig, "sampling": SamplingConfig,
             "optim": OptimConfig, "eval": EvalConfig}  # fmt: skip


def _unknown(key: str, valid: list[str], where: str) -> ValueError:
    close = difflib.get_close_matches(key, valid, n=3, cutoff=0.5)
    rest = [v for v in valid if v not in close]
    hint = f" (did you mean {', '.join(map(repr, close))}?)" if close else ""
    return ValueError(f"unknown {where} key {key!r}{hint}; valid keys are {close + rest}")


def to_dict(config: ExperimentConfig) -> dict[str, Any]:
    """Nested plain-JSON dict of ``config`` (tuples become lists)."""
    out: dict[str, Any] = {"preset": config.preset, "profile": config.profile}
    for name in _SECTIONS:
        section = getattr(config, name)
        out[name] = {
            f.name: list(v) if isinstance(v := getattr(section, f.name), tuple) else v
            for f in dataclasses.fields(section)
        }
    return out


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert ``value`` (JSON or a command-line string) to the annotated type ``tp``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):  # X | None
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), key)
    if origin is tuple:
        if isinstance(value, str):
            text = value.strip().strip("()")
            value = json.loads(text) if text.startswith("[") else [v for v in text.split(",") if v]
        if not isinstance(value, list | tuple):
            raise ValueError(f"{key}: expected a list of values, got {value!r}")
        fixed = len(args) > 1 and args[1] is not Ellipsis
        if fixed and len(value) != len(args):
            raise ValueError(f"{key}: expected {len(args)} values, got {value!r}")
        return tuple(_coerce(v, args[i] if fixed else args[0], key) for i, v in enumerate(value))
    if isinstance(value, str) and tp is not str:
        text = value.strip().lower().replace("_", "")
        if tp is bool and text in _TRUE + _FALSE:
            return text in _TRUE
        try:  # an int literal stays an int (milestone 150 is a step, 0.75 a fraction)
            value = int(text) if text.lstrip("+-").isdigit() else float(text)
        except ValueError:
            raise ValueError(f"{key}: expected {tp.__name__}, got {value!r}") from None
    if tp is bool and isinstance(value, int) and value in (0, 1):
        return bool(value)
    if tp is int and isinstance(value, float) and value.is_integer():
        return int(value)
    ok = {bool: (bool,), int: (int,), float: (int, float), str: (str,)}.get(tp, (object,))
    if not isinstance(value, ok) or (tp is not bool and isinstance(value, bool)):
        raise ValueError(f"{key}: expected {getattr(tp, '__name__', tp)}, got {value!r}")
    return value


def _build_section(cls: type, values: dict[str, Any], where: str) -> Any:
    if not isinstance(values, dict):
        raise TypeError(f"config section {where!r} must be a dict, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    for key in values:
        if key not in valid:
            raise _unknown(key, valid, f"{where!r}")
    return cls(**{k: _coerce(v, hints[k], f"{where}.{k}") for k, v in values.items()})


def _migrate_legacy(data: dict[str, Any]) -> dict[str, Any]:
    """Configs written before ``data.variant`` was folded into ``model.mode`` (older run stores,
    the shipped weights' json) still load: the key is dropped when it equals ``model.mode``."""
    section = data.get("data")
    if not (isinstance(section, dict) and "variant" in section):
        return data
    section = dict(section)
    legacy = section.pop("variant")
    mode = (data.get("model") or {}).get("mode", "binocular")
    if legacy != mode:
        raise ValueError(
            f"config has data.variant={legacy!r} but model.mode={mode!r}: data.variant is now "
            "model.mode (one name for the input mode); set model.mode and drop data.variant"
        )
    return {**data, "data": section}


def from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """Inverse of :func:`to_dict`; missing keys take defaults, unknown keys raise ValueError."""
    if not isinstance(data, dict):
        raise TypeError(f"a config must be a dict, got {type(data).__name__}")
    valid = ["preset", "profile", *_SECTIONS]
    for key in data:
        if key not in valid:
            raise _unknown(key, valid, "top-level config")
    data = _migrate_legacy(data)
    sections = {k: _build_section(cls, data.get(k, {}), k) for k, cls in _SECTIONS.items()}
    return ExperimentConfig(
        preset=data.get("preset"), profile=data.get("profile", "cpu"), **sections
    )


def override(config: ExperimentConfig, changes: dict[str, Any]) -> ExperimentConfig:
    """A copy of ``config`` with dotted keys replaced, e.g. ``{"sampling.rho": 20}``.

    Values are coerced to the field's type (so strings from the command line work).
    """
    data = to_dict(config)
    valid = ["preset", "profile"]
    valid += [f"{n}.{f.name}" for n, cls in _SECTIONS.items() for f in dataclasses.fields(cls)]
    for key, value in changes.items():
        if key not in valid:
            raise _unknown(key, valid, "config")
        if "." in key:
            section, name = key.split(".", 1)
            data[section][name] = value
        else:
            data[key] = value
    return from_dict(data)


def parse_set(items: list[str] | tuple[str, ...]) -> dict[str, str]:
    """Parse ``["sampling.rho=20", "optim.amp=false"]`` into a dict for :func:`override`."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects key=value (e.g. sampling.rho=20), got {item!r}")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


#: Fields that do not change what a run computes (excluded from ``config_hash(scope="train")``).
NON_RESULT_KEYS = ("optim.num_workers", "optim.log_every", "optim.ckpt_every", "data.root",
                   "optim.tensorboard")  # fmt: skip

#: Keys added after runs were stored, with the value that reproduces the older behaviour: at
#: that value they are left out of :func:`config_hash`, so the existing run keys stay valid.
HASH_NEUTRAL_DEFAULTS = {
    "optim.cpu_amp": False,
    "optim.warmup": 0.0,
    "model.correlation_groups": 0,
    "optim.tensorboard": False,
}


def config_hash(config: ExperimentConfig, *, scope: str = "all", length: int = 10) -> str:
    """Stable short sha256 of the canonical JSON of ``config``.

    ``scope="all"`` hashes everything; ``scope="train"`` only what determines the trained
    weights (no eval section, no preset label, none of :data:`NON_RESULT_KEYS`), so runs that
    differ only in evaluation (e.g. ``psm-original`` and ``psm-original-bf``) share weights.
    Keys of :data:`HASH_NEUTRAL_DEFAULTS` at their neutral value are not hashed.
    """
    data = to_dict(config)
    for key, neutral in HASH_NEUTRAL_DEFAULTS.items():
        section, name = key.split(".")
        if data[section].get(name) == neutral:
            del data[section][name]
    if scope == "train":
        del data["eval"], data["preset"]
        for key in NON_RESULT_KEYS:
            section, name = key.split(".")
            data[section].pop(name, None)  # a hash-neutral default is gone already
    elif scope != "all":
        raise ValueError(f"scope must be 'all' or 'train', got {scope!r}")
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


# ---------------------------------------------------------------------------------------------
# Presets (the tables are in smdnets.engine.presets)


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
