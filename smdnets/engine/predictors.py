"""One predictor per method: the dense predictions that evaluation, ``smdnets predict``, the
paper's figures and the bench make, registered as the backbones are.

A predictor is built once from a run's config, ``build_predictor(config)``, or from names,
``build_predictor(method="original", post_process="sm")``; the names are checked there, once,
and an unknown one is an error listing the valid ones. It is then called on a model and a batch::

    predictor = build_predictor(config)
    prediction = predictor(model, left, right, out_size=(H_out, W_out))
    prediction.disparity  # (B, H_out, W_out), input px

Every predictor has the signature of :class:`Predictor`: ``left`` / ``right`` are (B, C, h, w)
images in [0, 1] (C = 3 RGB, or 1 for grey backbones; right None for monocular models),
``out_size`` is the output grid (H_out, W_out) in output px, and the :class:`Prediction` holds
the disparity on that grid and, where the method gives one, its uncertainty (entropy, nats).
Disparities stay in INPUT px at every output size, the unit of the paper's metrics (multiply by
W_out / w for output-grid px), so every method's numbers share one unit.

The methods (Table 4's protocol): ``smd`` queries the SMD head at the output pixel centres
(Eq. 6, entropy Eq. 7); ``original`` is the backbone's own regression at the input resolution,
*nearest*-upsampled to the output grid, after an optional post-processing: ``bf`` (weighted
median, :func:`smdnets.postprocess.weighted_median`) or ``sm`` (single-modal average of the
cost volume, :func:`smdnets.postprocess.single_modal`; "CE+SM" for a CE-trained backbone).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from smdnets import postprocess
from smdnets.precision import check_precision

__all__ = [
    "BF_LABELS",
    "BFPredictor",
    "OriginalPredictor",
    "POSTPROCESS",
    "PREDICT_METHOD",
    "PREDICT_METHODS",
    "Prediction",
    "Predictor",
    "SMDPredictor",
    "SMPredictor",
    "build_predictor",
    "list_predictors",
    "predictor_key",
    "register_predictor",
    "resize_nearest",
]

#: Disparity labels of the BF weighted median (Ma et al. filter one label slice each).
BF_LABELS = 128
#: ``model.method`` (a training method) -> the method its runs predict with: ``ce`` trains the
#: cost volume with cross-entropy and predicts like ``original``, the backbone's own disparity.
PREDICT_METHOD = {"smd": "smd", "original": "original", "ce": "original"}


def resize_nearest(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Nearest resampling of (..., h, w) maps by pixel centres (``nearest-exact``).

    Under the package convention (pixel j covers [j, j+1)) an output pixel takes the value of
    the input pixel that contains its centre, for any (also non-integer) factor.

    Args:
        x: (..., h, w) maps (any dtype; resampled in float32, returned in ``x``'s dtype).
        size: (H_out, W_out) output px.
    """
    lead = x.shape[:-2]
    flat = x.reshape(-1, 1, *x.shape[-2:])
    dtype = flat.dtype
    out = F.interpolate(flat.float(), size=tuple(size), mode="nearest-exact")
    return out.to(dtype).reshape(*lead, *size)


@dataclass(frozen=True)
class Prediction:
    """A predictor's output on the (H_out, W_out) grid.

    Attributes:
        disparity: (B, H_out, W_out) in input px (a tensor, or the caller's preallocated
            array when ``outputs`` were given).
        entropy: (B, H_out, W_out) entropy in nats (Eq. 7), when asked and the method has one.
    """

    disparity: Tensor | np.ndarray
    entropy: Tensor | np.ndarray | None = None

    def as_dict(self) -> dict[str, Tensor | np.ndarray]:
        """``{"disparity": ..., "entropy": ...}`` without the missing entries."""
        out = {"disparity": self.disparity}
        if self.entropy is not None:
            out["entropy"] = self.entropy
        return out


