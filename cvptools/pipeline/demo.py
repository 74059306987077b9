"""The embedded default: reconstruct a held-out synthetic scene and report its accuracy.

:func:`run_demo` generates the scene of :data:`~cvptools.data.synthetic.DEMO_SEED` (a seed
in no training, validation or test split), reconstructs it with the bundled weights, evaluates
depth maps and point cloud against the exact ground truth, renders a picture of the cloud and
writes everything under one folder::

    OUT/scene/demo_31337/        the synthetic scene (MVSNet layout, GT depths and points.ply)
    OUT/recon/demo_31337/        depth_est/, confidence/, previews/, images/, cams/, eval/
    OUT/recon/demo_31337.ply     the fused point cloud
    OUT/pointcloud.png           the cloud rendered from the first camera
    OUT/metrics.json             depth and point-cloud metrics, timings

Re-running reuses the scene and the finished views (``overwrite`` recomputes).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cvptools._int_checks import check_int
from cvptools.pipeline.evaluate import format_table, write_json
from cvptools.pipeline.fuse import fusion_params
from cvptools.pipeline.infer import (
    InferSettings,
    bundled_weights_path,
    load_model,
    resolve_device,
)
from cvptools.pipeline.reconstruct import ReconstructSettings, reconstruct_scene

__all__ = ["DEMO_SIZE", "DEMO_VIEWS", "DemoSettings", "run_demo", "render_cloud", "demo_table"]

#: Default demo image size ``(width, height)`` in px.
DEMO_SIZE = (320, 256)
#: Default number of demo views.
DEMO_VIEWS = 12


@dataclass(frozen=True)
class DemoSettings:
    """The demo scene and how :func:`run_demo` reconstructs it.

    Attributes:
        size: ``(width, height)`` of the scene's images (px, each >= 1).
        num_views: cameras in the scene (an int >= 2).
        views_per_ref: views per depth map, reference included (an int >= 2).
        planes: coarse depth planes (an even int >= 2).
        device: ``"auto"``, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``
            (:func:`~cvptools.pipeline.infer.resolve_device`).
        threshold: f-score threshold (mm; > 0). The default is 2 mm: at 320x256 a pixel
            covers ~1 mm of surface, so DTU's 0.5 mm (tuned for 1600x1200) would say little.
        overwrite: regenerate the scene and recompute every view.
        progress: progress bars.

    Raises:
        ValueError: naming the field, for a value out of range or of the wrong type.
    """

    size: tuple[int, int] = DEMO_SIZE
    num_views: int = DEMO_VIEWS
    views_per_ref: int = 5
    planes: int = 96
    device: str = "auto"
    threshold: float = 2.0
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        try:
            w, h = self.size
            size = (check_int(w, "size", 1), check_int(h, "size", 1))
        except (TypeError, ValueError):
            raise ValueError(f"size must be (width, height) in px, each >= 1, "
                             f"got {self.size!r}") from None
        object.__setattr__(self, "size", size)
        for name in ("num_views", "views_per_ref"):
            object.__setattr__(self, name, check_int(getattr(self, name), name, 2))
        planes = check_int(self.planes, "planes", 2)
        if planes % 2:
            raise ValueError(f"planes must be an even int >= 2, got {planes}")
        object.__setattr__(self, "planes", planes)
        if not isinstance(self.device, str):
            raise ValueError(f"device must be a device name such as 'auto' or 'cpu', "
                             f"got {self.device!r}")
        if isinstance(self.threshold, bool) or not (
                isinstance(self.threshold, (int, float)) and self.threshold > 0):
            raise ValueError(f"threshold must be a number > 0, got {self.threshold!r}")
        object.__setattr__(self, "threshold", float(self.threshold))
        for name in ("overwrite", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")


def _scene_matches(root: Path, seed: int, width: int, height: int, views: int) -> bool:
    meta = root / "scene.json"  # written last by write_scene: its presence = complete scene
    if not meta.is_file():
        return False
    try:
        m = json.loads(meta.read_text())
    except ValueError:
        return False
    return (m.get("seed"), m.get("width"), m.get("height"), m.get("num_views")) == (
        seed, width, height, views)


def render_cloud(ply: str | os.PathLike, png: str | os.PathLike, view=None,
                 window_size: tuple[int, int] = (640, 512)) -> Path:
    """Render a PLY to a PNG with :func:`cvptools.viz.pointcloud.render_point_cloud_png`
    (pyvista off-screen, matplotlib fallback), or a z-buffered splat into ``view`` when the
    viz module is unavailable (an empty cloud gives a blank picture).

    Args:
        ply: the point cloud.
        png: output image (written atomically).
        view: an unbatched or ``(1,)`` :class:`~cvptools.geometry.camera.Camera` to render from.
        window_size: ``(width, height)`` of the picture (px).
    """
    from cvptools.data.ply import read_ply

    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    cloud = read_ply(ply)
    pts, rgb = cloud["xyz"], cloud.get("rgb")
    if view is not None:
        s = window_size[0] / view.width
        view = view.scale(s)
    if not len(pts):  # e.g. a random network: nothing survives fusion; a blank picture
        return _splat(pts, rgb, None, png, window_size)
    try:
        from cvptools.viz.pointcloud import render_point_cloud_png
    except ModuleNotFoundError:
        return _splat(pts, rgb, view, png, window_size)
    return render_point_cloud_png(png, pts, colors=rgb, view=view,
                                  window_size=None if view is not None else window_size)


def _splat(pts, rgb, view, png, window_size) -> Path:
    """Minimal fallback: nearest-point z-buffer projection into ``view``."""
    from cvptools.data.io import write_image

    W, H = window_size
    img = np.ones((H, W, 3))
    if view is not None:
        from cvptools.geometry.camera import Camera

        cam = Camera(view.intrinsics.reshape(1, 3, 3), view.extrinsics.reshape(1, 4, 4),
                     view.height, view.width)
        pix, z = cam.project(torch.as_tensor(pts, dtype=cam.dtype)[None])
        pix, z = pix.reshape(-1, 2).numpy(), z.reshape(-1).numpy()
        u, v = np.round(pix[:, 0] * W / view.width), np.round(pix[:, 1] * H / view.height)
        ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        order = np.argsort(-z[ok])  # far first, near overwrite
        uu, vv = u[ok][order].astype(int), v[ok][order].astype(int)
        col = (rgb[ok][order] / 255.0) if rgb is not None else np.zeros((len(uu), 3))
        img[vv, uu] = col
    write_image(png, img)
    return Path(png)


def demo_table(report) -> str:
    """The short table printed by the demo."""
    rows = {}
    if report.depth:
        d = report.depth
        rows["depth maps"] = {"a": d["mae"], "b": 100 * d["within_1"], "c": 100 * d["within_2"],
                              "d": 100 * d["within_4"]}
    table = format_table(rows, [("a", "MAE [mm]", ".2f"), ("b", "<1mm [%]", ".1f"),
                                ("c", "<2mm [%]", ".1f"), ("d", "<4mm [%]", ".1f")])
    if report.cloud:
        c = report.cloud
        t = c["threshold"]
        rows2 = {"point cloud": {"acc": c["accuracy"], "comp": c["completeness"],
                                 "ov": c["overall"], "f": 100 * c["fscore"]
                                 if c["fscore"] == c["fscore"] else float("nan")}}
        table += "\n\n" + format_table(rows2, [
            ("acc", "acc [mm]", ".3f"), ("comp", "comp [mm]", ".3f"),
            ("ov", "overall [mm]", ".3f"), ("f", f"f-score@{t:g}mm [%]", ".1f")])
    return table


def run_demo(
    out: str | os.PathLike = "cvptools_demo",
    weights: str | os.PathLike | None = None,
    settings: DemoSettings = DemoSettings(),
    *,
    log: Callable[[str], object] = print,
) -> dict:
    """Generate, reconstruct and evaluate the demo scene (module docstring).

    Args:
        out: output folder.
        weights: checkpoint; None = the bundled weights (a clear error when not installed).
        settings: the scene's size and views, planes, device, threshold, resumption and
            progress (:class:`DemoSettings`).
        log: where messages go.

    Returns:
        The metrics dict also written to ``OUT/metrics.json``.

    Raises:
        TypeError: ``settings`` is not a :class:`DemoSettings`.
        FileNotFoundError: when the bundled weights are not installed and no ``weights``.
    """
    from cvptools.data.synthetic import DEMO_SEED, make_scene, write_scene

    if not isinstance(settings, DemoSettings):
        raise TypeError(f"settings must be a DemoSettings, got {type(settings).__name__}")
    num_views, overwrite, progress = settings.num_views, settings.overwrite, settings.progress
    t_start = time.perf_counter()
    if weights is None and not bundled_weights_path().is_file():
        raise FileNotFoundError(
            f"the bundled weights {bundled_weights_path()} are not installed yet; "
            "pass weights= (a checkpoint file)"
        )
    dev = resolve_device(settings.device)
    model = load_model(weights, planes=settings.planes, device=dev)
    out = Path(out)
    width, height = settings.size
    name = f"demo_{DEMO_SEED}"
    scene_dir = out / "scene" / name
    t0 = time.perf_counter()
    if overwrite or not _scene_matches(scene_dir, DEMO_SEED, width, height, num_views):
        log(f"generating the synthetic scene (seed {DEMO_SEED}, {num_views} views, "
            f"{width}x{height}) ...")
        write_scene(scene_dir, make_scene(DEMO_SEED, width, height, num_views,
                                          progress=progress))
    t_scene = time.perf_counter() - t0
    log(f"reconstructing with {'the bundled weights' if weights is None else weights} "
        f"on {dev} ...")
    infer = InferSettings(num_views=settings.views_per_ref, device=dev, overwrite=overwrite,
                          progress=progress,
                          weights_name=None if weights is None else str(weights))
    report = reconstruct_scene(
        scene_dir, out / "recon", model,
        ReconstructSettings(infer, fusion=fusion_params("synthetic"),
                            threshold=settings.threshold),
    )
    from cvptools.data.scene import MVSScene

    ref = MVSScene(out / "recon" / name).load_camera(0)
    png = out / "pointcloud.png"
    t0 = time.perf_counter()
    render_cloud(report.ply, png, view=ref)
    t_render = time.perf_counter() - t0
    metrics = report.to_dict()
    metrics.update({
        "seed": DEMO_SEED, "image_size": [width, height], "scene_views": num_views,
        "scene_seconds": t_scene, "render_seconds": t_render, "picture": str(png),
        "total_seconds": time.perf_counter() - t_start,
    })
    write_json(out / "metrics.json", metrics)
    log("")
    log(demo_table(report))
    log("")
    log(f"{report.num_points} points in {report.ply}; picture {png}; metrics {out / 'metrics.json'}"
        f" ({metrics['total_seconds']:.0f} s)")
    return metrics
