"""Epipolar geometry of reference pixels and the paper's residual depth search range.

For a reference pixel ``p`` the ray ``d -> d A p + b`` (see
:func:`cvptools.geometry.warping.relative_projection`) traces the epipolar line in the source
image: it starts at the epipole (``d = 0``) and runs to the vanishing point of the ray
(``d -> inf``). Every source pixel ``q`` on that line back-projects to a ray that meets the
reference ray exactly, at the depth

    d(q) = ((q b_z - b_xy) . e) / ((a_xy - q a_z) . e),    a = A p,

where ``e`` is the line's direction. This closed form is the ray intersection of
docs/design.md section 1, item 6, without iteration.

The two-view quantities kornia has primitives for are composed from kornia:
:func:`fundamental_matrix` (``projection_from_KRt``, ``fundamental_from_projections``) and
:func:`epipolar_lines` (``compute_correspond_epilines``). The per-pixel search range that the
network runs every forward (:func:`epipolar_geometry`, :func:`depth_at_source_pixel`,
:func:`residual_search_range`) keeps its closed form, pinned in
``tests/geometry/test_kornia_interop.py`` to kornia's projection, epipolar lines and DLT
triangulation of the shifted pixels. Every function taking cameras accepts
:class:`~cvptools.geometry.Camera` or kornia ``PinholeCamera`` objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.epipolar import (
    compute_correspond_epilines,
    fundamental_from_projections,
    projection_from_KRt,
)

from cvptools._validation import check_batch, check_same_device, check_shape, check_tensor
from cvptools.geometry.camera import DEPTH_EPS, Camera, CameraLike, as_camera
from cvptools.geometry.warping import _check_pair, project_rays, reference_rays

__all__ = [
    "EpipolarGeometry",
    "epipolar_geometry",
    "epipolar_lines",
    "fundamental_matrix",
    "depth_at_source_pixel",
    "SearchRange",
    "residual_search_range",
    "REDUCTIONS",
]

#: How :func:`residual_search_range` combines the source views.
REDUCTIONS = ("mean", "min", "max")


class EpipolarGeometry(NamedTuple):
    """Where reference pixels at their depth land in a source view.

    Attributes:
        pixels: projections ``(B, H, W, 2)`` as ``(u, v)`` source pixels.
        direction: unit direction ``(B, H, W, 2)`` of the epipolar line at the projection,
            pointing towards increasing reference depth.
        valid: ``(B, H, W)`` bool: the point is in front of both cameras and the line is
            well defined (non-zero baseline, finite depth).
        ray: ``(B, H, W, 3)`` the vector ``a = A p`` (homogeneous source direction of the ray).
        offset: ``(B, 3)`` the vector ``b`` (homogeneous source image of the reference centre).
    """

    pixels: torch.Tensor
    direction: torch.Tensor
    valid: torch.Tensor
    ray: torch.Tensor
    offset: torch.Tensor


def _check_depth(depth: torch.Tensor, ref: Camera, name: str = "depth") -> None:
    # ref first: its size and batch define the expected depth shape.
    if not isinstance(ref, Camera):
        raise ValueError(f"ref must be a cvptools.geometry.Camera, got {type(ref).__name__}")
    if len(ref.batch_shape) != 1:
        raise ValueError(f"ref must have batch shape (B,), got {tuple(ref.batch_shape)}")
    check_shape(depth, name, ("B", ref.height, ref.width))
    check_batch(ref.batch_shape[0], depth.shape[0], name)
    check_same_device((name, depth), ("ref", ref.intrinsics))


def fundamental_matrix(ref: CameraLike, src: CameraLike) -> torch.Tensor:
    """Fundamental matrices ``F`` with ``q^T F p = 0`` for a reference pixel ``p`` and its
    source match ``q`` (homogeneous pixels, integer pixel centres).

    Composed from kornia: ``fundamental_from_projections`` of the two projection matrices
    ``projection_from_KRt(K, R, t)`` (full ``K``, skew included). Not normalised: entries scale
    with the focal lengths and the baseline; a zero baseline gives ``F = 0``.

    Args:
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``).
        src: source cameras ``(B,)``.

    Returns:
        ``(B, 3, 3)`` in the cameras' dtype.
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    _check_pair(ref, src)
    P_ref = projection_from_KRt(ref.intrinsics, ref.rotation, ref.translation.unsqueeze(-1))
    P_src = projection_from_KRt(src.intrinsics, src.rotation, src.translation.unsqueeze(-1))
    return fundamental_from_projections(P_ref, P_src)


