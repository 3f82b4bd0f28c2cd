"""The backbone contract: :class:`BackboneOutput`, the :class:`Backbone` base and the registry.

A backbone turns a stereo pair (or a single image, or an active image with its reference pattern)
into feature maps for the SMD head (the paper's "feature extractor" of Sec. 3.1) and, on request,
its own original disparity prediction for the baselines of Tables 1 and 4.

Conventions (the book's method page, section Conventions): images are float tensors (B, C, H, W) in
[0, 1]; disparities are in pixels of the network INPUT; a feature map of any resolution covers the
whole input extent, so ``smdnets.query.sample_features`` can read it at continuous (x, y) input
coordinates.

A new backbone module only needs::

    from .base import Backbone, BackboneOutput, register_backbone

    @register_backbone("name")
    class MyNet(Backbone):
        modes = ("binocular",)
        ...

plus one ``from . import name`` line in ``smdnets/backbones/__init__.py``.
"""

from __future__ import annotations

import abc
import operator
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from smdnets.arrays import isfinite

__all__ = [
    "Backbone",
    "BackboneOutput",
    "DEFAULT_IN_CHANNELS",
    "MODES",
    "WIDTHS",
    "check_choice",
    "count_parameters",
    "create_backbone",
    "get_backbone_class",
    "list_backbones",
    "register_backbone",
]

MODES = ("binocular", "monocular", "active")
WIDTHS = ("full", "tiny")
# Channels of ONE view per mode: RGB for passive stereo and monocular, grey (or IR) for active,
# whose second "view" is the fixed reference dot pattern (1 channel too).
DEFAULT_IN_CHANNELS = {"binocular": 3, "monocular": 3, "active": 1}

_REGISTRY: dict[str, type[Backbone]] = {}


@dataclass
class BackboneOutput:
    """What every backbone returns.

    Attributes:
        features: feature maps (B, C_i, H_i, W_i), each covering the input image extent (any
            resolution); ``sum(C_i) == backbone.feature_dim``. These feed the SMD head.
        disparity: the backbone's original disparity outputs (B, H, W) in input px at input
            resolution, last = final; in training mode all intermediate supervised outputs
            (PSM: the three hourglasses). None unless ``original=True``.
        cost_logits: logits (B, D, H, W) over the integer disparity bins 0..D-1 (input px) at
            input resolution, aligned one-to-one with ``disparity``; None for backbones without a
            cost volume or when ``original=False``.
    """

    features: list[Tensor]
    disparity: list[Tensor] | None = None
    cost_logits: list[Tensor] | None = None


def register_backbone(name: str) -> Callable[[type[Backbone]], type[Backbone]]:
    """Class decorator that makes a :class:`Backbone` subclass available to ``create_backbone``."""

    def decorator(cls: type[Backbone]) -> type[Backbone]:
        if not (isinstance(cls, type) and issubclass(cls, Backbone)):
            raise TypeError(
                f"@register_backbone({name!r}) expects a Backbone subclass, got {cls!r}"
            )
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"backbone name {name!r} is already registered by {_REGISTRY[name]}")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return decorator


def list_backbones() -> list[str]:
    """Names of the registered backbones, sorted."""
    return sorted(_REGISTRY)


