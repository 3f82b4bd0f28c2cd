"""The paper's figures, one module per figure, with the runs they share and their claims.

- :mod:`smdnets.paper.figures.runs`: the runs, test pairs and GT-grid predictions they share;
- :mod:`smdnets.paper.figures.fig1_point_clouds`: Figs. 1 and 7, point clouds;
- :mod:`smdnets.paper.figures.fig2_toy` (data: :mod:`smdnets.paper.figures.fig2_toy_data`,
  plot: :mod:`smdnets.paper.figures.fig2_toy_plot`): Fig. 2, the 1D toy;
- :mod:`smdnets.paper.figures.fig3_maps`: Fig. 3, the bimodal head's output maps;
- :mod:`smdnets.paper.figures.fig5_resolution`: Fig. 5, ultra resolution and memory;
- :mod:`smdnets.paper.figures.fig6_qualitative`: Fig. 6, Table 4's methods on one test pair;
- :mod:`smdnets.paper.figures.real_scenes`: real scenes on the real-data pages;
- :mod:`smdnets.paper.figures.claims`: the claims of Figs. 1-3, checked by the tables' rule.
"""

__all__ = []
