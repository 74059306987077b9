"""Procedural DTU-like scenes with exact ground truth (the package's embedded default data).

A scene is an object cluster around the origin (boxes, spheres, a ground plane with a relief
height field, a backdrop of vertical panels with their own reliefs), textured with skimage
photographs and multi-octave value noise, lit by a Lambertian directional light plus ambient,
and seen by a DTU-like rig: cameras on a sphere cap 560-680 mm from the cluster, focal length
scaled from DTU's 2892 px at 1600 px width, so depths fall in about 450-950 mm. Units are mm.
World axes: z up, the ground is ``z = 0`` (plus relief), cameras look from the ``-y`` side.

Everything is rendered by a pure-torch ray caster (:mod:`cvptools.data._raycast`): depths are
exact (float64 intersections, stored float32), images are supersampled and mip-mapped.

Determinism: the content comes from ``seed`` and the cameras from ``rig_seed`` through their
own seeded generators (never a global RNG), so the same arguments give identical arrays. Seed
ranges of the splits are disjoint: :data:`TRAIN_SEEDS`, :data:`VAL_SEEDS`, :data:`TEST_SEEDS`,
and :data:`DEMO_SEED` lies in none of them.

Example:
    >>> scene = make_scene(0, width=80, height=64, num_views=3, point_spacing=None)
    >>> scene.images.shape, scene.depths.shape
    (torch.Size([3, 3, 64, 80]), torch.Size([3, 64, 80]))
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cvptools._atomic import atomic_write_text
from cvptools.data._raycast import (
    Box,
    Light,
    Plane,
    Sphere,
    Texture,
    make_texture,
    render_depth,
    render_views,
    surface_attributes,
)
from cvptools.geometry.camera import Camera, look_at, scale_intrinsics

__all__ = [
    "SyntheticScene",
    "make_scene",
    "write_scene",
    "make_dataset",
    "pair_score",
    "TRAIN_SEEDS",
    "VAL_SEEDS",
    "TEST_SEEDS",
    "DEMO_SEED",
    "DTU_RIG_SEED",
    "DTU_FOCAL",
    "NUM_DEPTH",
    "SPLIT_SEEDS",
]

#: Seeds of the training scenes.
TRAIN_SEEDS = range(0, 10000)
#: Seeds of the validation scenes.
VAL_SEEDS = range(10000, 11000)
#: Seeds of the test scenes.
TEST_SEEDS = range(20000, 21000)
#: The demo scene's seed: in no split, never used for training.
DEMO_SEED = 31337
#: Split name -> seed range.
SPLIT_SEEDS = {"train": TRAIN_SEEDS, "val": VAL_SEEDS, "test": TEST_SEEDS}
#: The one camera rig the DTU training layout shares across scans (DTU has a single rig).
DTU_RIG_SEED = 0
#: DTU's focal length (px) at 1600 px image width; scaled with the width.
DTU_FOCAL = 2892.0
#: Depth-plane count written into ``cam.txt`` (MVSNet practice).
NUM_DEPTH = 192
#: Width (px) of the fixed-resolution renders behind visibility, pairs and depth ranges, so
#: the GT point cloud and view selection do not depend on the output resolution.
_VIS_WIDTH = 160

_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "camera",
           "moon", "coins", "hubble_deep_field", "immunohistochemistry", "page", "text", "clock")
_TEX_SIZE = 512


# ------------------------------------------------------------------------------- the scene
@dataclass
class SyntheticScene:
    """A rendered synthetic scene with exact ground truth.

    Attributes:
        images: ``(V, 3, H, W)`` float32 RGB in ``[0, 1]``.
        depths: ``(V, H, W)`` float32 camera-frame z (mm), 0 where no surface (sky).
        masks: ``(V, H, W)`` bool, valid depth.
        intrinsics: ``(V, 3, 3)`` float64 ``K`` (px, integer pixel centres).
        extrinsics: ``(V, 4, 4)`` float64 world-to-camera (OpenCV axes).
        depth_min, depth_max: ``(V,)`` float64 depth range per view (true depths plus a
            margin of 4% of the span, at least 5 mm).
        pairs: ``{ref: [(src, score), ...]}`` best first (see :func:`pair_score`).
        points: ``(N, 3)`` float32 GT points on the visible surfaces inside ``bounds``.
        point_colors: ``(N, 3)`` float32 albedo in ``[0, 1]``.
        point_normals: ``(N, 3)`` float32 unit normals.
        bounds: ``(2, 3)`` float64 min/max corner of the evaluated region (mm).
        lights: one :class:`~cvptools.data._raycast.Light` per view.
        seed, rig_seed: the generator seeds.
        point_spacing: spacing (mm) of the GT point grid, None when no points were sampled.
    """

    images: torch.Tensor
    depths: torch.Tensor
    masks: torch.Tensor
    intrinsics: torch.Tensor
    extrinsics: torch.Tensor
    depth_min: torch.Tensor
    depth_max: torch.Tensor
    pairs: dict[int, list[tuple[int, float]]]
    points: torch.Tensor
    point_colors: torch.Tensor
    point_normals: torch.Tensor
    bounds: torch.Tensor
    lights: list[Light] = field(default_factory=list)
    seed: int = 0
    rig_seed: int = 0
    point_spacing: float | None = None

    @property
    def num_views(self) -> int:
        """``V``."""
        return self.images.shape[0]

    @property
    def height(self) -> int:
        """``H`` (px)."""
        return self.images.shape[-2]

    @property
    def width(self) -> int:
        """``W`` (px)."""
        return self.images.shape[-1]

    def __repr__(self) -> str:
        return (f"SyntheticScene(seed={self.seed}, rig_seed={self.rig_seed}, "
                f"views={self.num_views}, size={self.width}x{self.height}, "
                f"points={self.points.shape[0]}, device={self.images.device})")

    def cameras(self, dtype: torch.dtype = torch.float32) -> Camera:
        """All views as one :class:`~cvptools.geometry.camera.Camera` of batch shape ``(V,)``."""
        return Camera(self.intrinsics.to(dtype), self.extrinsics.to(dtype), self.height,
                      self.width)

    def depth_interval(self, num_depth: int = NUM_DEPTH) -> torch.Tensor:
        """``(V,)`` plane spacing ``(depth_max - depth_min) / num_depth`` (the ``cam.txt``
        convention ``depth_max = depth_min + num_depth * interval``)."""
        return (self.depth_max - self.depth_min) / num_depth


# ------------------------------------------------------------------------------- textures
@functools.cache
def _photo(name: str) -> np.ndarray:
    """A skimage photograph as float32 ``(h, w)`` or ``(h, w, 3)`` in ``[0, 1]`` (cached)."""
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    img = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else 1.0)
    img.setflags(write=False)
    return img


def _noise(gen: torch.Generator, channels: int, size: int, first: int = 2,
           persistence: float = 0.6) -> torch.Tensor:
    """Multi-octave value noise ``(channels, size, size)`` normalised to ``[0, 1]``.

    Built coarse to fine: a random ``first x first`` lattice, then repeatedly upsampled x2
    (bicubic) and a finer random lattice added with amplitude ``persistence^k``, down to
    one value per texel.
    """
    out = torch.rand(1, channels, first, first, generator=gen)
    amp, n = 1.0, first
    while n < size:
        n = min(2 * n, size)
        amp *= persistence
        out = F.interpolate(out, size=(n, n), mode="bicubic", align_corners=False)
        out = out + amp * torch.rand(1, channels, n, n, generator=gen)
    out = out[0]
    lo = out.amin(dim=(1, 2), keepdim=True)
    hi = out.amax(dim=(1, 2), keepdim=True)
    return (out - lo) / (hi - lo).clamp(min=1e-6)


def _normalise_albedo(img: torch.Tensor) -> torch.Tensor:
    """Stretch to the 1-99% range, then map into ``[0.06, 0.94]``: no black, no white."""
    flat = img.flatten()
    sample = flat[:: max(1, flat.numel() // 20000)].sort().values
    lo, hi = sample[int(0.01 * (sample.numel() - 1))], sample[int(0.99 * (sample.numel() - 1))]
    return 0.06 + 0.88 * ((img - lo) / (hi - lo).clamp(min=1e-3)).clamp(0, 1)


def _random_color(rng: np.random.Generator) -> torch.Tensor:
    return torch.tensor(rng.uniform(0.05, 1.0, 3), dtype=torch.float32)


def _make_texture_image(rng: np.random.Generator, gen: torch.Generator, kind: str
                        ) -> torch.Tensor:
    """One ``(3, 512, 512)`` albedo texture: a photograph or procedural noise."""
    S = _TEX_SIZE
    detail = _noise(gen, 1, S, first=16, persistence=0.85)
    if kind == "photo":
        name = _PHOTOS[int(rng.integers(len(_PHOTOS)))]
        photo = _photo(name)
        h, w = photo.shape[:2]
        ch, cw = int(h * rng.uniform(0.55, 1.0)), int(w * rng.uniform(0.55, 1.0))
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        crop = torch.from_numpy(np.ascontiguousarray(photo[y0:y0 + ch, x0:x0 + cw]))
        crop = crop[None] if crop.ndim == 2 else crop.permute(2, 0, 1)
        img = F.interpolate(crop[None], size=(S, S), mode="bilinear", antialias=True,
                            align_corners=False)[0]
        if img.shape[0] == 1:  # grey photo: tint between two random colours
            a, b = _random_color(rng), _random_color(rng)
            img = a[:, None, None] + img * (b - a)[:, None, None]
        img = img * (0.75 + 0.5 * detail)
    elif kind == "marble":
        n = _noise(gen, 2, S, first=2)
        x = torch.linspace(0, 1, S)[None, :] * math.cos(rng.uniform(0, math.pi)) + \
            torch.linspace(0, 1, S)[:, None] * math.sin(rng.uniform(0, math.pi))
        stripes = 0.5 + 0.5 * torch.sin(2 * math.pi * rng.uniform(3, 9) * x + 7.0 * n[0])
        a, b = _random_color(rng), _random_color(rng)
        img = a[:, None, None] + stripes[None] * (b - a)[:, None, None]
        img = img * (0.7 + 0.6 * detail) * (0.8 + 0.4 * n[1:2])
    else:  # "noise": palette mix of two noise fields
        n = _noise(gen, 3, S, first=int(rng.choice([2, 4, 8])), persistence=0.72)
        a, b, c = _random_color(rng), _random_color(rng), _random_color(rng)
        img = (a[:, None, None] + n[0:1] * (b - a)[:, None, None]
               + (n[1:2] - 0.5) * c[:, None, None])
        img = img * (0.75 + 0.5 * detail) * (0.7 + 0.6 * n[2:3])
    return _normalise_albedo(img)


# ---------------------------------------------------------------------------------- world
@dataclass
class _World:
    prims: list
    textures: list[Texture]
    bounds: torch.Tensor
    sky: float


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_axis(axis: np.ndarray, a: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def _build_world(seed: int, device=None, textures: bool = True) -> _World:
    """The scene content of ``seed``: primitives, textures (skipped, i.e. an empty list, when
    ``textures`` is False: geometry only), evaluation bounds."""
    rng = np.random.default_rng([int(seed), 1])
    gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    prims: list = []
    kinds: list[str] = []

    # Stage: a ground disc z = 0 with a relief (a height field) and a backdrop of three
    # vertical panels (the back of an octagon around the cluster, facing it, some with reliefs);
    # above the panels is sky (no depth). The backdrop keeps every depth below ~950 mm. The
    # panels stop 5 mm below the ground, which is flat there (the relief stays inside r 230).
    apothem = rng.uniform(230.0, 270.0)
    top = rng.uniform(260.0, 420.0)
    half_w = apothem * math.tan(math.pi / 8)
    k = int(rng.integers(3, 7))
    ang, rad = rng.uniform(0, 2 * math.pi, k), 150.0 * np.sqrt(rng.uniform(0, 1, k))
    bumps = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(35, 80, k),
                      rng.uniform(-0.4, 1.0, k) * 22.0], 1)
    prims.append(Plane(_t64([0, 0, 0]), _t64([1, 0, 0]), _t64([0, 1, 0]), _t64([0, 0, 1]),
                       _t64(bumps), (-math.inf, math.inf, -math.inf, math.inf), texture=0,
                       uv_offset=tuple(rng.uniform(0, 1, 2)),
                       radius=apothem / math.cos(math.pi / 8)))
    kinds.append("photo" if rng.uniform() < 0.7 else "noise")
    for phi in np.radians([45.0, 90.0, 135.0]):
        c, s = math.cos(phi), math.sin(phi)
        k = int(rng.integers(1, 3)) if rng.uniform() < 0.6 else 0
        radius = rng.uniform(30, min(70.0, half_w - 5.0), k)
        bumps = np.stack([rng.uniform(-half_w + radius, half_w - radius),
                          rng.uniform(radius + 10.0, top - radius - 5.0),
                          radius, rng.uniform(8, 25, k)], 1) if k else np.zeros((0, 4))
        prims.append(Plane(_t64([apothem * c, apothem * s, 0]), _t64([-s, c, 0]),
                           _t64([0, 0, 1]), _t64([-c, -s, 0]), _t64(bumps),
                           (-half_w * 1.002, half_w * 1.002, -5.0, top),
                           texture=len(kinds), uv_offset=tuple(rng.uniform(0, 1, 2))))
        kinds.append("photo" if rng.uniform() < 0.6 else "marble")

    # Object cluster: boxes (some stacked) and spheres (some floating), placed by rejection.
    n_box, n_sph = int(rng.integers(2, 5)), int(rng.integers(2, 5))
    placed: list[tuple[float, float, float]] = []  # (x, y, footprint radius)
    order = ["box"] * n_box + ["sphere"] * n_sph
    rng.shuffle(order)
    corners_all = []
    for kind in order:
        if kind == "box":
            half = np.array([rng.uniform(14, 40), rng.uniform(14, 40), rng.uniform(12, 55)])
            foot = float(np.hypot(half[0], half[1]))
        else:
            r = rng.uniform(15, 42)
            foot = r
        for _ in range(50):
            rad, ang = 100.0 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
            x, y = rad * math.cos(ang), rad * math.sin(ang)
            if all(math.hypot(x - px, y - py) > 0.75 * (foot + pr) for px, py, pr in placed):
                break
        placed.append((x, y, foot))
        tex = len(kinds)
        kinds.append(str(rng.choice(["photo", "noise", "marble"], p=[0.5, 0.3, 0.2])))
        off = tuple(rng.uniform(0, 1, 2))
        if kind == "box":
            tilt_axis = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a), 0.0])
            Rw = _rot_axis(tilt_axis, math.radians(rng.uniform(-8, 8))) @ _rot_z(
                rng.uniform(0, math.pi))
            axes = Rw.T  # rows = local axes in world
            signs = np.array([[i, j, kk] for i in (-1, 1) for j in (-1, 1) for kk in (-1, 1)])
            corners = (signs * half) @ axes
            zc = -corners[:, 2].min() - 3.0  # sink 3 mm into the ground
            center = np.array([x, y, zc])
            prims.append(Box(_t64(center), _t64(axes), _t64(half), tex, off))
            corners_all.append(corners + center)
            if rng.uniform() < 0.35:  # a smaller box on top
                top_z = center[2] + corners[:, 2].max()  # highest corner of the base box
                h2 = np.array([half[0] * rng.uniform(0.4, 0.8), half[1] * rng.uniform(0.4, 0.8),
                               rng.uniform(8, 25)])
                ax2 = _rot_z(rng.uniform(0, math.pi)).T @ axes
                c2 = np.array([x, y, top_z + h2[2] - 2.0])
                prims.append(Box(_t64(c2), _t64(ax2), _t64(h2), len(kinds), off))
                kinds.append(str(rng.choice(["photo", "noise", "marble"])))
                corners_all.append((signs * h2) @ ax2 + c2)
        else:
            float_up = rng.uniform(15, 60) if rng.uniform() < 0.3 else -3.0
            center = np.array([x, y, r + float_up])
            axes = _rot_axis(rng.normal(size=3), rng.uniform(0, math.pi))
            prims.append(Sphere(_t64(center), float(r), _t64(axes), tex, off))
            corners_all.append(np.array([center - r, center + r]))

    pts = np.concatenate(corners_all, 0)
    ground_lo = float(prims[0].bumps[:, 3].clamp(max=0).sum()) if prims[0].bumps.numel() else 0.0
    lo = np.array([pts[:, 0].min() - 30, pts[:, 1].min() - 30, min(ground_lo, -3.0) - 1.0])
    lim = apothem - 40.0
    lo[:2] = np.maximum(lo[:2], -lim)
    hi = np.array([min(pts[:, 0].max() + 30, lim), min(pts[:, 1].max() + 30, lim),
                   pts[:, 2].max() + 5.0])
    sky = float(rng.uniform(0.04, 0.15))
    texs = []
    for kind in kinds if textures else []:  # last: geometry does not depend on textures
        img = _make_texture_image(rng, gen, kind)
        texs.append(make_texture(img, tile=float(rng.uniform(80, 200))))
    if device is not None:
        texs = [t.to(device) for t in texs]
    return _World(prims, texs, _t64(np.stack([lo, hi])), sky)


# ------------------------------------------------------------------------------------ rig
def _look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera ``(4, 4)`` of a camera at ``position`` looking at ``target`` (z up),
    rolled by ``roll`` radians about its optical axis."""
    E = look_at(_t64(position), _t64(target), _t64(np.array([0.0, 0.0, -1.0]))).numpy()
    c, s = math.cos(roll), math.sin(roll)
    roll_3 = np.eye(4)
    roll_3[:2, :2] = [[c, s], [-s, c]]
    return roll_3 @ E


