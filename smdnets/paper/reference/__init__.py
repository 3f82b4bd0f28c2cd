"""The committed reference results: the frozen plan, its shards and every later build compared.

- :mod:`smdnets.paper.reference.committed`: the committed plan and shards as the book reads them;
- :mod:`smdnets.paper.reference.acceptance`: which shards may join the plan, and their writer;
- :mod:`smdnets.paper.reference.shard_format`: a shard's file format and checks;
- :mod:`smdnets.paper.reference.shards`: what one training of the plan leaves (a shard);
- :mod:`smdnets.paper.reference.freeze`: freezing the plan before any of its shards trains;
- :mod:`smdnets.paper.reference.reproduce`: ``smdnets reproduce``, training the missing shards;
- :mod:`smdnets.paper.reference.spot_check`: a committed shard retrained and compared, or certified;
- :mod:`smdnets.paper.reference.plan_page`: the plan as the status page states it;
- :mod:`smdnets.paper.reference.report`: a build's verdicts as one markdown report;
- :mod:`smdnets.paper.reference.cluster`: the same shards as a Dask task graph;
- :mod:`smdnets.paper.reference.schedule`: the book build's training schedule (prefetch);
- :mod:`smdnets.paper.reference.result_files`: ``rows.csv``, ``checks.csv``,
  ``provenance.json`` of a build, and a build compared with the committed ones;
- :mod:`smdnets.paper.reference.rebuilds`: second builds compared with the reference;
- :mod:`smdnets.paper.reference.build_cost`: what a build cost, and with more workers;
- :mod:`smdnets.paper.reference.recipe_search`: the search for the ``cpu`` training recipe.
"""

__all__ = []
