"""The paper's tables: which runs make which row, the reproduced tables and their claims.

- :mod:`smdnets.paper.tables.synthetic`: Tables 1-4 on synthetic data (and the
  :class:`~smdnets.paper.tables.synthetic.Row` every table is made of);
- :mod:`smdnets.paper.tables.synthetic_page`: what a page of Tables 1-4 shows beside them;
- :mod:`smdnets.paper.tables.seeds`: the training seeds of a build or a notebook;
- :mod:`smdnets.paper.tables.real`: Tables 5-7 on real data (KITTI 2015, Middlebury v3);
- :mod:`smdnets.paper.tables.real_data`: the real data of Tables 5-7;
- :mod:`smdnets.paper.tables.kitti_submission`: Table 6, the KITTI submission folder;
- :mod:`smdnets.paper.tables.ablation`: one SMD-head ablation variant beside its closest row;
- :mod:`smdnets.paper.tables.reported`: the paper's own numbers beside the reproduced ones;
- :mod:`smdnets.paper.tables.claims`: the claims of the tables checked one by one.
"""

__all__ = []