def get_backbone_class(name: str) -> type[Backbone]:
    """The registered class of ``name`` (for its class attributes, e.g. ``modes``)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown backbone {name!r}; valid names are {list_backbones()}")
    return _REGISTRY[name]


def create_backbone(name: str, **kwargs) -> Backbone:
    """Instantiate the backbone registered as ``name`` (kwargs: max_disp, width, mode, ...)."""
    return get_backbone_class(name)(**kwargs)


def check_choice(what: str, value: str, choices: tuple[str, ...]) -> str:
    """Return ``value`` if it is one of ``choices``, else raise a ValueError listing them."""
    if value not in choices:
        raise ValueError(f"{what} must be one of {list(choices)}, got {value!r}")
    return value


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class Backbone(nn.Module, abc.ABC):
    """Base class: stores the contract attributes and validates inputs.

    Subclasses set ``modes`` (supported settings), call ``super().__init__`` and implement
    ``forward(left, right=None, *, original=False) -> BackboneOutput`` starting with
    ``self.check_inputs(left, right)``.

    Attributes:
        feature_dim: sum of the channels of ``BackboneOutput.features`` (input size of the head).
        stride: input height and width must be multiples of it (``SMDNet.predict`` pads).
        max_disp: disparity range in input px (cost volumes cover bins 0..max_disp-1).
        in_channels: channels of ONE view (3 for RGB, 1 for the active grey image and pattern).
        mode: "binocular" (left + right), "monocular" (left only) or "active" (grey + pattern).

    Class attributes, what training reads (never the registry name):

    - ``modes``: the input modes the class supports.
    - ``supervision_weights``: weights of the backbone's own disparity outputs in the
      ``original`` objective, coarse to final (deep supervision), e.g. PSMNet's (0.5, 0.7, 1.0);
      also the weights of its cost volumes in the ``ce`` objective.
    - ``original_loss``: ``"smooth_l1"`` (PSMNet/HSMNet, :func:`smdnets.losses.psm_multi_loss`)
      or ``"l1"`` on the final output (the U-Net) for the ``original`` objective.
    - ``has_cost_volume``: whether ``original=True`` returns ``cost_logits`` (needed by ``ce``).
    - ``selects_original``: whether ``forward`` also accepts ``original="disparity"`` or
      ``original="cost_logits"``, computing only that output (the other is None); the
      ``original`` and ``ce`` objectives then ask for the one they read.
    """

    name: str = "backbone"
    modes: tuple[str, ...] = ("binocular",)
    supervision_weights: tuple[float, ...] = (1.0,)
    original_loss: str = "l1"
    has_cost_volume: bool = False
    selects_original: bool = False

    def __init__(
        self,
        *,
        mode: str,
        max_disp: int,
        stride: int,
        in_channels: int | None = None,
        max_disp_multiple: int = 1,
    ) -> None:
        super().__init__()
        check_choice(f"{type(self).__name__} mode", mode, self.modes)
        try:  # accept any integral type (numpy ints from configs), reject floats and bools
            if isinstance(max_disp, bool):
                raise TypeError
            max_disp = operator.index(max_disp)
        except TypeError:
            raise ValueError(
                f"max_disp must be a positive integer (px), got {max_disp!r}"
            ) from None
        if max_disp <= 0:
            raise ValueError(f"max_disp must be a positive integer (px), got {max_disp!r}")
        if max_disp % max_disp_multiple:
            suggestion = max_disp_multiple * max(1, round(max_disp / max_disp_multiple))
            raise ValueError(
                f"{type(self).__name__} needs max_disp to be a multiple of {max_disp_multiple}, "
                f"got {max_disp}; use e.g. {suggestion}"
            )
        self.mode = mode
        self.max_disp = max_disp
        self.stride = stride
        self.in_channels = DEFAULT_IN_CHANNELS[mode] if in_channels is None else int(in_channels)
        if self.in_channels <= 0:
            raise ValueError(f"in_channels must be positive, got {in_channels!r}")
        self.feature_dim = 0  # set by the subclass

    @property
    def num_views(self) -> int:
        """Images per sample: 1 for monocular, 2 otherwise."""
        return 1 if self.mode == "monocular" else 2

    def check_views(self, left: Tensor, right: Tensor | None) -> None:
        """Raise a clear TypeError/ValueError if the views do not fit this backbone's mode.

        Checks types, (B, C, H, W) shapes, that a right view is given exactly when the mode needs
        one, that both views match in shape, dtype and device, finiteness and channel count. Any
        size is accepted (``SMDNet`` pads to the stride; see :meth:`check_inputs`).
        """
        if not isinstance(left, Tensor):
            raise TypeError(f"left must be a torch.Tensor (B, C, H, W), got {type(left).__name__}")
        if left.dim() != 4:
            raise ValueError(f"left must have shape (B, C, H, W), got {tuple(left.shape)}")
        if not left.is_floating_point():
            raise TypeError(f"images must be floating point in [0, 1], got dtype {left.dtype}")
        if self.mode == "monocular":
            if right is not None:
                raise ValueError(
                    "a monocular backbone takes right=None (it sees the left image only)"
                )
        else:
            if right is None:
                what = "the reference pattern" if self.mode == "active" else "the right image"
                raise ValueError(f"a {self.mode} model needs {what} as `right`, got None")
            if not isinstance(right, Tensor):
                raise TypeError(f"right must be a torch.Tensor, got {type(right).__name__}")
            if right.shape != left.shape:
                raise ValueError(
                    f"left and right must have the same shape, got {tuple(left.shape)} and "
                    f"{tuple(right.shape)}"
                )
            if right.dtype != left.dtype or right.device != left.device:
                raise ValueError(
                    f"left and right must share dtype and device, got {left.dtype}/{left.device} "
                    f"and {right.dtype}/{right.device}"
                )
        # a traced graph (torch.export, ONNX) has no data to look at: the exported predictor
        # checks nothing at run time (smdnets.engine.export says so)
        traced = torch.compiler.is_exporting() or torch.compiler.is_compiling()
        for what, img in (("left", left), ("right", right)):
            if not traced and img is not None and not bool(isfinite(img).all()):
                raise ValueError(f"{what} image contains NaN or inf values; clean the input")
        c = left.shape[1]
        if c != self.in_channels:
            raise ValueError(
                f"{type(self).__name__} ({self.mode}) expects {self.in_channels} channel(s) per "
                f"view, got left with {c} (shape {tuple(left.shape)})"
            )

    def check_inputs(self, left: Tensor, right: Tensor | None) -> None:
        """:meth:`check_views`, and sizes that are positive multiples of ``stride``."""
        self.check_views(left, right)
        h, w = left.shape[-2:]
        if h % self.stride or w % self.stride or h == 0 or w == 0:
            raise ValueError(
                f"{type(self).__name__} needs input height and width to be positive multiples of "
                f"its stride {self.stride}, got {h}x{w}; pad the images (SMDNet.predict does)"
            )

    @abc.abstractmethod
    def forward(
        self, left: Tensor, right: Tensor | None = None, *, original: bool = False
    ) -> BackboneOutput:
        """Feature maps for the head (and, with ``original``, the backbone's own outputs)."""
