# Table of contents of the companion book (Jupyter Book 1.x, built from the repository root).
# Pages under book/notebooks/ are the notebooks of notebooks/, executed by papermill in the
# chosen profile by `python -m smdnets.paper.book.build` (what `make book` runs).
format: jb-book
root: book/intro
parts:
  - caption: The method
    chapters:
      - file: book/method
      - file: book/datasets
      - file: book/notebooks/fig2_smoothness_bias
      - file: book/notebooks/fig3_method_overview
  - caption: The paper's tables and figures
    chapters:
      - file: book/notebooks/table1_output_representation
      - file: book/notebooks/table2_sampling
      - file: book/notebooks/table3_gt_resolution
      - file: book/notebooks/table4_comparison
      - file: book/notebooks/table5_6_kitti
      - file: book/notebooks/table7_middlebury
      - file: book/notebooks/fig5_ultra_resolution
      - file: book/notebooks/fig1_fig7_point_clouds
      - file: book/notebooks/ablation
  - caption: Status, performance, reference
    chapters:
      - file: book/notebooks/reproduction_status
      - file: book/notebooks/performance
      - file: book/gpu
      - file: book/notes
      - file: book/api
        sections:
          - file: book/api/core_head
          - file: book/api/core_metrics
          - file: book/api/core_output
          - file: book/api/backbones
          - file: book/api/backbone_blocks
          - file: book/api/data
          - file: book/api/datasets
          - file: book/api/engine_training
          - file: book/api/engine_runs
          - file: book/api/engine_predict
          - file: book/api/paper_tables
          - file: book/api/paper_figures
          - file: book/api/paper_stats
          - file: book/api/paper_reference
          - file: book/api/paper_book
          - file: book/api/bench
          - file: book/api/cli
