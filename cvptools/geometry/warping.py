"""Plane-sweep homographies and differentiable warping of source features to the reference view.

Both fronto-parallel planes (paper eq. 1) and per-pixel depth hypotheses (paper eq. 3) go
through one code path: a reference pixel ``p`` at depth ``d`` lands in the source view at

    x_s ~ d * A p + b,    A = K_s R_s R_r^-1 K_r^-1,    b = K_s (t_s - R_s R_r^-1 t_r),

which is exactly ``H(d) p`` for the plane ``z_r = d``: ``H(d) = A + b e_3^T K_r^-1 / d``.

Every function taking cameras accepts :class:`~cvptools.geometry.Camera` objects or kornia
``PinholeCamera`` objects (converted once by :func:`~cvptools.geometry.as_camera`). The
plane-sweep homographies are composed from kornia's ``relative_camera_motion`` and
``projection_from_KRt``; the per-forward functions (:func:`relative_projection`,
:func:`ray_map`, :func:`grid_rays`, :func:`reference_rays`, :func:`project_rays`,
:func:`sample_along_rays`) keep their own batched arithmetic, pinned to kornia's projection,
``DepthWarper`` and ``warp_frame_depth`` in ``tests/geometry/test_kornia_interop.py``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import convert_points_to_homogeneous
from kornia.geometry.epipolar import projection_from_KRt, relative_camera_motion

from cvptools._validation import check_batch, check_positive, check_same_device, check_shape
from cvptools.geometry.camera import DEPTH_EPS, Camera, CameraLike, as_camera
from cvptools.geometry.tracing import is_tracing

__all__ = [
    "OUTSIDE_GRID",
    "check_hypotheses",
    "pixel_to_grid",
    "plane_sweep_homographies",
    "project_rays",
    "grid_rays",
    "project_reference_rays",
    "ray_map",
    "reference_rays",
    "relative_projection",
    "sample_along_rays",
    "warp_at_depth_map",
    "warp_to_reference",
]


def _check_pair(ref: Camera, src: Camera) -> int:
    # Callers convert with as_camera first; this guards the private entry points.
    if not isinstance(ref, Camera) or not isinstance(src, Camera):
        raise ValueError("ref and src must be cvptools.geometry.Camera objects")
    if len(ref.batch_shape) != 1:
        raise ValueError(f"ref must have batch shape (B,), got {tuple(ref.batch_shape)}")
    if len(src.batch_shape) != 1:
        raise ValueError(f"src must have batch shape (B,), got {tuple(src.batch_shape)}")
    check_batch(ref.batch_shape[0], src.batch_shape[0], "src")
    check_same_device(("ref", ref.intrinsics), ("src", src.intrinsics))
    return ref.batch_shape[0]


def relative_projection(
    ref: CameraLike, src: CameraLike
) -> tuple[torch.Tensor, torch.Tensor]:
    """The affine map from reference pixels and depth to homogeneous source pixels.

    ``[A | b]`` is kornia's ``projection_from_KRt(K_s, R, t)`` of the relative motion
    ``relative_camera_motion(R_r, t_r, R_s, t_s)``, with ``A``'s block right-multiplied by
    ``K_r^-1``.

    Args:
        ref: reference cameras, batch shape ``(B,)`` (``Camera`` or kornia ``PinholeCamera``).
        src: source cameras, batch shape ``(B,)``.

    Returns:
        ``A`` ``(B, 3, 3)`` and ``b`` ``(B, 3)`` such that a reference pixel ``p = (u, v, 1)``
        at depth ``d`` projects to ``d A p + b`` (homogeneous source pixel, last entry = source
        depth).
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    _check_pair(ref, src)
    # Written out rather than composed from kornia: it runs per view and forward, and the
    # 3x3 products are all it needs (pinned to projection_from_KRt in the tests).
    R_rel = src.rotation @ ref.rotation.transpose(-1, -2)
    t_rel = src.translation - (R_rel @ ref.translation.unsqueeze(-1)).squeeze(-1)
    A = src.intrinsics @ R_rel @ ref.intrinsics_inverse
    b = (src.intrinsics @ t_rel.unsqueeze(-1)).squeeze(-1)
    return A, b


