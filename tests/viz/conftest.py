"""Small hand-built rigs and numpy geometry for the viz tests (independent of cvptools.geometry).

Truth here is plain matrix algebra: pixels back-projected with ``K^-1`` and ``R^T``, points
projected with ``K (R X + t)``, epipolar directions by finite differences of two projections.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cvptools.geometry.camera import Camera


def look_at(center, target, down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World-to-camera ``(4, 4)`` (OpenCV axes) looking from ``center`` at ``target``."""
    center, target, down = (np.asarray(a, dtype=np.float64) for a in (center, target, down))
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, z])
    E[:3, 3] = -E[:3, :3] @ center
    return E


class Rig:
    """Numpy cameras ``K (V, 3, 3)``, ``E (V, 4, 4)`` of one image size, with helpers."""

    def __init__(self, K: np.ndarray, E: np.ndarray, height: int, width: int) -> None:
        self.K, self.E, self.height, self.width = K, E, height, width

    def camera(self, i: int, level: int = 0) -> Camera:
        """View ``i`` as an unbatched :class:`Camera` at pyramid ``level`` (K scaled by hand)."""
        K = self.level_K(i, level)
        s = 2**level
        return Camera(torch.from_numpy(K), torch.from_numpy(self.E[i].copy()),
                      self.height // s, self.width // s)

    def level_K(self, i: int, level: int) -> np.ndarray:
        """``K`` of view ``i`` at ``level``: ``f' = s f``, ``c' = s (c + 0.5) - 0.5``."""
        s = 0.5**level
        K = self.K[i].copy()
        K[:2, :2] *= s
        K[:2, 2] = s * (K[:2, 2] + 0.5) - 0.5
        return K

    def ray_point(self, i: int, pixel, depth, level: int = 0) -> np.ndarray:
        """World point(s) of view ``i``'s pixel at camera-frame depth (broadcasts)."""
        K = self.level_K(i, level)
        R, t = self.E[i, :3, :3], self.E[i, :3, 3]
        p = np.array([pixel[0], pixel[1], 1.0])
        ray = np.linalg.solve(K, p)
        ray = ray / ray[2]
        pc = np.multiply.outer(np.atleast_1d(depth), ray)  # (n, 3) camera frame
        return (pc - t) @ R  # R^T (x - t)

    def project(self, i: int, X: np.ndarray, level: int = 0) -> np.ndarray:
        """Pixels ``(n, 2)`` of world points ``(n, 3)`` in view ``i``."""
        K = self.level_K(i, level)
        pc = X @ self.E[i, :3, :3].T + self.E[i, :3, 3]
        ph = pc @ K.T
        return ph[:, :2] / ph[:, 2:]


@pytest.fixture
def rig() -> Rig:
    """Three cameras 600-700 units from the origin, 64x48 px, off-centre principal points."""
    height, width = 48, 64
    centers = [(0.0, -40.0, -650.0), (120.0, -20.0, -620.0), (-90.0, 60.0, -700.0)]
    Ks, Es = [], []
    for i, c in enumerate(centers):
        f = 90.0 + 7.0 * i
        Ks.append(np.array([[f, 0.0, 31.5 + 0.7 * i], [0.0, f * 1.02, 23.5 - 0.4 * i],
                            [0.0, 0.0, 1.0]]))
        Es.append(look_at(c, (5.0 * i, 0.0, 0.0), down=(0.05 * i, 1.0, 0.0)))
    return Rig(np.stack(Ks), np.stack(Es), height, width)


def bisect_depth(f, lo: np.ndarray, hi: np.ndarray, iters: int = 80) -> np.ndarray:
    """Roots of a monotone vectorised ``f`` bracketed by ``[lo, hi]`` (bisection)."""
    lo, hi = lo.copy(), hi.copy()
    flo = f(lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        fm = f(mid)
        left = np.sign(fm) == np.sign(flo)
        lo = np.where(left, mid, lo)
        flo = np.where(left, fm, flo)
        hi = np.where(left, hi, mid)
    return 0.5 * (lo + hi)