def _rig_layout(num_views: int) -> list[tuple[float, float]]:
    """(elevation, azimuth) in degrees, rows on a sphere cap, serpentine like DTU's ids."""
    n_rows = max(1, round(math.sqrt(num_views / 2)))
    counts = [num_views // n_rows + (1 if i < num_views % n_rows else 0) for i in range(n_rows)]
    out = []
    for i, c in enumerate(counts):
        el = 48.0 + min(9.0, 36.0 / max(n_rows - 1, 1)) * (i - (n_rows - 1) / 2)
        step = min(10.0, 90.0 / max(c - 1, 1))
        az = [step * (j - (c - 1) / 2) for j in range(c)]
        out += [(el, a) for a in (az if i % 2 == 0 else az[::-1])]
    return out


def _build_rig(rig_seed: int, num_views: int, width: int, height: int):
    """``K`` ``(V, 3, 3)`` and world-to-camera ``E`` ``(V, 4, 4)`` float64 of the DTU-like rig.

    Random draws are size independent (jitters are fractions of the image size), so one
    ``rig_seed`` gives the same rig at every resolution.
    """
    rng = np.random.default_rng([int(rig_seed), 2])
    focal = DTU_FOCAL * width / 1600.0 * rng.uniform(0.99, 1.01)
    Ks, Es = [], []
    for el, az in _rig_layout(num_views):
        j = rng.uniform(-1, 1, 10)
        el_r, az_r = math.radians(el + 1.5 * j[0]), math.radians(az + 1.5 * j[1])
        dist = 620.0 + 60.0 * j[2]
        target = np.array([8.0 * j[3], 8.0 * j[4], 35.0 + 8.0 * j[5]])
        pos = target + dist * np.array([math.cos(el_r) * math.sin(az_r),
                                        -math.cos(el_r) * math.cos(az_r), math.sin(el_r)])
        Es.append(_look_at(pos, target, math.radians(3.0 * j[6])))
        K = np.array([[focal * (1 + 0.002 * j[7]), 0.0, (width - 1) / 2 + 0.01 * width * j[8]],
                      [0.0, focal * (1 + 0.002 * j[7]), (height - 1) / 2 + 0.01 * height * j[9]],
                      [0.0, 0.0, 1.0]])
        Ks.append(K)
    return _t64(np.stack(Ks)), _t64(np.stack(Es))


def _lights(seed: int, num_views: int, variation: bool) -> list[Light]:
    """One light per view: a base light, jittered per view when ``variation``."""
    rng = np.random.default_rng([int(seed), 3])
    base_el, base_az = rng.uniform(35, 75), rng.uniform(0, 360)
    base_i, base_a = rng.uniform(0.6, 0.8), rng.uniform(0.28, 0.4)
    out = []
    for _ in range(num_views):
        j = rng.uniform(-1, 1, 4)
        if not variation:
            j[:] = 0
        el = math.radians(base_el + 20 * j[0])
        az = math.radians(base_az + 60 * j[1])
        direction = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
        out.append(Light(direction, float(base_i * (1 + 0.25 * j[2])),
                         float(base_a * (1 + 0.1 * j[3]))))
    return out


def _dtu_lights(seed: int, num_lights: int = 7) -> list[Light]:
    """``num_lights`` global light conditions of a scan (fixed across views, like DTU)."""
    rng = np.random.default_rng([int(seed), 4])
    az0 = rng.uniform(0, 360)
    out = []
    for k in range(num_lights):
        el = math.radians(rng.uniform(30, 80))
        az = math.radians(az0 + 360.0 * k / num_lights + rng.uniform(-20, 20))
        direction = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
        out.append(Light(direction, float(rng.uniform(0.5, 0.85)), float(rng.uniform(0.25, 0.4))))
    return out


# ----------------------------------------------------------------------- pairs, GT points
def pair_score(theta_deg: torch.Tensor, theta0: float = 5.0, sigma1: float = 1.0,
               sigma2: float = 10.0) -> torch.Tensor:
    """MVSNet's view-selection weight of a triangulation angle (docs/design.md section 5).

    ``exp(-(θ-θ0)^2 / (2 σ1^2))`` for ``θ <= θ0`` else ``exp(-(θ-θ0)^2 / (2 σ2^2))``: angles
    of about 4-15 degrees score best.
    """
    sigma = torch.where(theta_deg <= theta0, sigma1, sigma2)
    return torch.exp(-((theta_deg - theta0) ** 2) / (2 * sigma**2))


def _centers(E: torch.Tensor) -> torch.Tensor:
    return -(E[..., :3, :3].transpose(-1, -2) @ E[..., :3, 3:])[..., 0]


def _project(K, E, X):
    """Pixels ``(N, 2)`` and depth ``(N,)`` of world points ``X`` ``(N, 3)`` in one view."""
    pc = X @ E[:3, :3].T + E[:3, 3]
    z = pc[:, 2]
    uv = (pc[:, :2] / z.clamp(min=1e-9)[:, None]) * K.diagonal()[:2] + K[:2, 2]
    return uv, z


def _lookup(depth: torch.Tensor, uv: torch.Tensor):
    """Nearest-pixel indices and inside-image flag of pixels ``uv`` ``(N, 2)``."""
    H, W = depth.shape
    ui, vi = uv[:, 0].round().long(), uv[:, 1].round().long()
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    return ui.clamp(0, W - 1), vi.clamp(0, H - 1), inside


def _pairs(K, E, depths, max_sources: int = 10, stride: int = 8):
    """View selection from the (visibility-resolution) depth maps.

    For each reference, pixels on a ``stride`` grid are back-projected; a source scores
    ``sum pair_score(angle)`` over those of the points it sees unoccluded (its depth map
    agrees within 1%). Returns ``{ref: [(src, score), ...]}`` best first.
    """
    V, H, W = depths.shape
    C = _centers(E)
    out: dict[int, list[tuple[int, float]]] = {}
    vs, us = torch.meshgrid(torch.arange(0, H, stride), torch.arange(0, W, stride), indexing="ij")
    for r in range(V):
        d = depths[r, vs, us].reshape(-1).double()
        ok = d > 0
        pix = torch.stack([us.reshape(-1)[ok], vs.reshape(-1)[ok], torch.ones_like(d[ok])], 1)
        cam = (pix.double() @ torch.linalg.inv(K[r]).T) * d[ok, None]
        X = (cam - E[r, :3, 3]) @ E[r, :3, :3]
        scores = []
        for s in range(V):
            if s == r:
                continue
            uv, z = _project(K[s], E[s], X)
            ui, vi, inside = _lookup(depths[s], uv)
            ds = depths[s][vi, ui].double()
            seen = inside & (z > 0) & ((ds - z).abs() < 0.01 * z)
            a, b = C[r] - X[seen], C[s] - X[seen]
            cosang = (a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1))
            theta = torch.rad2deg(torch.arccos(cosang.clamp(-1, 1)))
            scores.append((s, float(pair_score(theta).sum())))
        scores.sort(key=lambda x: (-x[1], x[0]))
        out[r] = scores[:max_sources]
    return out


