"""The paper companion, one sub-package per concept:

- :mod:`smdnets.paper.stats`: the statistical rules fixed before any result (the verdict of a
  check, the sample sizes, the convergence criterion);
- :mod:`smdnets.paper.reference`: the committed reference results (the frozen plan, its shards,
  their training and scheduling, the result files, later builds compared, build cost);
- :mod:`smdnets.paper.tables`: the paper's Tables 1-7 and the ablation (their rows, data, the
  paper's numbers and the claims checked on them);
- :mod:`smdnets.paper.figures`: the paper's Figs. 1-7 (their runs, maps, toy and claims);
- :mod:`smdnets.paper.book`: the book's pages and build (status data and status page, page
  blocks, the landing page, notebook parameters, the source repository).

Two names of the reproduction plan stay as they were before the grouping:
``python -m smdnets.paper.rebuilds`` and ``smdnets.paper.sizing`` (the same code as
:mod:`smdnets.paper.reference.rebuilds` and :mod:`smdnets.paper.stats.sizing`).

Imports the engine and the core. Nothing in the package imports it but the CLI; notebooks and
tests do.
"""

__all__ = []
