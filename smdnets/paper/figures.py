"""Former home of the figure helpers, kept so that ``from smdnets.paper import figures`` and
``figures.<name>`` keep working: every name is re-exported from its module.

- :mod:`smdnets.paper.figure_runs`: runs, test pairs and GT-grid predictions (shared).
- :mod:`smdnets.paper.fig3_maps`: Fig. 3, the bimodal head's output maps.
- :mod:`smdnets.paper.fig5_resolution`: Fig. 5, any-scale predictions, zoom levels, peak memory.
- :mod:`smdnets.paper.fig1_point_clouds`: Figs. 1 and 7, point clouds and flying pixels.

New code imports from those modules.
"""

from __future__ import annotations

from smdnets.paper.fig1_point_clouds import (
    CLOUD_PRESETS,
    cloud_comparison,
    nominal_camera,
    plot_point_clouds,
    point_cloud,
)
from smdnets.paper.fig3_maps import FIG3_PRESET, map_statistics, output_maps, plot_fig3
from smdnets.paper.fig5_resolution import (
    FIG5_MEMORY_METHODS,
    FIG5_PRESETS,
    FIG5_SCALES,
    child_memory,
    fig5_memory_path,
    measure_memory,
    memory_peaks,
    multires_predictions,
    original_prediction,
    plot_memory,
    plot_scales,
    plot_zoom_levels,
    write_memory_csv,
    zoom_center,
    zoom_panels,
)
from smdnets.paper.figure_runs import load_runs, method_of, predict_gt, test_pair

__all__ = [
    "CLOUD_PRESETS",
    "FIG3_PRESET",
    "FIG5_MEMORY_METHODS",
    "FIG5_PRESETS",
    "FIG5_SCALES",
    "child_memory",
    "cloud_comparison",
    "fig5_memory_path",
    "load_runs",
    "map_statistics",
    "measure_memory",
    "memory_peaks",
    "method_of",
    "multires_predictions",
    "nominal_camera",
    "original_prediction",
    "output_maps",
    "plot_fig3",
    "plot_memory",
    "plot_point_clouds",
    "plot_scales",
    "plot_zoom_levels",
    "point_cloud",
    "predict_gt",
    "test_pair",
    "write_memory_csv",
    "zoom_center",
    "zoom_panels",
]
