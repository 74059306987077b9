"""The training loop: single process or DDP, exact resume, signals, validation, logging.

Run folder (``OUT``)::

    config.json       the TrainConfig of the run
    last.pt           newest training checkpoint (each epoch, every N steps, on SIGINT/SIGTERM)
    epoch_XXX.pt      checkpoint after XXX completed epochs
    best.pt           checkpoint with the lowest validation mean abs error
    metrics.csv       one row per logged step (kind=train) and per epoch (kind=val)
    tb/               TensorBoard events (when tensorboard is installed)
    model.pt          final weights for CVPMVSNet.load ({"config", "state_dict"})

Exactness: the data order and every random choice in loading are pure functions of
``(seed, epoch, index)`` (:mod:`cvptools.training.datasets`), and checkpoints hold the model,
optimiser, scheduler, grad scaler and RNG states plus the position ``(epoch, step)``. On CPU, a
run stopped at any checkpoint and resumed with the same thread count reaches bit-for-bit the
weights of an uninterrupted run. (CUDA kernels such as grid_sample's backward use atomics and
are not bit-reproducible, resumed or not.)

DDP: ``batch_size`` is the global batch per optimiser step; rank ``r`` processes micro-batches
``r * accumulate .. (r + 1) * accumulate - 1`` of it (:class:`GlobalBatchSampler`), each of
``batch_size / (world * accumulate)`` samples. The step's loss is the mean of the micro-batch
losses (each micro-batch's loss is :func:`~cvptools.losses.multilevel_depth_loss`, a mean over
its valid pixels), which DDP's gradient averaging reproduces exactly. BatchNorm normalises each
micro-batch with its own statistics (plain per-rank BatchNorm), so a DDP run with ``world``
ranks follows the same parameter trajectory as a single process with
``accumulate = world * accumulate`` (up to float summation order). BatchNorm *running* statistics
differ between the two: DDP broadcasts rank 0's buffers, which saw only rank 0's micro-batches.
``sync_bn`` (CUDA) instead normalises over all ranks' micro-batches.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset, default_collate

from cvptools._atomic import remove_stale_temps
from cvptools.losses import multilevel_depth_loss
from cvptools.models.cvp import CVPMVSNet
from cvptools.training.checkpoint import (
    capture_rng,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
    write_failure,
)
from cvptools.training.config import TrainConfig
from cvptools.training.datasets import (
    EpochDataset,
    GlobalBatchSampler,
    SyntheticDataset,
    build_datasets,
    derive_seed,
)
from cvptools.training.distributed import (
    DistContext,
    all_reduce_sum,
    barrier,
    broadcast_flag,
    cleanup,
    init_distributed,
)
from cvptools.training.metrics import DepthMetricSums, MetricsLogger, threshold_key
from cvptools.training.signals import GracefulStop

__all__ = ["Trainer", "TrainResult", "TrainNet", "RESUME_MUTABLE", "train", "build_model",
           "resolve_resume", "restore_training_state", "TrainingDiverged",
           "MAX_SKIPPED_STEPS"]

#: Config fields a resumed run may change (they do not alter the computation).
RESUME_MUTABLE = ("epochs", "num_workers", "checkpoint_every", "log_every", "device",
                  "max_val_samples", "cache_dir", "data_root", "val_root")


class TrainNet(CVPMVSNet):
    """:class:`CVPMVSNet` whose convolution autocast can be float16 (CUDA ``amp``).

    Same parameters and state-dict keys as :class:`CVPMVSNet`; ``amp_dtype`` (None by
    default) overrides the dtype the network autocasts its feature and 3D convolutions to.
    Warping, variance, soft-argmax and geometry stay float32 either way.
    """

    amp_dtype: torch.dtype | None = None

    def _autocast(self, device: torch.device, *args, **kwargs):
        if self.amp_dtype is not None:
            return torch.autocast(device_type=device.type, dtype=self.amp_dtype)
        return super()._autocast(device, *args, **kwargs)


def build_model(cfg: TrainConfig) -> TrainNet:
    """The network of a config, initialised from ``cfg.seed`` (same weights on every rank)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(cfg.seed, 0x1417))
        net = TrainNet(cfg.model_config())
    if cfg.precision == "amp":
        net.amp_dtype = torch.float16
    net.train_level_stats = cfg.train_norm_stats == "level"
    return net


