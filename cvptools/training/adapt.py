"""Self-supervised adaptation: fine-tune a network on a user's own scenes, no ground truth.

The network is trained on the MVSNet-layout scenes given (``images/``, ``cams/``,
``pair.txt``; ground-truth depths, if a folder has them, are dropped on load and never
seen) with the losses of :mod:`cvptools.training.selfsup`: photometric consistency of the
reference with the source views warped at the predicted depth, at every pyramid level, plus
edge-aware smoothness. Optionally a second round (``pseudo_steps``) adds pseudo-labels: the
adapted network's depth of every view, kept where it passes the fusion's cross-view
geometric check against the other views' depths.

Run folder (``run_dir``)::

    config.json        the AdaptConfig
    last.pt            training checkpoint (every ``checkpoint_every`` steps, at the round
                       change, on SIGINT/SIGTERM); resumable bit for bit on CPU
    pseudo_labels.pt   the second round's labels (written once, before its first step)
    metrics.csv        one row per step (loss = the total self-supervised loss)

and the final weights go to ``out`` (atomic, :meth:`CVPMVSNet.save` format with the source
weights' own config, so ``infer`` / ``reconstruct --weights`` use the same inference settings).

Exactness as in :mod:`cvptools.training.loop`: data are loaded once into memory, the order of
the items is a pure function of ``(seed, epoch)`` (:class:`GlobalBatchSampler`), and the
checkpoint holds weights, optimiser, RNG states and the step; a run stopped at a checkpoint
and resumed with the same thread count reaches the weights of an uninterrupted run bit for bit.

BatchNorm: training mode, as in :class:`~cvptools.training.Trainer` (each batch's own
statistics). With the default ``batch_size = 1`` that is each cost volume's own statistics,
which is what ``norm_stats="volume"`` uses at inference. Per-level statistics calibrated
for the source weights (``norm_stats="level"``, the bundled weights') do not fit the adapted
ones: :meth:`Adapter.export` writes those with ``norm_stats="volume"`` and no calibration
(:func:`cvptools.models.calibrate_level_stats` on the user's scenes restores the fast path).

The cross-view check is :func:`cvptools.pipeline.fuse.consistency_check`; this package may
not import the pipeline (CONTRIBUTING.md), so the caller passes it (``consistency_check=``;
``cvptools adapt`` does).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from cvptools._atomic import atomic_path, atomic_write_text, remove_stale_temps
from cvptools.geometry.camera import Camera
from cvptools.models.cvp import BUNDLED_WEIGHTS, CVPMVSNet
from cvptools.training.checkpoint import (
    capture_rng,
    load_checkpoint,
    save_checkpoint,
    write_failure,
)
from cvptools.training.config import config_from_dict, config_to_dict
from cvptools.training.datasets import GlobalBatchSampler, derive_seed
from cvptools.training.loop import restore_training_state
from cvptools.training.metrics import MetricsLogger
from cvptools.training.selfsup import OCCLUSION_MODES, SelfSupWeights, selfsup_loss
from cvptools.training.signals import GracefulStop

__all__ = [
    "AdaptConfig",
    "AdaptResult",
    "Adapter",
    "adapt",
    "ADAPT_RESUME_MUTABLE",
    "RANGE_END_WARN",
    "ConsistencyCheck",
    "range_end_share",
    "pseudo_labels_for_view",
]

#: AdaptConfig fields a resumed run may change: they do not alter the steps already taken
#: (``steps`` only while the run is still in its photometric round and has no second round,
#: so a run can be continued for longer).
ADAPT_RESUME_MUTABLE = ("checkpoint_every", "log_every", "device", "steps")
#: Share of coarse-level pixels at the ends of the depth range above which the run warns
#: (a diverging adaptation pushes depths onto ``depth_min`` / ``depth_max``).
RANGE_END_WARN = 0.2

#: ``check(ref, pixels (N, 2), depth (N,), src, src_depth (H, W), reproj_px, rel_depth) ->
#: (ok (N,), reprojected depth (N,))``, e.g. :func:`cvptools.pipeline.fuse.consistency_check`.
ConsistencyCheck = Callable[..., tuple[torch.Tensor, torch.Tensor]]


@dataclass
class AdaptConfig:
    """Everything that determines an adaptation run.

    Attributes:
        scenes: MVSNet-layout scene folders, or folders of such scenes.
        weights: the starting weights: ``"bundled"`` (:meth:`CVPMVSNet.pretrained`'s file),
            a :meth:`CVPMVSNet.save` file or a training checkpoint.
        steps: optimiser steps of the photometric round (>= 0).
        pseudo_steps: optimiser steps of the pseudo-label round after it (0 = none).
        height / width: adaptation image size (px), divisible by ``2^levels``.
        num_views: views per sample, reference included (>= 2).
        batch_size: samples per step (1: BatchNorm statistics per cost volume, as the bundled
            weights' inference uses).
        lr: Adam learning rate.
        grad_clip: max global gradient L2 norm (0 = off).
        levels / coarse_planes / residual_hypotheses: the network's pyramid during
            adaptation (the written weights keep the source's config).
        seed: seed of the item order.
        photometric / smoothness / pseudo: loss weights (:class:`SelfSupWeights`; these
            and the next five settings default to its defaults).
        occlusion: ``"min"`` or ``"mean"`` (:data:`~cvptools.training.selfsup.OCCLUSION_MODES`).
        ssim_alpha: SSIM share of the photometric error.
        gradient_weight: image-gradient L1 weight of the photometric error.
        smoothness_order: 1 or 2.
        edge_gamma: edge sensitivity of the smoothness weights.
        reproj_px / rel_depth / min_views / label_sources: the pseudo-label check
            (reference px, relative depth, agreeing views needed, source views checked).
        checkpoint_every: write ``last.pt`` every N steps (0 = only at the round change and
            on signals).
        log_every: a ``metrics.csv`` row every N steps.
        device: ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``.
    """

    scenes: tuple[str, ...] = ()
    weights: str = "bundled"
    steps: int = 100
    pseudo_steps: int = 0
    height: int = 128
    width: int = 160
    num_views: int = 3
    batch_size: int = 1
    lr: float = 2e-4
    grad_clip: float = 1.0
    levels: int = 2
    coarse_planes: int = 48
    residual_hypotheses: int = 8
    seed: int = 0
    # The loss settings default to SelfSupWeights' own.
    photometric: float = SelfSupWeights.photometric
    smoothness: float = SelfSupWeights.smoothness
    pseudo: float = SelfSupWeights.pseudo
    occlusion: str = SelfSupWeights.occlusion
    ssim_alpha: float = SelfSupWeights.alpha
    gradient_weight: float = SelfSupWeights.gradient_weight
    smoothness_order: int = SelfSupWeights.smoothness_order
    edge_gamma: float = SelfSupWeights.edge_gamma
    reproj_px: float = 1.0
    rel_depth: float = 0.01
    min_views: int = 2
    label_sources: int = 4
    checkpoint_every: int = 10
    log_every: int = 1
    device: str = "auto"

    def __post_init__(self) -> None:
        if isinstance(self.scenes, (str, Path)):
            self.scenes = (str(self.scenes),)
        self.scenes = tuple(str(Path(s)) for s in self.scenes)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        need(len(self.scenes) > 0, "scenes must name at least one scene folder")
        need(bool(self.weights), "weights must be 'bundled' or a weights file")
        for name in ("steps", "pseudo_steps", "checkpoint_every"):
            v = getattr(self, name)
            need(type(v) is int and v >= 0, f"{name} must be an int >= 0, got {v!r}")
        need(self.steps + self.pseudo_steps > 0, "steps + pseudo_steps must be > 0")
        for name in ("height", "width", "batch_size", "levels", "log_every", "min_views",
                     "label_sources"):
            v = getattr(self, name)
            need(type(v) is int and v >= 1, f"{name} must be an int >= 1, got {v!r}")
        need(type(self.num_views) is int and self.num_views >= 2,
             f"num_views must be an int >= 2 (reference + sources), got {self.num_views!r}")
        for name in ("coarse_planes", "residual_hypotheses"):
            v = getattr(self, name)
            need(type(v) is int and v >= 2 and v % 2 == 0,
                 f"{name} must be an even int >= 2, got {v!r}")
        f = 2**self.levels
        need(self.height % f == 0 and self.width % f == 0,
             f"height x width {self.height}x{self.width} must be divisible by 2^levels = {f}")
        need(math.isfinite(self.lr) and self.lr > 0, f"lr must be > 0, got {self.lr}")
        for name in ("grad_clip", "photometric", "smoothness", "pseudo", "gradient_weight",
                     "edge_gamma"):
            v = getattr(self, name)
            need(math.isfinite(v) and v >= 0, f"{name} must be >= 0 and finite, got {v!r}")
        need(0.0 <= self.ssim_alpha <= 1.0, f"ssim_alpha must be in [0, 1], got {self.ssim_alpha}")
        need(self.occlusion in OCCLUSION_MODES,
             f"occlusion must be one of {OCCLUSION_MODES}, got {self.occlusion!r}")
        need(self.smoothness_order in (1, 2),
             f"smoothness_order must be 1 or 2, got {self.smoothness_order!r}")
        need(self.reproj_px > 0, f"reproj_px must be > 0, got {self.reproj_px}")
        need(self.rel_depth > 0, f"rel_depth must be > 0, got {self.rel_depth}")
        need(self.min_views <= self.label_sources,
             f"min_views {self.min_views} exceeds label_sources {self.label_sources}")
        need(self.device in ("auto", "cpu", "cuda"),
             f"device must be 'auto', 'cpu' or 'cuda', got {self.device!r}")

    def loss_weights(self) -> SelfSupWeights:
        """The :class:`SelfSupWeights` of this config."""
        return SelfSupWeights(
            photometric=self.photometric, smoothness=self.smoothness, pseudo=self.pseudo,
            occlusion=self.occlusion, alpha=self.ssim_alpha,
            gradient_weight=self.gradient_weight, smoothness_order=self.smoothness_order,
            edge_gamma=self.edge_gamma)

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict (:func:`~cvptools.training.config.config_to_dict`)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> AdaptConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming ``where``
        (:func:`~cvptools.training.config.config_from_dict`)."""
        return config_from_dict(cls, d, where, "adaptation config")

    def replace(self, **changes) -> AdaptConfig:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)


@dataclass
class AdaptResult:
    """What :meth:`Adapter.fit` returns.

    Attributes:
        out: the weights file (written only when the run completed).
        run_dir: the run folder.
        global_step: optimiser steps done.
        interrupted: ``"SIGINT"`` / ``"SIGTERM"`` when stopped early, else None.
        first_loss / last_loss: mean photometric term of the first and the last logged step.
        range_end_share: share of coarse-level pixels at the depth range's ends at the last
            step (see :func:`range_end_share`).
        labelled: share of pixels carrying a pseudo-label (None without a second round).
    """

    out: Path
    run_dir: Path
    global_step: int
    interrupted: str | None
    first_loss: float
    last_loss: float
    range_end_share: float
    labelled: float | None


def range_end_share(depth: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor,
                    planes: int) -> float:
    """Share of pixels whose depth lies within one plane spacing of either range end.

    Args:
        depth: ``(B, h, w)`` depth (the coarsest level's).
        depth_min / depth_max: ``(B,)`` the range.
        planes: plane count of the sweep (spacing ``(max - min) / (planes - 1)``).

    Returns:
        The share in ``[0, 1]``.
    """
    span = ((depth_max - depth_min) / max(planes - 1, 1)).to(depth.dtype)[:, None, None]
    d = depth.detach()
    near = d - depth_min.to(d.dtype)[:, None, None] < span
    far = depth_max.to(d.dtype)[:, None, None] - d < span
    return float((near | far).float().mean())


def pseudo_labels_for_view(
    ref: Camera, depth: torch.Tensor, sources: Sequence[tuple[Camera, torch.Tensor]],
    check: ConsistencyCheck, reproj_px: float, rel_depth: float, min_views: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-label of one view from its own depth and its source views' depths.

    A pixel is labelled when at least ``min_views`` sources agree under ``check``
    (:func:`cvptools.pipeline.fuse.consistency_check`); its label is the mean of its depth
    and the agreeing sources' reprojected depths (the fusion's rule).

    Args:
        ref: ``(1,)`` camera of the view, image size ``(H, W)``.
        depth: ``(H, W)`` its predicted depth.
        sources: ``(camera (1,), depth (H_s, W_s))`` of each source view.
        check: the consistency check.
        reproj_px / rel_depth: its thresholds.
        min_views: agreeing sources needed.

    Returns:
        ``target`` ``(H, W)`` (0 where unlabelled) and ``mask`` ``(H, W)`` bool.
    """
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, device=depth.device),
                          torch.arange(W, device=depth.device), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1)], 1).to(depth.dtype)
    d = depth.reshape(-1)
    count = torch.zeros_like(d, dtype=torch.int64)
    dsum = torch.zeros_like(d)
    for cam, sd in sources:
        ok, d2 = check(ref, pix, d, cam, sd, reproj_px, rel_depth)
        count += ok
        dsum += torch.where(ok, d2, torch.zeros_like(d2))
    keep = (count >= min_views) & torch.isfinite(d) & (d > 0)
    target = torch.where(keep, (d + dsum) / (1 + count).to(d.dtype), torch.zeros_like(d))
    return target.view(H, W), keep.view(H, W)


class Adapter(GracefulStop):
    """Runs a self-supervised adaptation (see the module docstring).

    Args:
        cfg: the configuration; on resume the checkpoint's is used and fields of ``cfg``
            that differ from it must be in :data:`ADAPT_RESUME_MUTABLE`. May be None when
            resuming.
        out: the weights file to write at the end.
        run_dir: run folder (checkpoints, labels, metrics); default ``out`` with the suffix
            ``.run`` (``adapted.pt`` -> ``adapted.run/``).
        resume: None (fresh; refused when ``run_dir`` already holds a run), ``"last"``
            (``run_dir/last.pt``) or a checkpoint path.
        consistency_check: the cross-view check for pseudo-labels (needed when
            ``pseudo_steps > 0``): :func:`cvptools.pipeline.fuse.consistency_check`.
        overrides: on resume, the fields explicitly requested (the command line's flags;
            default: all of ``cfg``'s).
        progress: show a tqdm bar.
        quiet: print nothing.
        install_signals: handle SIGINT/SIGTERM (main thread only): finish the step, write
            ``last.pt``, return with ``interrupted`` set.

    Raises:
        ValueError: a bad config, a refused change on resume, an existing run without
            ``resume``, or ``pseudo_steps`` without ``consistency_check``.
        FileNotFoundError: a missing scene, weights file or checkpoint.
    """

    def __init__(self, cfg: AdaptConfig | None, out, run_dir=None, resume: str | None = None,
                 consistency_check: ConsistencyCheck | None = None,
                 overrides: dict | None = None, progress: bool = True, quiet: bool = False,
                 install_signals: bool = True) -> None:
        self.out = Path(out)
        self.run_dir = Path(run_dir) if run_dir is not None else self.out.with_suffix(".run")
        self.payload = None
        self.resume_path = None
        if resume is not None:
            p = self.run_dir / "last.pt" if resume in ("last", "") else Path(resume)
            if not p.is_file():
                raise FileNotFoundError(f"{p}: no checkpoint to resume from")
            self.resume_path = p
            self.payload = load_checkpoint(p)
            if self.payload.get("kind") != "adapt":
                raise ValueError(f"{p}: not an adaptation checkpoint (a train run's? resume "
                                 "it with cvptools train)")
            saved = AdaptConfig.from_dict(self.payload["train_config"],
                                          where=f"{p} train_config")
            if overrides is None:
                overrides = cfg.to_dict() if cfg is not None else {}
            cfg = self._merge(saved, overrides)
            done = int(self.payload["global_step"])
            if cfg.steps != saved.steps and (saved.pseudo_steps or done > cfg.steps):
                raise ValueError(f"resume: steps may change only for a run without "
                                 f"pseudo_steps and not past them ({done} steps done)")
        elif cfg is None:
            raise ValueError("a fresh adaptation needs an AdaptConfig")
        elif (self.run_dir / "last.pt").exists():
            raise ValueError(f"run_dir {self.run_dir} already holds a run (last.pt); pass "
                             "resume='last' to continue it or choose another out / run_dir")
        self.cfg = cfg
        if cfg.pseudo_steps > 0 and consistency_check is None:
            raise ValueError(
                "pseudo_steps > 0 needs consistency_check= (cvptools.pipeline.fuse."
                "consistency_check; the training package may not import the pipeline)")
        self.check = consistency_check
        self.progress = progress and not quiet
        self.quiet = quiet
        self.install_signals = install_signals
        self._stop: str | None = None
        self._old_handlers: dict = {}

    @staticmethod
    def _merge(saved: AdaptConfig, changes: dict) -> AdaptConfig:
        """``saved`` with the fields of ``changes`` that may change on resume applied."""
        a = saved.to_dict()
        b = AdaptConfig.from_dict({**a, **changes}, where="resume").to_dict()
        for k in changes:
            if b[k] != a[k] and k not in ADAPT_RESUME_MUTABLE:
                raise ValueError(f"resume: {k} = {b[k]!r} differs from the run's {a[k]!r}; "
                                 f"only {', '.join(ADAPT_RESUME_MUTABLE)} may change when "
                                 "resuming")
        return saved.replace(**{k: b[k] for k in changes if k in ADAPT_RESUME_MUTABLE})

    # ------------------------------------------------------------------ helpers
    def _print(self, *args) -> None:
        if not self.quiet:
            from tqdm import tqdm

            tqdm.write(" ".join(str(a) for a in args), file=sys.stderr)


    def _load_data(self) -> None:
        from cvptools.data.datasets import SceneDataset

        cfg = self.cfg
        ds = SceneDataset(list(cfg.scenes), cfg.num_views, size=(cfg.height, cfg.width))
        keys = ("images", "intrinsics", "extrinsics", "depth_min", "depth_max", "view_ids")
        self.items = []
        from tqdm import tqdm

        for i in tqdm(range(len(ds)), desc="loading views", disable=not self.progress,
                      leave=False, file=sys.stderr):
            s = ds[i]  # ground truth ("depth", "mask") is dropped here, never used
            self.items.append({k: s[k].contiguous() for k in keys})
        self.item_keys = ds.items  # (scene index, view id) per item
        self.scenes = ds.scenes

    def _source_net(self) -> CVPMVSNet:
        w = self.cfg.weights
        return CVPMVSNet.load(BUNDLED_WEIGHTS if w == "bundled" else Path(w))

    def _batch(self, indices: list[int]) -> dict:
        from torch.utils.data import default_collate

        b = default_collate([self.items[i] for i in indices])
        return {k: v.to(self.device) if v.is_floating_point() else v for k, v in b.items()}

    def _save(self) -> None:
        payload = {
            "kind": "adapt",
            "config": self.src_config.to_dict(),
            "state_dict": self.net.state_dict(),
            "train_config": self.cfg.to_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng": capture_rng(),
            "epoch": self.global_step // self.steps_per_epoch,
            "step": self.global_step % self.steps_per_epoch,
            "global_step": self.global_step,
            "extra": dict(self.extra),
        }
        save_checkpoint(payload, self.run_dir / "last.pt")

    # ------------------------------------------------------------------ setup
    def _setup(self) -> None:
        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(self.run_dir)
        if cfg.device == "auto":
            self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        else:
            self.device = torch.device(cfg.device)
        src = self._source_net()  # a missing or bad weights file fails before any loading
        self._load_data()
        if len(self.items) < cfg.batch_size:
            raise ValueError(f"batch_size {cfg.batch_size} exceeds the {len(self.items)} "
                             "views of the scenes")
        self.steps_per_epoch = len(self.items) // cfg.batch_size
        self.src_config = src.config
        # The adaptation network: the source's weights with the adaptation pyramid; plain
        # engine and bicubic upsampling (what training runs), fp32.
        self.net = src.with_config(levels=cfg.levels, coarse_planes=cfg.coarse_planes,
                                   residual_hypotheses=cfg.residual_hypotheses,
                                   upsampling="bicubic", precision="fp32", engine="plain",
                                   legacy=None).to(self.device).train()
        del src
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.sched = torch.optim.lr_scheduler.MultiStepLR(self.opt, milestones=[])
        self.global_step = 0
        self.extra = {"first_photometric": math.nan, "last_photometric": math.nan,
                      "range_end_share": math.nan, "first_range_end_share": math.nan}
        if self.payload is not None:
            p = self.payload
            restore_training_state(p, self.resume_path, self.net, self.opt, self.sched)
            self.global_step = int(p["global_step"])
            self.extra.update(p.get("extra") or {})
            self.payload = None
        else:
            torch.manual_seed(derive_seed(cfg.seed, 0xADA))
            cfg_text = json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n"
            atomic_write_text(self.run_dir / "config.json", cfg_text)
        self.logger = MetricsLogger(self.run_dir, (), tensorboard=False, quiet=True,
                                    fresh=self.resume_path is None)
        if self.resume_path is not None:
            self.logger.truncate(self.global_step, val_done=False)
        self.labels = None

    # ------------------------------------------------------------------ pseudo-labels
    @torch.no_grad()
    def _predict_all(self) -> list[torch.Tensor] | None:
        """Each item's depth ``(H, W)`` by the current weights (eval mode, volume BN)."""
        from tqdm import tqdm

        net = self.net.with_config(norm_stats="volume").to(self.device).eval()
        out = []
        for i in tqdm(range(len(self.items)), desc="pseudo-labels: depth", leave=False,
                      disable=not self.progress, file=sys.stderr):
            if self._stop is not None:
                return None
            b = self._batch([i])
            o = net(b["images"], b["intrinsics"], b["extrinsics"], b["depth_min"],
                    b["depth_max"])
            out.append(o.depth[0].cpu())
        return out

    def _make_labels(self) -> bool:
        """Compute and write ``pseudo_labels.pt``; False when stopped by a signal."""
        cfg = self.cfg
        depths = self._predict_all()
        if depths is None:
            return False
        index = {key: i for i, key in enumerate(self.item_keys)}
        H, W = cfg.height, cfg.width

        def cam(j: int) -> Camera:
            t = self.items[j]
            return Camera(t["intrinsics"][0][None].double(), t["extrinsics"][0][None].double(),
                          H, W)

        targets, masks = [], []
        for i, (si, _vid) in enumerate(self.item_keys):
            it = self.items[i]
            srcs = [s for s in self.scenes[si].view(int(it["view_ids"][0])).source_ids
                    if (si, s) in index][: cfg.label_sources]
            sources = [(cam(index[(si, s)]), depths[index[(si, s)]].double()) for s in srcs]
            t, m = pseudo_labels_for_view(cam(i), depths[i].double(), sources, self.check,
                                          cfg.reproj_px, cfg.rel_depth, cfg.min_views)
            targets.append(t.float())
            masks.append(m)
        labels = {"target": torch.stack(targets), "mask": torch.stack(masks),
                  "global_step": self.global_step}
        with atomic_path(self.run_dir / "pseudo_labels.pt") as tmp:
            torch.save(labels, tmp)
        self.labels = labels
        share = float(labels["mask"].float().mean())
        self.extra["labelled"] = share
        self._print(f"pseudo-labels: {100 * share:.1f}% of the pixels pass the cross-view check "
                    f"(>= {cfg.min_views} of {cfg.label_sources} views)")
        return True

    def _ensure_labels(self) -> bool:
        if self.labels is not None:
            return True
        path = self.run_dir / "pseudo_labels.pt"
        if path.is_file():
            lab = torch.load(path, map_location="cpu", weights_only=True)
            if int(lab.get("global_step", -1)) == self.cfg.steps:
                self.labels = lab
                return True
        if self.global_step != self.cfg.steps:
            raise ValueError(f"{path}: pseudo-labels missing or stale, and the run is past the "
                             f"step ({self.cfg.steps}) they must be made at")
        return self._make_labels()

    # ------------------------------------------------------------------ steps
    def _step(self) -> tuple[float, dict, float]:
        cfg = self.cfg
        epoch, step = divmod(self.global_step, self.steps_per_epoch)
        sampler = GlobalBatchSampler(len(self.items), cfg.batch_size, cfg.seed, epoch)
        idx = sampler.step_indices(step)[0]
        b = self._batch(idx)
        self.opt.zero_grad(set_to_none=True)
        out = self.net(b["images"], b["intrinsics"], b["extrinsics"], b["depth_min"],
                       b["depth_max"])
        kw = {}
        if self.global_step >= cfg.steps:
            kw = {"pseudo_depth": self.labels["target"][idx].to(self.device),
                  "pseudo_mask": self.labels["mask"][idx].to(self.device),
                  "pseudo_scale": (b["depth_max"] - b["depth_min"]) / cfg.coarse_planes}
        loss, terms = selfsup_loss(out.depths, b["images"], b["intrinsics"], b["extrinsics"],
                                   cfg.loss_weights(), **kw)
        loss.backward()
        params = [p for p in self.net.parameters() if p.grad is not None]
        if cfg.grad_clip > 0:
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
        else:
            gnorm = float(torch.nn.utils.get_total_norm([p.grad for p in params]))
        if math.isfinite(gnorm):
            self.opt.step()
        ends = range_end_share(out.depths[-1], b["depth_min"], b["depth_max"],
                               cfg.coarse_planes)
        return float(loss.detach()), {**terms, "grad_norm": gnorm}, ends

    def export(self) -> Path:
        """Write the current weights to ``out`` with the source weights' config (per-volume
        statistics instead of the source's per-level ones, which no longer fit)."""
        net = CVPMVSNet(self.src_config)
        net.load_state_dict(self.net.state_dict())
        if net.level_stats is not None:
            net.level_stats.clear()
        if net.config.norm_stats == "level":
            net = net.with_config(norm_stats="volume")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        try:
            net.save(self.out, adapt_config=self.cfg.to_dict(), global_step=self.global_step)
        except RuntimeError as exc:
            failure = write_failure(exc, self.out)
            if failure is None:
                raise
            raise failure from None
        return self.out

    def _result(self, stopped: str | None) -> AdaptResult:
        lab = self.extra.get("labelled")
        return AdaptResult(self.out, self.run_dir, self.global_step, stopped,
                           float(self.extra["first_photometric"]),
                           float(self.extra["last_photometric"]),
                           float(self.extra["range_end_share"]),
                           None if lab is None else float(lab))

    def fit(self) -> AdaptResult:
        """Adapt until ``steps + pseudo_steps`` steps are done or a signal arrives."""
        from tqdm import tqdm

        self._install()
        try:
            self._setup()
            cfg = self.cfg
            total = cfg.steps + cfg.pseudo_steps
            self._print(f"adapting on {len(self.items)} views of {len(self.scenes)} scene(s) | "
                        f"{cfg.width}x{cfg.height}, {cfg.num_views} views, {cfg.levels} "
                        f"levels | steps {cfg.steps} + {cfg.pseudo_steps} pseudo-label | "
                        f"{self.device} | from step {self.global_step} -> {self.out}")
            bar = tqdm(total=total, initial=self.global_step, desc="adapt", unit="step",
                       disable=not self.progress, dynamic_ncols=True, file=sys.stderr)
            try:
                while self.global_step < total:
                    if self._stop is not None:
                        break
                    if self.global_step >= cfg.steps and not self._ensure_labels():
                        break
                    t0 = time.perf_counter()
                    loss, terms, ends = self._step()
                    self.global_step += 1
                    if math.isnan(self.extra["first_photometric"]):
                        self.extra["first_photometric"] = terms["photometric"]
                        self.extra["first_range_end_share"] = ends
                    self.extra["last_photometric"] = terms["photometric"]
                    self.extra["range_end_share"] = ends
                    bar.set_postfix(loss=f"{loss:.4f}", photo=f"{terms['photometric']:.4f}",
                                    ends=f"{100 * ends:.0f}%", refresh=False)
                    bar.update()
                    if self.global_step % cfg.log_every == 0:
                        self.logger.log("train", {
                            "epoch": self.global_step // self.steps_per_epoch,
                            "step": self.global_step % self.steps_per_epoch,
                            "global_step": self.global_step, "lr": cfg.lr, "loss": loss,
                            "samples_per_s": cfg.batch_size / (time.perf_counter() - t0)})
                    if self._stop is None and (
                            self.global_step == cfg.steps and cfg.pseudo_steps
                            or cfg.checkpoint_every
                            and self.global_step % cfg.checkpoint_every == 0):
                        self._save()
            finally:
                bar.close()
            if self.global_step < total:
                self._save()
                stopped = self._stop or "SIGTERM"
                self._print(f"stopped by {stopped}: resume with --resume (checkpoint "
                            f"{self.run_dir / 'last.pt'})")
                return self._result(stopped)
            self._save()
            self.export()
            ends = self.extra["range_end_share"]
            if ends > RANGE_END_WARN and ends > 2 * self.extra["first_range_end_share"]:
                self._print(f"warning: {100 * ends:.0f}% of the coarse depths sit at the ends "
                            "of the depth range (was "
                            f"{100 * self.extra['first_range_end_share']:.0f}%): the adaptation "
                            "may have diverged; try a lower lr or fewer steps")
            self._print(f"photometric loss {self.extra['first_photometric']:.4f} -> "
                        f"{self.extra['last_photometric']:.4f}; weights in {self.out}")
            return self._result(None)
        finally:
            self._uninstall()
            if hasattr(self, "logger"):
                self.logger.close()


def adapt(cfg: AdaptConfig, out, resume: str | None = None, **kwargs) -> AdaptResult:
    """Convenience wrapper: ``Adapter(cfg, out, resume=resume, **kwargs).fit()``.

    Example:
        >>> from cvptools.pipeline.fuse import consistency_check
        >>> adapt(AdaptConfig(scenes=("my_scene",), steps=100), "adapted.pt",
        ...       consistency_check=consistency_check)
    """
    return Adapter(cfg, out, resume=resume, **kwargs).fit()
