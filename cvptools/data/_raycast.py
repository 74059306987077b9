"""Pure-torch ray caster behind :mod:`cvptools.data.synthetic` (no OpenGL).

Primitives: planes with an optional compactly supported relief (a height field, intersected by
ray marching plus false-position refinement), oriented boxes and spheres (both analytic).
Textures are mip-mapped images sampled trilinearly (level chosen from the pixel footprint), so
renders of one scene at different resolutions or from different views stay consistent.

Conventions (docs/design.md section 3): pixel centres are integers; extrinsics are 4x4
world-to-camera (OpenCV axes); a pixel's ray is ``C + t d`` with ``d = R^T K^-1 (u, v, 1)``, so
its camera-frame z is 1 and the ray parameter ``t`` of a hit *is* the depth. Units: mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

__all__ = [
    "Texture",
    "Plane",
    "Box",
    "Sphere",
    "Light",
    "make_texture",
    "sample_texture",
    "cast_rays",
    "render_depth",
    "render_views",
    "surface_attributes",
    "shade",
]

#: Hits closer than this ray parameter (mm) are ignored.
T_EPS = 1e-6
#: Footprint stretch ``1/|cos|`` is capped here: grazing surfaces get at most this much blur.
MAX_STRETCH = 8.0


# ----------------------------------------------------------------------------------- textures
@dataclass
class Texture:
    """A mip-mapped RGB texture repeated (mirrored) over surfaces.

    Attributes:
        atlas: ``(3, h, w + w / 2)`` float32 in ``[0, 1]``: level 0 (``h x w``, powers of two)
            at the left, each next level (2x2 average of the previous one) stacked in the
            right column, so one ``grid_sample`` call serves every level.
        offsets: ``(L, 2)`` long, ``(x, y)`` of level ``l`` in the atlas.
        sizes: ``(L, 2)`` long, ``(w_l, h_l)``.
        tile: world size (mm) of one repeat along u; v repeats every ``tile * h / w`` (square
            texels).
    """

    atlas: torch.Tensor
    offsets: torch.Tensor
    sizes: torch.Tensor
    tile: float

    @property
    def num_levels(self) -> int:
        """Mip level count ``L``."""
        return self.sizes.shape[0]

    @property
    def texel(self) -> float:
        """World size (mm) of one level-0 texel."""
        return self.tile / int(self.sizes[0, 0])

    def to(self, device) -> Texture:
        """Copy onto ``device``."""
        return Texture(self.atlas.to(device), self.offsets.to(device), self.sizes.to(device),
                       self.tile)


def make_texture(image: torch.Tensor, tile: float) -> Texture:
    """Build a :class:`Texture` from ``(3, h, w)`` float ``image`` (h, w powers of two)."""
    levels = [image.float().contiguous()]
    while min(levels[-1].shape[-2:]) > 1:
        levels.append(F.avg_pool2d(levels[-1][None], 2)[0])
    h, w = levels[0].shape[-2:]
    atlas = torch.zeros(3, h, w + max(1, w // 2))
    offsets, sizes = [], []
    x, y = 0, 0
    for i, lv in enumerate(levels):
        hl, wl = lv.shape[-2:]
        if i == 1:
            x, y = w, 0
        atlas[:, y:y + hl, x:x + wl] = lv
        offsets.append((x, y))
        sizes.append((wl, hl))
        if i >= 1:
            y += hl
    return Texture(atlas, torch.tensor(offsets), torch.tensor(sizes), float(tile))


def _mirror(x: torch.Tensor) -> torch.Tensor:
    """Mirrored repeat of ``[0, 1]``: seamless tiling without periodic textures."""
    m = torch.remainder(x, 2.0)
    return torch.where(m > 1.0, 2.0 - m, m)


def sample_texture(tex: Texture, u: torch.Tensor, v: torch.Tensor, lod: torch.Tensor
                   ) -> torch.Tensor:
    """Trilinear (mip-mapped) lookup.

    Args:
        tex: the texture.
        u, v: ``(N,)`` texture coordinates in repeats (1 = one tile).
        lod: ``(N,)`` mip level (0 = full resolution), fractional values blend two levels.

    Returns:
        ``(N, 3)`` float32 colours.
    """
    n = u.shape[0]
    if n == 0:
        return torch.zeros(0, 3, dtype=torch.float32, device=u.device)
    w0, h0 = (int(x) for x in tex.sizes[0])
    u = _mirror(u.float())
    v = _mirror(v.float() * (w0 / h0))
    lod = lod.float().clamp(0, tex.num_levels - 1)
    l0 = lod.floor().long()
    frac = lod - l0
    lv = torch.cat([l0, (l0 + 1).clamp(max=tex.num_levels - 1)])
    size = tex.sizes[lv].to(u.dtype)
    off = tex.offsets[lv].to(u.dtype)
    # Texel centres at (i + 0.5) / n of the tile; clamping to the level's outer texel centres
    # is border padding and keeps bilinear taps inside the level's atlas cell.
    x = torch.minimum((u.repeat(2) * size[:, 0] - 0.5).clamp(min=0.0), size[:, 0] - 1) + off[:, 0]
    y = torch.minimum((v.repeat(2) * size[:, 1] - 0.5).clamp(min=0.0), size[:, 1] - 1) + off[:, 1]
    H, W = tex.atlas.shape[-2:]
    grid = torch.stack([x * (2.0 / (W - 1)) - 1.0, y * (2.0 / (H - 1)) - 1.0], -1)
    s = F.grid_sample(tex.atlas[None], grid.view(1, 1, -1, 2), mode="bilinear",
                      padding_mode="border", align_corners=True)[0, :, 0].T
    return s[:n] * (1.0 - frac)[:, None] + s[n:] * frac[:, None]


# --------------------------------------------------------------------------------- primitives
def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` for per-ray ``(N, ...)`` ray origins; a shared ``(3,)`` origin as is."""
    return x[idx] if x.dim() == 2 else x


