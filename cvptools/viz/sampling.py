"""How depth is sampled: search-range maps, hypotheses along a ray, planes versus resolution."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from matplotlib.figure import Figure

from cvptools.geometry.camera import Camera, crop_intrinsics
from cvptools.geometry.epipolar import SearchRange, residual_search_range
from cvptools.geometry.sampling import num_depth_planes
from cvptools.geometry.warping import project_reference_rays
from cvptools.losses import depth_pyramid
from cvptools.models.cvp import CVPOutput
from cvptools.viz._common import (
    ArrayLike,
    as_batched_camera,
    as_camera_list,
    as_map,
    colorbar,
    new_figure,
    to_numpy,
)

__all__ = [
    "search_range_pyramid",
    "plot_search_range_map",
    "plot_depth_hypotheses",
    "ray_displacement",
    "sampling_table",
    "plot_sampling_vs_resolution",
]


def _stack_srcs(srcs: list[Camera]) -> Camera:
    return Camera.stack(srcs, dim=1)  # (1, N)


def search_range_pyramid(
    depth: ArrayLike,
    ref: Camera,
    srcs: Camera | Sequence[Camera],
    levels: int = 1,
    pixel_radius: float = 2.0,
    reduction: str = "mean",
    mask: ArrayLike | None = None,
) -> list[tuple[torch.Tensor, SearchRange]]:
    """The residual search range of every pixel at every level, from one level-0 depth map.

    Level ``l`` uses the ground-truth-style depth pyramid (:func:`cvptools.losses.depth_pyramid`:
    2x2 means, blocks across depth edges invalid) and the cameras scaled by ``0.5^l``.

    Args:
        depth: ``(H, W)`` level-0 reference depth (scene unit; 0 = invalid).
        ref: level-0 reference camera (batch shape ``()`` or ``(1,)``).
        srcs: level-0 source cameras: one, a list, or batch shape ``(N,)`` / ``(1, N)``.
        levels: number of levels.
        pixel_radius: ``r`` in source px.
        reduction: ``"mean"``, ``"min"`` or ``"max"`` over source views.
        mask: optional ``(H, W)`` valid pixels.

    Returns:
        Per level (finest first) ``(depth_l (H_l, W_l), SearchRange with (1, H_l, W_l)
        fields)``; ``valid`` also requires a valid depth.
    """
    ref_b = as_batched_camera(ref, "ref")
    src_list = as_camera_list(srcs, "srcs")
    d = torch.as_tensor(as_map(depth, "depth"), dtype=ref_b.dtype, device=ref_b.device)
    if tuple(d.shape) != (ref_b.height, ref_b.width):
        raise ValueError(f"depth has shape {tuple(d.shape)}, expected {ref_b.image_size}")
    m = None
    if mask is not None:
        m = torch.as_tensor(as_map(mask, "mask") > 0.5, device=d.device)[None]
    pyr = depth_pyramid(d[None], m, levels)
    out = []
    for level, (d_l, ok_l) in enumerate(pyr):
        s = 0.5**level
        ref_l = ref_b.scale(s) if level else ref_b
        srcs_l = _stack_srcs([c.scale(s) if level else c for c in src_list])
        safe = torch.where(ok_l, d_l, torch.ones_like(d_l))
        rng = residual_search_range(safe, ref_l, srcs_l, pixel_radius, reduction)
        rng = SearchRange(rng.lower, rng.upper, rng.valid & ok_l)
        out.append((torch.where(ok_l, d_l, torch.zeros_like(d_l))[0], rng))
    return out


def plot_search_range_map(
    depth: ArrayLike,
    ref: Camera,
    srcs: Camera | Sequence[Camera],
    pixel_radius: float = 2.0,
    num_hypotheses: int = 8,
    levels: int = 1,
    reduction: str = "mean",
    mask: ArrayLike | None = None,
    unit: str = "mm",
) -> Figure:
    """Per-pixel residual search span ``s_p`` and hypothesis spacing ``s_p / M``, per level.

    Row ``i`` shows level ``levels - 1 - i`` (coarsest on top). Left: the span
    ``upper - lower`` of :func:`cvptools.geometry.residual_search_range` in the scene unit;
    right: the spacing of the ``M`` residual hypotheses (``s_p / M``). Pixels without a
    valid range are grey. (The network itself sweeps planes at the coarsest level; its row
    shows what a residual search there would span.)

    Args:
        depth: ``(H, W)`` level-0 depth (e.g. ground truth or an estimate).
        ref: level-0 reference camera.
        srcs: level-0 source cameras (one, a list, or ``(N,)`` / ``(1, N)``).
        pixel_radius: ``r`` in source px.
        num_hypotheses: ``M`` residual hypotheses.
        levels: number of pyramid levels shown.
        reduction: how source views combine (``"mean"``, ``"min"``, ``"max"``).
        mask: optional ``(H, W)`` valid pixels.
        unit: scene unit.

    Returns:
        The figure; ``axes[i, 0].images[0]`` holds the span map of row ``i`` (masked array).
    """
    if num_hypotheses < 1:
        raise ValueError(f"num_hypotheses must be >= 1, got {num_hypotheses}")
    import matplotlib

    per_level = search_range_pyramid(depth, ref, srcs, levels, pixel_radius, reduction, mask)
    fig, axes = new_figure(levels, 2, size=(9.0, 3.3 * levels))
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad=(0.85, 0.85, 0.85))
    for row, level in enumerate(range(levels - 1, -1, -1)):
        _, rng = per_level[level]
        span = (rng.upper - rng.lower)[0].detach().cpu().double().numpy()
        ok = rng.valid[0].cpu().numpy()
        h, w = span.shape
        for col, (data, what) in enumerate(
            ((span, "search span s_p"), (span / num_hypotheses, "hypothesis spacing s_p/M"))
        ):
            ax = axes[row, col]
            vals = data[ok]
            lo, hi = (np.percentile(vals, [1, 99]) if vals.size else (0.0, 1.0))
            hi = hi if hi > lo else lo + 1e-6
            im = ax.imshow(np.ma.masked_array(data, ~ok), cmap=cmap, vmin=lo, vmax=hi,
                           interpolation="nearest")
            colorbar(ax, im, f"{what} [{unit}]")
            mean = float(vals.mean()) if vals.size else float("nan")
            ax.set_title(f"level {level} ({w}x{h}): mean {mean:.3g} {unit}", fontsize=9)
            ax.set_xlabel("u [px]")
        axes[row, 0].set_ylabel(f"±{pixel_radius:g} px, {reduction} over views")
    return fig


def _pixel_at_level(pixel: tuple[int, int], level: int) -> tuple[int, int]:
    # Level-l pixel whose cell contains level-0 pixel (u, v): (c + 0.5) / 2^l - 0.5 rounds to
    # c >> l.
    return int(pixel[0]) >> level, int(pixel[1]) >> level


def plot_depth_hypotheses(
    output: CVPOutput,
    pixel: tuple[int, int],
    batch: int = 0,
    gt_depth: ArrayLike | None = None,
    zoom: bool = True,
    unit: str = "mm",
) -> Figure:
    """The depth hypotheses of one pixel along its ray, coarse to fine.

    Top axes: depth on x, level on y (coarsest on top); each hypothesis is a dot coloured by
    its probability (``gid="hypotheses_level{l}"``), the estimate of each level a black bar
    (``gid="estimate_level{l}"``) and the residual search range ``[lower, upper]`` a grey band
    (the hypotheses span the same width but are centred on the upsampled depth, so band and
    dots need not coincide: the range is asymmetric in depth). With ``zoom`` a
    row per level follows (coarsest first) showing the probability of each hypothesis against
    its depth, so the fine levels' narrow ranges are readable.

    Args:
        output: a :class:`cvptools.models.CVPOutput`.
        pixel: ``(u, v)`` level-0 pixel; at level ``l`` the pixel ``(u >> l, v >> l)`` (the
            one whose cell contains it) is shown.
        batch: batch element.
        gt_depth: optional ``(H, W)`` level-0 ground truth (dashed line at its value).
        zoom: add the per-level probability rows.
        unit: scene unit.

    Returns:
        The figure.
    """
    import matplotlib

    L = output.levels
    H, W = output.depths[0].shape[-2:]
    u, v = int(pixel[0]), int(pixel[1])
    if not (0 <= u < W and 0 <= v < H):
        raise ValueError(f"pixel {pixel} is outside the {W}x{H} depth map")
    gt = None
    if gt_depth is not None:
        g = as_map(gt_depth, "gt_depth")
        gt = float(g[v, u]) if np.isfinite(g[v, u]) and g[v, u] > 0 else None
    rows = 1 + (L if zoom else 0)
    heights = [1.6 + 0.35 * L] + [1.0] * (rows - 1)
    fig, axes = new_figure(rows, 1, size=(7.5, sum(heights) * 1.25),
                           gridspec_kw={"height_ratios": heights})
    top = axes[0, 0]
    cmap = matplotlib.colormaps["viridis"]
    norm = matplotlib.colors.Normalize(0.0, 1.0)
    sc = None
    for row, level in enumerate(range(L - 1, -1, -1)):
        pu, pv = _pixel_at_level((u, v), level)
        hyp = output.hypotheses[level][batch]
        d = (hyp if hyp.dim() == 1 else hyp[:, pv, pu]).detach().double().cpu().numpy()
        logits = output.logits[level][batch, :, pv, pu].detach().double().cpu()
        prob = torch.softmax(logits, 0).numpy()
        est = float(output.depths[level][batch, pv, pu])
        rng = output.search_ranges[level]
        if rng is not None:
            lo, hi = float(rng.lower[batch, pv, pu]), float(rng.upper[batch, pv, pu])
            top.fill_betweenx([level - 0.3, level + 0.3], lo, hi, color="0.8", lw=0,
                              gid=f"range_level{level}")
        sc = top.scatter(d, np.full_like(d, level), c=prob, cmap=cmap, norm=norm, s=14,
                         edgecolors="none", gid=f"hypotheses_level{level}", zorder=3)
        top.plot([est, est], [level - 0.35, level + 0.35], "k-", lw=1.5,
                 gid=f"estimate_level{level}", zorder=4)
        if zoom:
            ax = axes[row + 1, 0]
            ax.vlines(d, 0, prob, color=cmap(prob), lw=2, gid=f"probability_level{level}")
            ax.plot(d, prob, "o", ms=3, color="0.3")
            ax.axvline(est, color="k", lw=1.2, label="estimate")
            if output.upsampled[level] is not None:
                up = float(output.upsampled[level][batch, pv, pu])
                ax.axvline(up, color="tab:orange", lw=1, ls=":", label="upsampled coarser")
            if gt is not None:
                ax.axvline(gt, color="tab:red", lw=1, ls="--", label="ground truth")
            step = float(np.median(np.diff(np.sort(d)))) if d.size > 1 else float("nan")
            kind = "planes" if hyp.dim() == 1 else "residual hypotheses"
            ax.set_title(f"level {level} pixel ({pu}, {pv}): {d.size} {kind}, "
                         f"spacing {step:.3g} {unit}", fontsize=9)
            ax.set_ylabel("P")
            ax.set_ylim(0, 1.05)
            if row == 0:
                ax.legend(fontsize=7, loc="upper right")
    if gt is not None:
        top.axvline(gt, color="tab:red", lw=1, ls="--", label="ground truth")
        top.legend(fontsize=7, loc="upper right")
    top.set_yticks(range(L))
    top.set_ylim(-0.6, L - 0.4)
    top.set_ylabel("level (coarsest on top)")
    top.set_title(f"depth hypotheses of pixel ({u}, {v}), coarse to fine")
    if sc is not None:
        colorbar(top, sc, "probability")
    axes[-1, 0].set_xlabel(f"depth [{unit}]")
    top.set_xlabel(f"depth [{unit}]")
    return fig


def _pixel_cameras(ref: Camera, src: Camera, pixel: tuple[float, float], n: int = 1):
    """``(n,)`` one-pixel crops of ``ref`` at ``pixel`` and ``(n,)`` copies of ``src``."""
    dt = torch.float64
    K = crop_intrinsics(ref.intrinsics.to(dt), float(pixel[1]), float(pixel[0]))
    ref_px = Camera(K.expand(n, 3, 3), ref.extrinsics.to(dt).expand(n, 4, 4), 1, 1)
    src_n = Camera(src.intrinsics.to(dt).expand(n, 3, 3), src.extrinsics.to(dt).expand(n, 4, 4),
                   src.height, src.width)
    return ref_px, src_n


def ray_displacement(
    ref: Camera, src: Camera, pixel: tuple[float, float], depths: ArrayLike, step: float
) -> np.ndarray:
    """Source-image displacement (px) of one depth ``step`` centred at each of ``depths``.

    ``|x(d + step/2) - x(d - step/2)|`` where ``x`` projects the reference pixel's ray into
    ``src``.

    Args:
        ref: reference camera (one view).
        src: source camera at the same level.
        pixel: ``(u, v)`` reference pixel at that level.
        depths: ``(K,)`` depths (scene unit).
        step: depth step (scene unit).

    Returns:
        ``(K,)`` displacement in source px (NaN where a point is behind a camera).
    """
    ref_b, src_b = as_batched_camera(ref, "ref"), as_batched_camera(src, "src")
    d = torch.as_tensor(to_numpy(depths, "depths").ravel(), dtype=torch.float64)
    ref_px, src_1 = _pixel_cameras(ref_b, src_b, pixel)
    near = (d - step / 2).clamp_min(1e-9)
    pix, front = project_reference_rays(ref_px, src_1, torch.stack([near, d + step / 2])
                                        .T.reshape(1, -1))
    pix = pix[0, :, 0, 0].view(-1, 2, 2)
    ok = front[0, :, 0, 0].view(-1, 2).all(1)
    disp = (pix[:, 1] - pix[:, 0]).norm(dim=-1)
    return torch.where(ok, disp, torch.full_like(disp, float("nan"))).numpy()


def sampling_table(
    ref: Camera,
    srcs: Camera | Sequence[Camera],
    depth_min: float,
    depth_max: float,
    levels: int,
    pixel_interval: float = 0.5,
    reduction: str = "mean",
) -> list[dict]:
    """Per level: image size, plane count (:func:`cvptools.geometry.num_depth_planes`), interval.

    Returns:
        One dict per level, finest first: ``level``, ``width``, ``height``, ``planes``
        (planes so that neighbours project ``pixel_interval`` px apart) and ``interval``
        (``(depth_max - depth_min) / planes``, scene unit).
    """
    ref_b = as_batched_camera(ref, "ref")
    src_list = as_camera_list(srcs, "srcs")
    dt = ref_b.dtype
    dmin = torch.tensor([float(depth_min)], dtype=dt, device=ref_b.device)
    dmax = torch.tensor([float(depth_max)], dtype=dt, device=ref_b.device)
    rows = []
    for level in range(levels):
        s = 0.5**level
        ref_l = ref_b.scale(s) if level else ref_b
        srcs_l = [c.scale(s) if level else c for c in src_list]
        m = int(num_depth_planes(ref_l, srcs_l, dmin, dmax, pixel_interval, reduction)[0])
        rows.append({
            "level": level, "width": ref_l.width, "height": ref_l.height, "planes": m,
            "interval": (float(depth_max) - float(depth_min)) / m,
        })
    return rows


def plot_sampling_vs_resolution(
    ref: Camera,
    src: Camera | Sequence[Camera],
    depth_min: float,
    depth_max: float,
    levels: int,
    pixel_interval: float = 0.5,
    reduction: str = "mean",
    pixel: tuple[float, float] | None = None,
    depth_step: float | None = None,
    unit: str = "mm",
) -> Figure:
    """Pixel displacement of a depth step at each level, and the plane count it implies.

    Left: for the reference ``pixel`` (default: the image centre) and depths across
    ``[depth_min, depth_max]``, the displacement in the first source view of one
    ``depth_step`` (default: the coarsest level's plane spacing), one curve per level
    (``gid="displacement_level{l}"``); the dotted line marks ``pixel_interval``. The same
    step moves the projection twice as far at each finer level. Right: the planes
    :func:`cvptools.geometry.num_depth_planes` gives each level (bars, ``gid="planes"``,
    labelled with the mean interval).

    Args:
        ref: level-0 reference camera.
        src: level-0 source camera(s); displacement uses the first.
        depth_min: near depth (scene unit).
        depth_max: far depth.
        levels: number of levels.
        pixel_interval: target displacement between neighbouring planes (px).
        reduction: how source views combine in the plane count.
        pixel: level-0 reference pixel ``(u, v)``.
        depth_step: depth step of the left panel (scene unit).
        unit: scene unit.

    Returns:
        The figure (two axes).
    """
    ref_b = as_batched_camera(ref, "ref")
    src_list = as_camera_list(src, "src")
    table = sampling_table(ref_b, src_list, depth_min, depth_max, levels, pixel_interval,
                           reduction)
    if depth_step is None:
        depth_step = table[-1]["interval"]
    if pixel is None:
        pixel = ((ref_b.width - 1) / 2, (ref_b.height - 1) / 2)
    depths = np.linspace(float(depth_min), float(depth_max), 65)
    fig, axes = new_figure(1, 2, size=(10.0, 3.8))
    ax, bx = axes[0]
    import matplotlib

    colours = matplotlib.colormaps["plasma"](np.linspace(0.0, 0.8, max(levels, 2)))
    for level in range(levels - 1, -1, -1):
        s = 0.5**level
        ref_l = ref_b.scale(s) if level else ref_b
        src_l = src_list[0].scale(s) if level else src_list[0]
        p = tuple(s * (np.asarray(pixel, dtype=float) + 0.5) - 0.5)
        disp = ray_displacement(ref_l, src_l, p, depths, depth_step)
        ax.plot(depths, disp, color=colours[level], gid=f"displacement_level{level}",
                label=f"level {level} ({ref_l.width}x{ref_l.height})")
    ax.axhline(pixel_interval, color="k", ls=":", lw=1, label=f"{pixel_interval:g} px")
    ax.set_yscale("log", base=2)
    ax.set_xlabel(f"depth [{unit}]")
    ax.set_ylabel(f"displacement of a {depth_step:.3g} {unit} step [px]")
    ax.set_title("same depth step, finer level -> larger image shift", fontsize=9)
    ax.legend(fontsize=7)
    names = [f"L{r['level']}\n{r['width']}x{r['height']}" for r in table]
    counts = [r["planes"] for r in table]
    bars = bx.bar(names, counts, color=[colours[r["level"]] for r in table], gid="planes")
    for b, r in zip(bars, table):
        bx.annotate(f"{r['planes']}\n{r['interval']:.3g} {unit}",
                    (b.get_x() + b.get_width() / 2, b.get_height()),
                    ha="center", va="bottom", fontsize=7)
    bx.set_ylabel(f"planes for {pixel_interval:g} px spacing")
    bx.set_title(f"plane count over [{float(depth_min):.1f}, {float(depth_max):.1f}] {unit}",
                 fontsize=9)
    bx.margins(y=0.2)
    return fig
