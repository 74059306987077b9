"""Depth, confidence and error maps with colour bars in physical units."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from cvptools.viz._common import ArrayLike, as_map, colorbar, new_figure

__all__ = ["plot_depth", "plot_confidence", "plot_error", "plot_depth_summary", "valid_depth"]

_INVALID_COLOUR = (0.85, 0.85, 0.85)


def valid_depth(depth: np.ndarray, mask: ArrayLike | None = None) -> np.ndarray:
    """Bool ``(H, W)``: finite, > 0 and inside ``mask`` (when given)."""
    ok = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        m = as_map(mask, "mask")
        if m.shape != depth.shape:
            raise ValueError(f"mask has shape {m.shape}, expected {depth.shape}")
        ok &= m > 0.5
    return ok


def _axes(ax: Axes | None) -> Axes:
    if ax is None:
        _, axes = new_figure(1, 1, size=(5.0, 3.6))
        ax = axes[0, 0]
    return ax


def _show(ax: Axes, data: np.ma.MaskedArray, cmap: str, vmin: float, vmax: float,
          label: str, title: str | None):
    import matplotlib

    cm = matplotlib.colormaps[cmap].with_extremes(bad=_INVALID_COLOUR)
    im = ax.imshow(data, cmap=cm, vmin=vmin, vmax=vmax, interpolation="nearest")
    colorbar(ax, im, label)
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    if title:
        ax.set_title(title)
    return im


def _limits(values: np.ndarray, vmin: float | None, vmax: float | None,
            percentiles: tuple[float, float] = (0.0, 100.0)) -> tuple[float, float]:
    if values.size:
        lo, hi = np.percentile(values, percentiles)
    else:
        lo, hi = 0.0, 1.0
    lo = float(lo) if vmin is None else float(vmin)
    hi = float(hi) if vmax is None else float(vmax)
    if not hi > lo:
        hi = lo + 1e-6 * max(1.0, abs(lo))
    return lo, hi


def plot_depth(
    depth: ArrayLike,
    mask: ArrayLike | None = None,
    ax: Axes | None = None,
    unit: str = "mm",
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = "viridis",
    title: str | None = "depth",
) -> Axes:
    """Show a depth map with a colour bar in the scene unit; invalid pixels grey.

    Args:
        depth: ``(H, W)`` (or ``(1, H, W)``) depth, tensor or array; 0 / non-finite = invalid.
        mask: optional ``(H, W)`` validity mask (> 0.5 = valid), combined with the depth test.
        ax: axes to draw into (a new figure when omitted).
        unit: the scene unit written on the colour bar (``"mm"`` for DTU).
        vmin: lower colour limit (default: the smallest valid depth).
        vmax: upper colour limit (default: the largest valid depth).
        cmap: matplotlib colour map name.
        title: axes title (``None`` for none).

    Returns:
        The axes; ``ax.images[0]`` holds the masked map and ``ax.images[0].colorbar`` the bar.
    """
    d = as_map(depth, "depth")
    ok = valid_depth(d, mask)
    lo, hi = _limits(d[ok], vmin, vmax)
    ax = _axes(ax)
    _show(ax, np.ma.masked_array(d, ~ok), cmap, lo, hi, f"depth [{unit}]", title)
    return ax


def plot_confidence(
    confidence: ArrayLike,
    mask: ArrayLike | None = None,
    ax: Axes | None = None,
    cmap: str = "magma",
    title: str | None = "confidence",
) -> Axes:
    """Show a confidence map (probability mass, unitless, colour range fixed to [0, 1]).

    Args:
        confidence: ``(H, W)`` values in [0, 1] (e.g. :attr:`CVPOutput.confidence` of one image).
        mask: optional ``(H, W)`` pixels to show (> 0.5); others grey.
        ax: axes to draw into (a new figure when omitted).
        cmap: matplotlib colour map name.
        title: axes title.

    Returns:
        The axes (``ax.images[0].colorbar`` is labelled ``"confidence [probability, 0-1]"``).
    """
    c = as_map(confidence, "confidence")
    ok = np.isfinite(c)
    if mask is not None:
        ok &= valid_depth(np.ones_like(c), mask)
    ax = _axes(ax)
    _show(ax, np.ma.masked_array(c, ~ok), cmap, 0.0, 1.0, "confidence [probability, 0-1]",
          title)
    return ax


def plot_error(
    depth: ArrayLike,
    gt_depth: ArrayLike,
    mask: ArrayLike | None = None,
    ax: Axes | None = None,
    unit: str = "mm",
    signed: bool = False,
    vmax: float | None = None,
    cmap: str | None = None,
    title: str | None = None,
) -> Axes:
    """Show the depth error against ground truth, in the scene unit.

    Pixels are compared where both depths are valid (and ``mask`` allows). The title gives the
    mean absolute error over those pixels unless ``title`` is set.

    Args:
        depth: ``(H, W)`` estimated depth.
        gt_depth: ``(H, W)`` ground-truth depth (0 / non-finite = no ground truth).
        mask: optional ``(H, W)`` pixels to evaluate.
        ax: axes to draw into (a new figure when omitted).
        unit: scene unit for the colour bar.
        signed: show ``depth - gt`` with a symmetric diverging map instead of ``|depth - gt|``.
        vmax: colour limit (default: the 95th percentile of the absolute error).
        cmap: colour map (default ``"inferno"``, or ``"coolwarm"`` when ``signed``).
        title: axes title (default: the mean absolute error).

    Returns:
        The axes; the colour bar is labelled ``"|depth error| [unit]"`` (or
        ``"depth error (est - gt) [unit]"``).
    """
    d = as_map(depth, "depth")
    g = as_map(gt_depth, "gt_depth")
    if d.shape != g.shape:
        raise ValueError(f"depth has shape {d.shape} but gt_depth has {g.shape}")
    ok = valid_depth(g, mask) & np.isfinite(d) & (d > 0)
    err = d - g
    absolute = np.abs(err[ok])
    top = float(np.percentile(absolute, 95)) if absolute.size else 1.0
    top = top if vmax is None else float(vmax)
    top = top if top > 0 else 1e-6
    ax = _axes(ax)
    if title is None:
        mae = float(absolute.mean()) if absolute.size else float("nan")
        title = f"depth error, mean |e| = {mae:.3g} {unit}"
    if signed:
        _show(ax, np.ma.masked_array(err, ~ok), cmap or "coolwarm", -top, top,
              f"depth error (est - gt) [{unit}]", title)
    else:
        _show(ax, np.ma.masked_array(np.abs(err), ~ok), cmap or "inferno", 0.0, top,
              f"|depth error| [{unit}]", title)
    return ax


def plot_depth_summary(
    depth: ArrayLike,
    gt_depth: ArrayLike | None = None,
    confidence: ArrayLike | None = None,
    image: ArrayLike | None = None,
    mask: ArrayLike | None = None,
    unit: str = "mm",
) -> Figure:
    """One row: image, estimate, ground truth, error and confidence (those given).

    Estimate and ground truth share one colour range (that of the valid ground truth, or of
    the estimate when there is none).

    Args:
        depth: ``(H, W)`` estimated depth.
        gt_depth: optional ``(H, W)`` ground truth.
        confidence: optional ``(H, W)`` confidence in [0, 1].
        image: optional reference image ``(3, H, W)`` or ``(H, W, 3)`` in [0, 1].
        mask: optional ``(H, W)`` evaluation mask.
        unit: scene unit.

    Returns:
        The figure.
    """
    from cvptools.viz._common import as_image

    panels = ["image"] * (image is not None) + ["depth"] + ["gt", "error"] * (
        gt_depth is not None
    ) + ["confidence"] * (confidence is not None)
    fig, axes = new_figure(1, len(panels), size=(4.0 * len(panels), 3.2))
    d = as_map(depth, "depth")
    ref = as_map(gt_depth, "gt_depth") if gt_depth is not None else d
    ok = valid_depth(ref, mask)
    lo, hi = _limits(ref[ok], None, None)
    for ax, name in zip(axes[0], panels):
        if name == "image":
            ax.imshow(as_image(image, "image"))
            ax.set_title("reference image")
            ax.set_axis_off()
        elif name == "depth":
            plot_depth(d, None, ax, unit, lo, hi, title="estimated depth")
        elif name == "gt":
            plot_depth(ref, mask, ax, unit, lo, hi, title="ground-truth depth")
        elif name == "error":
            plot_error(d, ref, mask, ax, unit)
        else:
            plot_confidence(confidence, None, ax)
    return fig