@dataclass
class Plane:
    """Plane ``(p - origin) . normal = h(s, t)`` with local coordinates ``s, t`` along e1, e2.

    ``h`` is a sum of bumps ``a (1 - r^2 / R^2)^3`` (``r < R``, zero outside), so the relief is
    C^2 smooth and exactly flat outside the bumps' bounding rectangle. ``extent`` limits the
    plane to ``s0 <= s <= s1, t0 <= t <= t1`` (infinite entries allowed) and ``radius`` to
    ``s^2 + t^2 <= radius^2``; the relief must lie inside both. ``normal`` points to the side
    the cameras are on.

    Attributes:
        origin, e1, e2, normal: ``(3,)`` float64, ``e1, e2, normal`` orthonormal.
        bumps: ``(K, 4)`` float64 rows ``(s_k, t_k, R_k, a_k)`` (mm).
        extent: ``(s0, s1, t0, t1)``.
        texture: index into the scene's textures; ``uv_offset`` shifts the texture (repeats).
        step: ray-marching step (mm) along the ray inside the relief's bounding box.
    """

    origin: torch.Tensor
    e1: torch.Tensor
    e2: torch.Tensor
    normal: torch.Tensor
    bumps: torch.Tensor
    extent: tuple[float, float, float, float]
    texture: int
    uv_offset: tuple[float, float] = (0.0, 0.0)
    radius: float = math.inf
    step: float = 4.0
    refine_iters: int = 30
    _box: tuple[torch.Tensor, torch.Tensor] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.axes = torch.stack([self.e1, self.e2, self.normal])  # rows: world -> local
        if self.bumps.numel():
            s, t, r, a = self.bumps.unbind(1)
            s0, s1 = float((s - r).min()), float((s + r).max())
            t0, t1 = float((t - r).min()), float((t + r).max())
            # Height bounds from a 0.5 mm grid: the relief is C^2 with curvature below
            # 6 |a| / R^2, so between grid nodes it exceeds the sampled range by far less than
            # the 1 mm margin. A tight slab keeps the marched interval short.
            gs = torch.linspace(s0, s1, max(2, int((s1 - s0) / 0.5) + 1), dtype=s.dtype)
            gt = torch.linspace(t0, t1, max(2, int((t1 - t0) / 0.5) + 1), dtype=s.dtype)
            hmin, hmax = 0.0, 0.0
            for row in gs.split(256):
                S, T = torch.meshgrid(row, gt, indexing="ij")
                h = self.height(S.reshape(-1), T.reshape(-1))
                hmin, hmax = min(hmin, float(h.min())), max(hmax, float(h.max()))
            lo = torch.tensor([s0, t0, hmin - 1.0], dtype=s.dtype)
            hi = torch.tensor([s1, t1, hmax + 1.0], dtype=s.dtype)
            self._box = (lo, hi)
            self.step = float(r.min()) / 4.0

    def world_bounds(self) -> torch.Tensor | None:
        """``(8, 3)`` world corners of the bounded part (extent, radius, relief heights), or
        None for an unbounded plane (no screen-space culling)."""
        s0, s1, t0, t1 = self.extent
        if math.isfinite(self.radius):
            s0, s1 = max(s0, -self.radius), min(s1, self.radius)
            t0, t1 = max(t0, -self.radius), min(t1, self.radius)
        if not all(map(math.isfinite, (s0, s1, t0, t1))):
            return None
        h0, h1 = (float(self._box[0][2]), float(self._box[1][2])) if self._box else (0.0, 0.0)
        c = torch.tensor([[s, t, h] for s in (s0, s1) for t in (t0, t1) for h in (h0, h1)],
                         dtype=self.origin.dtype)
        return self.origin + c @ self.axes

    def height(self, s: torch.Tensor, t: torch.Tensor, grad: bool = False):
        """Relief ``h(s, t)`` (and ``dh/ds, dh/dt`` when ``grad``) for ``(N,)`` inputs."""
        if self.bumps.numel() == 0:
            z = torch.zeros_like(s)
            return (z, z, z) if grad else z
        b = self.bumps.to(s)
        inv_r2 = 1.0 / (b[:, 2] * b[:, 2])
        ds = s[:, None] - b[:, 0]
        dt = t[:, None] - b[:, 1]
        # In place: this is the ray caster's hot loop.
        w = ds * ds
        w.addcmul_(dt, dt).mul_(-inv_r2).add_(1.0).clamp_(min=0.0)
        w2 = w * w
        h = torch.mv(w2 * w, b[:, 3])
        if not grad:
            return h
        w2.mul_(-6.0 * b[:, 3] * inv_r2)
        return h, (w2 * ds).sum(1), (w2.mul_(dt)).sum(1)

    def _local(self, C: torch.Tensor, d: torch.Tensor):
        A = self.axes.to(d)
        return (C - self.origin.to(d)) @ A.T, d @ A.T

    def _in_extent(self, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        s0, s1, t0, t1 = self.extent
        ok = (s >= s0) & (s <= s1) & (t >= t0) & (t <= t1)
        if math.isfinite(self.radius):
            ok &= s * s + t * t <= self.radius * self.radius
        return ok

    def intersect(self, C: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor | None = None):
        """First hit ``t`` ``(N,)`` (inf on a miss) of rays ``C + t d``: ``d`` ``(N, 3)``,
        ``C`` ``(3,)`` (one origin) or ``(N, 3)``.

        ``t_max`` ``(N,)`` (optional): hits beyond it are not needed (already occluded), so
        the relief is not marched there.
        """
        Cl, dl = self._local(C, d)
        dz = dl[:, 2]
        tf = torch.where(dz != 0, -Cl[..., 2] / torch.where(dz != 0, dz, 1.0), torch.inf)
        sf, tt = Cl[..., 0] + tf * dl[:, 0], Cl[..., 1] + tf * dl[:, 1]
        ok = (tf > T_EPS) & self._in_extent(sf, tt)
        if self._box is not None:
            lo, hi = (x.to(d) for x in self._box)
            # The flat solution is only valid outside the relief's rectangle.
            inside = (sf >= lo[0]) & (sf <= hi[0]) & (tt >= lo[1]) & (tt <= hi[1])
            ok = ok & ~inside
        t_hit = torch.where(ok, tf, torch.inf)
        if self._box is None:
            return t_hit, None
        ta, tb = _slab(Cl, dl, lo, hi)
        ta = ta.clamp(min=T_EPS)
        if t_max is not None:
            tb = torch.minimum(tb, t_max)
        cand = (tb > ta).nonzero().squeeze(1)
        if cand.numel():
            root = self._march(_take(Cl, cand), dl[cand], ta[cand], tb[cand])
            t_hit[cand] = torch.minimum(t_hit[cand], root)
        return t_hit, None

    def _f(self, Cl, dl, t):
        p = Cl + t[:, None] * dl
        return p[:, 2] - self.height(p[:, 0], p[:, 1])

    def _march(self, Cl, dl, ta, tb) -> torch.Tensor:
        """First root of ``f(t) = z(t) - h(s(t), t(t))`` on ``[ta, tb]`` (inf if none)."""
        n = ta.shape[0]
        step = self.step / dl.norm(dim=1)
        lo_t = torch.full_like(ta, torch.inf)
        hi_t = torch.full_like(ta, torch.inf)
        f0 = self._f(Cl, dl, ta)
        pos0 = f0 > 0
        idx = torch.arange(n, device=ta.device)
        cur_t, cur_pos = ta, pos0
        cur_Cl, cur_dl, cur_tb, cur_step = Cl, dl, tb, step
        while idx.numel():
            nxt = torch.minimum(cur_t + cur_step, cur_tb)
            fn = self._f(cur_Cl, cur_dl, nxt)
            crossed = ((fn > 0) != cur_pos) | (fn == 0)
            if bool(crossed.any()):
                ci = idx[crossed]
                lo_t[ci] = cur_t[crossed]
                hi_t[ci] = nxt[crossed]
            keep = ~crossed & (nxt < cur_tb)
            idx, cur_t, cur_pos = idx[keep], nxt[keep], cur_pos[keep]
            cur_dl, cur_tb, cur_step = cur_dl[keep], cur_tb[keep], cur_step[keep]
            cur_Cl = _take(cur_Cl, keep)
        found = torch.isfinite(lo_t).nonzero().squeeze(1)
        out = torch.full_like(ta, torch.inf)
        if found.numel() == 0:
            return out
        out[found] = self._refine(_take(Cl, found), dl[found], lo_t[found], hi_t[found])
        return out

    def _refine(self, Cl, dl, a, b) -> torch.Tensor:
        """Safeguarded Newton on brackets ``[a, b]`` of a sign change (bisection when a
        Newton step leaves the bracket); converged rays drop out."""
        fa = self._f(Cl, dl, a)
        c = 0.5 * (a + b)
        out = c.clone()
        tol = max(1e-12, 64.0 * torch.finfo(a.dtype).eps) * float(b.abs().max())
        idx = torch.arange(a.shape[0], device=a.device)
        pos_a = fa > 0
        for _ in range(self.refine_iters):
            p = Cl + c[:, None] * dl
            h, hs, ht = self.height(p[:, 0], p[:, 1], grad=True)
            fc = p[:, 2] - h
            dfc = dl[:, 2] - hs * dl[:, 0] - ht * dl[:, 1]
            right = (fc > 0) == pos_a  # root in [c, b]
            a = torch.where(right, c, a)
            b = torch.where(right, b, c)
            step = fc / torch.where(dfc != 0, dfc, 1.0)
            newton = c - step
            ok = (dfc != 0) & (newton >= a) & (newton <= b)
            c_new = torch.where(ok, newton, 0.5 * (a + b))
            done = (ok & (step.abs() <= tol)) | (fc == 0) | ((b - a) <= tol)
            out[idx] = torch.where(fc == 0, c, c_new)
            keep = ~done
            if not bool(keep.any()):
                break
            idx, a, b, c, pos_a, dl = idx[keep], a[keep], b[keep], c_new[keep], pos_a[keep], \
                dl[keep]
            Cl = _take(Cl, keep)
        return out

    def surface(self, p: torch.Tensor):
        """Normals ``(N, 3)`` and texture coordinates ``(N, 2)`` (mm) at hit points ``p``."""
        A = self.axes.to(p)
        q = (p - self.origin.to(p)) @ A.T
        _, hs, ht = self.height(q[:, 0], q[:, 1], grad=True)
        n = A[2] - hs[:, None] * A[0] - ht[:, None] * A[1]
        return F.normalize(n, dim=1), q[:, :2]


@dataclass
class Box:
    """Oriented box: centre ``(3,)``, ``axes`` ``(3, 3)`` (rows: local axes in world), ``half``
    ``(3,)`` half extents (mm). Each face carries its own texture offset."""

    center: torch.Tensor
    axes: torch.Tensor
    half: torch.Tensor
    texture: int
    uv_offset: tuple[float, float] = (0.0, 0.0)

    def world_bounds(self) -> torch.Tensor:
        """``(8, 3)`` world corners."""
        signs = torch.tensor([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)],
                             dtype=self.center.dtype)
        return self.center + (signs * self.half) @ self.axes

    def intersect(self, C: torch.Tensor, d: torch.Tensor, t_max=None):
        """Slab method: entry ``t`` ``(N,)`` (inf on a miss or from inside) and the entry
        face's local axis ``(N,)``; ``C`` ``(3,)`` or ``(N, 3)``, ``d`` ``(N, 3)``."""
        A = self.axes.to(d)
        Cl = (C - self.center.to(d)) @ A.T
        dl = d @ A.T
        half = self.half.to(d)
        safe = torch.where(dl != 0, dl, torch.full_like(dl, 1e-30))
        t1 = (-half - Cl) / safe
        t2 = (half - Cl) / safe
        t_near, axis = torch.minimum(t1, t2).max(dim=1)
        t_far = torch.maximum(t1, t2).min(dim=1).values
        hit = (t_near <= t_far) & (t_near > T_EPS)
        return torch.where(hit, t_near, torch.inf), axis

    def surface(self, p: torch.Tensor, axis: torch.Tensor):
        """Outward normals ``(N, 3)`` and in-face texture coordinates ``(N, 2)`` (mm) of hit
        points ``p`` on the faces across local ``axis`` ``(N,)``."""
        A = self.axes.to(p)
        q = (p - self.center.to(p)) @ A.T
        sign = torch.sign(q.gather(1, axis[:, None]))[:, 0]
        n = A[axis] * sign[:, None]
        # In-face coordinates: the two other local axes, shifted per face.
        ia = (axis + 1) % 3
        ib = (axis + 2) % 3
        face = axis * 2 + (sign > 0).long()
        off = 37.0 * face.to(p.dtype)
        uv = torch.stack([q.gather(1, ia[:, None])[:, 0] + off,
                          q.gather(1, ib[:, None])[:, 0] - 1.7 * off], 1)
        return n, uv


