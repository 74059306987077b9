"""Torch datasets over MVSNet-layout scenes, DTU (training and test layouts), Tanks and Temples.

Every dataset yields the sample dicts of :mod:`cvptools.data.scene` (``images (V, 3, H, W)``,
``intrinsics (V, 3, 3)``, ``extrinsics (V, 4, 4)``, ``depth_min ()``, ``depth_max ()``,
``view_ids (V,)``, ``scene``, and ``depth``/``mask (H, W)`` where ground truth exists), which
``torch.utils.data.default_collate`` batches to ``(B, V, 3, H, W)`` etc. ``num_views`` always
counts the reference: ``V = num_views``, ``num_views - 1`` source views.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from cvptools.data.io import DEFAULT_NUM_DEPTH, read_cam_txt, read_image, read_pair_txt, read_pfm
from cvptools.data.scene import CropArg, MVSScene, SizeArg, build_sample
from cvptools.geometry.camera import scale_intrinsics

__all__ = [
    "SceneDataset",
    "DTUDataset",
    "TanksAndTemplesDataset",
    "DTU_TRAIN_SCANS",
    "DTU_VAL_SCANS",
    "DTU_TEST_SCANS",
    "TNT_INTERMEDIATE_SCENES",
    "TNT_ADVANCED_SCENES",
]

#: DTU training scans of the MVSNet split (79 scans).
DTU_TRAIN_SCANS = (
    2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53,
    55, 57, 58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91,
    92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113,
    115, 116, 119, 120, 121, 122, 123, 124, 125, 126, 127, 128,
)
#: DTU validation scans of the MVSNet split (18 scans).
DTU_VAL_SCANS = (3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117)
#: DTU evaluation scans (22 scans, the list every paper reports on; docs/design.md section 6).
DTU_TEST_SCANS = (
    1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118,
)
#: Tanks and Temples intermediate scenes.
TNT_INTERMEDIATE_SCENES = (
    "Family", "Francis", "Horse", "Lighthouse", "M60", "Panther", "Playground", "Train",
)
#: Tanks and Temples advanced scenes.
TNT_ADVANCED_SCENES = ("Auditorium", "Ballroom", "Courtroom", "Museum", "Palace", "Temple")

#: Number of DTU lighting conditions (``light`` 0..6).
DTU_NUM_LIGHTS = 7


def _check_num_views(num_views: int) -> int:
    if int(num_views) != num_views or int(num_views) < 1:
        raise ValueError(f"num_views must be an integer >= 1 (reference included), got "
                         f"{num_views}")
    return int(num_views)


class SceneDataset(Dataset):
    """One item per (scene, reference view) over MVSNet-layout scene folders.

    Args:
        root_or_roots: a scene folder (holding ``pair.txt``), a folder whose sub-folders are
            scenes (those holding a ``pair.txt``, sorted by name), or a list of either.
        num_views: views per item, reference included (``num_views - 1`` sources; repeated
            when a view lists fewer, see :meth:`MVSScene.source_views`).
        size: target ``(height, width)``, a scale factor, or None (each reference's size).
        depth_range: ``(depth_min, depth_max)`` overriding every cam file's range.
        crop: optional ``(top, left, height, width)`` in target pixels.
        depth_max_policy: see :func:`~cvptools.data.io.read_cam_txt`.
        num_depth: plane count assumed for cam files giving only ``depth_min depth_interval``.

    Raises:
        FileNotFoundError: when a folder or a scene file is missing.
        ValueError: when a scene is malformed or no scene is found.
    """

    def __init__(
        self,
        root_or_roots: str | os.PathLike | Sequence[str | os.PathLike],
        num_views: int = 3,
        size: SizeArg = None,
        depth_range: tuple[float, float] | None = None,
        crop: CropArg = None,
        depth_max_policy: str | float = "auto",
        num_depth: int = DEFAULT_NUM_DEPTH,
    ) -> None:
        self.num_views = _check_num_views(num_views)
        self.size = size
        self.depth_range = depth_range
        self.crop = crop
        roots = (
            [root_or_roots]
            if isinstance(root_or_roots, (str, os.PathLike))
            else list(root_or_roots)
        )
        folders: list[Path] = []
        for r in roots:
            r = Path(r)
            if not r.is_dir():
                raise FileNotFoundError(f"{r}: scene folder not found")
            if (r / "pair.txt").is_file():
                folders.append(r)
                continue
            subs = sorted(p for p in r.iterdir() if (p / "pair.txt").is_file())
            if not subs:
                raise FileNotFoundError(
                    f"{r}: neither a scene (no pair.txt) nor a folder of scenes"
                )
            folders += subs
        if not folders:
            raise ValueError("root_or_roots names no scene")
        self.scenes = [MVSScene(f, depth_max_policy, num_depth) for f in folders]
        self.items = [(si, vid) for si, sc in enumerate(self.scenes) for vid in sc.view_ids]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        si, vid = self.items[index]
        return self.scenes[si].sample(
            vid, self.num_views - 1, size=self.size, crop=self.crop, depth_range=self.depth_range
        )


class TanksAndTemplesDataset(SceneDataset):
    """Tanks and Temples scenes in MVSNet layout.

    Each scene is looked up as ``{root}/{split}/{scene}``, then ``{root}/{scene}``.

    Args:
        root: the dataset folder.
        split: ``"intermediate"`` or ``"advanced"``.
        scenes: scene names; None = the split's standard list
            (:data:`TNT_INTERMEDIATE_SCENES` or :data:`TNT_ADVANCED_SCENES`), all required.
        num_views: views per item, reference included.
        size, depth_range, crop, depth_max_policy, num_depth: as :class:`SceneDataset`.

    Raises:
        FileNotFoundError: listing the scenes not found and where they were looked for.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "intermediate",
        scenes: Sequence[str] | None = None,
        num_views: int = 5,
        size: SizeArg = None,
        depth_range: tuple[float, float] | None = None,
        crop: CropArg = None,
        depth_max_policy: str | float = "auto",
        num_depth: int = DEFAULT_NUM_DEPTH,
    ) -> None:
        lists = {"intermediate": TNT_INTERMEDIATE_SCENES, "advanced": TNT_ADVANCED_SCENES}
        if split not in lists:
            raise ValueError(f"split must be 'intermediate' or 'advanced', got {split!r}")
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: Tanks and Temples folder not found")
        names = list(lists[split] if scenes is None else scenes)
        if not names:
            raise ValueError("scenes must not be empty")
        folders, missing = [], []
        for name in names:
            for cand in (root / split / name, root / name):
                if (cand / "pair.txt").is_file():
                    folders.append(cand)
                    break
            else:
                missing.append(name)
        if missing:
            raise FileNotFoundError(
                f"{root}: scene(s) {', '.join(missing)} not found (looked for "
                f"{root / split}/NAME/pair.txt and {root}/NAME/pair.txt)"
            )
        self.split = split
        super().__init__(folders, num_views, size, depth_range, crop, depth_max_policy,
                         num_depth)