def _grid(lo: float, hi: float, step: float) -> torch.Tensor:
    """Multiples of ``step`` in ``[lo, hi]`` (a global lattice: independent of the bounds)."""
    return torch.arange(math.ceil(lo / step), math.floor(hi / step) + 1,
                        dtype=torch.float64) * step


def _surface_samples(world: _World, spacing: float):
    """GT samples on every primitive inside the bounds: points, normals, primitive, face."""
    lo, hi = world.bounds[0], world.bounds[1]
    signs = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)],
                         dtype=torch.float64)
    corners = lo + signs * (hi - lo)
    pts, nrm, pid, face = [], [], [], []
    for i, p in enumerate(world.prims):
        if isinstance(p, Plane):
            q = (corners - p.origin) @ p.axes.T
            hmin = float(p._box[0][2]) if p._box is not None else 0.0
            hmax = float(p._box[1][2]) if p._box is not None else 0.0
            if q[:, 2].min() > hmax or q[:, 2].max() < hmin:
                continue  # the bounds do not reach this plane
            s0, s1, t0, t1 = p.extent
            ss = _grid(max(float(q[:, 0].min()), s0), min(float(q[:, 0].max()), s1), spacing)
            ts = _grid(max(float(q[:, 1].min()), t0), min(float(q[:, 1].max()), t1), spacing)
            S, T = torch.meshgrid(ss, ts, indexing="ij")
            S, T = S.reshape(-1), T.reshape(-1)
            m = p._in_extent(S, T)
            S, T = S[m], T[m]
            h = p.height(S, T)
            X = p.origin + S[:, None] * p.e1 + T[:, None] * p.e2 + h[:, None] * p.normal
            n, _ = p.surface(X)
            f = torch.zeros(X.shape[0], dtype=torch.long)
        elif isinstance(p, Box):
            Xs, ns, fs = [], [], []
            for axis in range(3):
                a, b = (axis + 1) % 3, (axis + 2) % 3
                ga = _grid(-float(p.half[a]), float(p.half[a]), spacing)
                gb = _grid(-float(p.half[b]), float(p.half[b]), spacing)
                A_, B_ = torch.meshgrid(ga, gb, indexing="ij")
                for sign in (-1.0, 1.0):
                    q = torch.zeros(A_.numel(), 3, dtype=torch.float64)
                    q[:, axis] = sign * p.half[axis]
                    q[:, a], q[:, b] = A_.reshape(-1), B_.reshape(-1)
                    Xs.append(p.center + q @ p.axes)
                    ns.append((sign * p.axes[axis]).expand(q.shape[0], 3))
                    fs.append(torch.full((q.shape[0],), axis, dtype=torch.long))
            X, n, f = torch.cat(Xs), torch.cat(ns), torch.cat(fs)
        else:
            count = max(8, round(4 * math.pi * p.radius**2 / spacing**2))
            k = torch.arange(count, dtype=torch.float64) + 0.5
            zc = 1 - 2 * k / count
            phi = k * math.pi * (3 - math.sqrt(5))
            rr = (1 - zc * zc).sqrt()
            n = torch.stack([rr * phi.cos(), rr * phi.sin(), zc], 1)
            X = p.center + p.radius * n
            f = torch.zeros(count, dtype=torch.long)
        keep = ((X >= lo) & (X <= hi)).all(1)
        pts.append(X[keep])
        nrm.append(n[keep])
        pid.append(torch.full((int(keep.sum()),), i, dtype=torch.long))
        face.append(f[keep])
    return torch.cat(pts), torch.cat(nrm), torch.cat(pid), torch.cat(face)


