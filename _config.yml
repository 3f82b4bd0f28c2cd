# Jupyter Book 1.x configuration (the book is built from the repository root:
#   jupyter-book build . --toc book/_toc.yml -W -n --keep-going )
title: "SMD-Nets companion"
author: "The SMD-Nets companion authors"
copyright: "2026"
only_build_toc_files: true
exclude_patterns:
  - _build
  - .venv
  - venv
  - "**/.ipynb_checkpoints"
  - .pytest_cache
  - .ruff_cache
  - runs
  - data
  - notebooks
  - tests
  - README.md
execute:
  # Notebooks are executed by papermill (smdnets.paper.book.build) before the build; the book renders
  # those executed copies as they are and never re-executes or caches them itself.
  execute_notebooks: "off"
parse:
  myst_enable_extensions:
    - dollarmath
    - amsmath
    - colon_fence
    - deflist
html:
  use_repository_button: false
  use_issues_button: false
sphinx:
  extra_extensions:
    # MathJax 3 served from _static (the extension copies its bundled files into the HTML), so
    # the built book typesets formulas without a network; the default is a CDN.
    - sphinx-mathjax-offline
    - sphinx.ext.autodoc
    - sphinx.ext.napoleon
    - sphinx.ext.viewcode
    # the landing page's verdict table, written at build time from the status page's checks
    - smdnets.paper.book.landing
  config:
    html_context:
      # the theme's mode when the reader has chosen none: without it pydata-sphinx-theme logs
      # "Got invalid theme mode" on the console of every first visit
      default_mode: auto
    # tables scroll inside their own box, never the page (book/_static/custom.css)
    html_static_path: ["book/_static"]
    html_css_files: ["custom.css"]
    mathjax_path: mathjax/tex-chtml.js
    autodoc_typehints: none
    autodoc_member_order: bysource
    napoleon_google_docstring: true
    napoleon_numpy_docstring: false
    nitpick_ignore_regex:
      - ["py:class", ".*"]
      - ["py:(func|meth|mod|attr)", "(os|torch|numpy|np|cv2|pandas|pd)\\..*"]
      - ["py:obj", ".*"]
      - ["py:exc", ".*"]
      - ["py:data", ".*"]
    suppress_warnings:
      - "mystnb.unknown_mime_type"