def _scan_number(scan: int | str) -> int:
    if isinstance(scan, str):
        s = scan.strip().lower()
        s = s[4:] if s.startswith("scan") else s
        if not s.isdigit():
            raise ValueError(f"scan {scan!r} must be a number or 'scanN'")
        return int(s)
    return int(scan)


class DTUDataset(Dataset):
    """DTU in the MVSNet preprocessing: the training layout or the per-scan test layout.

    Training layout (``layout="train"``)::

        root/Cameras/train/{id:08d}_cam.txt        shared by all scans
        root/Cameras/pair.txt                      shared by all scans
        root/Rectified/scan{n}_train/rect_{id+1:03d}_{light}_r5000.png
        root/Depths/scan{n}_train/depth_map_{id:04d}.pfm

    In the MVSNet data the images are 640x512 and the depth maps 160x128, and the training
    cam files' intrinsics refer to the 160x128 frame (the 1/4-resolution feature map), not to
    the images. ``intrinsics_size`` says which frame the intrinsics refer to; ``"auto"`` picks,
    per item, whichever of the image and depth sizes has its centre closer to the principal
    point. By default (``size=None``) items come at the depth map's resolution: the images are
    resized (bilinear, antialiased) to the depth size and the intrinsics rescaled with the
    half-pixel rule from the frame they refer to; nothing is upsampled. An explicit ``size``
    resizes images and depth (nearest) to it.

    Test layout (``layout="test"``): ``root/scan{n}/`` is an :class:`MVSScene`
    (``images/{id:08d}.jpg``, ``cams/{id:08d}_cam.txt`` with intrinsics for the images,
    ``pair.txt``).

    Args:
        root: the dataset folder.
        split: ``"train"``, ``"val"`` or ``"test"``: picks the standard scan list
            (:data:`DTU_TRAIN_SCANS`, :data:`DTU_VAL_SCANS`, :data:`DTU_TEST_SCANS`) when
            ``scans`` is None.
        layout: ``"train"`` or ``"test"``; None = ``"test"`` for ``split="test"``, else
            ``"train"``.
        num_views: views per item, reference included.
        light: training layout only: an int 0..6 (fixed), None (random per item, drawn from a
            generator seeded by ``(seed, epoch, index)``, so reproducible and identical in
            every DataLoader worker; see :meth:`set_epoch`), or ``"all"`` (one item per
            scan, view and light, MVSNet practice: 7x the items).
        scans: scan numbers (ints or ``"scanN"``); None = the split's standard list. Every
            scan must be present.
        size: target ``(height, width)``, a scale factor of the reference image, or None (see
            above).
        depth_range: ``(depth_min, depth_max)`` overriding the cam files'.
        crop: optional ``(top, left, height, width)`` in target pixels.
        depth_max_policy: see :func:`~cvptools.data.io.read_cam_txt` (DTU files give
            ``425 2.5``: 905 with the default 192 planes; ``num_depth=256`` gives the
            released CVP-MVSNet's 1065).
        num_depth: plane count assumed for cam files giving only two numbers.
        seed: seed of the random light choice.
        intrinsics_size: training layout: ``"auto"``, ``"image"``, ``"depth"`` or
            ``(height, width)``: the frame the cam files' intrinsics refer to.

    Raises:
        FileNotFoundError: listing missing scans or files.
        ValueError: on bad arguments or malformed files.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        layout: str | None = None,
        num_views: int = 3,
        light: int | str | None = None,
        scans: Sequence[int | str] | None = None,
        size: SizeArg = None,
        depth_range: tuple[float, float] | None = None,
        crop: CropArg = None,
        depth_max_policy: str | float = "auto",
        num_depth: int = DEFAULT_NUM_DEPTH,
        seed: int = 0,
        intrinsics_size: str | tuple[int, int] = "auto",
    ) -> None:
        lists = {"train": DTU_TRAIN_SCANS, "val": DTU_VAL_SCANS, "test": DTU_TEST_SCANS}
        if split not in lists:
            raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
        if layout is None:
            layout = "test" if split == "test" else "train"
        if layout not in ("train", "test"):
            raise ValueError(f"layout must be 'train' or 'test', got {layout!r}")
        if not (light is None or light == "all" or (
            isinstance(light, int) and not isinstance(light, bool)
            and 0 <= light < DTU_NUM_LIGHTS
        )):
            raise ValueError(f"light must be None, 'all' or an int in 0..6, got {light!r}")
        if not (intrinsics_size in ("auto", "image", "depth") or (
            isinstance(intrinsics_size, (tuple, list)) and len(intrinsics_size) == 2
        )):
            raise ValueError(
                f"intrinsics_size must be 'auto', 'image', 'depth' or (height, width), got "
                f"{intrinsics_size!r}"
            )
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: DTU folder not found")
        self.split, self.layout, self.light = split, layout, light
        self.num_views = _check_num_views(num_views)
        self.size, self.depth_range, self.crop = size, depth_range, crop
        self.seed, self.epoch = int(seed), 0
        self.intrinsics_size = intrinsics_size
        self.scans = [_scan_number(s) for s in (lists[split] if scans is None else scans)]
        if not self.scans:
            raise ValueError("scans must not be empty")

        if layout == "test":
            folders = [self.root / f"scan{n}" for n in self.scans]
            missing = [n for n, f in zip(self.scans, folders) if not (f / "pair.txt").is_file()]
            if missing:
                raise FileNotFoundError(
                    f"{self.root}: DTU test-layout scan(s) {', '.join(map(str, missing))} not "
                    f"found (expected {self.root}/scanN/pair.txt; pass scans=[...] for a subset)"
                )
            self._scenes = SceneDataset(
                folders, self.num_views, size, depth_range, crop, depth_max_policy, num_depth
            )
            self.items = [(self._scenes.scenes[si].name, vid, None)
                          for si, vid in self._scenes.items]
            return

        cam_dir = self.root / "Cameras" / "train"
        pair_path = self.root / "Cameras" / "pair.txt"
        if not pair_path.is_file():
            raise FileNotFoundError(f"{pair_path}: DTU training-layout pair file not found")
        self.pairs = read_pair_txt(pair_path)
        self.cams = {}
        for vid in self.pairs:
            p = cam_dir / f"{vid:08d}_cam.txt"
            if not p.is_file():
                raise FileNotFoundError(f"{p}: camera file missing for view {vid}")
            self.cams[vid] = read_cam_txt(p, depth_max_policy, num_depth)
        missing = [n for n in self.scans
                   if not (self.root / "Rectified" / f"scan{n}_train").is_dir()]
        if missing:
            raise FileNotFoundError(
                f"{self.root}: DTU training-layout scan(s) {', '.join(map(str, missing))} not "
                f"found (expected {self.root}/Rectified/scanN_train/; pass scans=[...] for a "
                "subset)"
            )
        lights = range(DTU_NUM_LIGHTS) if light == "all" else [light]
        self.items = [(f"scan{n}", vid, lt) for n in self.scans for vid in self.pairs
                      for lt in lights]

    def set_epoch(self, epoch: int) -> None:
        """Change the epoch mixed into the seed of the random light choice."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def image_path(self, scan: int | str, view_id: int, light: int) -> Path:
        """Training-layout image file of a scan, view and light."""
        n = _scan_number(scan)
        return (self.root / "Rectified" / f"scan{n}_train"
                / f"rect_{view_id + 1:03d}_{light}_r5000.png")

    def depth_path(self, scan: int | str, view_id: int) -> Path:
        """Training-layout depth map of a scan and view."""
        n = _scan_number(scan)
        return self.root / "Depths" / f"scan{n}_train" / f"depth_map_{view_id:04d}.pfm"

    def _light_of(self, index: int) -> int:
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        return int(rng.integers(0, DTU_NUM_LIGHTS))

    def _cam_frame(self, K: np.ndarray, img_hw, depth_hw) -> tuple[int, int]:
        """The (H, W) frame the intrinsics ``K`` refer to."""
        mode = self.intrinsics_size
        if mode == "image" or (mode == "auto" and depth_hw is None):
            return img_hw
        if mode == "depth":
            if depth_hw is None:
                raise ValueError("intrinsics_size='depth' needs depth maps")
            return depth_hw
        if mode != "auto":
            return int(mode[0]), int(mode[1])

        def off(hw):  # principal point's distance from the frame centre, in frame widths
            h, w = hw
            return abs(K[0, 2] - (w - 1) / 2) / w + abs(K[1, 2] - (h - 1) / 2) / h

        return depth_hw if off(depth_hw) < off(img_hw) else img_hw

    def __getitem__(self, index: int) -> dict:
        scan, ref, light = self.items[index]
        if self.layout == "test":
            return self._scenes[index]
        if light is None:
            light = self.light if self.light is not None else self._light_of(index)
        srcs = [s for s, _ in self.pairs[ref]][: self.num_views - 1]
        if not srcs and self.num_views > 1:
            raise ValueError(f"{self.root / 'Cameras' / 'pair.txt'}: view {ref} has no sources")
        while len(srcs) < self.num_views - 1:  # repeat the best ones (as MVSScene does)
            srcs.append(srcs[len(srcs) % max(1, len(srcs))])
        ids = [ref] + srcs
        images = [read_image(self.image_path(scan, v, light)) for v in ids]
        dpath = self.depth_path(scan, ref)
        if not dpath.is_file():
            raise FileNotFoundError(f"{dpath}: DTU depth map missing")
        depth = read_pfm(dpath)
        depth_hw = depth.shape[:2]
        Ks = []
        for v, img in zip(ids, images):
            K = self.cams[v].intrinsics
            frame = self._cam_frame(K, img.shape[:2], depth_hw)
            ih, iw = img.shape[:2]
            if tuple(frame) != (ih, iw):  # bring K to the image's own frame
                K = scale_intrinsics(torch.from_numpy(K), (iw / frame[1], ih / frame[0]))
            Ks.append(K)
        size = self.size if self.size is not None else tuple(depth_hw)
        cam = self.cams[ref]
        dmin, dmax = (cam.depth_min, cam.depth_max) if self.depth_range is None else (
            float(self.depth_range[0]), float(self.depth_range[1]))
        return build_sample(
            images, Ks, [self.cams[v].extrinsics for v in ids], dmin, dmax, ids,
            depth=depth, size=size, crop=self.crop, scene=scan,
        )
