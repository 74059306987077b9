"""Differentiable multi-view geometry on kornia: cameras, warping, epipolar search ranges.

Every function taking cameras accepts a :class:`Camera` or a kornia ``PinholeCamera``
(:func:`as_camera`; :meth:`Camera.from_kornia` / :meth:`Camera.to_kornia` convert exactly).

Example:
    >>> from cvptools.geometry import Camera, warp_to_reference, residual_search_range
"""

from cvptools.geometry.camera import (
    DEPTH_EPS,
    Camera,
    CameraLike,
    as_camera,
    crop_intrinsics,
    look_at,
    scale_intrinsics,
)
from cvptools.geometry.epipolar import (
    EpipolarGeometry,
    SearchRange,
    depth_at_source_pixel,
    epipolar_geometry,
    epipolar_lines,
    fundamental_matrix,
    residual_search_range,
)
from cvptools.geometry.sampling import (
    depth_interval_for_pixel_shift,
    epipolar_segment_length,
    num_depth_planes,
    plan_pyramid,
    pyramid_sizes,
)
from cvptools.geometry.warping import (
    OUTSIDE_GRID,
    check_hypotheses,
    grid_rays,
    pixel_to_grid,
    plane_sweep_homographies,
    project_rays,
    project_reference_rays,
    ray_map,
    reference_rays,
    relative_projection,
    sample_along_rays,
    warp_at_depth_map,
    warp_to_reference,
)

__all__ = [
    "DEPTH_EPS",
    "OUTSIDE_GRID",
    "check_hypotheses",
    "pixel_to_grid",
    "grid_rays",
    "project_rays",
    "ray_map",
    "reference_rays",
    "sample_along_rays",
    "Camera",
    "CameraLike",
    "as_camera",
    "look_at",
    "EpipolarGeometry",
    "SearchRange",
    "crop_intrinsics",
    "depth_at_source_pixel",
    "depth_interval_for_pixel_shift",
    "fundamental_matrix",
    "epipolar_geometry",
    "epipolar_lines",
    "epipolar_segment_length",
    "num_depth_planes",
    "plan_pyramid",
    "plane_sweep_homographies",
    "project_reference_rays",
    "pyramid_sizes",
    "relative_projection",
    "residual_search_range",
    "scale_intrinsics",
    "warp_at_depth_map",
    "warp_to_reference",
]