def epipolar_lines(pixels: torch.Tensor, ref: CameraLike, src: CameraLike) -> torch.Tensor:
    """Epipolar lines in the source image of reference pixels.

    kornia's ``compute_correspond_epilines`` of :func:`fundamental_matrix`: lines
    ``(a, b, c)`` with ``a u + b v + c = 0`` and ``a^2 + b^2 = 1``, so ``|a u + b v + c|`` is
    the distance in source pixels of ``(u, v)`` to the line. The line holds the projections of
    the reference pixel at every depth, also the part behind either camera.

    Args:
        pixels: reference pixels ``(B, N, 2)`` as ``(u, v)`` (sub-pixel allowed).
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``).
        src: source cameras ``(B,)``.

    Returns:
        ``(B, N, 3)`` lines in the source image.
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    B = _check_pair(ref, src)
    check_tensor(pixels, "pixels")
    check_shape(pixels, "pixels", ("B", "N", 2))
    check_batch(B, pixels.shape[0], "pixels")
    check_same_device(("pixels", pixels), ("ref", ref.intrinsics))
    F = fundamental_matrix(ref, src)
    return compute_correspond_epilines(pixels.to(F.dtype), F)


class _Planes(NamedTuple):
    """:class:`EpipolarGeometry` as separate ``(B, H, W)`` components: projection ``p*``,
    unit direction ``e*``, validity, ray ``a*``; the offset ``b*`` ``(B, 1, 1)``."""

    px: torch.Tensor
    py: torch.Tensor
    ex: torch.Tensor
    ey: torch.Tensor
    valid: torch.Tensor
    ax: torch.Tensor
    ay: torch.Tensor
    az: torch.Tensor
    bx: torch.Tensor
    by: torch.Tensor
    bz: torch.Tensor


def _geometry_planes(depth: torch.Tensor, ref: Camera, src: Camera) -> tuple[_Planes, tuple]:
    """The math of :func:`epipolar_geometry` on separate components (elementwise arithmetic
    on ``(B, H, W, k)`` tensors runs strided; on ``(B, H, W)`` planes it runs contiguous).
    Returns the planes and the ``(rays, offset)`` of :func:`reference_rays`."""
    a, b = reference_rays(ref, src, depth.dtype)  # (B, H, W, 3), (B, 3)
    ax, ay, az = a.movedim(-1, 0).contiguous().unbind(0)
    bx, by, bz = b[:, :, None, None].unbind(1)
    good_depth = torch.isfinite(depth) & (depth > 0)
    # Scalar fill values (here and below): no image-sized constant in an exported graph.
    d = torch.where(good_depth, depth, 1.0)
    pixels, front = project_rays(d.unsqueeze(1), a, b)
    px, py = pixels[:, 0].movedim(-1, 0).contiguous().unbind(0)
    # d/dd of the projection is (a_xy b_z - b_xy a_z) / z^2: its sign is that of the numerator.
    tx, ty = ax * bz - bx * az, ay * bz - by * az
    norm = (tx * tx + ty * ty).sqrt()  # not torch.hypot: the ONNX exporter has none
    # Over every pixel; an explicit dim: the ONNX exporter has no full-tensor amax.
    scale = norm.flatten().amax(0).clamp_min(torch.finfo(depth.dtype).tiny)
    line_ok = norm > 1e-12 * scale
    inv = torch.where(line_ok, norm, 1.0).reciprocal()
    valid = good_depth & front[:, 0] & line_ok
    return _Planes(px, py, tx * inv, ty * inv, valid, ax, ay, az, bx, by, bz), (a, b)


def epipolar_geometry(
    depth: torch.Tensor, ref: CameraLike, src: CameraLike
) -> EpipolarGeometry:
    """Project each reference pixel at its depth into ``src`` and give the epipolar direction.

    The projection is ``K_s (R X + t)`` of the back-projected point (what kornia's
    ``PinholeCamera.unproject`` then ``project`` give, with skew), and ``direction`` is the
    unit tangent of :func:`epipolar_lines` at it, oriented towards larger depth.

    Args:
        depth: reference depth map ``(B, H, W)`` (scene unit); pixels with depth <= 0 or
            non-finite depth are returned invalid.
        ref: reference cameras ``(B,)`` of image size ``(H, W)`` (``Camera`` or kornia
            ``PinholeCamera``).
        src: source cameras ``(B,)``.

    Returns:
        :class:`EpipolarGeometry` with ``pixels`` and ``direction`` ``(B, H, W, 2)``.
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    check_tensor(depth, "depth")
    _check_depth(depth, ref)
    # Closed form on the rays of reference_rays, not kornia's unproject/project + epilines: the
    # residual range runs it per view and level, and the tangent needs no F (pinned to kornia
    # in the tests).
    g, (a, b) = _geometry_planes(depth, ref, src)
    return EpipolarGeometry(
        torch.stack((g.px, g.py), -1), torch.stack((g.ex, g.ey), -1), g.valid, a, b
    )