@dataclass(frozen=True)
class Predictor(abc.ABC):
    """The options every predictor takes; subclasses implement ``__call__``.

    Attributes:
        chunk: query points per head call (smd); None: from ``chunk_bytes``.
        chunk_bytes: activation bytes per head call (smd; default
            :data:`smdnets.query.DEFAULT_CHUNK_BYTES`); give chunk or chunk_bytes.
        with_entropy: also return the entropy map (smd with a probabilistic head).
        precision: ``"float32"`` or ``"bfloat16"`` (smd only, :mod:`smdnets.precision`).
        bf_kw: keyword arguments of :func:`smdnets.postprocess.weighted_median` (bf).
    """

    #: the registry's names of the class (set by :func:`register_predictor`)
    method: ClassVar[str] = ""
    post_process: ClassVar[str] = "none"

    chunk: int | None = None
    chunk_bytes: int | None = None
    with_entropy: bool = False
    precision: str = "float32"
    bf_kw: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.method != "smd" and check_precision(self.precision) != "float32":
            raise ValueError(f"precision {self.precision!r} applies to method='smd' only")

    @abc.abstractmethod
    def __call__(
        self,
        model,
        left: Tensor,
        right: Tensor | None,
        *,
        out_size: tuple[int, int],
        outputs: Mapping[str, np.ndarray | Tensor] | None = None,
    ) -> Prediction:
        """Dense prediction of a batch on the (H_out, W_out) grid.

        Args:
            model: an :class:`smdnets.model.SMDNet` (its backbone gives the original outputs).
            left, right: (B, C, h, w) images in [0, 1] (right None for a monocular model).
            out_size: (H_out, W_out) output grid, output px.
            outputs: preallocated (B, H_out, W_out) (or (H_out, W_out) for B = 1) arrays to
                write into, e.g. ``np.memmap``; their keys are the maps computed (smd: any of
                :meth:`smdnets.model.SMDNet.available_outputs`; original: ``disparity``).

        Returns:
            the :class:`Prediction`, disparity in input px.
        """


_REGISTRY: dict[tuple[str, str], type[Predictor]] = {}


def register_predictor(method: str, post_process: str = "none") -> Callable:
    """Class decorator: register a :class:`Predictor` subclass under (method, post_process)."""

    def decorate(cls: type[Predictor]) -> type[Predictor]:
        key = (method, post_process)
        if key in _REGISTRY:
            raise ValueError(f"predictor {key} is registered already ({_REGISTRY[key].__name__})")
        if not (isinstance(cls, type) and issubclass(cls, Predictor)):
            raise TypeError(f"{cls!r} is not a Predictor subclass")
        cls.method, cls.post_process = method, post_process
        _REGISTRY[key] = cls
        return cls

    return decorate


def list_predictors() -> list[tuple[str, str]]:
    """The registered (method, post_process) pairs, in registration order."""
    return list(_REGISTRY)


def _valid_names() -> str:
    by_method: dict[str, list[str]] = {}
    for method, post in _REGISTRY:
        by_method.setdefault(method, []).append(post)
    return "; ".join(f"method {m!r} with post_process {posts}" for m, posts in by_method.items())


def predictor_key(method: str, post_process: str = "none") -> tuple[str, str]:
    """(method, post_process) checked against the registry: THE check of these names.

    Raises:
        ValueError: an unknown method, post-process or pair, listing the valid ones.
    """
    methods = list(dict.fromkeys(m for m, _ in _REGISTRY))
    posts = list(dict.fromkeys(p for _, p in _REGISTRY))
    if method not in methods:
        raise ValueError(f"unknown method {method!r}; valid: {methods} ({_valid_names()})")
    if post_process not in posts:
        raise ValueError(f"unknown postprocess {post_process!r}; valid: {posts} ({_valid_names()})")
    if (method, post_process) not in _REGISTRY:
        raise ValueError(
            f"post-processing {post_process!r} does not apply to method {method!r}; valid: "
            f"{_valid_names()}"
        )
    return method, post_process


def build_predictor(
    config=None, *, method: str | None = None, post_process: str | None = None, **options
) -> Predictor:
    """The predictor of a run's config, or of a method and post-processing.

    Args:
        config: an :class:`smdnets.engine.config.ExperimentConfig`: its method
            (:data:`PREDICT_METHOD` of ``model.method``), ``eval.postprocess`` and
            ``eval.chunk`` (when ``chunk`` / ``chunk_bytes`` are not given).
        method: ``smd`` or ``original`` (instead of, or overriding, the config's).
        post_process: ``none``, ``bf`` or ``sm`` (original only; default: the config's, else
            ``none``).
        options: the :class:`Predictor` options (chunk, chunk_bytes, with_entropy, precision,
            bf_kw).

    Raises:
        ValueError: unknown names (listing the valid ones) or bad options.
    """
    if config is not None:
        method = PREDICT_METHOD[config.model.method] if method is None else method
        post_process = config.eval.postprocess if post_process is None else post_process
        if "chunk" not in options and "chunk_bytes" not in options:
            options["chunk"] = config.eval.chunk
    if method is None:
        raise ValueError("give a config or a method (e.g. build_predictor(method='smd'))")
    key = predictor_key(method, "none" if post_process is None else post_process)
    return _REGISTRY[key](**options)


