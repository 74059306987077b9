"""Training data: dataset construction from a :class:`TrainConfig`, the seeded batch sampler,
photometric augmentation, a synthetic-scene dataset and an analytic textured-plane dataset.

Data order is a pure function of ``(seed, epoch)`` (:class:`GlobalBatchSampler`), and every
random choice made while loading an item (augmentation, DTU light) is a pure function of
``(seed, epoch, index)``: the order and content of every batch are the same in an uninterrupted
run, a resumed run, any number of DataLoader workers and any number of DDP ranks.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from cvptools._atomic import atomic_path
from cvptools.geometry.camera import look_at

__all__ = [
    "GlobalBatchSampler",
    "EpochDataset",
    "PlaneSceneDataset",
    "SyntheticDataset",
    "photometric_augment",
    "build_datasets",
    "derive_seed",
    "SAMPLE_KEYS",
    "VAL_SEED_OFFSET",
]

#: Keys of a sample dict the training loop uses (others are dropped before collation).
SAMPLE_KEYS = ("images", "intrinsics", "extrinsics", "depth_min", "depth_max", "depth", "mask")
#: First seed of the validation scenes of the ``planes`` dataset (train seeds start at 0).
VAL_SEED_OFFSET = 1_000_000


def derive_seed(*parts: int) -> int:
    """A 63-bit seed that is a pure function of integer ``parts`` (NumPy SeedSequence)."""
    ss = np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts])
    return int(ss.generate_state(1, dtype=np.uint64)[0] & np.uint64(2**63 - 1))


# ---------------------------------------------------------------------- sampling
class GlobalBatchSampler(Sampler):
    """Micro-batches of ``(epoch, index)`` for one rank, the order a pure function of seed/epoch.

    The epoch's permutation is ``torch.randperm(len, generator seeded by derive_seed(seed,
    epoch))``. Optimiser step ``s`` consumes the global batch ``perm[s B : (s + 1) B]``; it is
    split into ``world * accumulate`` consecutive micro-batches of ``B / (world * accumulate)``
    items, micro-batch ``j`` going to rank ``j // accumulate``. Hence a single process with
    ``accumulate = world * a`` sees exactly the micro-batches that ``world`` DDP ranks with
    ``accumulate = a`` see together. The last incomplete global batch is dropped.

    Args:
        length: dataset size.
        batch_size: GLOBAL batch ``B``.
        seed: run seed.
        epoch: epoch number (0-based).
        rank / world: this process's DDP rank and the world size.
        accumulate: micro-batches per step on each rank.
        max_steps: cap on steps (0 = none).
        start_step: first step to yield (resuming mid-epoch).
    """

    def __init__(self, length: int, batch_size: int, seed: int, epoch: int, rank: int = 0,
                 world: int = 1, accumulate: int = 1, max_steps: int = 0,
                 start_step: int = 0) -> None:
        parts = world * accumulate
        if batch_size % parts:
            raise ValueError(
                f"batch_size {batch_size} must be divisible by world_size x accumulate = "
                f"{world} x {accumulate}"
            )
        if length < batch_size:
            raise ValueError(
                f"the training split has {length} samples, fewer than one batch ({batch_size})"
            )
        self.length, self.batch_size, self.seed, self.epoch = length, batch_size, seed, epoch
        self.rank, self.world, self.accumulate = rank, world, accumulate
        self.micro = batch_size // parts
        steps = length // batch_size
        self.num_steps = min(steps, max_steps) if max_steps else steps
        self.start_step = start_step

    def permutation(self) -> torch.Tensor:
        """The epoch's permutation ``(length,)`` int64."""
        g = torch.Generator().manual_seed(derive_seed(self.seed, self.epoch))
        return torch.randperm(self.length, generator=g)

    def step_indices(self, step: int) -> list[list[int]]:
        """This rank's ``accumulate`` micro-batches of dataset indices at ``step``."""
        perm = self.permutation()
        return self._micro_batches(perm, step)

    def _micro_batches(self, perm: torch.Tensor, step: int) -> list[list[int]]:
        base = step * self.batch_size
        out = []
        for a in range(self.accumulate):
            j = self.rank * self.accumulate + a
            lo = base + j * self.micro
            out.append(perm[lo:lo + self.micro].tolist())
        return out

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        perm = self.permutation()
        for step in range(self.start_step, self.num_steps):
            for mb in self._micro_batches(perm, step):
                yield [(self.epoch, i) for i in mb]

    def __len__(self) -> int:
        return max(0, self.num_steps - self.start_step) * self.accumulate