def _depths_at_shifts(
    g: _Planes, shifts: Sequence[float | torch.Tensor]
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """:func:`depth_at_source_pixel` for each of ``shifts`` on the planes of one geometry.

    With ``q = p + s e`` and ``|e| = 1`` the closed form's numerator is
    ``(p b_z - b_xy) . e + s b_z`` and its denominator ``(a_xy - p a_z) . e - s a_z``: the dot
    products are shared by every shift.
    """
    num0 = (g.px * g.bz - g.bx) * g.ex + (g.py * g.bz - g.by) * g.ey
    den0 = (g.ax - g.px * g.az) * g.ex + (g.ay - g.py * g.az) * g.ey
    tol = torch.finfo(den0.dtype).eps * ((g.ax * g.ax + g.ay * g.ay).sqrt() + 1)
    out = []
    for s in shifts:
        den = den0 - s * g.az
        den_ok = den.abs() > tol
        d = (num0 + s * g.bz) / torch.where(den_ok, den, 1.0)
        z_src = d * g.az + g.bz
        valid = g.valid & den_ok & torch.isfinite(d) & (d > 0) & (z_src > DEPTH_EPS)
        out.append((torch.where(valid, d, float("nan")), valid))
    return out


def depth_at_source_pixel(
    geometry: EpipolarGeometry, shift: float | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth along each reference ray whose projection is ``shift`` px along the epipolar line.

    Args:
        geometry: the output of :func:`epipolar_geometry`.
        shift: signed distance in source pixels from the projection, along ``direction``
            (positive = towards larger depth); a float or a ``(B, H, W)`` tensor.

    Returns:
        ``depth`` ``(B, H, W)`` and ``valid`` ``(B, H, W)``: invalid where the shifted pixel
        is beyond the epipole or the ray's vanishing point (no intersection in front of both
        cameras); invalid depths are set to NaN.
    """
    # The two-ray intersection in closed form instead of kornia's triangulate_points (a
    # per-pixel SVD/eigh): this is the per-forward inner step. Pinned to it in the tests.
    px, py = geometry.pixels.unbind(-1)
    ex, ey = geometry.direction.unbind(-1)
    ax, ay, az = geometry.ray.unbind(-1)
    bx, by, bz = geometry.offset[:, :, None, None].unbind(1)
    g = _Planes(px, py, ex, ey, geometry.valid, ax, ay, az, bx, by, bz)
    return _depths_at_shifts(g, [shift])[0]


class SearchRange(NamedTuple):
    """Per-pixel residual depth search range.

    Attributes:
        lower: ``(B, H, W)`` depth of the near bound.
        upper: ``(B, H, W)`` depth of the far bound.
        valid: ``(B, H, W)`` bool: at least one source view gave a bounded range; elsewhere
            ``lower = upper = depth`` (zero span: the refinement keeps the depth).
    """

    lower: torch.Tensor
    upper: torch.Tensor
    valid: torch.Tensor

    @property
    def span(self) -> torch.Tensor:
        """``upper - lower``: ``(B, H, W)``."""
        return self.upper - self.lower


def _as_views(srcs: CameraLike | Sequence[CameraLike]) -> list[Camera]:
    if isinstance(srcs, PinholeCamera):
        srcs = as_camera(srcs, "srcs")
    if isinstance(srcs, Camera):
        if len(srcs.batch_shape) == 1:
            return [srcs]
        if len(srcs.batch_shape) != 2:
            raise ValueError(f"srcs must have batch shape (B,) or (B, N), got {srcs.batch_shape}")
        return [srcs.view(i) for i in range(srcs.batch_shape[1])]
    views = [as_camera(v, f"srcs[{i}]") for i, v in enumerate(srcs)]
    if not views:
        raise ValueError("srcs must hold at least one source camera")
    return views


def residual_search_range(
    depth: torch.Tensor,
    ref: CameraLike,
    srcs: CameraLike | Sequence[CameraLike],
    pixel_radius: float = 2.0,
    reduction: str = "mean",
) -> SearchRange:
    """The paper's per-pixel depth search range from ``±pixel_radius`` px on the epipolar line.

    For every reference pixel at its current depth and every source view, the depth is
    projected into the source view and moved ``pixel_radius`` px both ways along the epipolar
    line; the two source pixels are back-projected as rays and intersected with the reference
    ray (closed form). The two depths bound the range for that view. Views are combined by
    ``reduction``: ``"mean"`` averages the bounds over the views that bound the pixel,
    ``"min"`` / ``"max"`` take the bounds of the view with the smallest / largest span.

    Args:
        depth: current depth estimate ``(B, H, W)`` (> 0, scene unit).
        ref: reference cameras ``(B,)`` of image size ``(H, W)`` (the depth map's level), a
            ``Camera`` or a kornia ``PinholeCamera``.
        srcs: source cameras, batch shape ``(B, N)`` or a list of ``(B,)`` cameras (``Camera``
            or ``PinholeCamera``), with the intrinsics of the same pyramid level as ``ref``.
            A kornia camera scaled with its own ``PinholeCamera.scale`` has its principal point
            off by ``(s - 1) / 2`` px (kornia issue 4263): scale a :class:`Camera` instead.
        pixel_radius: ``r`` in source pixels (> 0); the paper uses 2.
        reduction: one of ``"mean"``, ``"min"``, ``"max"``.

    Returns:
        :class:`SearchRange` with ``lower`` / ``upper`` ``(B, H, W)``; ``lower <= depth <= upper``.

    Example:
        >>> rng = residual_search_range(depth_up, cams_l.view(0), src_cams_l)
        >>> spacing = rng.span / 8   # M = 8 residual hypotheses, ~0.5 px apart
    """
    ref = as_camera(ref, "ref")
    check_tensor(depth, "depth")
    _check_depth(depth, ref)
    if not (float(pixel_radius) > 0 and torch.isfinite(torch.tensor(float(pixel_radius)))):
        raise ValueError(f"pixel_radius must be finite and > 0, got {pixel_radius}")
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    views = _as_views(srcs)
    if not views:
        raise ValueError("srcs must hold at least one source camera")
    r = float(pixel_radius)
    for i, src in enumerate(views):
        g, _ = _geometry_planes(depth, ref, src)
        (lo_i, ok_lo), (hi_i, ok_hi) = _depths_at_shifts(g, [-r, r])
        del g
        if i == 0:  # (N, B, H, W), each view written in place: no list beside the stack
            lo = lo_i.new_empty((len(views),) + lo_i.shape)
            hi = hi_i.new_empty(lo.shape)
            ok = ok_lo.new_empty(lo.shape)
        lo[i], hi[i] = lo_i, hi_i
        torch.logical_and(ok_lo, ok_hi, out=ok[i])
        del lo_i, hi_i, ok_lo, ok_hi
    any_ok = ok.any(0)
    zero = 0.0
    if reduction == "mean":
        count = ok.sum(0).clamp_min(1).to(depth.dtype)
        invalid = ~ok
        # In place: the bounds of views that do not bound a pixel count 0.
        lower = lo.masked_fill_(invalid, zero).sum(0) / count
        upper = hi.masked_fill_(invalid, zero).sum(0) / count
    else:
        span = hi - lo
        fill = float("inf") if reduction == "min" else float("-inf")
        span = torch.where(ok, span, fill)
        idx = (span.argmin(0) if reduction == "min" else span.argmax(0)).unsqueeze(0)
        lower = torch.where(ok, lo, zero).gather(0, idx)[0]
        upper = torch.where(ok, hi, zero).gather(0, idx)[0]
    lower = torch.where(any_ok, lower, depth)
    upper = torch.where(any_ok, upper, depth)
    return SearchRange(lower, upper, any_ok)
