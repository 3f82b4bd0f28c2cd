"""The training seeds of a build or a notebook: given, from the environment, or the profile's."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["DEFAULT_SEEDS", "default_seeds", "parse_seeds", "resolve_seeds"]


#: Training seeds per profile, fixed before looking at results: the cpu profile trains every
#: row with 3 seeds so that each verdict has a seed interval (``make book SEEDS=0,1,2,3,4,5``
#: or ``$SMDNETS_SEEDS`` runs more); tiny (CI) and paper (GPU budget) train one.
DEFAULT_SEEDS = {"tiny": (0,), "cpu": (0, 1, 2), "paper": (0,)}


def parse_seeds(text: str, *, source: str) -> tuple[int, ...]:
    """Seeds from comma-separated integers (``"0,1,2"``); ValueError naming ``source`` (e.g.
    ``--seeds`` or ``SMDNETS_SEEDS``) when the text is not such a list or is empty."""
    try:
        seeds = tuple(int(s) for s in text.replace(" ", "").split(",") if s)
    except ValueError:
        raise ValueError(
            f"{source} must be comma-separated integers, e.g. 0,1,2; got {text!r}"
        ) from None
    if not seeds:
        raise ValueError(f"{source} is empty: give seeds like 0,1,2")
    return seeds


def default_seeds(profile: str) -> tuple[int, ...]:
    """The seeds a profile's book reads: ``$SMDNETS_SEEDS`` (e.g. ``0,1,2,3,4,5``, what ``make
    book SEEDS=...`` sets), else the seeds of the profile's frozen plan whose shards are all
    committed (:func:`smdnets.paper.reference.committed.complete_seeds`; the cpu reference), else
    :data:`DEFAULT_SEEDS` (fixed before looking at results)."""
    env = os.environ.get("SMDNETS_SEEDS", "").strip()
    if env:
        return parse_seeds(env, source="SMDNETS_SEEDS (unset it for the profile's seeds)")
    from smdnets.paper.reference.committed import complete_seeds

    return complete_seeds(profile) or DEFAULT_SEEDS[profile]


def resolve_seeds(seeds, profile: str) -> tuple[int, ...]:
    """The training seeds of a notebook: ``seeds`` (an int or a list), else the profile's."""
    if seeds is None:
        return default_seeds(profile)
    if isinstance(seeds, int | np.integer):
        return (int(seeds),)
    out = tuple(int(s) for s in seeds)
    if not out:
        raise ValueError("seeds is empty: give at least one training seed, or None")
    return out
