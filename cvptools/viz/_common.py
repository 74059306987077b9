"""Shared plumbing of the plotting helpers: backend choice, figures, array conversions.

Figures are built with :class:`matplotlib.figure.Figure` directly, never through pyplot:
nothing is registered in pyplot's global figure list (no leaks in loops, no double display in
notebooks) and nothing needs a display. Save them with ``fig.savefig(path)``; in Jupyter,
evaluating the figure displays it.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

import matplotlib
import numpy as np
import torch

from cvptools.geometry.camera import Camera

#: What the plotting functions accept for maps, images and point sets: a tensor (any device,
#: detached on the fly) or a numpy array.
ArrayLike = torch.Tensor | np.ndarray


def _select_backend() -> None:
    """Use Agg when there is no display and nobody chose a backend (never inside Jupyter)."""
    if os.environ.get("MPLBACKEND") or "ipykernel" in sys.modules:
        return
    if "matplotlib.pyplot" in sys.modules:  # the application already chose
        return
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        matplotlib.use("Agg")


_select_backend()

from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


class VizFigure(Figure):
    """A matplotlib figure that renders itself as PNG in Jupyter (``_repr_png_``).

    Built without pyplot, so no backend has to register a display formatter for it.
    """

    def _repr_png_(self) -> bytes:
        import io

        buf = io.BytesIO()
        self.savefig(buf, format="png", bbox_inches="tight")
        return buf.getvalue()


def new_figure(nrows: int = 1, ncols: int = 1, size: tuple[float, float] | None = None,
               **kwargs) -> tuple[Figure, np.ndarray]:
    """A pyplot-free figure and its axes as a 2D object array ``(nrows, ncols)``."""
    if size is None:
        size = (4.2 * ncols, 3.4 * nrows)
    fig = VizFigure(figsize=size, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, **kwargs)
    return fig, axes


def to_numpy(x, name: str) -> np.ndarray:
    """A float64 numpy copy of a tensor or array (detached, on the CPU)."""
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a tensor or array, got {type(x).__name__}") from None


def as_map(x, name: str) -> np.ndarray:
    """A ``(H, W)`` map from ``(H, W)``, ``(1, H, W)`` or ``(1, 1, H, W)`` input."""
    a = to_numpy(x, name)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"{name} must be a (H, W) map, got shape {tuple(np.shape(x))}")
    return a


def as_image(x, name: str) -> np.ndarray:
    """An ``(H, W, 3)`` RGB array in [0, 1] from ``(3, H, W)`` / ``(1, 3, H, W)`` / HWC input.

    ``(H, W)`` grey images are repeated to RGB; uint8 arrays are divided by 255.
    """
    is_uint8 = (isinstance(x, np.ndarray) and x.dtype == np.uint8) or (
        isinstance(x, torch.Tensor) and x.dtype == torch.uint8
    )
    a = to_numpy(x, name)
    while a.ndim > 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    elif a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, 0, -1)
    elif a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] in (1, 3) and a.shape[0] != 1:
        # Ambiguous (3, H, 3): channels first is the package's layout.
        a = np.moveaxis(a, 0, -1)
    if a.ndim != 3 or a.shape[-1] not in (1, 3):
        raise ValueError(f"{name} must be an RGB image (3, H, W) or (H, W, 3), got {a.shape}")
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    if is_uint8:
        a = a / 255.0
    return np.clip(a, 0.0, 1.0)


def as_batched_camera(cam: Camera, name: str) -> Camera:
    """``(1,)`` float64 CPU cameras from unbatched or ``(1,)`` ones (one view to plot).

    Plots are computed on the CPU in float64 whatever device and dtype the caller uses.
    """
    if not isinstance(cam, Camera):
        raise ValueError(f"{name} must be a cvptools.geometry.Camera, got {type(cam).__name__}")
    shape = tuple(cam.batch_shape)
    cam = Camera(cam.intrinsics.detach().to("cpu", torch.float64),
                 cam.extrinsics.detach().to("cpu", torch.float64), cam.height, cam.width)
    if shape == ():
        return Camera(cam.intrinsics[None], cam.extrinsics[None], cam.height, cam.width)
    if shape == (1,):
        return cam
    raise ValueError(f"{name} must be one camera (batch shape () or (1,)), got {shape}")


def as_camera_list(cams: Camera | Sequence[Camera], name: str) -> list[Camera]:
    """A list of ``(1,)`` cameras from one camera, a list, or ``(N,)`` / ``(1, N)`` cameras."""
    if isinstance(cams, Camera):
        shape = tuple(cams.batch_shape)
        if shape in ((), (1,)):
            return [as_batched_camera(cams, name)]
        if len(shape) == 2 and shape[0] == 1:
            return [as_batched_camera(cams.view(i), name) for i in range(shape[1])]
        if len(shape) == 1:
            return [as_batched_camera(cams[i], name) for i in range(shape[0])]
        raise ValueError(f"{name} must have batch shape (N,) or (1, N), got {shape}")
    out = [as_batched_camera(c, f"{name}[{i}]") for i, c in enumerate(cams)]
    if not out:
        raise ValueError(f"{name} must hold at least one camera")
    return out


def level_pixel(pixel: np.ndarray, level: int) -> np.ndarray:
    """The level-``l`` coordinates of level-0 pixel coordinates (``c -> (c + 0.5) / 2^l - 0.5``)."""
    s = 0.5**level
    return s * (np.asarray(pixel, dtype=np.float64) + 0.5) - 0.5


def colorbar(ax: Axes, mappable, label: str):
    """A colour bar beside ``ax`` with ``label`` (which names the unit)."""
    cb = ax.figure.colorbar(mappable, ax=ax, shrink=0.9)
    cb.set_label(label)
    return cb


__all__: list[str] = []
