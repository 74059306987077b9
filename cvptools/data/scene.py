"""One multi-view scene in MVSNet layout, and the sample dicts the network consumes.

Layout of a scene folder (docs/design.md section 5)::

    root/images/{id:08d}.jpg|.jpeg|.png    the views
    root/cams/{id:08d}_cam.txt             their cameras (world-to-camera, K in pixels)
    root/pair.txt                          source views per reference, best first
    root/depths/{id:08d}.pfm               optional ground-truth depth (camera-frame z)
    root/masks/{id:08d}.png                optional validity masks (> 0.5 = valid)

A *sample* is a dict of tensors for one reference view and its source views, ready for the
network (and for ``torch.utils.data.default_collate``, which adds the batch dimension)::

    images      (V, 3, H, W) float32 RGB in [0, 1], view 0 the reference
    intrinsics  (V, 3, 3)    float32, for the returned (resized, cropped) images
    extrinsics  (V, 4, 4)    float32 world-to-camera
    depth_min   ()           float32, the reference view's range (scene unit)
    depth_max   ()           float32
    view_ids    (V,)         int64
    depth       (H, W)       float32 ground truth (only when the reference has one)
    mask        (H, W)       bool, depth > 0 and finite (and the mask file, if any)
    scene       str          the scene's name
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cvptools.data.io import (
    DEFAULT_NUM_DEPTH,
    CamFile,
    read_cam_txt,
    read_image,
    read_pfm,
)
from cvptools.geometry.camera import Camera, crop_intrinsics, scale_intrinsics

__all__ = ["SceneView", "MVSScene", "build_sample", "IMAGE_EXTENSIONS", "image_file_size"]

#: Image suffixes recognised in ``images/`` (case-insensitive), in order of preference.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")

_IMAGE_NAME = re.compile(r"^(\d{8})(\.[A-Za-z]+)$")

SizeArg = tuple[int, int] | float | None
CropArg = tuple[int, int, int, int] | None


def image_file_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(H, W)`` of an image file, read from its header only (PIL).

    Raises:
        FileNotFoundError: if the file is missing.
        ValueError: naming the file when it is not a readable image.
    """
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with Image.open(path) as im:
            w, h = im.size
    except Exception as exc:
        raise ValueError(f"{path}: cannot read image ({type(exc).__name__}: {exc})") from None
    return int(h), int(w)


def _resolve_size(size: SizeArg, height: int, width: int, name: str = "size") -> tuple[int, int]:
    if size is None:
        return height, width
    if isinstance(size, (int, float)) and not isinstance(size, bool):
        s = float(size)
        if not s > 0:
            raise ValueError(f"{name} as a scale must be > 0, got {size}")
        return max(1, round(height * s)), max(1, round(width * s))
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be None, a scale or (height, width), got {size!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"{name} must be positive, got {size!r}")
    return h, w