def _gt_points(world: _World, K_vis, E, vis_depths, vis_pids, spacing: float):
    """GT points seen by at least one view (front facing, same primitive at the nearest
    visibility pixel, depth within 1%), with albedo colours and normals."""
    X, n, pid, face = _surface_samples(world, spacing)
    C = _centers(E)
    # Cheap culls first: object points under the ground, points facing no camera.
    ground = world.prims[0]
    keep = (pid == 0) | (X[:, 2] >= ground.height(X[:, 0], X[:, 1]) - 1e-6)
    Xf, nf = X.float(), n.float()
    facing = torch.zeros_like(keep)
    for c0 in range(0, X.shape[0], 1 << 17):
        sl = slice(c0, c0 + (1 << 17))
        facing[sl] = ((nf[sl] @ C.float().T) > (nf[sl] * Xf[sl]).sum(1, keepdim=True)).any(1)
    rest = (keep & facing).nonzero().squeeze(1)  # candidates not seen yet
    visible = torch.zeros(X.shape[0], dtype=torch.bool)
    Kf, Ef, Cf = K_vis.float(), E.float(), C.float()
    for v in range(E.shape[0]):
        Xr, nr = Xf[rest], nf[rest]
        uv, z = _project(Kf[v], Ef[v], Xr)
        ui, vi, inside = _lookup(vis_depths[v], uv)
        seen = inside & (z > 0) & (vis_pids[v][vi, ui] == pid[rest])
        seen &= ((Cf[v] - Xr) * nr).sum(1) > 0  # front facing
        seen &= (vis_depths[v][vi, ui] - z).abs() < 0.01 * z
        visible[rest[seen]] = True
        rest = rest[~seen]  # each point needs one view only
    X, n, pid, face = X[visible], n[visible], pid[visible], face[visible]
    # Albedo of the point's neighbourhood: the mip level of a footprint of one spacing.
    dev = world.textures[0].atlas.device
    colors, _ = surface_attributes(world.prims, world.textures, X.to(dev),
                                   torch.full((X.shape[0],), spacing, dtype=X.dtype, device=dev),
                                   pid.to(dev), face.to(dev), -n.to(dev), 1.0)
    return X.float(), colors.cpu(), n.float()