@dataclass
class Sphere:
    """Sphere ``|p - center| = radius`` (mm); ``axes`` ``(3, 3)`` orient its tri-planar texture."""

    center: torch.Tensor
    radius: float
    axes: torch.Tensor
    texture: int
    uv_offset: tuple[float, float] = (0.0, 0.0)

    def world_bounds(self) -> torch.Tensor:
        """``(8, 3)`` corners of the bounding cube."""
        signs = torch.tensor([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)],
                             dtype=self.center.dtype)
        return self.center + signs * self.radius

    def intersect(self, C: torch.Tensor, d: torch.Tensor, t_max=None):
        """Nearer root ``t`` ``(N,)`` (inf on a miss); ``C`` ``(3,)`` or ``(N, 3)``."""
        oc = C - self.center.to(d)
        a = (d * d).sum(1)
        b = (d * oc).sum(1)
        tc = -b / a
        # Perpendicular form of the discriminant: no cancellation between |oc|^2 and r^2.
        q = oc + tc[:, None] * d
        disc = (self.radius * self.radius - (q * q).sum(1)) / a
        t = tc - disc.clamp(min=0).sqrt()
        hit = (disc >= 0) & (t > T_EPS)
        return torch.where(hit, t, torch.inf), None

    def surface(self, p: torch.Tensor):
        """Outward normals ``(N, 3)`` (texture coordinates are tri-planar: None)."""
        n = (p - self.center.to(p)) / self.radius
        return F.normalize(n, dim=1), None


