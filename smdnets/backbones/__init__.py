"""Backbones for the SMD head: a registry of 2D and 3D stereo networks.

``create_backbone(name, **kw)`` builds one (``max_disp``, ``width="full"|"tiny"``,
``mode="binocular"|"monocular"|"active"``); ``list_backbones()`` lists the names. Each backbone is
called as ``backbone(left, right=None, *, original=False) -> BackboneOutput`` (see
:mod:`smdnets.backbones.base` for the contract).
"""

# Importing a backbone module registers it (each imports the registry from .base itself).
from . import hsm, hsm_official, psm, unet  # noqa: F401
from .base import (
    MODES,
    WIDTHS,
    Backbone,
    BackboneOutput,
    count_parameters,
    create_backbone,
    get_backbone_class,
    list_backbones,
    register_backbone,
)

__all__ = [
    "MODES",
    "WIDTHS",
    "Backbone",
    "BackboneOutput",
    "count_parameters",
    "create_backbone",
    "get_backbone_class",
    "list_backbones",
    "register_backbone",
]