# ---------------------------------------------------------------------------------- render
def _vis_size(width: int, height: int) -> tuple[float, int, int]:
    s = _VIS_WIDTH / width
    return s, _VIS_WIDTH, max(1, round(height * s))


def _depth_range(*depth_sets: torch.Tensor):
    """Per-view ``(lo, hi)`` over the valid depths of all given ``(V, H, W)`` sets, with a
    margin of 4% of the span (at least 5 mm)."""
    lo = torch.stack([torch.where(d > 0, d, torch.inf).flatten(1).amin(1) for d in depth_sets]
                     ).amin(0).double()
    hi = torch.stack([d.flatten(1).amax(1) for d in depth_sets]).amax(0).double()
    margin = (0.04 * (hi - lo)).clamp(min=5.0)
    return (lo - margin).clamp(min=1.0), hi + margin


def _check_size(width: int, height: int, num_views: int) -> None:
    for name, v in (("width", width), ("height", height), ("num_views", num_views)):
        if int(v) != v or int(v) < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")


def _progress_reporter(progress, num_views: int, desc: str):
    """``(report, close)`` for :func:`make_scene`'s ``progress`` (a bool or a callable)."""
    if callable(progress):
        return progress, lambda: None
    if not progress:
        return (lambda stage, done, total: None), lambda: None
    from tqdm.auto import tqdm

    bar = tqdm(total=num_views, desc=desc, unit="view")

    def report(stage: str, done: int, total: int) -> None:
        if stage == "render":
            bar.update(done - bar.n)
        else:
            bar.set_postfix_str(stage if done < total else "")

    return report, bar.close