Primitive = Plane | Box | Sphere


@dataclass
class Light:
    """Directional light: unit ``direction`` (towards the light, world), ``intensity``,
    ``ambient``; radiance = albedo (ambient + intensity max(0, n . l))."""

    direction: tuple[float, float, float]
    intensity: float
    ambient: float


# ------------------------------------------------------------------------------------ casting
def _slab(Cl, dl, lo, hi):
    """Entry/exit ray parameters ``(N,)`` of the axis-aligned box ``[lo, hi]`` (local frame)."""
    safe = torch.where(dl != 0, dl, torch.full_like(dl, 1e-30))
    t1 = (lo - Cl) / safe
    t2 = (hi - Cl) / safe
    return torch.minimum(t1, t2).max(dim=1).values, torch.maximum(t1, t2).min(dim=1).values


def _pixel_box(corners: torch.Tensor | None, K, E, height, width):
    """Conservative pixel rectangle ``(u0, u1, v0, v1)`` (exclusive ends) of world corners."""
    if corners is None:
        return 0, width, 0, height
    pc = corners.to(E) @ E[:3, :3].T + E[:3, 3]
    if bool((pc[:, 2] <= 1e-3).any()):
        return 0, width, 0, height
    pix = (pc / pc[:, 2:]) @ K.T
    u0 = max(0, math.floor(float(pix[:, 0].min())) - 1)
    u1 = min(width, math.ceil(float(pix[:, 0].max())) + 2)
    v0 = max(0, math.floor(float(pix[:, 1].min())) - 1)
    v1 = min(height, math.ceil(float(pix[:, 1].max())) + 2)
    return u0, u1, v0, v1