# ---------------------------------------------------------------------- augmentation
def photometric_augment(images: torch.Tensor, rng: np.random.Generator,
                        brightness: float = 0.1, contrast: float = 0.2,
                        gamma: float = 0.2) -> torch.Tensor:
    """Independent brightness / contrast / gamma jitter of every view.

    Per view: ``x' = clip((x - mean) c + mean + b, 0, 1) ** g`` with ``c ~ U(1 - contrast,
    1 + contrast)``, ``b ~ U(-brightness, brightness)``, ``log g ~ U(log(1 - gamma),
    -log(1 - gamma))``. Geometry is untouched, so depth, cameras and masks stay valid.

    Args:
        images: ``(V, 3, H, W)`` RGB in [0, 1].
        rng: the generator drawing the factors (seeded by the caller).

    Returns:
        ``(V, 3, H, W)`` float32 in [0, 1].
    """
    V = images.shape[0]
    c = rng.uniform(1 - contrast, 1 + contrast, V)
    b = rng.uniform(-brightness, brightness, V)
    lg = -math.log(1 - gamma) if gamma > 0 else 0.0
    g = np.exp(rng.uniform(-lg, lg, V))
    c, b, g = (torch.as_tensor(x, dtype=images.dtype).view(V, 1, 1, 1) for x in (c, b, g))
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    out = ((images - mean) * c + mean + b).clamp(0.0, 1.0)
    return out.clamp_min(1e-6).pow(g).clamp(0.0, 1.0)


class EpochDataset(Dataset):
    """Wraps a dataset for the training loop: items are addressed by ``(epoch, index)``.

    The epoch is forwarded to the base dataset's ``set_epoch`` (DTU's seeded light choice) and
    mixed into the seed of the augmentation, so an item is a pure function of
    ``(seed, epoch, index)`` wherever it is loaded. Only :data:`SAMPLE_KEYS` are kept.

    Args:
        base: a dataset of sample dicts.
        seed: run seed.
        augment: apply :func:`photometric_augment`.
    """

    def __init__(self, base: Dataset, seed: int = 0, augment: bool = False) -> None:
        self.base, self.seed, self.augment = base, int(seed), bool(augment)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key) -> dict:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(epoch)
        s = self.base[index]
        if "depth" not in s:
            raise ValueError(f"training sample {index} ({s.get('scene', '?')}) has no GT depth")
        # contiguous: a DataLoader worker's collate makes them so, and the convolutions' results
        # depend on the memory format (bit-exactness with any num_workers)
        s = {k: s[k].contiguous() for k in SAMPLE_KEYS if k in s}
        if "mask" not in s:
            d = s["depth"]
            s["mask"] = torch.isfinite(d) & (d > 0)
        if self.augment:
            rng = np.random.default_rng([self.seed, int(epoch), int(index), 0xA06])
            s["images"] = photometric_augment(s["images"], rng)
        return s


# ---------------------------------------------------------------------- analytic planes
_DOWN = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)  # world +y shows as image +y