def plane_sweep_homographies(
    ref: CameraLike, src: CameraLike, depths: torch.Tensor
) -> torch.Tensor:
    """Homographies from reference to source pixels for fronto-parallel planes (paper eq. 1).

    The planes are ``z = d`` in the reference camera frame (normal = reference principal axis):
    ``H(d) = K_s (R + t n^T / d) K_r^-1`` with ``[R | t]`` the motion from the reference to the
    source camera and ``n = (0, 0, 1)``. Composed from kornia: the motion is
    ``relative_camera_motion``, ``P = K_s [R | t]`` is ``projection_from_KRt``, and
    ``H(d) = P [K_r^-1; n^T K_r^-1 / d]`` (a reference pixel at depth ``d`` is the homogeneous
    point ``(K_r^-1 p, 1 / d)`` up to scale). The full ``K`` is used, skew included. Apply them
    with ``kornia.geometry.linalg.transform_points`` or
    ``kornia.geometry.transform.warp_perspective`` (``align_corners=True``).

    Args:
        ref: reference cameras, batch shape ``(B,)`` (``Camera`` or kornia ``PinholeCamera``).
        src: source cameras, batch shape ``(B,)``.
        depths: plane depths ``(B, M)``, > 0, in the scene unit.

    Returns:
        ``(B, M, 3, 3)`` homographies mapping homogeneous reference pixels to source pixels.
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    B = _check_pair(ref, src)
    check_shape(depths, "depths", ("B", "M"))
    check_batch(B, depths.shape[0], "depths")
    check_same_device(("ref", ref.intrinsics), ("depths", depths))
    check_positive(depths, "depths")
    R, t = relative_camera_motion(
        ref.rotation, ref.translation.unsqueeze(-1), src.rotation, src.translation.unsqueeze(-1)
    )
    P = projection_from_KRt(src.intrinsics, R, t)  # (B, 3, 4)
    K_inv = ref.intrinsics_inverse
    A = P[..., :3] @ K_inv  # (B, 3, 3)
    outer = P[..., 3:] @ K_inv[:, 2:, :]  # (B, 3, 3): P's last column times n^T K_r^-1
    return A.unsqueeze(1) + outer.unsqueeze(1) / depths.to(A.dtype)[..., None, None]


def check_hypotheses(
    depth_hypotheses: torch.Tensor, batch: int, height: int, width: int, positive: bool = True
) -> torch.Tensor:
    """Check depth hypotheses and broadcast plane depths to per-pixel form.

    Args:
        depth_hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths.
        batch: expected ``B``.
        height: reference image height ``H``.
        width: reference image width ``W``.
        positive: also require every depth > 0 (``ValueError`` otherwise; a value check,
            skipped while a graph exporter records, :func:`~cvptools.geometry.tracing.is_tracing`).

    Returns:
        ``(B, M, H, W)`` hypotheses (planes as a broadcast view, no copy).
    """
    if depth_hypotheses.dim() == 2:
        check_shape(depth_hypotheses, "depth_hypotheses", ("B", "M"))
    else:
        check_shape(depth_hypotheses, "depth_hypotheses", ("B", "M", height, width))
    check_batch(batch, depth_hypotheses.shape[0], "depth_hypotheses")
    if positive and not is_tracing():
        check_positive(depth_hypotheses.detach(), "depth_hypotheses")
    if depth_hypotheses.dim() == 2:
        depth_hypotheses = depth_hypotheses[:, :, None, None].expand(-1, -1, height, width)
    return depth_hypotheses


def pixel_to_grid(
    height: int, width: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """The ``(3, 3)`` map from homogeneous pixels of a ``height x width`` image to
    ``grid_sample``'s normalised coordinates with ``align_corners=True``.

    ``[[2 / (W - 1), 0, -1], [0, 2 / (H - 1), -1], [0, 0, 1]]`` (``W - 1`` clamped to 1e-8 as
    in kornia's ``normalize_pixel_coordinates``, so a 1-px image maps pixel 0 to -1): pixel
    ``(u, v)`` lies in ``[-1, 1]^2`` exactly when it is inside ``[0, W - 1] x [0, H - 1]``.
    """
    sx = 2.0 / max(width - 1, 1e-8)
    sy = 2.0 / max(height - 1, 1e-8)
    return torch.tensor(
        [[sx, 0.0, -1.0], [0.0, sy, -1.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device
    )


def ray_map(
    ref: CameraLike, src: CameraLike, dtype: torch.dtype | None = None,
    normalized: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """What :func:`grid_rays` makes the rays of :func:`reference_rays` from.

    Args:
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``).
        src: source cameras ``(B,)``.
        dtype: dtype of the result (the cameras' by default).
        normalized: map the rays and the offset by :func:`pixel_to_grid` of the source
            image, so a projection divided by its last entry is directly a ``grid_sample``
            coordinate (``align_corners=True``); the last entry stays the source depth.

    Returns:
        ``A`` ``(B, 3, 3)`` of :func:`relative_projection`, its offset ``b`` ``(B, 3)``
        (mapped where ``normalized``) and ``to_grid``: the ``(3, 3)`` map
        :func:`grid_rays` applies to each ray where ``normalized``, else None.
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    A, b = relative_projection(ref, src)
    dtype = A.dtype if dtype is None else dtype
    A, b = A.to(dtype), b.to(dtype)
    if not normalized:
        return A, b, None
    to_grid = pixel_to_grid(src.height, src.width, dtype, A.device)
    return A, b @ to_grid.T, to_grid


def grid_rays(
    A: torch.Tensor, u: torch.Tensor, v: torch.Tensor, to_grid: torch.Tensor | None = None
) -> torch.Tensor:
    """The rays ``A (u, v, 1)`` of a grid of pixels, each then mapped by ``to_grid``.

    One broadcast multiply-add per ray from its own coordinates (a matrix product with an
    inner dimension of 3 over the grid runs far below the memory speed), so a caller may make
    the rays of a block of rows when it needs them instead of holding the whole grid's.

    Args:
        A: ``(B, 3, 3)`` (:func:`ray_map`).
        u: ``(W,)`` the grid's column coordinates (px).
        v: ``(h,)`` its row coordinates (px), e.g. ``Camera.pixel_axes()[1][r0:r1]``.
        to_grid: optional ``(3, 3)`` map of each ray (:func:`ray_map`'s).

    Returns:
        ``(B, h, W, 3)`` in ``A``'s dtype.
    """
    cols = A.transpose(1, 2)[:, None, None]  # (B, 1, 1, 3, 3): cols[..., j, :] = A[:, :, j]
    u, v = u.to(A.dtype), v.to(A.dtype)
    rays = torch.addcmul(
        cols[..., 2, :] + cols[..., 1, :] * v[None, :, None, None],
        cols[..., 0, :], u[None, None, :, None],
    )
    return rays if to_grid is None else rays @ to_grid.T


def reference_rays(
    ref: CameraLike,
    src: CameraLike,
    dtype: torch.dtype | None = None,
    pixels: torch.Tensor | None = None,
    normalized: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per reference pixel ``p`` the ray ``A p`` and the offset ``b`` of
    :func:`relative_projection`: ``p`` at depth ``d`` projects to the homogeneous source
    pixel ``d A p + b``.

    Args:
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``); their image
            size ``(H, W)`` defines the pixel grid.
        src: source cameras ``(B,)``.
        dtype: dtype of the result (the cameras' by default).
        pixels: optional ``(B, P)`` flat reference pixel indices ``v W + u``: rays of those
            pixels only.
        normalized: premultiply by :func:`pixel_to_grid` of the source image, so the
            projection divided by its last entry is directly a ``grid_sample`` coordinate
            (``align_corners=True``); the last entry stays the source depth.

    Returns:
        ``rays`` ``(B, H, W, 3)`` (``(B, P, 3)`` with ``pixels``) and ``offset`` ``(B, 3)``:
        :func:`ray_map` made into :func:`grid_rays` over the whole grid.
    """
    ref = as_camera(ref, "ref")
    # Its own 3x3 map rather than kornia's unproject + project: the network runs it per view
    # and level, and kornia's projection would drop the skew K[0, 1]. Pinned to
    # PinholeCamera.unproject/project and normalize_pixel_coordinates in the tests.
    A, b, to_grid = ray_map(ref, src, dtype, normalized)
    if pixels is None:
        return grid_rays(A, *ref.pixel_axes(), to_grid), b
    grid = convert_points_to_homogeneous(ref.pixel_grid().to(A.dtype))  # (H, W, 3)
    rays = torch.einsum("bij,bpj->bpi", A, grid.reshape(-1, 3)[pixels])
    return (rays if to_grid is None else rays @ to_grid.T), b


def project_rays(
    depth: torch.Tensor, rays: torch.Tensor, offset: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project depths along rays of :func:`reference_rays`.

    Args:
        depth: ``(B, M, *S)`` depths along each ray (``S`` the rays' pixel shape).
        rays: ``(B, *S, 3)``.
        offset: ``(B, 3)``.

    Returns:
        ``xy`` ``(B, M, *S, 2)``: source pixels (or grid coordinates for normalised rays), and
        ``front`` ``(B, M, *S)`` bool, the point lies in front of the source camera
        (depth > :data:`~cvptools.geometry.DEPTH_EPS`). Where ``front`` is False ``xy`` is
        finite garbage (divided by 1 instead of the depth): mask it before use.
    """
    # kornia's project_points / cam2pixel neither flag points behind the camera nor keep the
    # gradient finite there (kornia issues 4555, 4267): the divide is written out.
    lead = (slice(None),) + (None,) * (rays.dim() - 1)
    x = torch.addcmul(offset[lead], depth.unsqueeze(-1), rays.unsqueeze(1))
    z = x[..., 2]
    front = z > DEPTH_EPS
    # Dividing by 1 behind the camera keeps xy and its gradient finite (0 * inf is NaN).
    z_safe = torch.where(front, z, 1.0)  # a scalar: no volume-sized constant when exported
    return x[..., :2] / z_safe.unsqueeze(-1), front


#: ``grid_sample`` coordinate given to invalid samples: all four bilinear taps fall outside
#: any image of width and height >= 2, so zero padding makes such a sample exactly 0.
OUTSIDE_GRID = -4.0


def sample_along_rays(
    src_features: torch.Tensor,
    rays: torch.Tensor,
    offset: torch.Tensor,
    depth: torch.Tensor,
    align_corners: bool = True,
    zero_outside: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples of source features at the projections of depths along normalised rays.

    The one sampling rule of the package (:func:`warp_to_reference`, the cost volume and the
    candidate scoring all call it): grid coordinates from :func:`reference_rays` with
    ``normalized=True``, zero padding.

    Args:
        src_features: ``(B, C, H_s, W_s)``.
        rays: ``(B, h, w, 3)`` normalised rays (:func:`reference_rays`, ``normalized=True``).
        offset: ``(B, 3)`` their offset.
        depth: ``(B, M, h, w)`` depths (scene unit).
        align_corners: ``True`` reads pixel ``x`` at ``x`` (the package convention).
            ``False`` is the released implementation's rule (docs/design.md sec. 4.2): the
            same coordinates sampled with ``align_corners=False``, so pixel ``x`` is read at
            ``x W / (W - 1) - 0.5``.
        zero_outside: invalid samples are exactly 0. ``False`` keeps what the zero-padded
            bilinear read gives for points in front of the camera but outside the image (the
            released code has no validity mask); points behind the camera are 0 either way.

    Returns:
        ``volume`` ``(B, C, M, h, w)`` and ``valid`` ``(B, M, h, w)`` bool: the point is in
        front of the source camera and the position read lies inside
        ``[0, W_s - 1] x [0, H_s - 1]``.
    """
    # Own grid_sample call rather than DepthWarper / warp_frame_depth: those take one depth map
    # per call (no M hypotheses in one batch), one K for both frames (warp_frame_depth, kornia
    # issue 642) and no validity mask. Pinned to both in the tests.
    B, _, Hs, Ws = src_features.shape
    M, h, w = depth.shape[1:]
    grid, front = project_rays(depth, rays, offset)
    if align_corners:
        inside = grid.abs().amax(-1) <= 1
    else:  # read position x W / (W - 1) - 0.5 inside [0, W - 1]  <=>  |g| <= 1 - 1 / W
        limit = grid.new_tensor([1 - 1 / Ws, 1 - 1 / Hs])
        inside = (grid.abs() <= limit).all(-1)
    valid = inside & front
    blank = ~(valid if zero_outside else front)
    if grid.requires_grad:
        grid = grid.masked_fill(blank.unsqueeze(-1), OUTSIDE_GRID)
    else:
        grid = grid.masked_fill_(blank.unsqueeze(-1), OUTSIDE_GRID)
    volume = F.grid_sample(
        src_features, grid.to(src_features.dtype).reshape(B, M * h, w, 2), mode="bilinear",
        padding_mode="zeros", align_corners=align_corners,
    ).view(B, -1, M, h, w)
    if Hs < 2 or Ws < 2:  # a 1-px wide image reads its one column at any coordinate
        volume = volume * (~blank).unsqueeze(1).to(volume.dtype)
    return volume, valid


def project_reference_rays(
    ref: CameraLike, src: CameraLike, depth_hypotheses: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project every reference pixel at every hypothesis depth into the source view.

    Args:
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``); their image
            size ``(H, W)`` defines the pixel grid.
        src: source cameras ``(B,)``.
        depth_hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths (> 0).

    Returns:
        ``pixels`` ``(B, M, H, W, 2)`` source pixel coordinates ``(u, v)`` and
        ``front`` ``(B, M, H, W)`` bool, False where the point is behind the source camera
        (those pixels are set to -1e4, far outside any image).
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    B = _check_pair(ref, src)
    H, W = ref.image_size
    check_same_device(("ref", ref.intrinsics), ("depth_hypotheses", depth_hypotheses))
    d = check_hypotheses(depth_hypotheses, B, H, W)
    rays, b = reference_rays(ref, src, d.dtype)
    pix, front = project_rays(d, rays, b)
    pix = torch.where(front.unsqueeze(-1), pix, torch.full_like(pix, -1e4))
    return pix, front


def warp_to_reference(
    src_features: torch.Tensor,
    ref: CameraLike,
    src: CameraLike,
    depth_hypotheses: torch.Tensor,
    align_corners: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp source features onto the reference pixel grid at each depth hypothesis.

    One code path serves plane sweeps (``(B, M)`` hypotheses, paper eq. 1) and per-pixel
    residual hypotheses (``(B, M, H, W)``, paper eq. 3). Sampling is bilinear with
    ``align_corners=True`` (pixel centres at integers). A sample is valid when its point is in
    front of the source camera and its projection lies inside ``[0, W_s-1] x [0, H_s-1]``;
    invalid samples are exactly zero. Differentiable w.r.t. ``src_features``,
    ``depth_hypotheses`` and the camera tensors.

    At a per-pixel depth map (``M = 1``) this is kornia's ``warp_frame_depth`` with two
    intrinsics instead of one (kornia issue 642), and for planes it is ``DepthWarper`` with
    ``pinhole_dst = src`` and ``pinhole_src = ref``, both up to the validity mask (kornia reads
    the zero padding within 1 px outside the image, here such samples are 0).

    Args:
        src_features: source feature maps ``(B, C, H_s, W_s)`` matching ``src``'s image size.
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``) with image
            size ``(H, W)`` (the output grid).
        src: source cameras ``(B,)`` with image size ``(H_s, W_s)``.
        depth_hypotheses: ``(B, M)`` or ``(B, M, H, W)`` depths (> 0, scene unit).
        align_corners: see :func:`sample_along_rays` (``False``: the released sampling rule).

    Returns:
        ``volume`` ``(B, C, M, H, W)`` and ``valid`` ``(B, M, H, W)`` (bool).

    Example:
        >>> vol, valid = warp_to_reference(feat_src, cams.view(0), cams.view(1), planes)
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    B = _check_pair(ref, src)
    check_shape(src_features, "src_features", ("B", "C", src.height, src.width))
    check_batch(B, src_features.shape[0], "src_features")
    check_same_device(("src_features", src_features), ("ref", ref.intrinsics))
    check_same_device(("ref", ref.intrinsics), ("depth_hypotheses", depth_hypotheses))
    H, W = ref.image_size
    d = check_hypotheses(depth_hypotheses, B, H, W)
    rays, offset = reference_rays(ref, src, d.dtype, normalized=True)
    return sample_along_rays(src_features, rays, offset, d, align_corners=align_corners)


def warp_at_depth_map(
    src_features: torch.Tensor,
    ref: CameraLike,
    src: CameraLike,
    depth: torch.Tensor,
    mask: torch.Tensor | None = None,
    fill: float | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp source features onto the reference pixel grid at one depth per reference pixel.

    :func:`warp_to_reference` at a depth map (``M = 1``) that may have pixels without a
    depth: where ``mask`` is False the depth is replaced by ``fill`` before warping, so the
    warp is defined, and its gradient finite, whatever those pixels hold (0, NaN, a depth
    left out on purpose). Differentiable w.r.t. ``src_features``, ``depth`` inside ``mask``,
    a tensor ``fill`` and the camera tensors.

    Args:
        src_features: ``(B, C, H_s, W_s)`` matching ``src``'s image size.
        ref: reference cameras ``(B,)`` with image size ``(H, W)`` (the output grid).
        src: source cameras ``(B,)`` with image size ``(H_s, W_s)``.
        depth: ``(B, H, W)`` reference depths (scene unit; > 0 wherever ``mask`` is set). Its
            dtype is the dtype of the projection.
        mask: optional ``(B, H, W)`` bool, the pixels whose own depth is warped (default:
            all).
        fill: the depth warped at the other pixels (> 0, scene unit): a float or a tensor
            broadcasting to ``(B, H, W)``, e.g. a scene's mean depth.

    Returns:
        ``warped`` ``(B, C, H, W)`` and ``valid`` ``(B, H, W)`` bool: the sample's point is in
        front of the source camera and projects inside ``[0, W_s-1] x [0, H_s-1]``
        (invalid samples are exactly 0). Outside ``mask`` both describe the ``fill`` depth;
        ``valid & mask`` keeps the pixels' own depths only.

    Raises:
        ValueError: ``depth`` not ``(B, H, W)``, a ``mask`` of another shape or not bool, a
            depth used that is not positive, or the errors of :func:`warp_to_reference`.

    Example:
        >>> warped, valid = warp_at_depth_map(img_src, cams.view(0), cams.view(1), depth,
        ...                                   mask=depth > 0)
    """
    check_shape(depth, "depth", ("B", "H", "W"))
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor, got {getattr(mask, 'dtype', mask)!r}")
        if mask.shape != depth.shape:
            raise ValueError(f"mask must have depth's shape {tuple(depth.shape)}, got "
                             f"{tuple(mask.shape)}")
        depth = torch.where(mask, depth, fill)
    volume, valid = warp_to_reference(src_features, ref, src, depth.unsqueeze(1))
    return volume[:, :, 0], valid[:, 0]
