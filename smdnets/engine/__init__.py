"""The engine: configs and presets, builders, training, evaluation, checkpoints, the run store.

Imports the core (``smdnets.mixture``, ``head``, ``query``, ``sampling``, ``losses``,
``metrics``, ``backbones``, ``data``, ...) and nothing above it. :mod:`smdnets.engine.experiments`
is the run store: ``run(preset, profile=...)`` trains once and caches.
"""

__all__ = []