def build_sample(
    images: Sequence[np.ndarray | torch.Tensor],
    intrinsics: Sequence[np.ndarray | torch.Tensor],
    extrinsics: Sequence[np.ndarray | torch.Tensor],
    depth_min: float,
    depth_max: float,
    view_ids: Sequence[int],
    depth: np.ndarray | torch.Tensor | None = None,
    mask: np.ndarray | torch.Tensor | None = None,
    size: SizeArg = None,
    crop: CropArg = None,
    scene: str = "",
) -> dict:
    """Resize and crop the views of one sample consistently and stack them into tensors.

    Every view is resized to the target size with bilinear interpolation
    (``align_corners=False, antialias=True``) and its intrinsics with
    :func:`~cvptools.geometry.camera.scale_intrinsics` (per-axis factors, the package's
    half-pixel rule ``c -> s (c + 0.5) - 0.5``). The ground-truth depth is resized with
    nearest-neighbour sampling of the same pixel mapping (``nearest-exact``): depths are never
    blended across object boundaries, so a resized depth holds only depths of the original.
    The crop ``(top, left, height, width)`` is applied after the resize, in resized pixels,
    with :func:`~cvptools.geometry.camera.crop_intrinsics`.

    Args:
        images: per view ``(H_i, W_i, 3)`` float RGB in ``[0, 1]`` (numpy) or ``(3, H_i, W_i)``
            (torch); view 0 is the reference.
        intrinsics: per view ``(3, 3)`` ``K`` for that view's image as given.
        extrinsics: per view ``(4, 4)`` world-to-camera.
        depth_min: reference depth range start (scene unit).
        depth_max: reference depth range end.
        view_ids: the view ids, reference first.
        depth: optional reference ground truth ``(H_d, W_d)`` (any resolution with the same
            field of view as the reference image; 0 or non-finite = invalid).
        mask: optional extra validity mask of the depth's size (nonzero = valid).
        size: target ``(height, width)``, a scale of the reference image's size, or None
            (the reference image's size).
        crop: optional ``(top, left, height, width)`` in target pixels.
        scene: scene name stored under ``"scene"``.

    Returns:
        The sample dict described in :mod:`cvptools.data.scene`.
    """
    n = len(images)
    if not (n == len(intrinsics) == len(extrinsics) == len(view_ids)) or n == 0:
        raise ValueError(
            f"images, intrinsics, extrinsics and view_ids must have one entry per view, got "
            f"{len(images)}, {len(intrinsics)}, {len(extrinsics)}, {len(view_ids)}"
        )
    if not (np.isfinite(depth_min) and np.isfinite(depth_max) and 0 < depth_min < depth_max):
        raise ValueError(
            f"depth range must satisfy 0 < depth_min < depth_max, got ({depth_min}, {depth_max})"
        )
    tensors = []
    for i, img in enumerate(images):
        t = torch.as_tensor(np.asarray(img) if not isinstance(img, torch.Tensor) else img)
        if not isinstance(img, torch.Tensor):
            if t.dim() != 3 or t.shape[2] != 3:
                raise ValueError(f"images[{i}] must have shape (H, W, 3), got {tuple(t.shape)}")
            t = t.permute(2, 0, 1)
        elif t.dim() != 3 or t.shape[0] != 3:
            raise ValueError(f"images[{i}] must have shape (3, H, W), got {tuple(t.shape)}")
        tensors.append(t.to(torch.float32))
    ref_h, ref_w = tensors[0].shape[1:]
    th, tw = _resolve_size(size, ref_h, ref_w)

    out_images, out_K = [], []
    for i, t in enumerate(tensors):
        K = torch.as_tensor(np.asarray(intrinsics[i]) if not isinstance(intrinsics[i], torch.Tensor)
                            else intrinsics[i]).to(torch.float64)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsics[{i}] must have shape (3, 3), got {tuple(K.shape)}")
        h, w = t.shape[1:]
        if (h, w) != (th, tw):
            t = F.interpolate(
                t[None], size=(th, tw), mode="bilinear", align_corners=False, antialias=True
            )[0].clamp_(0.0, 1.0)
            K = scale_intrinsics(K, (tw / w, th / h))
        out_images.append(t)
        out_K.append(K)
    E = []
    for i, e in enumerate(extrinsics):
        e = torch.as_tensor(np.asarray(e) if not isinstance(e, torch.Tensor) else e)
        if e.shape != (4, 4):
            raise ValueError(f"extrinsics[{i}] must have shape (4, 4), got {tuple(e.shape)}")
        E.append(e.to(torch.float64))

    gt = valid = None
    if depth is not None:
        gt = torch.as_tensor(np.asarray(depth) if not isinstance(depth, torch.Tensor)
                             else depth).to(torch.float32)
        if gt.dim() != 2:
            raise ValueError(f"depth must have shape (H, W), got {tuple(gt.shape)}")
        extra = None
        if mask is not None:
            extra = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor)
                                    else mask)
            if extra.shape != gt.shape:
                raise ValueError(
                    f"mask shape {tuple(extra.shape)} differs from depth {tuple(gt.shape)}"
                )
            extra = extra.to(torch.float32)
        if tuple(gt.shape) != (th, tw):
            gt = F.interpolate(gt[None, None], size=(th, tw), mode="nearest-exact")[0, 0]
            if extra is not None:
                extra = F.interpolate(extra[None, None], size=(th, tw), mode="nearest-exact")[0, 0]
        valid = torch.isfinite(gt) & (gt > 0)
        if extra is not None:
            valid &= extra > 0.5

    if crop is not None:
        try:
            top, left, ch, cw = (int(v) for v in crop)
        except (TypeError, ValueError):
            raise ValueError(f"crop must be (top, left, height, width), got {crop!r}") from None
        if top < 0 or left < 0 or ch < 1 or cw < 1 or top + ch > th or left + cw > tw:
            raise ValueError(
                f"crop (top={top}, left={left}, height={ch}, width={cw}) exceeds the "
                f"{th}x{tw} image"
            )
        out_images = [t[:, top:top + ch, left:left + cw] for t in out_images]
        out_K = [crop_intrinsics(K, top, left) for K in out_K]
        if gt is not None:
            gt = gt[top:top + ch, left:left + cw]
            valid = valid[top:top + ch, left:left + cw]

    sample = {
        "images": torch.stack(out_images).contiguous(),
        "intrinsics": torch.stack(out_K).to(torch.float32),
        "extrinsics": torch.stack(E).to(torch.float32),
        "depth_min": torch.tensor(float(depth_min), dtype=torch.float32),
        "depth_max": torch.tensor(float(depth_max), dtype=torch.float32),
        "view_ids": torch.tensor([int(v) for v in view_ids], dtype=torch.int64),
        "scene": str(scene),
    }
    if gt is not None:
        sample["depth"] = gt.contiguous()
        sample["mask"] = valid.contiguous()
    return sample


