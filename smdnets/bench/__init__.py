"""The benchmark suite of ``smdnets bench`` (see ``README.md`` in this folder).

:mod:`smdnets.bench.runner` runs the benchmarks listed in its ``BENCHMARKS`` and writes their
tables; each benchmark is one function of :mod:`~smdnets.bench.model`,
:mod:`~smdnets.bench.predict`, :mod:`~smdnets.bench.data` or :mod:`~smdnets.bench.backbones`.
This layer imports the core and the engine, never :mod:`smdnets.paper`.
"""

__all__ = []
