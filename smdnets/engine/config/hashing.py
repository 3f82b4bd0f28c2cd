"""Run keys: the canonical dict of a config and its short hash.

:func:`~smdnets.engine.config.to_dict` is the plain-JSON form of a config (a run's
``config.json``) and :func:`~smdnets.engine.config.config_hash` the sha256 of its canonical
JSON, the key in a run's name (``<preset>-<profile>-<hash>``). ``scope="train"`` hashes only
what decides the trained weights, so runs that differ in evaluation alone share one training.
A run key must not change for a config that trains the same: keys added later are hashed only
away from their neutral value (``HASH_NEUTRAL_DEFAULTS``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

from smdnets.engine.config.schema import SECTIONS, ExperimentConfig

__all__ = ["HASH_NEUTRAL_DEFAULTS", "NON_RESULT_KEYS", "config_hash", "to_dict"]


def to_dict(config: ExperimentConfig) -> dict[str, Any]:
    """Nested plain-JSON dict of ``config`` (tuples become lists)."""
    out: dict[str, Any] = {"preset": config.preset, "profile": config.profile}
    for name in SECTIONS:
        section = getattr(config, name)
        out[name] = {
            f.name: list(v) if isinstance(v := getattr(section, f.name), tuple) else v
            for f in dataclasses.fields(section)
        }
    return out


#: Fields that do not change what a run computes (excluded from ``config_hash(scope="train")``).
NON_RESULT_KEYS = (
    "optim.num_workers",
    "optim.log_every",
    "optim.ckpt_every",
    "data.root",
    "optim.tensorboard",
)

#: Keys added after runs were stored, with the value that reproduces the older behaviour: at
#: that value they are left out of :func:`~smdnets.engine.config.config_hash`, so the existing
#: run keys stay valid.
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