def make_scene(
    seed: int,
    width: int = 160,
    height: int = 128,
    num_views: int = 49,
    device: torch.device | str | None = None,
    *,
    rig_seed: int | None = None,
    supersample: int = 2,
    adaptive_aa: bool = True,
    light_variation: bool = True,
    point_spacing: float | None = 0.5,
    chunk_rays: int = 1 << 18,
    progress: bool | Callable[[str, int, int], None] = False,
) -> SyntheticScene:
    """Generate and render one synthetic scene.

    Args:
        seed: content seed (objects, textures, lights).
        width, height: image size (px); the focal length is ``2892 * width / 1600`` (DTU's
            field of view), the principal point within 1% of the centre.
        num_views: ``V`` cameras on the sphere cap (49 like DTU; ids ordered row by row).
        device: where to render (default CPU); the outputs stay there.
        rig_seed: camera-rig seed (default ``seed``); fix it to share one rig across scenes.
        supersample: ``s x s`` colour samples per pixel (1 disables); depth is always the
            exact value of the pixel-centre ray.
        adaptive_aa: supersample only pixels where surface or depth changes (the rest is
            already band-limited by mip-mapping); False supersamples every pixel (slower).
        light_variation: jitter light direction and intensity per view (False: one light for
            all views, so every surface point has the same colour in every view).
        point_spacing: GT point-cloud grid spacing (mm); None skips the point cloud.
        chunk_rays: rays cast at once (bounds memory; 1600x1184 works with the default).
        progress: False; True for a tqdm bar over the views; or a callable
            ``progress(stage, done, total)`` told as the work advances, stage by stage:
            ``"build"`` (objects and textures), ``"render"`` (after each group of rendered
            views: ``done`` of ``total`` views), ``"pairs"`` (view selection) and, with
            ``point_spacing``, ``"points"`` (the GT cloud); every stage but ``"render"``
            reports ``done`` 0 at its start and 1 (``total`` 1) at its end.

    Returns:
        A :class:`SyntheticScene` (tensors on ``device``, the point cloud on CPU).

    Raises:
        ValueError: on non-positive sizes, view counts, spacings or supersampling factors.
    """
    _check_size(width, height, num_views)
    if int(supersample) < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")
    if point_spacing is not None and not point_spacing > 0:
        raise ValueError(f"point_spacing must be > 0 mm or None, got {point_spacing!r}")
    rig_seed = int(seed) if rig_seed is None else int(rig_seed)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    report, close = _progress_reporter(progress, num_views, f"scene {seed}")
    report("build", 0, 1)
    world = _build_world(seed, dev)
    report("build", 1, 1)
    K, E = _build_rig(rig_seed, num_views, width, height)
    lights = _lights(seed, num_views, light_variation)
    _, Wv, Hv = _vis_size(width, height)
    K_vis = scale_intrinsics(K, (Wv / width, Hv / height))

    images = torch.empty(num_views, 3, height, width, dtype=torch.float32, device=dev)
    depths = torch.empty(num_views, height, width, dtype=torch.float32, device=dev)
    vis_d = torch.empty(num_views, Hv, Wv, dtype=torch.float32)
    vis_p = torch.empty(num_views, Hv, Wv, dtype=torch.long)
    # Small views are rendered several at a time (fewer, larger tensor operations).
    group = max(1, chunk_rays // (height * width))
    report("render", 0, num_views)
    for g0 in range(0, num_views, group):
        g = slice(g0, min(num_views, g0 + group))
        img, d, pid = render_views(world.prims, world.textures, K[g], E[g], height, width,
                                   [[lt] for lt in lights[g]], supersample=supersample,
                                   adaptive=adaptive_aa, sky=world.sky, device=dev,
                                   chunk_rays=chunk_rays)
        depths[g], images[g] = d.float(), img[:, 0]
        if (Hv, Wv) != (height, width):
            d, pid = render_depth(world.prims, K_vis[g], E[g], Hv, Wv, dtype=torch.float32,
                                  device=dev, chunk_rays=chunk_rays)
        vis_d[g], vis_p[g] = d.float().cpu(), pid.cpu()
        report("render", g.stop, num_views)
    dmin, dmax = _depth_range(depths.cpu(), vis_d)
    report("pairs", 0, 1)
    pairs = _pairs(K, E, vis_d)
    report("pairs", 1, 1)
    if point_spacing is not None:
        report("points", 0, 1)
        pts, cols, nrm = _gt_points(world, K_vis, E, vis_d, vis_p, float(point_spacing))
        report("points", 1, 1)
    else:
        pts = cols = nrm = torch.zeros(0, 3)
    close()
    return SyntheticScene(
        images=images, depths=depths, masks=depths > 0, intrinsics=K.to(dev),
        extrinsics=E.to(dev), depth_min=dmin.to(dev), depth_max=dmax.to(dev), pairs=pairs,
        points=pts, point_colors=cols, point_normals=nrm, bounds=world.bounds, lights=lights,
        seed=int(seed), rig_seed=rig_seed,
        point_spacing=None if point_spacing is None else float(point_spacing),
    )


# ---------------------------------------------------------------------------------- writing
def write_scene(path: str | os.PathLike, scene_or_seed: SyntheticScene | int,
                **make_kwargs) -> Path:
    """Write a scene in the MVSNet layout (every file atomically).

    Files: ``images/{id:08d}.png``, ``cams/{id:08d}_cam.txt`` (depth line
    ``depth_min interval 192 depth_max``, ``interval = (max - min) / 192``),
    ``depths/{id:08d}.pfm``, ``masks/{id:08d}.png`` (255 = valid depth), ``pair.txt``,
    ``points.ply`` (GT cloud: x y z, nx ny nz float32, red green blue uchar) and
    ``scene.json`` (seeds, size, bounds in mm, point spacing).

    Args:
        path: the scene folder (created).
        scene_or_seed: a :class:`SyntheticScene`, or a seed passed to :func:`make_scene`.
        **make_kwargs: forwarded to :func:`make_scene` when a seed is given.

    Returns:
        ``Path(path)``.
    """
    from cvptools.data.io import write_cam_txt, write_image, write_pair_txt, write_pfm
    from cvptools.data.ply import write_ply_points

    if isinstance(scene_or_seed, SyntheticScene):
        if make_kwargs:
            raise ValueError(f"make_kwargs {sorted(make_kwargs)} need a seed, not a scene")
        scene = scene_or_seed
    else:
        scene = make_scene(int(scene_or_seed), **make_kwargs)
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    images = scene.images.permute(0, 2, 3, 1).cpu().numpy()
    depths = scene.depths.cpu().numpy()
    masks = scene.masks.cpu().numpy()
    K, E = scene.intrinsics.cpu().numpy(), scene.extrinsics.cpu().numpy()
    dmin, dmax = scene.depth_min.cpu().numpy(), scene.depth_max.cpu().numpy()
    for v in range(scene.num_views):
        write_image(root / "images" / f"{v:08d}.png", images[v])
        write_pfm(root / "depths" / f"{v:08d}.pfm", depths[v])
        write_image(root / "masks" / f"{v:08d}.png", masks[v])
        write_cam_txt(root / "cams" / f"{v:08d}_cam.txt", K[v], E[v], float(dmin[v]),
                      float(dmax[v] - dmin[v]) / NUM_DEPTH, NUM_DEPTH, float(dmax[v]))
    write_pair_txt(root / "pair.txt", scene.pairs)
    write_ply_points(root / "points.ply", scene.points, scene.point_colors, scene.point_normals)
    meta = {
        "generator": "cvptools.data.synthetic", "seed": scene.seed, "rig_seed": scene.rig_seed,
        "width": scene.width, "height": scene.height, "num_views": scene.num_views,
        "unit": "mm", "bounds": scene.bounds.tolist(), "point_spacing": scene.point_spacing,
        "num_points": int(scene.points.shape[0]), "ground_plane": [0.0, 0.0, 1.0, 0.0],
    }
    atomic_write_text(root / "scene.json", json.dumps(meta, indent=2) + "\n")
    return root


def make_dataset(
    path: str | os.PathLike,
    n_scenes: int,
    split: str = "train",
    width: int = 160,
    height: int = 128,
    *,
    seed_offset: int = 0,
    num_views: int = 49,
    image_scale: int = 4,
    rig_seed: int = DTU_RIG_SEED,
    supersample: int = 2,
    adaptive_aa: bool = True,
    num_lights: int = 7,
    device: torch.device | str | None = None,
    chunk_rays: int = 1 << 18,
    progress: bool = False,
) -> list[int]:
    """Write ``n_scenes`` scans in the DTU training layout (MVSNet preprocessing).

    Layout: ``Cameras/train/{id:08d}_cam.txt`` and ``Cameras/pair.txt`` (one rig shared by
    every scan, like DTU; ``K`` at the depth-map resolution ``width x height``),
    ``Rectified/scan{n}_train/rect_{id+1:03d}_{light}_r5000.png`` for ``light`` in
    ``0..num_lights-1`` (global light conditions, fixed across views, like DTU's seven) at
    ``image_scale`` times the depth size (DTU: 640x512 images for 160x128 depths; their
    intrinsics are ``scale_intrinsics(K, image_scale)``, half-pixel rule),
    ``Depths/scan{n}_train/depth_map_{id:04d}.pfm`` and a list file ``{split}.txt`` of the scan
    names. Scan ``n`` is ``seed + 1`` so scans of different splits never collide.

    The shared ``cam.txt`` depth range covers the true depths of every scan written by this
    call (with the margin of :func:`make_scene`); ``pair.txt`` comes from the rig looking at
    a proxy scene seeded by ``rig_seed``.

    Args:
        path: dataset root.
        n_scenes: number of scans.
        split: ``"train"``, ``"val"`` or ``"test"``: seeds ``SPLIT_SEEDS[split][seed_offset:]``.
        width, height: depth-map size (px).
        seed_offset: first seed within the split's range.
        num_views: views per scan.
        image_scale: image size / depth size (1 writes images at the depth size: 16x cheaper).
        rig_seed: the shared rig.
        supersample, adaptive_aa: anti-aliasing, as in :func:`make_scene`.
        num_lights: light conditions per scan.
        device: where to render.
        chunk_rays: rays cast at once.
        progress: tqdm bar over the scans.

    Returns:
        The seeds written.
    """
    from cvptools.data.io import write_cam_txt, write_image, write_pair_txt, write_pfm

    if split not in SPLIT_SEEDS:
        raise ValueError(f"split must be one of {sorted(SPLIT_SEEDS)}, got {split!r}")
    _check_size(width, height, num_views)
    if int(n_scenes) < 1:
        raise ValueError(f"n_scenes must be >= 1, got {n_scenes!r}")
    if int(image_scale) != image_scale or int(image_scale) < 1:
        raise ValueError(f"image_scale must be a positive integer, got {image_scale!r}")
    seeds_range = SPLIT_SEEDS[split]
    if seed_offset < 0 or seed_offset + n_scenes > len(seeds_range):
        raise ValueError(
            f"seed_offset {seed_offset} + n_scenes {n_scenes} leave the {split} seed range "
            f"{seeds_range.start}..{seeds_range.stop - 1}"
        )
    seeds = [seeds_range[seed_offset + i] for i in range(int(n_scenes))]
    s = int(image_scale)
    ss = int(supersample)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    root = Path(path)
    K, E = _build_rig(rig_seed, num_views, width, height)
    K_img = scale_intrinsics(K, s)
    lo = torch.full((num_views,), torch.inf, dtype=torch.float64)
    hi = torch.zeros(num_views, dtype=torch.float64)
    it = seeds
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(seeds, desc=f"DTU {split}", unit="scan")
    for seed in it:
        world = _build_world(seed, dev)
        lights = _dtu_lights(seed, num_lights)
        scan = f"scan{seed + 1}_train"
        depths, _ = render_depth(world.prims, K, E, height, width, dtype=torch.float64,
                                 device=dev, chunk_rays=chunk_rays)
        depths = depths.float().cpu()
        group = max(1, chunk_rays // (height * width * s * s))
        for g0 in range(0, num_views, group):
            g = slice(g0, min(num_views, g0 + group))
            imgs = render_views(world.prims, world.textures, K_img[g], E[g], height * s,
                                width * s, [lights] * (g.stop - g.start), supersample=ss,
                                adaptive=adaptive_aa, sky=world.sky,
                                depth_dtype=torch.float32, device=dev,
                                chunk_rays=chunk_rays)[0].cpu()
            for v in range(g.start, g.stop):
                write_pfm(root / "Depths" / scan / f"depth_map_{v:04d}.pfm", depths[v].numpy())
                for li in range(num_lights):
                    write_image(root / "Rectified" / scan / f"rect_{v + 1:03d}_{li}_r5000.png",
                                imgs[v - g.start, li].permute(1, 2, 0).numpy())
        a, b = _depth_range(depths)
        lo, hi = torch.minimum(lo, a), torch.maximum(hi, b)
    for v in range(num_views):
        write_cam_txt(root / "Cameras" / "train" / f"{v:08d}_cam.txt", K[v], E[v],
                      float(lo[v]), float(hi[v] - lo[v]) / NUM_DEPTH, NUM_DEPTH, float(hi[v]))
    # View selection from a proxy scene at the visibility resolution.
    proxy = _build_world(rig_seed + 7_000_000, dev, textures=False)
    _, Wv, Hv = _vis_size(width, height)
    K_vis = scale_intrinsics(K, (Wv / width, Hv / height))
    vis = render_depth(proxy.prims, K_vis, E, Hv, Wv, dtype=torch.float32, device=dev,
                       chunk_rays=chunk_rays)[0].cpu()
    write_pair_txt(root / "Cameras" / "pair.txt", _pairs(K, E, vis))
    names = [f"scan{seed + 1}" for seed in seeds]
    atomic_write_text(root / f"{split}.txt", "\n".join(names) + "\n")
    return seeds
