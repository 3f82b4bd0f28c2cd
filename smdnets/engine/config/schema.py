"""The config schema: the frozen sections of a run and the checks each makes of its values.

An ``ExperimentConfig`` is a preset label, a profile and five sections (``ModelConfig``,
``DataConfig``, ``SamplingConfig``, ``OptimConfig``, ``EvalConfig``). Every section is a frozen
dataclass that validates itself on creation: enumerations, numeric bounds (finite, > 0 or >= 0,
int where a count), names that become path components, and the cross-field rules of a section.
:func:`~smdnets.engine.config.resolve_warmup` and
:func:`~smdnets.engine.config.resolve_milestones` live here because ``OptimConfig`` checks its
schedule with them. All of it is documented, and imported, as :mod:`smdnets.engine.config`.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field

from smdnets.backbones.base import MODES, WIDTHS
from smdnets.engine.predictors import POSTPROCESS, PREDICT_METHOD  # the registry's names
from smdnets.engine.presets import PROFILES
from smdnets.files import check_name
from smdnets.head import OUTPUT_DIMS

__all__ = [
    "GT_RESOLUTIONS",
    "METHODS",
    "SAMPLING_METHODS",
    "SECTIONS",
    "DataConfig",
    "EvalConfig",
    "ExperimentConfig",
    "ModelConfig",
    "OptimConfig",
    "SamplingConfig",
    "resolve_milestones",
    "resolve_warmup",
]

METHODS = tuple(PREDICT_METHOD)  # the training methods
GT_RESOLUTIONS = ("high", "low")
SAMPLING_METHODS = ("random", "dda")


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

    _choices = {
        "width": WIDTHS,
        "mode": MODES,
        "method": METHODS,
        "output": tuple(OUTPUT_DIMS),
        "scale_map": ("smooth", "clamp"),
    }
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


#: Section name -> its dataclass, in the order of :func:`smdnets.engine.config.to_dict`.
SECTIONS = {
    "model": ModelConfig,
    "data": DataConfig,
    "sampling": SamplingConfig,
    "optim": OptimConfig,
    "eval": EvalConfig,
}