@dataclass
class SceneView:
    """One view of an :class:`MVSScene`.

    Attributes:
        id: view id (the ``{id:08d}`` in the file names).
        image_path: the image file.
        cam_path: the ``cam.txt`` file.
        depth_path: the ground-truth PFM, or None.
        source_ids: source view ids from ``pair.txt``, best first.
        scores: the matching ``pair.txt`` scores.
        mask_path: the mask image, or None.
    """

    id: int
    image_path: Path
    cam_path: Path
    depth_path: Path | None
    source_ids: list[int]
    scores: list[float] = field(default_factory=list)
    mask_path: Path | None = None


class MVSScene:
    """A scene folder in MVSNet layout (see :mod:`cvptools.data.scene`), validated on open.

    Opening checks that ``pair.txt`` is well formed, that every view it names has an image
    and a ``cam.txt``, and parses every camera (so a malformed file fails here, naming the
    file and line). The views are the references listed in ``pair.txt``; images it does not
    list are ignored (with a warning).

    Args:
        root: the scene folder.
        depth_max_policy: how ``cam.txt`` depth ranges are completed (see
            :func:`~cvptools.data.io.read_cam_txt`): ``"auto"``, ``"interval"`` or a float.
        num_depth: plane count assumed for cam files giving only ``depth_min depth_interval``.

    Raises:
        FileNotFoundError: naming the missing folder, ``pair.txt``, image or cam file.
        ValueError: naming the file (and line) that is malformed or names absent views.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        depth_max_policy: str | float = "auto",
        num_depth: int = DEFAULT_NUM_DEPTH,
    ) -> None:
        from cvptools.data.io import _read_pair_lines

        self.root = Path(root)
        self.depth_max_policy = depth_max_policy
        self.num_depth = int(num_depth)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: scene folder not found")
        image_dir = self.root / "images"
        if not image_dir.is_dir():
            raise FileNotFoundError(f"{image_dir}: images folder not found (MVSNet layout "
                                    "needs images/, cams/ and pair.txt)")
        images: dict[int, Path] = {}
        for p in sorted(image_dir.iterdir()):
            m = _IMAGE_NAME.match(p.name)
            if not m or m.group(2).lower() not in IMAGE_EXTENSIONS:
                continue
            vid = int(m.group(1))
            if vid in images:
                raise ValueError(f"{image_dir}: two images for view {vid}: "
                                 f"{images[vid].name} and {p.name}")
            images[vid] = p
        pair_path = self.root / "pair.txt"
        pairs, lines = _read_pair_lines(
            pair_path, None, id_bound=(max(images) + 1) if images else None
        )
        for ref, srcs in pairs.items():
            for vid in [ref] + [s for s, _ in srcs]:
                if vid not in images:
                    line = lines[ref][0] if vid == ref else lines[ref][1]
                    raise ValueError(
                        f"{pair_path}:{line}: names view {vid} but {image_dir} has no image "
                        f"{vid:08d}{{{','.join(IMAGE_EXTENSIONS)}}}"
                    )
        unlisted = sorted(set(images) - set(pairs))
        if unlisted:
            warnings.warn(
                f"{self.root}: {len(unlisted)} image(s) not listed in pair.txt are ignored "
                f"(e.g. {images[unlisted[0]].name})",
                stacklevel=2,
            )
        depth_dir, mask_dir = self.root / "depths", self.root / "masks"
        self._views: dict[int, SceneView] = {}
        self._cams: dict[int, CamFile] = {}
        for vid in sorted(pairs):
            cam_path = self.root / "cams" / f"{vid:08d}_cam.txt"
            if not cam_path.is_file():
                raise FileNotFoundError(
                    f"{cam_path}: camera file missing for image {images[vid].name}"
                )
            self._cams[vid] = read_cam_txt(cam_path, depth_max_policy, self.num_depth)
            depth_path = depth_dir / f"{vid:08d}.pfm"
            mask_path = mask_dir / f"{vid:08d}.png"
            self._views[vid] = SceneView(
                id=vid,
                image_path=images[vid],
                cam_path=cam_path,
                depth_path=depth_path if depth_path.is_file() else None,
                source_ids=[s for s, _ in pairs[vid]],
                scores=[float(sc) for _, sc in pairs[vid]],
                mask_path=mask_path if mask_path.is_file() else None,
            )
        self._sizes: dict[int, tuple[int, int]] = {}

    # ------------------------------------------------------------------ metadata
    @property
    def name(self) -> str:
        """The scene folder's name."""
        return self.root.resolve().name

    @property
    def view_ids(self) -> list[int]:
        """Ids of the views (the references of ``pair.txt``), ascending."""
        return list(self._views)

    @property
    def num_views(self) -> int:
        """Number of views."""
        return len(self._views)

    @property
    def views(self) -> list[SceneView]:
        """All :class:`SceneView` records, by ascending id."""
        return list(self._views.values())

    def view(self, view_id: int) -> SceneView:
        """The :class:`SceneView` of ``view_id``."""
        try:
            return self._views[int(view_id)]
        except KeyError:
            raise ValueError(
                f"view_id {view_id} is not a view of {self.root} (views: {self._id_range()})"
            ) from None

    def _id_range(self) -> str:
        ids = self.view_ids
        return f"{ids[0]}..{ids[-1]}" if ids else "none"

    def cam_file(self, view_id: int) -> CamFile:
        """The parsed ``cam.txt`` of ``view_id`` (float64 matrices)."""
        self.view(view_id)
        return self._cams[int(view_id)]

    def image_size(self, view_id: int | None = None) -> tuple[int, int]:
        """``(H, W)`` of one view's image, or with ``view_id=None`` the size all views share.

        Raises:
            ValueError: with ``view_id=None`` when the views differ in size (naming two).
        """
        if view_id is not None:
            vid = self.view(view_id).id
            if vid not in self._sizes:
                self._sizes[vid] = image_file_size(self._views[vid].image_path)
            return self._sizes[vid]
        sizes = {vid: self.image_size(vid) for vid in self._views}
        distinct = sorted(set(sizes.values()))
        if len(distinct) > 1:
            a = next(v for v, s in sizes.items() if s == distinct[0])
            b = next(v for v, s in sizes.items() if s == distinct[1])
            raise ValueError(
                f"{self.root}: images differ in size: view {a} is {distinct[0][0]}x"
                f"{distinct[0][1]}, view {b} is {distinct[1][0]}x{distinct[1][1]} (pass a "
                "view_id, or a size to sample())"
            )
        return distinct[0]

    def depth_range(self, view_id: int) -> tuple[float, float]:
        """``(depth_min, depth_max)`` of ``view_id`` from its ``cam.txt`` (scene unit)."""
        cam = self.cam_file(view_id)
        return cam.depth_min, cam.depth_max

    def source_views(self, view_id: int, n: int, repeat: bool = True) -> list[int]:
        """The ``n`` best source views of ``view_id`` (``pair.txt`` order).

        When fewer than ``n`` are listed, the listed ones are repeated in order (best first,
        cyclically: ``[a, b]`` for ``n=5`` gives ``[a, b, a, b, a]``) so a batch keeps a
        fixed view count; the network then sees a view twice, which is harmless for the
        variance cost. With ``repeat=False`` this raises instead.

        Raises:
            ValueError: if ``view_id`` has no source views at all, or too few and
                ``repeat=False``.
        """
        if int(n) < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        srcs = self.view(view_id).source_ids
        n = int(n)
        if len(srcs) >= n:
            return srcs[:n]
        if not srcs:
            raise ValueError(
                f"{self.root / 'pair.txt'}: view {view_id} has no source views ({n} requested)"
            )
        if not repeat:
            raise ValueError(
                f"{self.root / 'pair.txt'}: view {view_id} has {len(srcs)} source views, "
                f"{n} requested"
            )
        return [srcs[i % len(srcs)] for i in range(n)]

    # ------------------------------------------------------------------ loading
    def load_image(self, view_id: int) -> torch.Tensor:
        """The image of ``view_id`` as ``(3, H, W)`` float32 RGB in ``[0, 1]``."""
        img = read_image(self.view(view_id).image_path)
        self._sizes[int(view_id)] = img.shape[:2]
        return torch.from_numpy(img).permute(2, 0, 1).contiguous()

    def load_camera(self, view_id: int) -> Camera:
        """The unbatched float32 :class:`~cvptools.geometry.camera.Camera` of ``view_id``.

        Its size is the image's (read from the file header).
        """
        cam = self.cam_file(view_id)
        h, w = self.image_size(view_id)
        return Camera(
            torch.from_numpy(cam.intrinsics).to(torch.float32),
            torch.from_numpy(cam.extrinsics).to(torch.float32),
            h,
            w,
        )

    def load_depth(self, view_id: int) -> torch.Tensor | None:
        """Ground-truth depth ``(H, W)`` float32 of ``view_id``, or None when there is none."""
        p = self.view(view_id).depth_path
        return None if p is None else torch.from_numpy(read_pfm(p))

    def load_mask(self, view_id: int) -> torch.Tensor | None:
        """The ``masks/`` image of ``view_id`` as ``(H, W)`` bool (> 0.5), or None."""
        p = self.view(view_id).mask_path
        if p is None:
            return None
        return torch.from_numpy(read_image(p).mean(axis=2) > 0.5)

    def sample(
        self,
        ref_id: int,
        num_src: int,
        size: SizeArg = None,
        crop: CropArg = None,
        depth_range: tuple[float, float] | None = None,
        repeat: bool = True,
    ) -> dict:
        """One network-ready sample: ``ref_id`` and its ``num_src`` best source views.

        See :func:`build_sample` for resizing (bilinear images, rescaled intrinsics,
        nearest-neighbour depth) and :meth:`source_views` for the repetition of source views
        when fewer than ``num_src`` exist.

        Args:
            ref_id: reference view id.
            num_src: number of source views (``V = num_src + 1``).
            size: target ``(height, width)``, a scale factor, or None (the reference size;
                other views are resized to it).
            crop: optional ``(top, left, height, width)`` in target pixels.
            depth_range: ``(depth_min, depth_max)`` overriding the reference cam file's.
            repeat: repeat source views when too few exist (else raise).

        Returns:
            The sample dict (see the module docstring); ``depth``/``mask`` only when the
            reference has ground truth.
        """
        ids = [self.view(ref_id).id] + self.source_views(ref_id, num_src, repeat=repeat)
        images = [self.load_image(v) for v in ids]
        cams = [self.cam_file(v) for v in ids]
        if depth_range is None:
            dmin, dmax = cams[0].depth_min, cams[0].depth_max
        else:
            dmin, dmax = (float(x) for x in depth_range)
        depth = self.load_depth(ids[0])
        mask = self.load_mask(ids[0]) if depth is not None else None
        if mask is not None and tuple(mask.shape) != tuple(depth.shape):
            mask = F.interpolate(mask[None, None].float(), size=tuple(depth.shape),
                                 mode="nearest-exact")[0, 0]
        return build_sample(
            images,
            [c.intrinsics for c in cams],
            [c.extrinsics for c in cams],
            dmin,
            dmax,
            ids,
            depth=depth,
            mask=mask,
            size=size,
            crop=crop,
            scene=self.name,
        )

    def __len__(self) -> int:
        return self.num_views

    def __repr__(self) -> str:
        return f"MVSScene({str(self.root)!r}, views={self.num_views})"