@register_predictor("smd")
class SMDPredictor(Predictor):
    """The SMD head queried densely on the output grid (Eq. 6; entropy Eq. 7):
    :meth:`smdnets.model.SMDNet.predict`, chunk by chunk, memory flat in the output size."""

    def __call__(self, model, left, right, *, out_size, outputs=None) -> Prediction:
        if outputs is not None:
            keys = list(outputs)  # every preallocated map is filled (e.g. mu1, b1 for a bench)
        else:
            keys = ["disparity"]
            if self.with_entropy and model.head.output != "disparity":
                keys.append("entropy")
        maps = model.predict(
            left,
            right,
            out_size=out_size,
            chunk=self.chunk,
            chunk_bytes=self.chunk_bytes,
            keys=keys,
            outputs=outputs,
            precision=self.precision,
        )
        if outputs is None:
            maps = {k: torch.as_tensor(v) for k, v in maps.items()}
        return Prediction(maps["disparity"], maps.get("entropy"))


class _InputResolution(Predictor):
    """The backbone's own disparity at the input resolution, post-processed by
    :meth:`refine`, nearest-upsampled to the output grid (Table 4's protocol)."""

    def refine(self, model, left: Tensor, disp: Tensor, logits: Tensor | None) -> Tensor:
        """(B, h, w) disparity in input px from the backbone's ``disp`` and cost ``logits``."""
        return disp

    def __call__(self, model, left, right, *, out_size, outputs=None) -> Prediction:
        disp, logits = model.original_outputs(left, right)
        disp = resize_nearest(self.refine(model, left, disp, logits), out_size)
        if outputs is None:
            return Prediction(disp)
        return Prediction(_copy_into(outputs, "disparity", disp))


def _copy_into(outputs: Mapping[str, np.ndarray | Tensor], key: str, value: Tensor):
    """Write the (B, H_out, W_out) ``value`` into the preallocated ``outputs[key]``; return it."""
    if set(outputs) - {key}:
        raise ValueError(f"this method gives only {key!r}, not {sorted(set(outputs) - {key})}")
    dst = outputs[key]
    if isinstance(dst, np.ndarray):
        dst[...] = value.detach().cpu().numpy().reshape(dst.shape)
    else:
        dst.copy_(value.detach().reshape(dst.shape))
    return dst


@register_predictor("original")
class OriginalPredictor(_InputResolution):
    """The backbone's own regression (the "original" rows of Tables 1 and 4)."""


@register_predictor("original", "bf")
class BFPredictor(_InputResolution):
    """BF: the original disparity through the joint weighted median of Ma et al. 2013,
    guided by the grey left image, on :data:`BF_LABELS` labels between its min and max."""

    def refine(self, model, left, disp, logits):
        guide = left.mean(dim=1) if left.shape[1] > 1 else left[:, 0]
        # network output is continuous: quantise it to BF_LABELS labels between its min and max
        options = {"num_labels": BF_LABELS, **(self.bf_kw or {})}
        return torch.stack(
            [postprocess.weighted_median(d, g, **options) for d, g in zip(disp, guide)]
        )


@register_predictor("original", "sm")
class SMPredictor(_InputResolution):
    """SM: the single-modal weighted average over the backbone's probability volume (Chen
    et al. 2019); with a CE-trained backbone the paper's "CE+SM"."""

    def refine(self, model, left, disp, logits):
        if logits is None:
            raise ValueError(f"{type(model.backbone).__name__} has no cost volume for SM")
        return postprocess.single_modal(logits, dim=1)


#: the prediction methods and post-processings of the registry
PREDICT_METHODS = tuple(dict.fromkeys(m for m, _ in list_predictors()))
POSTPROCESS = tuple(dict.fromkeys(p for _, p in list_predictors()))
