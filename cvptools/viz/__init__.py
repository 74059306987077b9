"""Figures and renderings of depth maps, epipolar search ranges and depth sampling.

Every plotting function returns a :class:`matplotlib.figure.Figure` or
:class:`matplotlib.axes.Axes` built without pyplot (Agg-safe, nothing shown, nothing kept in
pyplot's figure list): save with ``fig.savefig(path)``; in Jupyter evaluating the figure
displays it. Point clouds render off-screen with pyvista (EGL) and fall back to matplotlib.

Example:
    >>> from cvptools.viz import plot_depth, plot_epipolar_search
    >>> plot_depth(depth, unit="mm").figure.savefig("depth.png")
"""

from cvptools.viz.epipolar import (
    EpipolarSearch,
    clip_line,
    epipolar_search,
    plot_epipolar_search,
    plot_epipolar_search_pyramid,
)
from cvptools.viz.maps import (
    plot_confidence,
    plot_depth,
    plot_depth_summary,
    plot_error,
    valid_depth,
)
from cvptools.viz.pointcloud import (
    camera_frustums,
    frustum_segments,
    pyvista_available,
    render_point_cloud,
    render_point_cloud_png,
)
from cvptools.viz.sampling import (
    plot_depth_hypotheses,
    plot_sampling_vs_resolution,
    plot_search_range_map,
    ray_displacement,
    sampling_table,
    search_range_pyramid,
)

__all__ = [
    "EpipolarSearch",
    "camera_frustums",
    "clip_line",
    "epipolar_search",
    "frustum_segments",
    "plot_confidence",
    "plot_depth",
    "plot_depth_hypotheses",
    "plot_depth_summary",
    "plot_epipolar_search",
    "plot_epipolar_search_pyramid",
    "plot_error",
    "plot_sampling_vs_resolution",
    "plot_search_range_map",
    "pyvista_available",
    "ray_displacement",
    "render_point_cloud",
    "render_point_cloud_png",
    "sampling_table",
    "search_range_pyramid",
    "valid_depth",
]
