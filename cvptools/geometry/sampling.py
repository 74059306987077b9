"""The paper's depth-sampling principle and the pyramid plan.

Depth samples whose projections in a source image are closer than ~0.5 px carry no new
information (bilinear sampling cannot tell them apart). So the coarse level gets just enough
fronto-parallel planes for neighbouring planes to project ~0.5 px apart, and each finer level
searches ``±2`` px along the epipolar line with 8 hypotheses (0.5 px apart).

Every function taking cameras accepts :class:`~cvptools.geometry.Camera` or kornia
``PinholeCamera`` objects. kornia's nearest primitive, ``DepthWarper.compute_subpixel_step``,
gives half a pixel of parallax in inverse depth at the image centre only; the functions here
measure the projections of every (strided) pixel, so they stay the package's own and are pinned
to kornia's step for rectified stereo in ``tests/geometry/test_kornia_interop.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from cvptools._validation import (
    check_batch,
    check_positive,
    check_same_device,
    check_shape,
    check_tensor,
)
from cvptools.geometry.camera import Camera, CameraLike, as_camera
from cvptools.geometry.epipolar import _as_views, residual_search_range
from cvptools.geometry.warping import project_reference_rays

__all__ = [
    "depth_interval_for_pixel_shift",
    "epipolar_segment_length",
    "num_depth_planes",
    "plan_pyramid",
    "pyramid_sizes",
]


def _check_range(ref: Camera, depth_min: torch.Tensor, depth_max: torch.Tensor) -> int:
    """Validate a ``(B,)`` depth range for ``(B,)`` reference cameras; returns ``B``."""
    if not isinstance(ref, Camera) or len(ref.batch_shape) != 1:
        shape = tuple(ref.batch_shape) if isinstance(ref, Camera) else type(ref).__name__
        raise ValueError(f"ref must be a Camera with batch shape (B,), got {shape}")
    B = ref.batch_shape[0]
    for name, t in (("depth_min", depth_min), ("depth_max", depth_max)):
        check_tensor(t, name)
        check_shape(t, name, ("B",))
        check_batch(B, t.shape[0], name)
        check_same_device((name, t), ("ref", ref.intrinsics))
        check_positive(t, name)
    if not bool((depth_max > depth_min).all()):
        raise ValueError("depth_max must be greater than depth_min (are they swapped?)")
    return B


def _check_pixels(value: float, name: str) -> None:
    if not (math.isfinite(float(value)) and float(value) > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value}")


def depth_interval_for_pixel_shift(
    depth: torch.Tensor, ref: CameraLike, src: CameraLike, pixels: float = 0.5
) -> torch.Tensor:
    """Depth step that moves a reference pixel's projection by ``pixels`` px in ``src``.

    Defined symmetrically: half the span between the depths whose projections lie
    ``pixels`` px before and after the current projection on the epipolar line. For rectified
    stereo (focal ``f``, baseline ``b``) this is ``(f b / (f b / d - p) - f b / (f b / d + p)) / 2``
    ≈ ``p d^2 / (f b)``.

    Args:
        depth: ``(B, H, W)`` depths (> 0, scene unit).
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``).
        src: one source view ``(B,)``.
        pixels: the image displacement ``p`` (finite, > 0) in source pixels.

    Returns:
        ``(B, H, W)`` depth interval in the scene unit; NaN where undefined (no baseline,
        point behind a camera, or the shift passes the epipole/vanishing point).
    """
    _check_pixels(pixels, "pixels")
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    rng = residual_search_range(depth, ref, src, pixel_radius=pixels, reduction="mean")
    return torch.where(rng.valid, rng.span / 2, torch.full_like(depth, float("nan")))


def epipolar_segment_length(
    ref: CameraLike,
    src: CameraLike,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    stride: int = 4,
) -> torch.Tensor:
    """Mean length in source pixels of the epipolar segments of ``[depth_min, depth_max]``.

    Each reference pixel on a grid with the given ``stride`` is projected at ``depth_min`` and
    ``depth_max``; pixels whose middle-depth projection falls outside the source image are
    ignored (they have no cost anyway), unless no pixel is inside.

    Args:
        ref: reference cameras ``(B,)`` (``Camera`` or kornia ``PinholeCamera``).
        src: source cameras ``(B,)``.
        depth_min: ``(B,)`` near depth (> 0, scene unit).
        depth_max: ``(B,)`` far depth (> depth_min).
        stride: pixel subsampling of the reference grid (>= 1).

    Returns:
        ``(B,)`` mean segment length in source pixels.

    Raises:
        ValueError: on a bad range (shape, batch, device, non-finite, non-positive, swapped),
            ``ref`` not ``(B,)`` cameras, or ``stride < 1``.
    """
    ref, src = as_camera(ref, "ref"), as_camera(src, "src")
    _check_range(ref, depth_min, depth_max)
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    planes = torch.stack([depth_min, (depth_min + depth_max) / 2, depth_max], 1)
    pix, front = project_reference_rays(ref, src, planes)
    pix, front = pix[:, :, ::stride, ::stride], front[:, :, ::stride, ::stride]
    length = (pix[:, 2] - pix[:, 0]).norm(dim=-1)  # (B, h, w)
    mid = pix[:, 1]
    inside = (
        (mid[..., 0] >= 0) & (mid[..., 0] <= src.width - 1)
        & (mid[..., 1] >= 0) & (mid[..., 1] <= src.height - 1)
    )
    ok = front.all(1)
    use = ok & inside
    use = torch.where(use.flatten(1).any(1)[:, None, None], use, ok)
    total = torch.where(use, length, torch.zeros_like(length)).flatten(1).sum(1)
    return total / use.flatten(1).sum(1).clamp_min(1)


def num_depth_planes(
    ref: CameraLike,
    srcs: CameraLike | Sequence[CameraLike],
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    pixel_interval: float = 0.5,
    reduction: str = "mean",
) -> torch.Tensor:
    """Number of fronto-parallel planes so neighbouring planes project ``pixel_interval`` apart.

    The mean epipolar segment length of ``[depth_min, depth_max]`` (over reference pixels,
    then reduced over source views) divided by ``pixel_interval``, rounded up.

    Args:
        ref: reference cameras ``(B,)`` at the level's resolution (``Camera`` or kornia
            ``PinholeCamera``).
        srcs: source cameras ``(B, N)`` or a list of ``(B,)`` cameras, same level.
        depth_min: ``(B,)`` near depth (> 0).
        depth_max: ``(B,)`` far depth (> depth_min).
        pixel_interval: target displacement between neighbouring planes, source px
            (finite, > 0).
        reduction: ``"mean"``, ``"min"`` or ``"max"`` over the source views.

    Returns:
        ``(B,)`` int64 plane counts (>= 1).

    Raises:
        ValueError: on a bad depth range (see :func:`epipolar_segment_length`), a non-finite
            or non-positive ``pixel_interval`` or an unknown ``reduction``.

    Example:
        >>> num_depth_planes(cams.view(0), src_cams, dmin, dmax)   # (B,) plane counts
    """
    ref = as_camera(ref, "ref")
    _check_range(ref, depth_min, depth_max)
    _check_pixels(pixel_interval, "pixel_interval")
    if reduction not in ("mean", "min", "max"):
        raise ValueError(f"reduction must be 'mean', 'min' or 'max', got {reduction!r}")
    lengths = torch.stack(
        [epipolar_segment_length(ref, s, depth_min, depth_max) for s in _as_views(srcs)]
    )
    length = {"mean": lengths.mean(0), "min": lengths.amin(0), "max": lengths.amax(0)}[reduction]
    return torch.ceil(length / pixel_interval).clamp_min(1).long()


def plan_pyramid(height: int, width: int, coarsest: tuple[int, int] = (80, 64)) -> int:
    """Number of pyramid levels (input level included) so the coarsest is near ``coarsest``.

    The count ``n`` minimises ``|log(W / 2^(n-1) / cw)| + |log(H / 2^(n-1) / ch)|``, which
    reproduces the paper's choices: 160x128 -> 2, 640x480 -> 4, 800x576 -> 4, 1600x1184 -> 5.

    Args:
        height: input image height ``H`` (px).
        width: input image width ``W`` (px).
        coarsest: target coarsest size as ``(width, height)`` (px), the paper's 80x64.

    Returns:
        The number of levels ``L + 1`` (>= 1).
    """
    for name, v in (("height", height), ("width", width)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    cw, ch = coarsest
    if cw <= 0 or ch <= 0:
        raise ValueError(f"coarsest must be positive (width, height), got {coarsest}")
    best, best_err = 1, math.inf
    for n in range(1, 12):
        s = 2 ** (n - 1)
        if width / s < 2 or height / s < 2:
            break
        err = abs(math.log(width / s / cw)) + abs(math.log(height / s / ch))
        if err < best_err - 1e-12:
            best, best_err = n, err
    return best


def pyramid_sizes(height: int, width: int, levels: int) -> list[tuple[int, int]]:
    """Image sizes ``(H_l, W_l)`` for levels ``l = 0 .. levels-1`` (halving, exact).

    Raises:
        ValueError: when ``H`` or ``W`` is not divisible by ``2^(levels-1)``.
    """
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    f = 2 ** (levels - 1)
    if height % f or width % f:
        raise ValueError(
            f"image size {width}x{height} is not divisible by 2^(levels-1) = {f} "
            f"for {levels} levels"
        )
    return [(height >> l, width >> l) for l in range(levels)]