class TrainingDiverged(RuntimeError):
    """Raised after :data:`MAX_SKIPPED_STEPS` consecutive steps with non-finite gradients."""


#: Consecutive optimiser steps with non-finite gradients (skipped) before giving up.
MAX_SKIPPED_STEPS = 20


@dataclass
class TrainResult:
    """What :meth:`Trainer.fit` returns.

    Attributes:
        out_dir: the run folder.
        epochs_done: completed epochs.
        global_step: optimiser steps done.
        interrupted: the signal name (``"SIGINT"`` / ``"SIGTERM"``) when stopped early.
        last_val: the last validation metrics (or None).
        best: best validation mean abs error (inf if none).
        model_path: the exported final weights (None unless training completed).
    """

    out_dir: Path
    epochs_done: int
    global_step: int
    interrupted: str | None
    last_val: dict | None
    best: float
    model_path: Path | None


def _worker_init(_worker_id: int) -> None:
    # Ctrl-C reaches the whole process group; workers ignore it so the main process can
    # finish the step and write its checkpoint.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def resolve_resume(out_dir: Path, resume: str | None) -> Path | None:
    """The checkpoint a ``--resume`` value names (``"last"`` = ``OUT/last.pt``)."""
    if resume is None:
        return None
    path = out_dir / "last.pt" if resume in ("last", "") else Path(resume)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint to resume from")
    return path


def restore_training_state(
    payload: dict,
    path: str | Path,
    net: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    scaler: torch.amp.GradScaler | None = None,
) -> None:
    """Put a run back into the state of its checkpoint: weights, optimiser, schedule, the
    gradient scaler (when the run has one and the checkpoint holds its state) and the RNGs
    (:func:`~cvptools.training.checkpoint.restore_rng`).

    Args:
        payload: the checkpoint (:func:`~cvptools.training.checkpoint.load_checkpoint`) with
            ``state_dict``, ``optimizer``, ``scheduler``, ``rng`` and optionally ``scaler``.
        path: its file, for the message.
        net: the network to load ``state_dict`` into.
        optimizer: the optimiser.
        scheduler: the learning-rate scheduler.
        scaler: the ``amp`` gradient scaler, or None.

    Raises:
        ValueError: ``"{path}: checkpoint does not fit the run: ..."`` when a state is
            missing or does not fit (another architecture, optimiser or schedule).
    """
    try:
        net.load_state_dict(payload["state_dict"])
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        if scaler is not None and payload.get("scaler"):
            scaler.load_state_dict(payload["scaler"])
    except (RuntimeError, KeyError, ValueError) as exc:
        raise ValueError(f"{path}: checkpoint does not fit the run: {exc}") from None
    restore_rng(payload["rng"])