class PlaneSceneDataset(Dataset):
    """Tiny analytic scenes with exact ground truth: one textured, slanted plane.

    Item ``i`` is rendered from seed ``seed_offset + i``: a plane through ``(0, 0, z0)``
    (``z0 ~ U(520, 680)``, scene unit ~mm, DTU-like) with a normal tilted up to 30 degrees from
    the reference axis, textured by a sum of random colour sinusoids of the plane's own 2D
    coordinates (periods of 4 to 16 px at depth 600, at any image size), seen by a reference
    camera at the origin and ``num_views - 1`` source cameras on a circle of radius 40-80
    units around it, all looking at ``(0, 0, 600)``. Every pixel's ray is intersected with the
    plane exactly, so depth and colour are consistent across views to float64 precision.
    Depth range: 450 to 800. Fast (no files), meant for tests and smoke runs.

    Args:
        num_items: number of scenes (= items).
        height / width: image size, px.
        num_views: views per item (reference first).
        seed_offset: seed of item 0.
    """

    def __init__(self, num_items: int, height: int = 64, width: int = 80, num_views: int = 3,
                 seed_offset: int = 0) -> None:
        self.num_items, self.height, self.width = int(num_items), int(height), int(width)
        self.num_views, self.seed_offset = int(num_views), int(seed_offset)

    def __len__(self) -> int:
        return self.num_items

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.num_items:
            raise IndexError(f"index {index} out of range for {self.num_items} items")
        rng = np.random.default_rng([self.seed_offset + int(index), 0x91A7E])
        H, W, V = self.height, self.width, self.num_views
        f = 1.2 * W
        K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
        target = np.array([0.0, 0.0, 600.0])
        exts = [np.eye(4)]
        phase0 = rng.uniform(0, 2 * np.pi)
        for v in range(1, V):
            a = phase0 + 2 * np.pi * (v - 1) / max(1, V - 1)
            r = rng.uniform(40, 80)
            center = torch.tensor([r * np.cos(a), r * np.sin(a), 0.0], dtype=torch.float64)
            exts.append(look_at(center, torch.from_numpy(target), _DOWN).numpy())
        z0 = rng.uniform(520, 680)
        tilt, azim = np.radians(rng.uniform(0, 30)), rng.uniform(0, 2 * np.pi)
        n = np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), -np.cos(tilt)])
        p0 = np.array([0.0, 0.0, z0])
        e1 = np.cross(n, [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        k = 6
        periods = rng.uniform(4, 16, k) * 600.0 / f  # 4 to 16 px at the reference distance
        angles = rng.uniform(0, np.pi, k)
        freqs = np.stack([np.cos(angles), np.sin(angles)], 1) / periods[:, None]
        phases = rng.uniform(0, 2 * np.pi, (k, 3))
        amps = rng.uniform(0.3, 1.0, (k, 3))
        amps *= 0.45 / amps.sum(0, keepdims=True)
        base = rng.uniform(0.35, 0.65, 3)
        v_, u_ = np.mgrid[0:H, 0:W].astype(np.float64)
        pix = np.stack([u_, v_, np.ones_like(u_)], -1)  # (H, W, 3)
        rays_cam = pix @ np.linalg.inv(K).T  # z = 1
        images, depth0 = [], None
        for E in exts:
            R, t = E[:3, :3], E[:3, 3]
            C = -R.T @ t
            d = rays_cam @ R  # world directions R^T r, (H, W, 3)
            s = ((p0 - C) @ n) / (d @ n)  # ray parameter = camera-frame depth (r_z = 1)
            X = C + s[..., None] * d
            uv = np.stack([(X - p0) @ e1, (X - p0) @ e2], -1)  # (H, W, 2)
            arg = 2 * np.pi * (uv @ freqs.T)  # (H, W, k)
            col = base + np.einsum("hwkc,kc->hwc", np.sin(arg[..., None] + phases), amps)
            images.append(np.ascontiguousarray(np.clip(col, 0, 1).transpose(2, 0, 1)))
            if depth0 is None:
                depth0 = s
        return {
            "images": torch.from_numpy(np.stack(images)).float(),
            "intrinsics": torch.from_numpy(np.stack([K] * V)).float(),
            "extrinsics": torch.from_numpy(np.stack(exts)).float(),
            "depth_min": torch.tensor(450.0),
            "depth_max": torch.tensor(800.0),
            "depth": torch.from_numpy(depth0).float(),
            "mask": torch.from_numpy(np.isfinite(depth0) & (depth0 > 0)),
        }


# ---------------------------------------------------------------------- synthetic scenes
class SyntheticDataset(Dataset):
    """Scenes of :func:`cvptools.data.synthetic.make_scene`, one item per (scene, reference).

    Each scene is rendered once (without its GT point cloud) and cached as
    ``{cache_dir}/{W}x{H}_v{V}_{hash of the generator's source}/scene_{seed}.pt`` (written
    atomically, so concurrent workers / ranks may race harmlessly); a few scenes stay in
    memory. Images are stored as 8-bit (rounded), like the PNG/JPG photographs of real
    datasets. Item ``i`` is scene ``seeds[i // scene_views]`` with reference view
    ``i % scene_views`` and its ``num_views - 1`` best source views from the scene's pairs.

    Args:
        seeds: scene seeds (train and validation ranges must be disjoint).
        height / width: render size, px.
        num_views: views per item, reference included.
        scene_views: views rendered per scene.
        cache_dir: cache folder, or None for memory only.
        memory_scenes: scenes kept in memory.
    """

    def __init__(self, seeds: Sequence[int], height: int, width: int, num_views: int = 3,
                 scene_views: int = 5, cache_dir: str | os.PathLike | None = None,
                 memory_scenes: int = 8) -> None:
        self.seeds = [int(s) for s in seeds]
        self.height, self.width = int(height), int(width)
        self.num_views, self.scene_views = int(num_views), int(scene_views)
        if self.scene_views < 2:
            raise ValueError(f"scene_views must be >= 2, got {scene_views}")
        self.cache_dir = None if cache_dir is None else (
            Path(cache_dir) / f"{self.width}x{self.height}_v{self.scene_views}_{_generator_tag()}")
        self.memory_scenes = int(memory_scenes)
        self._memory: OrderedDict[int, dict] = OrderedDict()

    def __len__(self) -> int:
        return len(self.seeds) * self.scene_views

    def _cache_path(self, seed: int) -> Path | None:
        return None if self.cache_dir is None else self.cache_dir / f"scene_{seed}.pt"

    def _render(self, seed: int) -> dict:
        from cvptools.data.synthetic import make_scene

        sc = make_scene(seed, width=self.width, height=self.height, num_views=self.scene_views,
                        point_spacing=None)

        def t(x, dtype=torch.float32):
            return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x
                                   ).to(dtype)

        pairs = {int(r): [int(s) for s, _ in lst] for r, lst in dict(sc.pairs).items()}
        masks = getattr(sc, "masks", None)
        return {
            # 8-bit like the photographs of real datasets (and 4x smaller in the cache)
            "images": (t(sc.images).clamp(0, 1) * 255).round().to(torch.uint8),
            "depths": t(sc.depths),
            "masks": None if masks is None else t(masks, torch.bool),
            "intrinsics": t(sc.intrinsics), "extrinsics": t(sc.extrinsics),
            "depth_min": t(sc.depth_min).reshape(-1), "depth_max": t(sc.depth_max).reshape(-1),
            "pairs": pairs,
        }

    def scene(self, seed: int) -> dict:
        """The (cached) tensors of scene ``seed``."""
        if seed in self._memory:
            self._memory.move_to_end(seed)
            return self._memory[seed]
        path = self._cache_path(seed)
        sc = None
        if path is not None and path.is_file():
            try:
                sc = torch.load(path, map_location="cpu", weights_only=True)
            except Exception:  # a damaged cache entry is re-rendered
                sc = None
        if sc is None:
            sc = self._render(seed)
            if path is not None:
                with atomic_path(path) as tmp:
                    torch.save(sc, tmp)
        self._memory[seed] = sc
        while len(self._memory) > self.memory_scenes:
            self._memory.popitem(last=False)
        return sc

    def prepare(self, rank: int = 0, world: int = 1, progress: bool = False,
                should_stop: Callable[[], bool] | None = None) -> bool:
        """Render and cache this rank's share of the scenes (``seeds[rank::world]``).

        ``should_stop`` is asked before each scene (e.g. whether a SIGTERM arrived): when it
        returns True, rendering stops there (every finished scene stays cached).

        Returns:
            False when stopped early by ``should_stop``, else True.
        """
        todo = [s for s in self.seeds[rank::world]
                if self._cache_path(s) is None or not self._cache_path(s).is_file()]
        if self.cache_dir is None or not todo:
            return True
        from tqdm import tqdm

        for s in tqdm(todo, desc="rendering synthetic scenes", disable=not progress,
                      dynamic_ncols=True):
            if should_stop is not None and should_stop():
                return False
            sc = self._render(s)
            with atomic_path(self._cache_path(s)) as tmp:
                torch.save(sc, tmp)
        return True

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        seed = self.seeds[index // self.scene_views]
        ref = index % self.scene_views
        sc = self.scene(seed)
        srcs = [s for s in sc["pairs"].get(ref, []) if s != ref][: self.num_views - 1]
        if not srcs:
            srcs = [v for v in range(self.scene_views) if v != ref][: self.num_views - 1]
        while len(srcs) < self.num_views - 1:
            srcs.append(srcs[len(srcs) % max(1, len(srcs))])
        ids = [ref] + srcs
        depth = sc["depths"][ref]
        mask = torch.isfinite(depth) & (depth > 0)
        if sc["masks"] is not None:
            mask &= sc["masks"][ref]
        return {
            "images": sc["images"][ids].float() / 255.0,
            "intrinsics": sc["intrinsics"][ids].contiguous(),
            "extrinsics": sc["extrinsics"][ids].contiguous(),
            "depth_min": sc["depth_min"][ref].clone(),
            "depth_max": sc["depth_max"][ref].clone(),
            "depth": torch.where(mask, depth, torch.zeros_like(depth)),
            "mask": mask,
        }


def _generator_tag() -> str:
    """Short hash of the synthetic generator's source: a changed generator gets a new cache."""
    import hashlib

    from cvptools.data import synthetic

    h = hashlib.sha1()
    folder = Path(synthetic.__file__).parent
    for name in ("synthetic.py", "_raycast.py"):
        p = folder / name
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()[:8]


def _synthetic_seeds(split: str, n: int) -> list[int]:
    """The first ``n`` seeds of the synthetic module's split range."""
    from cvptools.data import synthetic

    name = {"train": "TRAIN_SEEDS", "val": "VAL_SEEDS"}[split]
    seeds = list(getattr(synthetic, name))
    if len(seeds) < n:
        raise ValueError(f"cvptools.data.synthetic.{name} holds {len(seeds)} seeds, "
                         f"{n} requested")
    return seeds[:n]


# ---------------------------------------------------------------------- construction
def _roots(text: str) -> list[str]:
    return [p.strip() for p in text.split(",") if p.strip()]


def build_datasets(cfg, out_dir: str | os.PathLike | None = None
                   ) -> tuple[Dataset, Dataset | None]:
    """The training and validation datasets of a :class:`TrainConfig` (not yet wrapped).

    Returns:
        ``(train, val)``; ``val`` is None when the config has no validation split.
    """
    size = (cfg.height, cfg.width)
    if cfg.dataset == "planes":
        train = PlaneSceneDataset(cfg.train_scenes, cfg.height, cfg.width, cfg.num_views, 0)
        val = PlaneSceneDataset(cfg.val_scenes, cfg.height, cfg.width, cfg.num_views,
                                VAL_SEED_OFFSET) if cfg.val_scenes else None
        return train, val
    if cfg.dataset == "synthetic":
        cache = cfg.cache_dir or (str(Path(out_dir) / "cache") if out_dir else None)
        train = SyntheticDataset(_synthetic_seeds("train", cfg.train_scenes), cfg.height,
                                 cfg.width, cfg.num_views, cfg.scene_views, cache)
        val = SyntheticDataset(_synthetic_seeds("val", cfg.val_scenes), cfg.height, cfg.width,
                               cfg.num_views, cfg.scene_views, cache) if cfg.val_scenes else None
        return train, val
    if cfg.dataset == "dtu":
        from cvptools.data.datasets import DTUDataset

        light = None if cfg.dtu_light == "random" else (
            "all" if cfg.dtu_light == "all" else int(cfg.dtu_light))
        common = dict(layout="train", num_views=cfg.num_views, light=light, size=size,
                      seed=cfg.seed)
        train = DTUDataset(cfg.data_root, "train", scans=cfg.dtu_train_scans or None, **common)
        val = DTUDataset(cfg.data_root, "val", scans=cfg.dtu_val_scans or None, **common)
        return train, val
    if cfg.dataset == "mvsnet":
        from cvptools.data.datasets import SceneDataset

        train = SceneDataset(_roots(cfg.data_root), cfg.num_views, size=size)
        val = SceneDataset(_roots(cfg.val_root), cfg.num_views, size=size) \
            if cfg.val_root else None
        return train, val
    raise ValueError(f"unknown dataset {cfg.dataset!r}")
