"""The companion book: its build, its pages and what they show.

- :mod:`smdnets.paper.book.build`: execute the notebooks, then build the HTML (``make book``);
- :mod:`smdnets.paper.book.status_data`: the paper's claims and their reproduction status (the
  numbers of the status page);
- :mod:`smdnets.paper.book.status_page`: the status page as a reader sees it (forest plot,
  one line per claim);
- :mod:`smdnets.paper.book.page_blocks`: what every page shows first (verdicts, seeds, narrow
  tables);
- :mod:`smdnets.paper.book.landing`: the landing page's verdict table (a Sphinx extension);
- :mod:`smdnets.paper.book.notebook_params`: strict papermill parameters;
- :mod:`smdnets.paper.book.repository`: the source checkout the book build needs.
"""

__all__ = []