class Trainer(GracefulStop):
    """Trains :class:`CVPMVSNet` with the recipe of a :class:`TrainConfig`.

    Args:
        cfg: the configuration. On resume the checkpoint's config is used; fields of ``cfg``
            (or of ``overrides`` when given) that differ from it must be in
            :data:`RESUME_MUTABLE`, else ``ValueError``. May be None when resuming.
        out_dir: run folder.
        resume: None (fresh run; refused when ``out_dir`` already holds one), ``"last"``
            (``out_dir/last.pt``) or a checkpoint path.
        train_set / val_set: datasets of sample dicts replacing the config's (tests, custom
            data); ``val_set=None`` with ``train_set`` given means no validation.
        progress: show tqdm bars (rank 0 only).
        quiet: print nothing.
        dist_ctx: a :class:`DistContext`; default: from torchrun's environment.
        install_signals: handle SIGINT/SIGTERM (main thread only): finish the step, write
            ``last.pt``, return with ``interrupted`` set.
        overrides: on resume, the fields explicitly requested (the command line's flags).
    """

    def __init__(self, cfg: TrainConfig | None, out_dir, resume: str | None = None,
                 train_set: Dataset | None = None, val_set: Dataset | None = None,
                 progress: bool = True, quiet: bool = False,
                 dist_ctx: DistContext | None = None, install_signals: bool = True,
                 overrides: dict | None = None) -> None:
        self.out = Path(out_dir)
        self.resume_path = resolve_resume(self.out, resume)
        self.payload = None
        if self.resume_path is not None:
            self.payload = load_checkpoint(self.resume_path)
            if overrides is None:
                overrides = cfg.to_dict() if cfg is not None else {}
            cfg = self._merge_resume_config(overrides, self.payload)
        elif cfg is None:
            raise ValueError("a fresh run needs a TrainConfig")
        elif (self.out / "last.pt").exists():
            raise ValueError(
                f"{self.out} already holds a run (last.pt); pass resume= to continue it or "
                "choose another out="
            )
        self.cfg = cfg
        self.ctx = dist_ctx or init_distributed(cfg.device)
        self.device = self.ctx.device
        if cfg.precision == "amp" and self.device.type != "cuda":
            raise ValueError("precision 'amp' (float16 autocast) needs CUDA; use 'bf16' on CPU")
        if cfg.sync_bn and self.ctx.enabled and self.device.type != "cuda":
            raise ValueError("sync_bn needs CUDA (SyncBatchNorm has no CPU implementation)")
        parts = self.ctx.world * cfg.accumulate
        if cfg.batch_size % parts:
            raise ValueError(
                f"batch_size {cfg.batch_size} (global) must be divisible by world_size x "
                f"accumulate = {self.ctx.world} x {cfg.accumulate}"
            )
        self.micro = cfg.batch_size // parts
        self.progress = progress and self.ctx.is_main and not quiet
        self.quiet = quiet or not self.ctx.is_main
        self.install_signals = install_signals
        self._custom_data = train_set is not None
        self.train_set, self.val_set = train_set, val_set
        self._stop: str | None = None
        self._old_handlers: dict = {}
        self._skipped_run = 0

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _merge_resume_config(changes: dict, payload: dict) -> TrainConfig:
        saved = TrainConfig.from_dict(payload["train_config"], where="checkpoint train_config")
        sd = saved.to_dict()
        apply = {}
        for k, v in TrainConfig.from_dict({**sd, **changes}).to_dict().items():
            if k not in changes or v == sd[k]:
                continue
            if k not in RESUME_MUTABLE:
                raise ValueError(
                    f"resume: {k} = {v!r} differs from the run's {sd[k]!r}; only "
                    f"{', '.join(RESUME_MUTABLE)} may change when resuming"
                )
            apply[k] = changes[k]
        return saved.replace(**apply) if apply else saved

    def _print(self, *args) -> None:
        if not self.quiet:
            from tqdm import tqdm

            tqdm.write(" ".join(str(a) for a in args), file=sys.stderr)

    def _setup(self) -> None:
        cfg, ctx = self.cfg, self.ctx
        if ctx.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            remove_stale_temps(self.out)  # temporaries of a killed run (last.pt, ...)
        barrier(ctx)
        if not self._custom_data:
            self.train_set, self.val_set = build_datasets(cfg, self.out)
        for ds in (self.train_set, self.val_set):
            if isinstance(ds, SyntheticDataset):
                # a signal stops rendering between scenes (finished ones stay cached)
                ds.prepare(ctx.rank, ctx.world, progress=self.progress,
                           should_stop=lambda: self._stop is not None)
        barrier(ctx)
        self.train_data = EpochDataset(self.train_set, cfg.seed, cfg.augment)
        self.val_data = None if self.val_set is None else EpochDataset(self.val_set, cfg.seed)

        self.dtype = torch.float64 if cfg.precision == "fp64" else torch.float32
        self.net = build_model(cfg).to(self.device, self.dtype)
        self.model: torch.nn.Module = self.net
        if ctx.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            if cfg.sync_bn:
                self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.net)
                self.net = self.model
            self.model = DDP(self.net, device_ids=[self.device.index]
                             if self.device.type == "cuda" else None)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr,
                                    weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.MultiStepLR(
            self.opt, milestones=list(cfg.milestones), gamma=cfg.gamma)
        self.scaler = torch.amp.GradScaler("cuda") if cfg.precision == "amp" else None
        self.epoch, self.step, self.global_step = 0, 0, 0
        self.best = math.inf
        self.extra = {"epoch_loss_sum": 0.0, "epoch_steps": 0, "skipped_steps": 0}
        self.last_val = None
        self._resumed_before_step = False
        if self.payload is not None:
            p = self.payload
            restore_training_state(p, self.resume_path, self.net, self.opt, self.sched,
                                   self.scaler)
            self.epoch, self.step = int(p["epoch"]), int(p["step"])
            self.global_step = int(p["global_step"])
            # The run's optimiser stepped before the checkpoint, but the scheduler's order check
            # only sees optimizer.step() calls of this process: a resume at an epoch's end
            # steps the schedule first (see _end_epoch).
            self._resumed_before_step = self.global_step > 0
            self.best = float(p.get("best", math.inf))
            self.extra.update(p.get("extra") or {})
            self.last_val = self.extra.get("last_val")
            self.payload = None  # free memory
        else:
            if cfg.init_weights:
                self._load_init_weights(cfg.init_weights)
            torch.manual_seed(derive_seed(cfg.seed, 0x7A1))
        # A fresh run starts its own metrics.csv (a run that died before its first checkpoint
        # may have left one); a resumed run continues the file.
        self.logger = MetricsLogger(self.out, cfg.thresholds, enabled=ctx.is_main,
                                    quiet=self.quiet, fresh=self.resume_path is None)
        if self.resume_path is not None:
            self.logger.truncate(self.global_step, val_done=self.step == 0)
        elif ctx.is_main:
            cfg.save(self.out / "config.json")

    def _load_init_weights(self, source: str) -> None:
        """Copy network weights from ``source`` (see :attr:`TrainConfig.init_weights`)."""
        from cvptools.models.cvp import BUNDLED_WEIGHTS

        path = BUNDLED_WEIGHTS if source == "bundled" else Path(source)
        src = CVPMVSNet.load(path)  # FileNotFoundError / ValueError naming the file
        try:
            self.net.load_state_dict(src.state_dict())
        except RuntimeError:
            raise ValueError(
                f"init_weights {path}: its network (feature channels "
                f"{list(src.config.feature_channels)}) does not match this run's "
                f"({list(self.net.config.feature_channels)})"
            ) from None
        stats = self.net.level_stats
        if self.cfg.train_norm_stats == "level":  # the statistics the run trains with
            if stats is None or stats.levels == 0:
                raise ValueError(f"init_weights {path}: train_norm_stats='level' needs weights "
                                 "with calibrated per-level statistics, and these have none")
        elif stats is not None:  # calibrated for the old weights only
            stats.clear()

    # ------------------------------------------------------------------ checkpoints
    def _save(self, name: str, val_done: bool) -> None:
        if not self.ctx.is_main:
            return
        payload = {
            "config": self.net.config.to_dict(),
            "state_dict": self.net.state_dict(),
            "train_config": self.cfg.to_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "scaler": None if self.scaler is None else self.scaler.state_dict(),
            "rng": capture_rng(),
            "epoch": self.epoch,
            "step": self.step,
            "global_step": self.global_step,
            "best": self.best,
            "extra": {**self.extra, "world": self.ctx.world, "val_done": val_done},
        }
        save_checkpoint(payload, self.out / name)

    def _save_all(self, names: list[str], val_done: bool) -> None:
        for n in names:
            self._save(n, val_done)
        barrier(self.ctx)

    def export(self, path: Path | None = None) -> Path:
        """Write the current weights for :meth:`CVPMVSNet.load` (config precision fp32)."""
        import dataclasses

        path = Path(path) if path is not None else self.out / "model.pt"
        cfg = dataclasses.replace(self.net.config, precision="fp32")
        net = CVPMVSNet(cfg)
        net.load_state_dict(self.net.state_dict())
        try:
            net.save(path, train_config=self.cfg.to_dict(), epochs=self.epoch,
                     global_step=self.global_step)
        except RuntimeError as exc:
            failure = write_failure(exc, path)
            if failure is None:
                raise
            raise failure from None
        return path

    # ------------------------------------------------------------------ steps
    def _to_device(self, batch: dict) -> dict:
        nb = self.device.type == "cuda"
        return {k: (v.to(self.device, self.dtype, non_blocking=nb) if v.is_floating_point()
                    else v.to(self.device, non_blocking=nb)) if torch.is_tensor(v) else v
                for k, v in batch.items()}

    def _forward_loss(self, model, b: dict) -> tuple[torch.Tensor, object]:
        out = model(b["images"], b["intrinsics"], b["extrinsics"], b["depth_min"],
                    b["depth_max"])
        # (mask passed as float: losses.check_shape refuses bool tensors)
        return multilevel_depth_loss(out.depths, b["depth"], b["mask"].float()), out

    def _train_step(self, micro_batches: list[dict]) -> tuple[float, float, bool]:
        """One optimiser step over this rank's micro-batches: ``(loss, grad_norm, applied)``."""
        cfg = self.cfg
        self.opt.zero_grad(set_to_none=True)
        total = torch.zeros((), dtype=torch.float64)
        n = len(micro_batches)
        for a, b in enumerate(micro_batches):
            b = self._to_device(b)
            sync = contextlib.nullcontext()
            if self.ctx.enabled and a < n - 1:
                sync = self.model.no_sync()
            with sync:
                loss, _ = self._forward_loss(self.model, b)
                scaled = loss / n
                if self.scaler is not None:
                    self.scaler.scale(scaled).backward()
                else:
                    scaled.backward()
            total += loss.detach().double().cpu() / n
        params = [p for p in self.net.parameters() if p.grad is not None]
        if self.scaler is not None:
            self.scaler.unscale_(self.opt)
        if cfg.grad_clip > 0:
            gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        else:
            gnorm = torch.nn.utils.get_total_norm([p.grad for p in params])
        gnorm = float(gnorm)
        applied = True
        if self.scaler is not None:
            self.scaler.step(self.opt)  # skips the step itself on inf/NaN gradients
            self.scaler.update()
        elif math.isfinite(gnorm):
            self.opt.step()
        else:
            applied = False
        return float(total), gnorm, applied

    def _loader(self, sampler, dataset) -> DataLoader:
        cfg = self.cfg
        return DataLoader(
            dataset, batch_sampler=sampler, num_workers=cfg.num_workers,
            collate_fn=default_collate, pin_memory=self.device.type == "cuda",
            worker_init_fn=_worker_init if cfg.num_workers else None,
            generator=torch.Generator().manual_seed(derive_seed(cfg.seed, self.epoch, 0xD1)),
        )

    def _stop_now(self) -> bool:
        return broadcast_flag(self._stop is not None, self.ctx)

    def _run_epoch(self) -> bool:
        """Train the rest of ``self.epoch``; False when stopped by a signal."""
        from tqdm import tqdm

        cfg, ctx = self.cfg, self.ctx
        sampler = GlobalBatchSampler(
            len(self.train_data), cfg.batch_size, cfg.seed, self.epoch, ctx.rank, ctx.world,
            cfg.accumulate, cfg.max_steps_per_epoch, self.step)
        n = sampler.num_steps
        if self.step >= n:
            return True
        it = iter(self._loader(sampler, self.train_data))
        bar = tqdm(total=n, initial=self.step, desc=f"epoch {self.epoch + 1}/{cfg.epochs}",
                   disable=not self.progress, dynamic_ncols=True, file=sys.stderr,
                   unit="step")
        try:
            while self.step < n:
                t0 = time.perf_counter()
                micro = [next(it) for _ in range(cfg.accumulate)]
                lr = self.opt.param_groups[0]["lr"]
                loss, gnorm, applied = self._train_step(micro)
                # one collective per step: the mean loss and whether any rank must stop
                red = all_reduce_sum(torch.tensor(
                    [loss, 1.0 if self._stop is not None else 0.0], dtype=torch.float64), ctx)
                loss = float(red[0]) / ctx.world
                stop = bool(red[1] > 0)
                dt = time.perf_counter() - t0
                self.step += 1
                self.global_step += 1
                if not applied:
                    self.extra["skipped_steps"] += 1
                    self._skipped_run += 1
                    self._print(f"step {self.global_step}: non-finite gradient, step skipped")
                    if self._skipped_run >= MAX_SKIPPED_STEPS:
                        raise TrainingDiverged(
                            f"{self._skipped_run} consecutive steps had non-finite gradients "
                            f"(precision {cfg.precision}; try a lower lr=, grad_clip= or "
                            "fp32); the last good checkpoint is "
                            f"{self.out / 'last.pt'}")
                else:
                    self._skipped_run = 0
                if math.isfinite(loss):
                    self.extra["epoch_loss_sum"] += loss
                    self.extra["epoch_steps"] += 1
                sps = cfg.batch_size / dt
                avg = self.extra["epoch_loss_sum"] / max(1, self.extra["epoch_steps"])
                bar.set_postfix(loss=f"{loss:.3f}", avg=f"{avg:.3f}", sps=f"{sps:.2f}",
                                lr=f"{lr:.2e}", refresh=False)
                bar.update()
                if self.global_step % cfg.log_every == 0:
                    self.logger.log("train", {
                        "epoch": self.epoch, "step": self.step, "global_step": self.global_step,
                        "lr": lr, "loss": loss, "samples_per_s": sps, "grad_norm": gnorm})
                if stop:
                    self._stop = self._stop or "SIGTERM"  # a peer rank was signalled
                    self._save_all(["last.pt"], val_done=False)
                    return False
                if cfg.checkpoint_every and self.global_step % cfg.checkpoint_every == 0:
                    self._save_all(["last.pt"], val_done=False)
        finally:
            bar.close()
            del it
        return True

    @torch.no_grad()
    def validate(self) -> dict | None:
        """Metrics of the current weights on the validation split (None without one).

        Returns ``{"mae", "within_<t>"..., "val_loss", "pixels"}``: mean absolute depth error
        over GT-valid pixels of the finest level, the share of those pixels within each
        threshold, and the mean of the batches' training loss. Returns None if stopped by a
        signal before the end.
        """
        if self.val_data is None:
            return None
        cfg, ctx = self.cfg, self.ctx
        n = len(self.val_data)
        if cfg.max_val_samples:
            n = min(n, cfg.max_val_samples)
        mine = list(range(ctx.rank, n, ctx.world))
        per_rank = math.ceil(n / ctx.world)
        num_batches = math.ceil(per_rank / self.micro)
        batches = [[(0, i) for i in mine[k * self.micro:(k + 1) * self.micro]]
                   for k in range(num_batches)]
        batches = [b for b in batches if b]
        loader = iter(DataLoader(self.val_data, batch_sampler=batches,
                                 num_workers=cfg.num_workers, collate_fn=default_collate,
                                 worker_init_fn=_worker_init if cfg.num_workers else None))
        sums = DepthMetricSums(cfg.thresholds)
        self.net.eval()
        from tqdm import tqdm

        bar = tqdm(total=num_batches, desc="validation", disable=not self.progress,
                   dynamic_ncols=True, file=sys.stderr)
        loss_sum = torch.zeros(2, dtype=torch.float64)
        try:
            for k in range(num_batches):
                if self._stop_now():
                    return None
                if k < len(batches):
                    b = self._to_device(next(loader))
                    loss, out = self._forward_loss(self.net, b)
                    sums.update(out.depth, b["depth"], b["mask"])
                    if math.isfinite(float(loss)):
                        loss_sum += torch.tensor([float(loss), 1.0], dtype=torch.float64)
                bar.update()
        finally:
            bar.close()
            self.net.train()
        sums.sums = all_reduce_sum(sums.sums, ctx)
        loss_sum = all_reduce_sum(loss_sum, ctx)
        res = sums.result()
        res["val_loss"] = float(loss_sum[0] / loss_sum[1]) if loss_sum[1] > 0 else math.nan
        return res

    def _end_epoch(self) -> bool:
        """Validate, step the schedule, write checkpoints; False when stopped by a signal."""
        cfg = self.cfg
        val = self.validate()
        if val is None and self.val_data is not None:  # stopped during validation
            self._save_all(["last.pt"], val_done=False)
            return False
        lr = self.opt.param_groups[0]["lr"]
        avg = self.extra["epoch_loss_sum"] / max(1, self.extra["epoch_steps"])
        with warnings.catch_warnings():
            if self._resumed_before_step:  # the one false alarm of a resume (see the resume above)
                warnings.filterwarnings(
                    "ignore", message=r"Detected call of `lr_scheduler.step\(\)`"
                )
            self.sched.step()
        self._resumed_before_step = False
        self.epoch += 1
        self.step = 0
        names = [f"epoch_{self.epoch:03d}.pt"]
        msg = f"epoch {self.epoch}/{cfg.epochs}: train loss {avg:.4f}, lr {lr:.3g}"
        if val is not None:
            self.last_val = val
            row = {"epoch": self.epoch - 1, "step": 0, "global_step": self.global_step,
                   "lr": lr, "loss": avg, **val}
            self.logger.log("val", row)
            within = ", ".join(f"<={t:g}: {100 * val[threshold_key(t)]:.1f}%"
                               for t in cfg.thresholds)
            msg += f" | val mae {val['mae']:.4f}, {within}, loss {val['val_loss']:.4f}"
            if math.isfinite(val["mae"]) and val["mae"] < self.best:
                self.best = val["mae"]
                names.append("best.pt")
        self.extra.update(epoch_loss_sum=0.0, epoch_steps=0, last_val=self.last_val)
        self._print(msg)
        self._save_all(names + ["last.pt"], val_done=True)
        return not self._stop_now()

    # ------------------------------------------------------------------ main
    def fit(self) -> TrainResult:
        """Train until ``cfg.epochs`` epochs are done or a signal arrives."""
        self._install()
        try:
            self._setup()
            cfg = self.cfg
            if self._stop_now():  # signalled while the data was being prepared
                stopped = self._stop or "SIGTERM"
                self._print(f"stopped by {stopped} before training: rerun the same command "
                            "(rendered scenes are cached)")
                return TrainResult(self.out, self.epoch, self.global_step, stopped,
                                   self.last_val, self.best, None)
            if self.ctx.is_main and not self.quiet:
                self._print(
                    f"training on {len(self.train_set)} samples"
                    + (f", validating on {len(self.val_set)}" if self.val_set is not None
                       else ", no validation split")
                    + f" | {cfg.width}x{cfg.height}, {cfg.num_views} views, "
                    f"{cfg.levels} levels, {cfg.coarse_planes}/{cfg.residual_hypotheses} "
                    f"hypotheses | batch {cfg.batch_size} = {self.ctx.world} rank(s) x "
                    f"{cfg.accumulate} x {self.micro} | {self.device}, {cfg.precision} | "
                    f"epoch {self.epoch + 1}, step {self.step} -> {self.out}")
            model_path = None
            while self.epoch < cfg.epochs:  # stops are agreed on collectively inside
                if not self._run_epoch():
                    break
                if not self._end_epoch():
                    break
            if self.epoch >= cfg.epochs and self.ctx.is_main:
                model_path = self.export()
                self._print(f"done: weights in {model_path}")
            barrier(self.ctx)
            stopped = self._stop if self.epoch < cfg.epochs else None
            if stopped is not None:
                self._print(f"stopped by {stopped}: resume with --resume "
                            f"(checkpoint {self.out / 'last.pt'})")
            return TrainResult(self.out, self.epoch, self.global_step, stopped,
                               self.last_val, self.best, model_path)
        finally:
            self._uninstall()
            if hasattr(self, "logger"):
                self.logger.close()
            cleanup(self.ctx)


def train(cfg: TrainConfig, out_dir, resume: str | None = None, **kwargs) -> TrainResult:
    """Convenience wrapper: ``Trainer(cfg, out_dir, resume, **kwargs).fit()``."""
    return Trainer(cfg, out_dir, resume, **kwargs).fit()
