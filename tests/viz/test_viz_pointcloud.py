"""Point-cloud rendering puts the points' colours where the pinhole model projects them."""

from __future__ import annotations

import imageio.v3 as iio
import matplotlib
import numpy as np
import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.viz import (
    frustum_segments,
    pyvista_available,
    render_point_cloud,
    render_point_cloud_png,
)

# A camera with non-square pixels, skew-free, off-centre principal point.
K = np.array([[120.0, 0.0, 70.3], [0.0, 110.0, 40.2], [0.0, 0.0, 1.0]])
E = np.eye(4)
E[:3, 3] = [10.0, -5.0, 20.0]
VIEW = Camera(torch.from_numpy(K), torch.from_numpy(E), 96, 128)
PIXELS = np.array([[10.0, 10.0], [100.0, 20.0], [64.0, 48.0], [30.0, 80.0], [95.0, 85.0]])
DEPTHS = np.array([500.0, 600.0, 700.0, 550.0, 650.0])


def _points(pixels=PIXELS, depths=DEPTHS):
    """World points whose projections in VIEW are ``pixels`` (plain algebra)."""
    rays = np.linalg.solve(K, np.column_stack([pixels, np.ones(len(pixels))]).T).T
    pc = rays / rays[:, 2:] * depths[:, None]
    return (pc - E[:3, 3]) @ E[:3, :3]


def _backends():
    out = [pytest.param("matplotlib", id="matplotlib")]
    reason = "pyvista cannot render off-screen here (no EGL/OpenGL)"
    out.append(pytest.param("pyvista", id="pyvista",
                            marks=pytest.mark.skipif(not pyvista_available(), reason=reason)))
    return out


@pytest.mark.parametrize("backend", _backends())
def test_red_points_land_on_their_projections(backend):
    img = render_point_cloud(_points(), colors="red", view=VIEW, point_size=3, backend=backend)
    assert img.shape == (96, 128, 3) and img.dtype == np.uint8
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    background = (img > 245).all(-1)
    assert (red | background).all()  # nothing else drawn
    want = np.zeros_like(red)
    for u, v in PIXELS.astype(int):
        want[v - 1: v + 2, u - 1: u + 2] = True  # 3 px points centred on the projection
    assert (red == want).all()


@pytest.mark.parametrize("backend", _backends())
def test_window_size_rescales_the_view(backend):
    img = render_point_cloud(_points(), colors=(1.0, 0.0, 0.0), view=VIEW, point_size=1,
                             window_size=(384, 288), backend=backend)
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    # Resized by 3 with the half-pixel rule: u -> 3 (u + 0.5) - 0.5 = 3 u + 1.
    want = np.zeros_like(red)
    for u, v in PIXELS.astype(int):
        want[3 * v + 1, 3 * u + 1] = True
    assert (red == want).all()


@pytest.mark.parametrize("backend", _backends())
def test_scalars_and_per_point_colours(backend):
    pts = _points(PIXELS[:2], DEPTHS[:2])
    img = render_point_cloud(pts, scalars=np.array([0.0, 1.0]), clim=(0.0, 1.0), view=VIEW,
                             point_size=5, backend=backend, scalar_label="error [mm]")
    viridis = (np.array(matplotlib.colormaps["viridis"]([0.0, 1.0]))[:, :3] * 255)
    for (u, v), c in zip(PIXELS[:2].astype(int), viridis):
        np.testing.assert_allclose(img[v, u], c, atol=3)
    cols = np.array([[0.2, 0.4, 0.6], [1.0, 0.0, 0.0]])
    img = render_point_cloud(pts, colors=cols, view=VIEW, point_size=5, backend=backend)
    for (u, v), c in zip(PIXELS[:2].astype(int), cols * 255):
        np.testing.assert_allclose(img[v, u], c, atol=2)


def test_frustum_corners_project_to_image_corners():
    seg = frustum_segments(VIEW, depth=50.0)
    assert seg.shape == (1, 8, 2, 3)
    centre = -E[:3, :3].T @ E[:3, 3]
    np.testing.assert_allclose(seg[0, :4, 0], np.tile(centre, (4, 1)), atol=1e-9)
    corners = seg[0, :4, 1]
    pc = corners @ E[:3, :3].T + E[:3, 3]
    np.testing.assert_allclose(pc[:, 2], 50.0)
    ph = pc @ K.T
    np.testing.assert_allclose(ph[:, :2] / ph[:, 2:],
                               [[-0.5, -0.5], [127.5, -0.5], [127.5, 95.5], [-0.5, 95.5]],
                               atol=1e-9)
    # The rectangle edges close the loop.
    np.testing.assert_allclose(seg[0, 4:, 0], corners)
    np.testing.assert_allclose(seg[0, 4:, 1], np.roll(corners, -1, axis=0))


def test_png_always_written(tmp_path, monkeypatch):
    import cvptools.viz.pointcloud as pc

    def broken(*args, **kwargs):
        raise RuntimeError("no OpenGL")

    monkeypatch.setattr(pc, "_render_pyvista", broken)
    monkeypatch.setattr(pc, "_warned", False)
    path = tmp_path / "sub" / "cloud.png"
    with pytest.warns(RuntimeWarning, match="matplotlib fallback"):
        out = render_point_cloud_png(path, _points(), colors="red", view=VIEW,
                                     cameras=VIEW, backend="auto")
    assert out == path and path.is_file()
    img = iio.imread(path)
    assert img.shape[:2] == (96, 128)
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    for u, v in PIXELS.astype(int):
        assert red[v, u]
    assert not list(tmp_path.glob("sub/.*"))  # no temporary files left behind


def test_isometric_fallback_and_errors(tmp_path):
    pts = np.random.default_rng(0).random((200, 3)) * 100
    img = render_point_cloud(pts, colors="red", cameras=VIEW, window_size=(160, 120),
                             backend="matplotlib")
    assert img.shape == (120, 160, 3)
    assert ((img[..., 0] > 200) & (img[..., 1] < 60)).sum() > 50
    with pytest.raises(ValueError, match="points"):
        render_point_cloud(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="backend"):
        render_point_cloud(pts, backend="opengl")
    with pytest.raises(ValueError, match="colors"):
        render_point_cloud(pts, colors=np.zeros((3, 3)))
