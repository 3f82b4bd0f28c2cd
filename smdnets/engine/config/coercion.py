"""Config (de)serialization: plain dicts and command-line strings to checked configs.

:func:`~smdnets.engine.config.from_dict` reads the JSON of
:func:`~smdnets.engine.config.to_dict` (a run's ``config.json``) back, migrating the keys of
older stores; :func:`~smdnets.engine.config.override` replaces dotted keys
(``{"sampling.rho": 20}``) and :func:`~smdnets.engine.config.parse_set` reads them from
``--set key=value``. Values are coerced to each field's annotated type, so JSON lists become
tuples and the strings of a command line become numbers, booleans or ``None``; an unknown key
raises a ValueError listing the valid keys, closest matches first.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from typing import Any

from smdnets.engine.config.hashing import to_dict
from smdnets.engine.config.schema import SECTIONS, ExperimentConfig

__all__ = ["from_dict", "override", "parse_set"]

#: Command-line spellings of a boolean (lower case).
_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _unknown(key: str, valid: list[str], where: str) -> ValueError:
    close = difflib.get_close_matches(key, valid, n=3, cutoff=0.5)
    rest = [v for v in valid if v not in close]
    hint = f" (did you mean {', '.join(map(repr, close))}?)" if close else ""
    return ValueError(f"unknown {where} key {key!r}{hint}; valid keys are {close + rest}")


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
    valid = ["preset", "profile", *SECTIONS]
    for key in data:
        if key not in valid:
            raise _unknown(key, valid, "top-level config")
    data = _migrate_legacy(data)
    sections = {k: _build_section(cls, data.get(k, {}), k) for k, cls in SECTIONS.items()}
    return ExperimentConfig(
        preset=data.get("preset"), profile=data.get("profile", "cpu"), **sections
    )


def override(config: ExperimentConfig, changes: dict[str, Any]) -> ExperimentConfig:
    """A copy of ``config`` with dotted keys replaced, e.g. ``{"sampling.rho": 20}``.

    Values are coerced to the field's type (so strings from the command line work).
    """
    data = to_dict(config)
    valid = ["preset", "profile"]
    valid += [f"{n}.{f.name}" for n, cls in SECTIONS.items() for f in dataclasses.fields(cls)]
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