def _cast_order(prims) -> list[int]:
    """Bounded primitives first: their hits let the planes skip marching occluded rays."""
    return sorted(range(len(prims)), key=lambda i: isinstance(prims[i], Plane))


def cast_rays(prims: Sequence[Primitive], C: torch.Tensor, d: torch.Tensor):
    """Nearest hit over all primitives for rays ``C + t d``.

    Args:
        prims: the primitives.
        C: ``(3,)`` shared ray origin or ``(N, 3)`` one per ray.
        d: ``(N, 3)`` directions (any length).

    Returns:
        ``t`` ``(N,)`` (inf on a miss), primitive index ``(N,)`` long (-1 on a miss), face
        ``(N,)`` long (box face axis, else 0).
    """
    n = d.shape[0]
    t_best = torch.full((n,), torch.inf, dtype=d.dtype, device=d.device)
    pid = torch.full((n,), -1, dtype=torch.long, device=d.device)
    face = torch.zeros(n, dtype=torch.long, device=d.device)
    for i in _cast_order(prims):
        t, aux = prims[i].intersect(C, d, t_best)
        better = t < t_best
        t_best = torch.where(better, t, t_best)
        pid = torch.where(better, i, pid)
        if aux is not None:
            face = torch.where(better, aux, face)
    return t_best, pid, face


def _view_rays(K, E, vid, uv, dtype):
    """Origins ``(N, 3)`` and directions ``(N, 3)`` of rays through pixel coordinates
    ``uv`` ``(N, 2)`` of views ``vid`` ``(N,)`` (``K`` ``(V, 3, 3)``, ``E`` ``(V, 4, 4)``).

    Directions have camera-frame z = 1, so a hit's ray parameter is its depth.
    """
    K = K.to(device=uv.device, dtype=torch.float64)
    E = E.to(device=uv.device, dtype=torch.float64)
    R = E[:, :3, :3]
    C = -(R.transpose(1, 2) @ E[:, :3, 3:])[..., 0]
    uv = uv.double()
    pix = torch.cat([uv, torch.ones_like(uv[:, :1])], 1)
    if K.shape[0] == 1:  # one view: plain matrix products
        d_cam = pix @ torch.linalg.inv(K[0]).T
        d_cam = d_cam / d_cam[:, 2:]
        return C[vid].to(dtype), (d_cam @ R[0]).to(dtype)
    d_cam = torch.einsum("nij,nj->ni", torch.linalg.inv(K)[vid], pix)
    d_cam = d_cam / d_cam[:, 2:]
    d = torch.einsum("nij,ni->nj", R[vid], d_cam)  # R^T d_cam
    return C[vid].to(dtype), d.to(dtype)


def _row_rays(K, E, v0, v1, width, dtype, device):
    """Shared origin ``(3,)`` and directions ``(v1 - v0, W, 3)`` of pixel rows ``v0:v1``."""
    vs = torch.arange(v0, v1, device=device, dtype=torch.float64)
    us = torch.arange(width, device=device, dtype=torch.float64)
    vv, uu = torch.meshgrid(vs, us, indexing="ij")
    uv = torch.stack([uu, vv], -1).reshape(-1, 2)
    vid = torch.zeros(uv.shape[0], dtype=torch.long, device=device)
    C, d = _view_rays(K[None], E[None], vid, uv, dtype)
    return C[0], d.view(v1 - v0, width, 3)


