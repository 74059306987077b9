"""The ``±r`` px epipolar rule behind the residual depth search, drawn on the images.

For a reference pixel at its depth, the source view sees the 3D point at its *projection*;
moving ``r`` px both ways along the epipolar line and intersecting those pixels' rays with the
reference ray bounds the depths the next level searches (docs/design.md section 1, item 6). The
numbers come from :func:`cvptools.geometry.epipolar_geometry`,
:func:`cvptools.geometry.depth_at_source_pixel` and
:func:`cvptools.geometry.residual_search_range`, evaluated for arbitrary (also sub-pixel)
reference pixels through one-pixel crops of the reference camera. The dashed epipolar line is
kornia's (``compute_correspond_epilines`` of the cameras' fundamental matrix, via
:func:`cvptools.geometry.epipolar_lines`). Cameras may be :class:`~cvptools.geometry.Camera` or
kornia ``PinholeCamera`` objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from cvptools.geometry.camera import Camera, CameraLike, as_camera, crop_intrinsics
from cvptools.geometry.epipolar import (
    depth_at_source_pixel,
    epipolar_geometry,
    epipolar_lines,
    residual_search_range,
)
from cvptools.layers.pyramid import downsample_image
from cvptools.viz._common import (
    ArrayLike,
    as_batched_camera,
    as_image,
    as_map,
    level_pixel,
    new_figure,
    to_numpy,
)

__all__ = [
    "EpipolarSearch",
    "epipolar_search",
    "clip_line",
    "plot_epipolar_search",
    "plot_epipolar_search_pyramid",
]


class EpipolarSearch(NamedTuple):
    """The epipolar search of ``N`` reference pixels in one source view (numpy, float64).

    Attributes:
        pixels: ``(N, 2)`` reference pixels ``(u, v)``.
        depth: ``(N,)`` their depths (scene unit).
        projection: ``(N, 2)`` where the 3D points land in the source image.
        direction: ``(N, 2)`` unit epipolar direction at the projection (towards larger depth).
        segment: ``(N, 2, 2)`` the source pixels ``projection -/+ r direction`` (near, far).
        lower: ``(N,)`` depth whose projection is the near end of the segment.
        upper: ``(N,)`` depth of the far end; ``upper - lower`` is the search span.
        valid: ``(N,)`` bool: the point is in front of both cameras and both ends intersect.
        hypotheses: ``(N, M)`` residual hypothesis depths ``d + m (upper - lower) / M``,
            ``m = -M/2 .. M/2 - 1`` (``M = 0`` when not asked for).
        hypothesis_pixels: ``(N, M, 2)`` their projections in the source image.
        line: ``(N, 3)`` the epipolar line ``(a, b, c)``, ``a u + b v + c = 0`` with
            ``a^2 + b^2 = 1``, in the source image (kornia's ``compute_correspond_epilines``).
    """

    pixels: np.ndarray
    depth: np.ndarray
    projection: np.ndarray
    direction: np.ndarray
    segment: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    valid: np.ndarray
    hypotheses: np.ndarray
    hypothesis_pixels: np.ndarray
    line: np.ndarray

    @property
    def span(self) -> np.ndarray:
        """``(N,)`` ``upper - lower``."""
        return self.upper - self.lower


def _pixels_array(pixels) -> np.ndarray:
    p = to_numpy(pixels, "pixels")
    if p.shape == (2,):
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"pixels must be (u, v) or (N, 2), got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("pixels must be finite")
    return p


def _depths_for(depth, pixels: np.ndarray, ref: Camera) -> np.ndarray:
    """Per-pixel depths from a scalar, an ``(N,)`` vector or a ``(H, W)`` map (nearest)."""
    d = to_numpy(depth, "depth")
    n = len(pixels)
    if d.ndim == 0:
        return np.full(n, float(d))
    if d.ndim == 1:
        if d.shape[0] != n:
            raise ValueError(f"depth has {d.shape[0]} values for {n} pixels")
        return d
    m = as_map(d, "depth")
    if m.shape != (ref.height, ref.width):
        raise ValueError(
            f"depth map has shape {m.shape}, expected the reference size "
            f"{(ref.height, ref.width)}"
        )
    iu = np.clip(np.rint(pixels[:, 0]).astype(int), 0, ref.width - 1)
    iv = np.clip(np.rint(pixels[:, 1]).astype(int), 0, ref.height - 1)
    return m[iv, iu]


def epipolar_search(
    pixels: ArrayLike | Sequence[float],
    depth: ArrayLike | float,
    ref: CameraLike,
    src: CameraLike,
    pixel_radius: float = 2.0,
    num_hypotheses: int = 0,
) -> EpipolarSearch:
    """Compute the ``±pixel_radius`` epipolar search of reference pixels in one source view.

    Args:
        pixels: ``(u, v)`` or ``(N, 2)`` reference pixel coordinates (sub-pixel allowed).
        depth: a scalar, ``(N,)`` depths, or the reference depth map ``(H, W)`` (read at
            the nearest pixel), in the scene unit.
        ref: the reference camera (batch shape ``()`` or ``(1,)``; ``Camera`` or kornia
            ``PinholeCamera``).
        src: the source camera (same level as ``ref``).
        pixel_radius: ``r`` in source pixels (2 in the paper).
        num_hypotheses: ``M`` residual hypotheses to place in the range (0 = none).

    Returns:
        :class:`EpipolarSearch` (numpy arrays).
    """
    ref = as_batched_camera(as_camera(ref, "ref"), "ref")
    src = as_batched_camera(as_camera(src, "src"), "src")
    p = _pixels_array(pixels)
    d = _depths_for(depth, p, ref)
    n = len(p)
    dtype = torch.float64
    pt = torch.as_tensor(p, dtype=dtype, device=ref.device)
    # A 1x1 crop whose pixel (0, 0) sits at (u, v) turns any pixel into a whole "image".
    K = crop_intrinsics(ref.intrinsics.to(dtype).expand(n, 3, 3), pt[:, 1], pt[:, 0])
    ref_px = Camera(K, ref.extrinsics.to(dtype).expand(n, 4, 4), 1, 1)
    src_n = Camera(
        src.intrinsics.to(dtype).expand(n, 3, 3), src.extrinsics.to(dtype).expand(n, 4, 4),
        src.height, src.width,
    )
    dt = torch.as_tensor(d, dtype=dtype, device=ref.device).view(n, 1, 1)
    geo = epipolar_geometry(dt, ref_px, src_n)
    r = float(pixel_radius)
    lo, ok_lo = depth_at_source_pixel(geo, -r)
    hi, ok_hi = depth_at_source_pixel(geo, r)
    rng = residual_search_range(dt, ref_px, src_n, pixel_radius=r)
    proj = geo.pixels[:, 0, 0]
    e = geo.direction[:, 0, 0]
    seg = torch.stack([proj - r * e, proj + r * e], 1)
    valid = (geo.valid & ok_lo & ok_hi & rng.valid)[:, 0, 0]
    if num_hypotheses:
        m = torch.arange(-num_hypotheses // 2, num_hypotheses // 2, dtype=dtype)
        span = (rng.upper - rng.lower)[:, 0, 0]
        hyp = dt.view(n, 1) + m[None] * (span / num_hypotheses)[:, None]
        x = hyp[..., None] * geo.ray[:, 0, 0, None, :] + geo.offset[:, None, :]
        hyp_pix = x[..., :2] / x[..., 2:]
    else:
        hyp = torch.zeros(n, 0, dtype=dtype)
        hyp_pix = torch.zeros(n, 0, 2, dtype=dtype)

    line = epipolar_lines(pt[None], ref, src)[0]

    def np_(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().numpy()

    return EpipolarSearch(
        p, d, np_(proj), np_(e), np_(seg), np_(lo[:, 0, 0]), np_(hi[:, 0, 0]),
        np_(valid), np_(hyp), np_(hyp_pix), np_(line),
    )


def clip_line(point: np.ndarray, direction: np.ndarray, height: int, width: int):
    """The part of the line ``point + t direction`` inside the image, or ``None``.

    The image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (pixel centres at integers).

    Returns:
        ``(2, 2)`` end points ``[(u0, v0), (u1, v1)]`` or ``None`` when the line misses.
    """
    t0, t1 = -np.inf, np.inf
    for k, hi in ((0, width - 0.5), (1, height - 0.5)):
        if abs(direction[k]) < 1e-12:
            if not -0.5 <= point[k] <= hi:
                return None
            continue
        a = (-0.5 - point[k]) / direction[k]
        b = (hi - point[k]) / direction[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    if not t1 > t0:
        return None
    return np.stack([point + t0 * direction, point + t1 * direction])


def _colour(i: int):
    # Bright colours that stay visible on photographs (drawn with a black outline).
    return ("#ffd400", "#ff4fa3", "#3ff0ff", "#7dff4f", "#ff8c1a")[i % 5]


def _outline(width: float) -> list:
    from matplotlib import patheffects

    return [patheffects.withStroke(linewidth=width, foreground="black"), patheffects.Normal()]


def plot_epipolar_search(
    ref_image: ArrayLike,
    src_image: ArrayLike,
    pixels: ArrayLike | Sequence[float],
    depth: ArrayLike | float,
    ref: CameraLike,
    src: CameraLike,
    pixel_radius: float = 2.0,
    ax: Sequence[Axes] | None = None,
    num_hypotheses: int = 0,
    zoom: float | None = None,
    unit: str = "mm",
) -> Figure:
    """Draw reference pixels and, in the source image, their epipolar search segments.

    On the reference image: a cross at each pixel. On the source image, per pixel: the
    epipolar line (dashed, kornia's epiline clipped to the image; ``gid="epipolar_line"``),
    the projection of
    the pixel's 3D point (``gid="projection"``), the segment ``projection ± r`` px along the
    line that defines the residual range (``gid="search_segment"``, its two points are the
    near and far end) and, with ``num_hypotheses``, the projections of the residual
    hypotheses (``gid="hypotheses"``). With one pixel the source title states the depth range.

    Args:
        ref_image: ``(3, H, W)`` or ``(H, W, 3)`` reference image in [0, 1].
        src_image: the source image at the size of ``src``.
        pixels: ``(u, v)`` or ``(N, 2)`` reference pixels.
        depth: scalar, ``(N,)`` depths or the ``(H, W)`` reference depth map (scene unit).
        ref: reference camera (batch shape ``()`` or ``(1,)``) at the images' level,
            ``Camera`` or kornia ``PinholeCamera``.
        src: source camera.
        pixel_radius: ``r`` in source pixels.
        ax: two axes ``(reference, source)`` to draw into (a new 1x2 figure when omitted).
        num_hypotheses: also mark ``M`` residual hypotheses (0 = no).
        zoom: half-width in source px of a view centred on the first projection (``None``:
            the whole image).
        unit: scene unit for the title.

    Returns:
        The figure.
    """
    ref_img = as_image(ref_image, "ref_image")
    src_img = as_image(src_image, "src_image")
    ref_b = as_batched_camera(as_camera(ref, "ref"), "ref")
    src_b = as_batched_camera(as_camera(src, "src"), "src")
    for name, img, cam in (("ref_image", ref_img, ref_b), ("src_image", src_img, src_b)):
        if img.shape[:2] != (cam.height, cam.width):
            raise ValueError(
                f"{name} is {img.shape[1]}x{img.shape[0]} but its camera is "
                f"{cam.width}x{cam.height}"
            )
    res = epipolar_search(pixels, depth, ref_b, src_b, pixel_radius, num_hypotheses)
    if ax is None:
        fig, axes = new_figure(1, 2, size=(9.0, 3.8))
        ax_ref, ax_src = axes[0]
    else:
        ax_ref, ax_src = ax
        fig = ax_ref.figure
    ax_ref.imshow(ref_img, interpolation="nearest")
    ax_src.imshow(src_img, interpolation="nearest")
    for i in range(len(res.pixels)):
        c = _colour(i)
        ax_ref.plot(*res.pixels[i], "+", color=c, ms=12, mew=2, gid="reference_pixel")
        la, lb, lc = res.line[i]
        # The line's foot point from the origin and its direction (b, -a).
        line = clip_line(np.array([-la * lc, -lb * lc]), np.array([lb, -la]), src_b.height,
                         src_b.width)
        if line is not None and np.isfinite(line).all():
            ax_src.plot(line[:, 0], line[:, 1], "--", color=c, lw=0.8, gid="epipolar_line",
                        label="epipolar line" if i == 0 else None)
        seg = res.segment[i]
        ax_src.plot(seg[:, 0], seg[:, 1], "-", color=c, lw=4, solid_capstyle="butt",
                    gid="search_segment", zorder=3, path_effects=_outline(6.5),
                    label=f"±{pixel_radius:g} px search" if i == 0 else None)
        ax_src.plot(*res.projection[i], "o", color="white", ms=6, mec="black", mew=1,
                    gid="projection", zorder=6, label="projection" if i == 0 else None)
        if res.hypotheses.shape[1]:
            hp = res.hypothesis_pixels[i]
            ax_src.plot(hp[:, 0], hp[:, 1], "|", ms=8, mew=1.2, color="white",
                        gid="hypotheses", zorder=5, path_effects=_outline(2.5),
                        label="residual hypotheses" if i == 0 else None)
    ax_ref.set_title(f"reference {ref_b.width}x{ref_b.height}")
    if len(res.pixels) == 1 and res.valid[0]:
        ax_src.set_title(
            f"source: depth {res.depth[0]:.1f} {unit}, ±{pixel_radius:g} px -> "
            f"[{res.lower[0]:.1f}, {res.upper[0]:.1f}] {unit}", fontsize=9,
        )
    else:
        ax_src.set_title(f"source {src_b.width}x{src_b.height}")
    for a, cam in ((ax_ref, ref_b), (ax_src, src_b)):
        a.set_xlim(-0.5, cam.width - 0.5)
        a.set_ylim(cam.height - 0.5, -0.5)
        a.set_xlabel("u [px]")
    if zoom is not None and np.isfinite(res.projection[0]).all():
        u, v = res.projection[0]
        ax_src.set_xlim(u - zoom, u + zoom)
        ax_src.set_ylim(v + zoom, v - zoom)
    ax_src.legend(loc="lower right", fontsize=7, framealpha=0.8)
    return fig


def _image_levels(image: np.ndarray, levels: int) -> list[np.ndarray]:
    t = torch.from_numpy(np.moveaxis(image, -1, 0).copy())
    out = [t]
    for _ in range(levels - 1):
        out.append(downsample_image(out[-1]))
    return [np.moveaxis(x.numpy(), 0, -1) for x in out]


def plot_epipolar_search_pyramid(
    ref_image: ArrayLike,
    src_image: ArrayLike,
    pixels: ArrayLike | Sequence[float],
    depth: ArrayLike | float,
    ref: CameraLike,
    src: CameraLike,
    levels: int,
    pixel_radius: float = 2.0,
    num_hypotheses: int = 0,
    zoom: float | None = None,
    unit: str = "mm",
) -> Figure:
    """:func:`plot_epipolar_search` at every pyramid level, coarsest on top.

    The same 3D points (level-0 pixels at their depths) are drawn at every level: images are
    halved by 2x2 averaging and cameras by :meth:`Camera.scale` (half-pixel rule), so a
    level-0 pixel ``c`` sits at ``(c + 0.5) / 2^l - 0.5``. The ``±r`` px segment keeps its
    length in pixels while the pixels grow, so the depth range it spans shrinks by about 2
    per finer level.

    Args:
        ref_image: level-0 reference image ``(3, H, W)`` / ``(H, W, 3)``.
        src_image: level-0 source image.
        pixels: level-0 reference pixels ``(u, v)`` or ``(N, 2)``.
        depth: scalar, ``(N,)`` or the level-0 depth map ``(H, W)``.
        ref: level-0 reference camera (``Camera`` or kornia ``PinholeCamera``; the levels are
            made with :meth:`Camera.scale`, not kornia's ``PinholeCamera.scale``, kornia issue
            4263).
        src: level-0 source camera.
        levels: number of levels ``L + 1`` (``H``, ``W`` divisible by ``2^(levels-1)``).
        pixel_radius: ``r`` in source px at each level.
        num_hypotheses: mark ``M`` residual hypotheses.
        zoom: half-width (level px) of a source view around the first projection.
        unit: scene unit.

    Returns:
        The figure with ``levels`` rows of (reference, source) axes; row ``i`` shows level
        ``levels - 1 - i``.
    """
    ref_b = as_batched_camera(as_camera(ref, "ref"), "ref")
    src_b = as_batched_camera(as_camera(src, "src"), "src")
    p0 = _pixels_array(pixels)
    d0 = _depths_for(depth, p0, ref_b)
    ref_imgs = _image_levels(as_image(ref_image, "ref_image"), levels)
    src_imgs = _image_levels(as_image(src_image, "src_image"), levels)
    fig, axes = new_figure(levels, 2, size=(9.0, 3.4 * levels))
    for row, level in enumerate(range(levels - 1, -1, -1)):
        s = 0.5**level
        ref_l = ref_b.scale(s) if level else ref_b
        src_l = src_b.scale(s) if level else src_b
        plot_epipolar_search(
            ref_imgs[level], src_imgs[level], level_pixel(p0, level), d0, ref_l, src_l,
            pixel_radius, ax=axes[row], num_hypotheses=num_hypotheses, zoom=zoom, unit=unit,
        )
        axes[row, 0].set_title(f"level {level}: reference {ref_l.width}x{ref_l.height}")
    return fig
