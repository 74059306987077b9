"""Off-screen point-cloud rendering (pyvista / VTK, EGL) with a matplotlib fallback.

VTK can abort the whole process (not raise) when no OpenGL context can be made, so whether
pyvista renders is probed once per process in a subprocess; when it cannot, or the render
fails, the matplotlib fallback is used and a warning is issued once. Set
``CVPTOOLS_RENDER_BACKEND=matplotlib`` (or ``pyvista``) to skip the probe.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from cvptools._atomic import atomic_path
from cvptools.geometry.camera import Camera
from cvptools.viz._common import ArrayLike, to_numpy

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

__all__ = [
    "BACKENDS",
    "frustum_segments",
    "camera_frustums",
    "pyvista_available",
    "render_point_cloud",
    "render_point_cloud_png",
]

#: Values of the ``backend`` argument of :func:`render_point_cloud`.
BACKENDS = ("auto", "pyvista", "matplotlib")

_PROBE = """
import os
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
import numpy as np, pyvista as pv
pl = pv.Plotter(off_screen=True, window_size=(16, 16))
pl.add_points(np.zeros((1, 3)), color="red")
img = pl.screenshot(return_img=True)
pl.close()
assert img.shape == (16, 16, 3)
"""

_warned = False


@functools.lru_cache(maxsize=1)
def pyvista_available() -> bool:
    """Whether pyvista can render off-screen here (probed once, in a subprocess)."""
    forced = os.environ.get("CVPTOOLS_RENDER_BACKEND", "").lower()
    if forced in ("matplotlib", "pyvista"):
        return forced == "pyvista"
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, timeout=60,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


def _warn_fallback(reason: str) -> None:
    global _warned
    if not _warned:
        warnings.warn(f"pyvista off-screen rendering unavailable ({reason}); "
                      "using the matplotlib fallback", RuntimeWarning, stacklevel=3)
        _warned = True


def _cameras_list(cameras) -> list[Camera]:
    if cameras is None:
        return []
    if isinstance(cameras, Camera):
        shape = tuple(cameras.batch_shape)
        if shape == ():
            return [cameras]
        flat = Camera(cameras.intrinsics.reshape(-1, 3, 3), cameras.extrinsics.reshape(-1, 4, 4),
                      cameras.height, cameras.width)
        return [flat[i] for i in range(flat.batch_shape[0])]
    out: list[Camera] = []
    for c in cameras:
        out += _cameras_list(c)
    return out


def frustum_segments(cameras: Camera | Sequence[Camera], depth: float) -> np.ndarray:
    """Line segments of each camera's viewing frustum cut at ``depth``.

    Args:
        cameras: cameras of any batch shape, or a list of cameras.
        depth: camera-frame z of the far rectangle (scene unit).

    Returns:
        ``(V, 8, 2, 3)`` world-space segments: 4 from the centre to the image corners
        ``(-0.5, -0.5) .. (W - 0.5, H - 0.5)`` at ``depth``, then the 4 rectangle edges.
    """
    segs = []
    for cam in _cameras_list(cameras):
        W, H = cam.width, cam.height
        corners = torch.tensor([[-0.5, -0.5, 1], [W - 0.5, -0.5, 1], [W - 0.5, H - 0.5, 1],
                                [-0.5, H - 0.5, 1]], dtype=torch.float64)
        K = cam.intrinsics.detach().cpu().double()
        E = cam.extrinsics.detach().cpu().double()
        rays = corners @ torch.linalg.inv(K).T
        pc = rays / rays[:, 2:] * float(depth)
        R, t = E[:3, :3], E[:3, 3]
        world = (pc - t) @ R  # R^T (x - t), row-wise
        c = -(R.T @ t)
        s = [torch.stack([c, world[i]]) for i in range(4)]
        s += [torch.stack([world[i], world[(i + 1) % 4]]) for i in range(4)]
        segs.append(torch.stack(s))
    if not segs:
        return np.zeros((0, 8, 2, 3))
    return torch.stack(segs).numpy()


def camera_frustums(cameras: Camera | Sequence[Camera], depth: float):
    """The frustums of :func:`frustum_segments` as one ``pyvista.PolyData`` of lines."""
    import pyvista as pv

    seg = frustum_segments(cameras, depth).reshape(-1, 2, 3)
    points = seg.reshape(-1, 3)
    n = len(seg)
    lines = np.column_stack([np.full(n, 2), 2 * np.arange(n), 2 * np.arange(n) + 1]).ravel()
    return pv.PolyData(points, lines=lines)


def _rgb_colours(colors, n: int) -> tuple[np.ndarray | None, object]:
    """Per-point ``(N, 3)`` uint8 colours, or ``None`` and a single colour spec."""
    if colors is None:
        return None, "tab:blue"
    if isinstance(colors, str) or (np.ndim(colors) == 1 and len(colors) in (3, 4)):
        return None, colors
    is_uint8 = (isinstance(colors, np.ndarray) and colors.dtype == np.uint8) or (
        isinstance(colors, torch.Tensor) and colors.dtype == torch.uint8
    )
    c = to_numpy(colors, "colors")
    if c.shape != (n, 3):
        raise ValueError(f"colors must be (N, 3) = ({n}, 3), got {c.shape}")
    if not is_uint8:
        c = np.clip(c, 0, 1) * 255
    return np.clip(np.rint(c), 0, 255).astype(np.uint8), None


def _view_to_vtk(pl, view: Camera, window_size: tuple[int, int], depth_range) -> None:
    """Make the pyvista camera the pinhole ``view`` exactly (full ``K``, any aspect).

    VTK's own camera model has square pixels and a centred principal point, so the
    projection matrix is given explicitly, built from ``K`` (rescaled to the window with the
    half-pixel rule). VTK's eye coordinates look down ``-z`` with ``y`` up, OpenCV's down
    ``+z`` with ``y`` down; pixel ``u`` maps to NDC ``2 (u + 0.5) / W - 1``.
    """
    from vtkmodules.vtkCommonMath import vtkMatrix4x4

    from cvptools.geometry.camera import scale_intrinsics

    W, H = window_size
    K = scale_intrinsics(view.intrinsics.detach().cpu().double(),
                         (W / view.width, H / view.height)).numpy()
    E = view.extrinsics.detach().cpu().double().numpy()
    R, t = E[:3, :3], E[:3, 3]
    centre = -R.T @ t
    cam = pl.camera
    cam.position = centre
    cam.focal_point = centre + R[2]
    cam.up = -R[1]  # OpenCV y points down
    near, far = depth_range
    P = np.zeros((4, 4))
    P[0, 0] = 2 * K[0, 0] / W
    P[0, 1] = -2 * K[0, 1] / W  # skew (eye y is minus OpenCV y)
    P[0, 2] = -(2 * (K[0, 2] + 0.5) / W - 1)
    P[1, 1] = 2 * K[1, 1] / H
    P[1, 2] = 2 * (K[1, 2] + 0.5) / H - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1.0
    m = vtkMatrix4x4()
    for i in range(4):
        for j in range(4):
            m.SetElement(i, j, float(P[i, j]))
    cam.SetExplicitProjectionTransformMatrix(m)
    cam.SetUseExplicitProjectionTransformMatrix(True)


def _view_depth_range(view: Camera, points: np.ndarray, frustums) -> tuple[float, float]:
    """Near and far planes that hold every point and frustum line in front of ``view``."""
    allp = points if frustums is None else np.concatenate([points, frustums.reshape(-1, 3)])
    E = view.extrinsics.detach().cpu().double().numpy()
    z = allp @ E[2, :3] + E[2, 3]
    z = z[z > 0]
    if not z.size:
        return 0.1, 10.0
    return float(z.min()) * 0.5, float(z.max()) * 2.0


def _render_pyvista(points, rgb, colour, scalars, clim, cmap, scalar_label, frustums,
                    window_size, view, point_size, background) -> np.ndarray:
    import pyvista as pv

    pl = pv.Plotter(off_screen=True, window_size=list(window_size))
    try:
        pl.set_background(background)
        cloud = pv.PolyData(points.astype(np.float32))
        kw = dict(point_size=point_size, render_points_as_spheres=False, lighting=False)
        if scalars is not None:
            cloud["scalars"] = scalars.astype(np.float32)
            pl.add_mesh(cloud, scalars="scalars", cmap=cmap, clim=clim,
                        scalar_bar_args={"title": scalar_label, "color": "black", "vertical": True,
                                         "position_x": 0.88, "position_y": 0.1, "height": 0.8,
                                         "width": 0.06}, **kw)
        elif rgb is not None:
            cloud["rgb"] = rgb
            pl.add_mesh(cloud, scalars="rgb", rgb=True, **kw)
        else:
            pl.add_mesh(cloud, color=colour, **kw)
        if frustums is not None and len(frustums):
            seg = frustums.reshape(-1, 2, 3)
            n = len(seg)
            lines = np.column_stack([np.full(n, 2), 2 * np.arange(n),
                                     2 * np.arange(n) + 1]).ravel()
            pl.add_mesh(pv.PolyData(seg.reshape(-1, 3), lines=lines), color="black",
                        line_width=1.5, lighting=False)
        if view is not None:
            _view_to_vtk(pl, view, window_size, _view_depth_range(view, points, frustums))
        else:
            pl.view_isometric()
            pl.reset_camera()
        img = pl.screenshot(return_img=True)
    finally:
        pl.close()
    return np.ascontiguousarray(img[..., :3])


def _render_matplotlib(points, rgb, colour, scalars, clim, cmap, scalar_label, frustums,
                       window_size, view, point_size, background) -> np.ndarray:
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    W, H = window_size
    dpi = 100
    fig = Figure(figsize=(W / dpi, H / dpi), dpi=dpi, facecolor=background)
    FigureCanvasAgg(fig)
    size_pt2 = (point_size * 72 / dpi) ** 2
    if scalars is not None:
        lo, hi = clim if clim is not None else (np.nanmin(scalars), np.nanmax(scalars))
        norm = matplotlib.colors.Normalize(float(lo), float(hi))
        c = matplotlib.colormaps[cmap](norm(scalars))[:, :3]
    elif rgb is not None:
        c = rgb / 255.0
    else:
        c = np.tile(matplotlib.colors.to_rgb(colour), (len(points), 1))
    if view is not None:
        ax = fig.add_axes((0, 0, 1, 1))
        ax.set_facecolor(background)
        cam = Camera(view.intrinsics.detach().cpu().double()[None],
                     view.extrinsics.detach().cpu().double()[None], view.height, view.width)
        pix, z = cam.project(torch.as_tensor(points, dtype=torch.float64)[None])
        pix, z = pix[0].numpy(), z[0].numpy()
        ok = np.isfinite(pix).all(1)
        order = np.argsort(-z[ok])  # painter's algorithm: far points first
        p = pix[ok][order]
        # Pixel (u, v) of a window_size image from a view_w x view_h camera.
        sx, sy = W / view.width, H / view.height
        ax.scatter((p[:, 0] + 0.5) * sx - 0.5, (p[:, 1] + 0.5) * sy - 0.5, s=size_pt2,
                   c=c[ok][order], marker="s", linewidths=0)
        if frustums is not None and len(frustums):
            seg = frustums.reshape(-1, 2, 3)
            sp, sz = cam.project(torch.as_tensor(seg.reshape(-1, 3))[None])
            sp = sp[0].numpy().reshape(-1, 2, 2)
            for s in sp:
                if np.isfinite(s).all():
                    ax.plot((s[:, 0] + 0.5) * sx - 0.5, (s[:, 1] + 0.5) * sy - 0.5, "k-",
                            lw=1)
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.set_axis_off()
    else:
        ax = fig.add_axes((0, 0, 1, 1), projection="3d")
        ax.set_facecolor(background)
        ax.scatter(points[:, 0], points[:, 1], points[:, 2], s=size_pt2, c=c, depthshade=False,
                   linewidths=0)
        if frustums is not None:
            for s in frustums.reshape(-1, 2, 3):
                ax.plot(s[:, 0], s[:, 1], s[:, 2], "k-", lw=1)
        allp = points if frustums is None else np.concatenate([points,
                                                               frustums.reshape(-1, 3)])
        bmin, bmax = allp.min(0), allp.max(0)
        mid, half = (bmin + bmax) / 2, (bmax - bmin).max() / 2 + 1e-9
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
    if scalars is not None:
        cax = ax.inset_axes((0.93, 0.1, 0.02, 0.8)) if view is not None else fig.add_axes(
            (0.93, 0.1, 0.02, 0.8))
        sm = matplotlib.cm.ScalarMappable(norm, cmap)
        fig.colorbar(sm, cax=cax).set_label(scalar_label)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return img


def render_point_cloud(
    points: ArrayLike,
    colors: ArrayLike | str | Sequence[float] | None = None,
    scalars: ArrayLike | None = None,
    cameras: Camera | Sequence[Camera] | None = None,
    path: str | os.PathLike | None = None,
    window_size: tuple[int, int] | None = None,
    view: Camera | None = None,
    point_size: float = 3.0,
    background: str = "white",
    cmap: str = "viridis",
    clim: tuple[float, float] | None = None,
    scalar_label: str = "error [mm]",
    frustum_depth: float | None = None,
    backend: str = "auto",
) -> np.ndarray:
    """Render a point cloud off-screen to an RGB image.

    Args:
        points: ``(N, 3)`` world points (tensor or array).
        colors: ``(N, 3)`` per-point RGB (floats in [0, 1] or uint8), or one colour
            (name or RGB tuple); ignored when ``scalars`` is given.
        scalars: ``(N,)`` values (e.g. error in mm or confidence) mapped through ``cmap``,
            with a colour bar titled ``scalar_label``.
        cameras: cameras to draw as frustums (any batch shape, or a list).
        path: also write the image there as PNG (atomically).
        window_size: ``(width, height)`` in px (default: ``view``'s size, else 800x600).
        view: a camera (one view) to render from, e.g. the reference camera: the image
            is then that camera's pinhole view. Default: an isometric view of everything.
        point_size: point size in px.
        background: background colour.
        cmap: colour map for ``scalars``.
        clim: ``(min, max)`` colour limits for ``scalars``.
        scalar_label: colour-bar title (give the unit).
        frustum_depth: depth of the drawn frustums (default: 10% of the cloud's extent).
        backend: ``"auto"`` (pyvista when it can render, else matplotlib), ``"pyvista"`` or
            ``"matplotlib"``.

    Returns:
        ``(height, width, 3)`` uint8 image.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    pts = to_numpy(points, "points")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    finite = np.isfinite(pts).all(1)
    rgb, colour = _rgb_colours(colors, len(pts)) if scalars is None else (None, None)
    sc = None
    if scalars is not None:
        sc = to_numpy(scalars, "scalars").ravel()
        if sc.shape != (len(pts),):
            raise ValueError(f"scalars must be (N,) = ({len(pts)},), got {sc.shape}")
        finite &= np.isfinite(sc)
        sc = sc[finite]
    pts = pts[finite]
    if rgb is not None:
        rgb = rgb[finite]
    if not len(pts):
        raise ValueError("points holds no finite point to render")
    if view is not None:
        if not isinstance(view, Camera):
            raise ValueError(f"view must be a Camera, got {type(view).__name__}")
        if tuple(view.batch_shape) == (1,):
            view = view[0]
        if tuple(view.batch_shape) != ():
            raise ValueError(f"view must be one camera, got batch shape {view.batch_shape}")
    if window_size is None:
        window_size = (view.width, view.height) if view is not None else (800, 600)
    frustums = None
    cams = _cameras_list(cameras)
    if cams:
        if frustum_depth is None:
            extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
            frustum_depth = 0.1 * extent if extent > 0 else 1.0
        frustums = frustum_segments(cams, frustum_depth)
    args = (pts, rgb, colour, sc, clim, cmap, scalar_label, frustums, tuple(window_size),
            view, point_size, background)
    img = None
    if backend in ("auto", "pyvista"):
        if backend == "pyvista" or pyvista_available():
            try:
                img = _render_pyvista(*args)
            except Exception as exc:  # VTK raises many types when OpenGL is unusable
                if backend == "pyvista":
                    raise
                _warn_fallback(f"{type(exc).__name__}: {exc}")
        else:
            _warn_fallback("no OpenGL context")
    if img is None:
        img = _render_matplotlib(*args)
    if path is not None:
        _write_png(path, img)
    return img


def _write_png(path: str | os.PathLike, img: np.ndarray) -> None:
    import imageio.v3 as iio

    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        iio.imwrite(tmp, img, extension=".png")


def render_point_cloud_png(path: str | os.PathLike, points: ArrayLike, **kwargs) -> Path:
    """Render with :func:`render_point_cloud` and write a PNG; always produces the file.

    pyvista is used when it can render here; otherwise (or when it fails) the matplotlib
    fallback renders the same view.

    Args:
        path: output ``.png`` path (written atomically; folders created).
        points: ``(N, 3)`` world points.
        **kwargs: any argument of :func:`render_point_cloud` except ``path``.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    kwargs.pop("path", None)
    try:
        render_point_cloud(points, path=path, **kwargs)
    except Exception as exc:
        if kwargs.get("backend") == "matplotlib":
            raise
        _warn_fallback(f"{type(exc).__name__}: {exc}")
        render_point_cloud(points, path=path, **{**kwargs, "backend": "matplotlib"})
    return Path(path)