def _cast_bands(prims, K, E, height, width, dtype, device, chunk_rays):
    """One view, row band by row band, with screen-space culling of bounded primitives.

    Yields ``(v0, v1, C (3,), dirs (h, W, 3), t, pid, face)`` (maps ``(h, W)``).
    """
    rows = max(1, chunk_rays // width)
    Kd, Ed = K.double(), E.double()
    boxes = [_pixel_box(p.world_bounds(), Kd, Ed, height, width) for p in prims]
    for v0 in range(0, height, rows):
        v1 = min(height, v0 + rows)
        C, dirs = _row_rays(K, E, v0, v1, width, dtype, device)
        h = v1 - v0
        t_best = torch.full((h, width), torch.inf, dtype=dtype, device=device)
        pid = torch.full((h, width), -1, dtype=torch.long, device=device)
        face = torch.zeros((h, width), dtype=torch.long, device=device)
        for i in _cast_order(prims):
            p, (u0, u1, b0, b1) = prims[i], boxes[i]
            r0, r1 = max(b0, v0) - v0, min(b1, v1) - v0
            if r0 >= r1 or u0 >= u1:
                continue
            sub = dirs[r0:r1, u0:u1].reshape(-1, 3)
            cur = t_best[r0:r1, u0:u1]
            t, aux = p.intersect(C, sub, cur.reshape(-1))
            t = t.view(r1 - r0, u1 - u0)
            better = t < cur
            t_best[r0:r1, u0:u1] = torch.where(better, t, cur)
            pid[r0:r1, u0:u1] = torch.where(better, i, pid[r0:r1, u0:u1])
            if aux is not None:
                aux = aux.view(r1 - r0, u1 - u0)
                face[r0:r1, u0:u1] = torch.where(better, aux, face[r0:r1, u0:u1])
        yield v0, v1, C, dirs, t_best, pid, face


def _centre_batches(prims, K, E, height, width, dtype, device, chunk_rays):
    """Pixel-centre rays of all views ``K (V, 3, 3)``, ``E (V, 4, 4)`` in batches of about
    ``chunk_rays``: several small views per batch (fewer, larger tensor operations), or one
    large view in culled row bands.

    Yields ``(vid (n,), lin (n,) = y * W + x, C (3,) or (n, 3), d (n, 3), t, pid, face)``.
    """
    V, npix = K.shape[0], height * width
    per = chunk_rays // npix
    if per >= 2:
        uv = torch.stack(torch.meshgrid(torch.arange(width, device=device),
                                        torch.arange(height, device=device),
                                        indexing="xy"), -1).reshape(-1, 2)
        lin = torch.arange(npix, device=device)
        Kd, Ed = K.double(), E.double()
        bounds = [p.world_bounds() for p in prims]
        for g0 in range(0, V, per):
            views = range(g0, min(V, g0 + per))
            vid = torch.arange(g0, views.stop, device=device).repeat_interleave(npix)
            C, d = _view_rays(K, E, vid, uv.repeat(len(views), 1), dtype)
            n = d.shape[0]
            t_best = torch.full((n,), torch.inf, dtype=dtype, device=device)
            pid = torch.full((n,), -1, dtype=torch.long, device=device)
            face = torch.zeros(n, dtype=torch.long, device=device)
            for i in _cast_order(prims):
                if bounds[i] is None:
                    idx = None
                else:  # screen-space culling: the rays inside each view's pixel rectangle
                    parts = []
                    for k, v in enumerate(views):
                        u0, u1, b0, b1 = _pixel_box(bounds[i], Kd[v], Ed[v], height, width)
                        if u0 < u1 and b0 < b1:
                            yy, xx = torch.meshgrid(torch.arange(b0, b1, device=device),
                                                    torch.arange(u0, u1, device=device),
                                                    indexing="ij")
                            parts.append((k * npix + yy * width + xx).reshape(-1))
                    if not parts:
                        continue
                    idx = torch.cat(parts)
                Ci = C if idx is None else C[idx]
                di = d if idx is None else d[idx]
                cur = t_best if idx is None else t_best[idx]
                t, aux = prims[i].intersect(Ci, di, cur)
                better = t < cur
                new_t = torch.where(better, t, cur)
                new_p = torch.where(better, i, pid if idx is None else pid[idx])
                if idx is None:
                    t_best, pid = new_t, new_p
                else:
                    t_best[idx], pid[idx] = new_t, new_p
                if aux is not None:
                    if idx is None:
                        face = torch.where(better, aux, face)
                    else:
                        face[idx] = torch.where(better, aux, face[idx])
            yield vid, lin.repeat(len(views)), C, d, t_best, pid, face
        return
    for v in range(V):
        for v0, v1, C, dirs, t, pid, face in _cast_bands(prims, K[v], E[v], height, width,
                                                         dtype, device, chunk_rays):
            n = (v1 - v0) * width
            vid = torch.full((n,), v, dtype=torch.long, device=device)
            lin = torch.arange(v0 * width, v1 * width, device=device)
            yield vid, lin, C, dirs.reshape(-1, 3), t.reshape(-1), pid.reshape(-1), \
                face.reshape(-1)


def surface_attributes(prims, textures, p, t, pid, face, d, focal):
    """Albedo ``(N, 3)`` and unit normals ``(N, 3)`` (facing the ray) at hit points.

    Args:
        p: ``(N, 3)`` hit points, ``t`` ``(N,)`` their depths, ``pid``/``face`` ``(N,)`` from
            :func:`cast_rays`, ``d`` ``(N, 3)`` ray directions.
        focal: focal length (px) of the sampling grid, a float or ``(N,)``: the sample
            footprint ``t / focal`` (stretched by ``1/sqrt|cos|`` on slanted surfaces) picks
            the mip level.
    """
    n = p.shape[0]
    albedo = torch.zeros(n, 3, dtype=torch.float32, device=p.device)
    normal = torch.zeros(n, 3, dtype=p.dtype, device=p.device)
    for i, prim in enumerate(prims):
        sel = (pid == i).nonzero().squeeze(1)
        if sel.numel() == 0:
            continue
        ps, ds = p[sel], d[sel]
        if isinstance(prim, Box):
            nrm, uv = prim.surface(ps, face[sel])
        else:
            nrm, uv = prim.surface(ps)
        # Two-sided: face the viewer.
        cos = (nrm * ds).sum(1) / ds.norm(dim=1)
        nrm = torch.where((cos > 0)[:, None], -nrm, nrm)
        tex = textures[prim.texture]
        stretch = (1.0 / cos.abs().clamp(min=1.0 / MAX_STRETCH)).sqrt()
        f = focal[sel] if isinstance(focal, torch.Tensor) else focal
        lod = torch.log2(t[sel] / f * stretch / tex.texel)
        ou, ov = prim.uv_offset
        if isinstance(prim, Sphere):
            # Tri-planar mapping: three planar projections blended by |n|^4 (no pole seams).
            A = prim.axes.to(ps)
            q = (ps - prim.center.to(ps)) @ A.T
            nl = (nrm @ A.T).abs() ** 4
            wts = (nl / nl.sum(1, keepdim=True)).float()
            col = torch.zeros(sel.numel(), 3, dtype=torch.float32, device=p.device)
            for k, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
                col += wts[:, k:k + 1] * sample_texture(
                    tex, q[:, a] / tex.tile + ou + 0.31 * k, q[:, b] / tex.tile + ov, lod)
            albedo[sel] = col
        else:
            albedo[sel] = sample_texture(tex, uv[:, 0] / tex.tile + ou, uv[:, 1] / tex.tile + ov,
                                         lod)
        normal[sel] = nrm
    return albedo, normal


def _light_tensors(lights: Sequence[Sequence[Light]], device):
    """``(V, L, 3)`` directions, ``(V, L)`` intensities and ambients."""
    ldir = torch.tensor([[lt.direction for lt in row] for row in lights], dtype=torch.float64,
                        device=device)
    inten = torch.tensor([[float(lt.intensity) for lt in row] for row in lights],
                         dtype=torch.float32, device=device)
    amb = torch.tensor([[float(lt.ambient) for lt in row] for row in lights],
                       dtype=torch.float32, device=device)
    return ldir, inten, amb


def shade(albedo, normal, valid, ldir, intensity, ambient, sky: float):
    """Lambertian radiance ``(N, 3)`` in ``[0, 1]``: albedo (ambient + intensity max(0, n . l))
    with per-sample ``ldir`` ``(N, 3)``, ``intensity`` ``(N,)``, ``ambient`` ``(N,)``;
    ``sky`` where ``valid`` is False."""
    lam = (normal * ldir.to(normal)).sum(1).clamp(min=0.0).float()
    rad = albedo * (ambient + intensity * lam)[:, None]
    rad = torch.where(valid[:, None], rad, torch.full_like(rad, sky))
    return rad.clamp(0.0, 1.0)


def _edge_mask(depth: torch.Tensor, pid: torch.Tensor, face: torch.Tensor) -> torch.Tensor:
    """Pixels ``(V, H, W)`` whose 3x3 neighbourhood changes primitive or box face, or where
    inverse depth (affine in the pixel coordinates on a plane) has a second difference above
    2% of itself: the pixels one centre sample cannot represent."""
    key = (pid * 8 + face).to(torch.float64)[:, None]
    kmax = F.max_pool2d(F.pad(key, (1, 1, 1, 1), mode="replicate"), 3, 1)
    kmin = -F.max_pool2d(F.pad(-key, (1, 1, 1, 1), mode="replicate"), 3, 1)
    edge = (kmax != kmin)[:, 0]
    inv = torch.where(depth > 0, 1.0 / depth.clamp(min=1e-12), 0.0)
    thr = 0.02 * inv
    edge[:, :, 1:-1] |= (inv[:, :, :-2] - 2 * inv[:, :, 1:-1] + inv[:, :, 2:]).abs() > \
        thr[:, :, 1:-1]
    edge[:, 1:-1] |= (inv[:, :-2] - 2 * inv[:, 1:-1] + inv[:, 2:]).abs() > thr[:, 1:-1]
    return edge


def render_views(prims, textures, K, E, height, width, lights=None, *, supersample: int = 2,
                 adaptive: bool = True, sky: float = 0.1, depth_dtype=torch.float64,
                 device=None, chunk_rays=1 << 18):
    """Render views: colour under each light, exact depth and primitive ids.

    Colour is anti-aliased with ``supersample x supersample`` samples per pixel. With
    ``adaptive`` (default) only pixels whose neighbourhood changes surface or depth (see
    :func:`_edge_mask`) get the extra samples; elsewhere the centre sample, shaded with the
    whole pixel's mip level, already is the pixel average (textures are mip-mapped, shading
    is smooth). ``adaptive=False`` renders every pixel with ``s x s`` samples (the image at
    ``s`` times the size with half-pixel rescaled intrinsics, averaged in ``s x s`` blocks:
    the exact area average, several times slower). Depth is always the exact hit of the
    pixel-centre ray.

    Args:
        prims, textures: the scene.
        K: ``(V, 3, 3)`` intrinsics, E: ``(V, 4, 4)`` world-to-camera; height, width (px).
        lights: per view a list of ``L`` lights (geometry is cast once, shaded per light);
            None renders depth and ids only.
        sky: grey value of pixels that hit nothing.
        depth_dtype: precision of the centre rays (float64: depth exact to ~1e-9 mm).
        chunk_rays: rays cast at once (bounds memory).

    Returns:
        ``images`` ``(V, L, 3, H, W)`` float32 in ``[0, 1]`` (None without lights), ``depth``
        ``(V, H, W)`` in ``depth_dtype`` (0 = no surface), ``pid`` ``(V, H, W)`` long (-1).
    """
    from cvptools.geometry.camera import scale_intrinsics

    device = torch.device(device) if device is not None else K.device
    V = K.shape[0]
    s = int(supersample)
    shading = lights is not None
    if shading and s > 1 and not adaptive:
        Ks = scale_intrinsics(K.double(), s)
        images = torch.empty(V, len(lights[0]), 3, height, width, device=device)
        for v in range(V):  # one view at a time: the s-times image is large
            img, _, _ = render_views(prims, textures, Ks[v:v + 1], E[v:v + 1], height * s,
                                     width * s, lights[v:v + 1], supersample=1, sky=sky,
                                     depth_dtype=torch.float32, device=device,
                                     chunk_rays=chunk_rays)
            images[v] = F.avg_pool2d(img[0], s)
        _, depth, pid = render_views(prims, textures, K, E, height, width, None,
                                     depth_dtype=depth_dtype, device=device,
                                     chunk_rays=chunk_rays)
        return images, depth, pid
    npix = height * width
    depth = torch.zeros(V, npix, dtype=depth_dtype, device=device)
    pid_map = torch.full((V, npix), -1, dtype=torch.long, device=device)
    face_map = torch.zeros((V, npix), dtype=torch.long, device=device)
    images = None
    if shading:
        L = len(lights[0])
        images = torch.empty(V, L, 3, npix, dtype=torch.float32, device=device)
        ldir, inten, amb = _light_tensors(lights, device)
        focal = (K[:, 0, 0] * K[:, 1, 1]).sqrt().to(device=device, dtype=torch.float64)
    for vid, lin, C, d, t, pid, face in _centre_batches(prims, K, E, height, width,
                                                        depth_dtype, device, chunk_rays):
        valid = torch.isfinite(t)
        tt = torch.where(valid, t, 0.0)
        depth[vid, lin], pid_map[vid, lin], face_map[vid, lin] = tt, pid, face
        if shading:
            albedo, normal = surface_attributes(prims, textures, C + tt[:, None] * d, tt, pid,
                                                face, d, focal[vid].to(tt))
            for li in range(L):
                images[vid, li, :, lin] = shade(albedo, normal, valid, ldir[vid, li],
                                                inten[vid, li], amb[vid, li], sky)
    depth = depth.view(V, height, width)
    pid_map = pid_map.view(V, height, width)
    if not shading:
        return None, depth, pid_map
    images = images.view(V, L, 3, height, width)
    if s > 1:
        edge = _edge_mask(depth, pid_map, face_map.view(V, height, width)).nonzero()
        g = (torch.arange(s, dtype=torch.float64, device=device) + 0.5) / s - 0.5
        gv, gu = torch.meshgrid(g, g, indexing="ij")
        offs = torch.stack([gu.reshape(-1), gv.reshape(-1)], -1)  # (s*s, 2) as (du, dv)
        per = max(1, chunk_rays // (s * s))
        for c0 in range(0, edge.shape[0], per):
            e = edge[c0:c0 + per]  # (m, 3) as (view, y, x)
            uv = (e[:, [2, 1]].double()[:, None, :] + offs[None]).reshape(-1, 2)
            vid = e[:, 0].repeat_interleave(s * s)
            C, d = _view_rays(K, E, vid, uv, torch.float32)
            t, pid, face = cast_rays(prims, C, d)
            valid = torch.isfinite(t)
            tt = torch.where(valid, t, 0.0)
            albedo, normal = surface_attributes(prims, textures, C + tt[:, None] * d, tt, pid,
                                                face, d, (focal[vid] * s).float())
            for li in range(L):
                rad = shade(albedo, normal, valid, ldir[vid, li], inten[vid, li],
                            amb[vid, li], sky).view(-1, s * s, 3).mean(1)
                images[e[:, 0], li, :, e[:, 1], e[:, 2]] = rad
    return images, depth, pid_map


def render_depth(prims, K, E, height, width, *, dtype=torch.float64, device=None,
                 chunk_rays=1 << 18):
    """Exact depth ``(V, H, W)`` (0 = none) and primitive ids ``(V, H, W)`` of views
    ``K (V, 3, 3)``, ``E (V, 4, 4)`` (a single ``(3, 3)``/``(4, 4)`` view gives ``(H, W)``)."""
    single = K.dim() == 2
    _, depth, pid = render_views(prims, None, K[None] if single else K,
                                 E[None] if single else E, height, width, None,
                                 depth_dtype=dtype, device=device, chunk_rays=chunk_rays)
    return (depth[0], pid[0]) if single else (depth, pid)
