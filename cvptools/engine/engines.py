"""The inference engines: who runs the feature network and the regulariser, and how."""

from __future__ import annotations

import abc
import contextlib
import warnings
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from cvptools._int_checks import check_int
from cvptools.engine import fastconv
from cvptools.engine import features as feat
from cvptools.engine import regularizer as reg
from cvptools.engine.workers import SingleThreadWorkers, check_workers, resolve_workers
from cvptools.layers.cost_volume import VarianceRows
from cvptools.layers.regularization import BatchNormStats, per_sample_batch_stats
from cvptools.runtime import release_free_heap

__all__ = ["ENGINES", "Engine", "FastEngine", "PlainEngine", "resolve_engine"]

#: Accepted engine names of :func:`resolve_engine`.
ENGINES = ("auto", "plain", "fast")


class Engine(abc.ABC):
    """Runs a feature network and a regulariser for a model.

    Attributes:
        name: ``"plain"`` or ``"fast"``.
        views_at_once: in inference, a model may make the features of every source view
            before the cost volume where they take no more memory than the running sums of
            a volume that streams the views (the volume then takes every view inside each
            block of rows, :func:`~cvptools.layers.variance_cost_volume`); False streams
            them, one view's features at a time.
    """

    name: ClassVar[str]
    views_at_once: bool = False

    @abc.abstractmethod
    def features(
        self,
        feature_net: nn.Module,
        images: torch.Tensor,
        memory_format: torch.memory_format = torch.contiguous_format,
        beside_volume: bool = False,
        workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        """Features of ``(N, 3, H, W)`` images: ``(N, F, H, W)`` in ``memory_format``, in the
        active autocast dtype when autocast is on, else ``images.dtype``. ``beside_volume``:
        the call runs while a cost volume's buffers are held (a source view streamed into
        it), so an engine may trade a little speed for less working memory. ``workers``
        (from :meth:`worker_pool`): the pool an engine that shares out the work uses; None:
        such an engine opens its own for the call."""

    @abc.abstractmethod
    def regularize(
        self,
        regularizer: nn.Module,
        cost: torch.Tensor | VarianceRows,
        volume_stats: bool = False,
        stats: BatchNormStats | None = None,
        workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        """Logits ``(B, M, H, W)`` of a cost volume ``(B, C, M, H, W)``: a tensor, or a
        :class:`~cvptools.layers.VarianceRows` computed where it is read (an engine that
        cannot read it so makes its whole volume first; see :meth:`takes_cost_rows`).

        ``volume_stats`` True: every BatchNorm normalises with each sample's own statistics
        (:func:`~cvptools.layers.regularization.per_sample_batch_stats`); ``stats``: with
        these fixed statistics (``regularizer(cost, stats)``, a
        :class:`~cvptools.layers.CostRegularization3D`); neither: the module as it is (eval
        mode: the running statistics). ``volume_stats`` and ``stats`` exclude each other.
        ``workers`` (from :meth:`worker_pool`): workers the engine may split the volume's
        work over; the result is the same.
        """

    def takes_fast_path(self, module: nn.Module, volume_stats: bool = False) -> bool:
        """Whether a call with ``module`` would take a fast path now (grad mode included)."""
        return False

    def takes_cost_rows(
        self, regularizer: nn.Module, volume_stats: bool = False, fixed_stats: bool = False
    ) -> bool:
        """Whether :meth:`regularize` of ``regularizer`` now (grad mode included) reads a
        :class:`~cvptools.layers.VarianceRows` where it needs it rather than making its whole
        volume first, so a model may pass one instead of the volume. False by default."""
        return False

    def before_volume(self) -> None:
        """Called by the model before it builds a volume-sized tensor (each level's cost
        volume), before the source features it makes for the volume (all at once, or each
        view beside it) and before each level's regulariser; an engine may release memory
        here. Does nothing by default."""
        return None

    def worker_pool(self) -> contextlib.AbstractContextManager[SingleThreadWorkers | None]:
        """A context giving the :class:`~cvptools.engine.workers.SingleThreadWorkers` that
        independent pieces of the model's work (feature tiles, the cost volume's rows,
        regulariser windows, the depth selection's scoring blocks) may run on, or None to run
        them in the calling thread. None by default. A model opens one for its whole forward:
        each worker thread keeps its own C heap arena, so fewer threads hold less freed
        memory."""
        return contextlib.nullcontext(None)


def _plain_features(
    feature_net: nn.Module, images: torch.Tensor, memory_format: torch.memory_format
) -> torch.Tensor:
    return feature_net(images).contiguous(memory_format=memory_format)


def _plain_regularize(
    regularizer: nn.Module, cost: torch.Tensor | VarianceRows, volume_stats: bool,
    stats: BatchNormStats | None,
) -> torch.Tensor:
    if volume_stats and stats is not None:
        raise ValueError("volume_stats and stats exclude each other")
    if isinstance(cost, VarianceRows):
        cost = cost.volume()
    if volume_stats:
        return per_sample_batch_stats(regularizer, cost)
    if stats is not None:
        return regularizer(cost, stats)
    return regularizer(cost)


@dataclass(frozen=True)
class PlainEngine(Engine):
    """The modules' own forwards everywhere (any device, training and autograd included)."""

    name: ClassVar[str] = "plain"

    def features(
        self,
        feature_net: nn.Module,
        images: torch.Tensor,
        memory_format: torch.memory_format = torch.contiguous_format,
        beside_volume: bool = False,
        workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        return _plain_features(feature_net, images, memory_format)

    def regularize(
        self,
        regularizer: nn.Module,
        cost: torch.Tensor | VarianceRows,
        volume_stats: bool = False,
        stats: BatchNormStats | None = None,
        workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        return _plain_regularize(regularizer, cost, volume_stats, stats)


@dataclass(frozen=True)
class FastEngine(Engine):
    """The fast CPU inference paths (same function as the plain modules up to float rounding).

    They apply with autograd off to a :class:`~cvptools.layers.FeatureNet` /
    :class:`~cvptools.layers.CostRegularization3D` of the expected structure in eval mode
    (:meth:`takes_fast_path`); any other call runs the plain module. Convolutions of float32
    and bfloat16 CPU tensors are fused oneDNN primitives; a failure of one raises.

    Attributes:
        tile_pixels: most pixels per feature-network conv call (a tile's window with its
            halo of one pixel per conv); None runs the whole batch at once. 2^16 px of the
            widest (64-channel) layer is 16 MiB of float32 activations per call.
        beside_volume_tile_pixels: the same for a source view whose features are made while
            a cost volume's running sums are held (``features(..., beside_volume=True)``):
            2^14 px keeps the working memory beside them near 4 MiB a layer, at the cost of
            more halo pixels for those views only.
        chunk_bytes: cost volumes whose full-resolution buffer (the widest full-resolution
            channel count, the compute dtype) exceeds this many bytes stream through the
            regulariser in chunks of rows so sized (the encoder's 6 overlap rows included),
            but of at least ``chunk_min_rows``; None runs whole volumes. A chunk's buffers
            together take several times this (about 6x at full and half resolution). The
            default, 8 MiB, gives 18 rows a chunk in each of two windows of a 640x480 volume
            (8 hypotheses, float32): the regulariser of that forward then adds about 0.1 GiB
            to its memory, where 16 MiB chunks add 0.2 GiB in the same time.
        chunk_min_rows: the fewest rows a streamed chunk holds (>= 1, rounded up to even),
            whatever ``chunk_bytes``: each chunk recomputes the encoder's overlap, so at
            1600 px wide, where 8 MiB would give 4 rows a window, the default 16 keeps the
            time of larger chunks (4-row chunks took 13% longer) with buffers near 9 MiB.
        channels_last: compute in ``channels_last`` / ``channels_last_3d`` layout (oneDNN's
            fast layout).
        workers: single-threaded workers that share out the feature network's tiles, the
            cost volume's blocks of rows, the regulariser's windows (``split_halo_share``)
            and the depth selection's scoring blocks (:mod:`~cvptools.engine.workers`,
            :meth:`worker_pool`; a model opens one pool for its whole forward):
            ``"auto"`` (as many as the calling thread's
            ``torch.get_num_threads()`` where the OpenMP runtime allows it, else none), None
            or 0 (the pieces one after another, each operator on torch's threads) or an int
            >= 2.
            Each worker takes the next piece when free, so a core shared with another
            process slows that work by its lost share, where OpenMP's even split of every
            operator waits for it; on a quiet machine the workers are as fast or faster (no
            barrier per operator). Two tiles (or regulariser windows) are in flight at once,
            so the feature working memory doubles (about 32 MiB more at the default tile
            size); each window streams in chunks of ``chunk_bytes / workers``. An int on a
            machine where workers cannot run (:func:`~cvptools.engine.workers.worker_support`)
            raises when the model runs.
        release_heap: before each cost volume, the source features made for it and each
            regulariser (:meth:`Engine.before_volume`), give the C heap's free pages back to
            the system
            (:func:`cvptools.runtime.release_free_heap`, glibc only): freed activations held
            in the heap's free lists otherwise add ~0.1 GiB to the peak memory of a 640x480
            forward. No allocator setting changes.
        split_halo_share: with workers (from :meth:`worker_pool`), the regulariser splits a
            cost volume into one window of columns or rows per worker, each with a halo of
            the network's receptive radius (18 px), when the halos add at most this share of
            the voxels (:func:`~cvptools.engine.regularizer.split_windows`); None never
            splits. A :class:`~cvptools.layers.VarianceRows` cost is then computed by each
            window, chunk by chunk, so its whole volume never exists (unsplit, it is made
            whole first). Beside a busy process the windows lose only the shared core's share,
            where OpenMP's even split of every conv waits for that core; on a quiet machine
            the split costs the halos' share. The default, 0.12, splits the volumes of
            640x480 and 320x240 images (6% and 11% more voxels with two workers), not
            coarser ones.
        views_at_once: see :class:`Engine`; True (the feature tiles bound the working memory
            of many views at once). The sources' features are then made at ``tile_pixels``,
            not ``beside_volume_tile_pixels``, and no volume-sized sums are kept.
    """

    tile_pixels: int | None = 2**16
    beside_volume_tile_pixels: int | None = 2**14
    chunk_bytes: int | None = 8 << 20
    chunk_min_rows: int = 16
    channels_last: bool = True
    release_heap: bool = True
    workers: int | str | None = "auto"
    split_halo_share: float | None = 0.12
    views_at_once: bool = True
    name: ClassVar[str] = "fast"

    def __post_init__(self) -> None:
        for field in ("tile_pixels", "beside_volume_tile_pixels", "chunk_bytes"):
            check_int(getattr(self, field), field, optional=True)
        check_int(self.chunk_min_rows, "chunk_min_rows")
        check_workers(self.workers)
        if not isinstance(self.views_at_once, bool):
            raise ValueError(f"views_at_once must be True or False, got {self.views_at_once!r}")
        share = self.split_halo_share
        if share is not None and (isinstance(share, bool) or not isinstance(share, (int, float))
                                  or not 0 <= share):
            raise ValueError(f"split_halo_share must be None or a number >= 0, got {share!r}")

    def takes_fast_path(self, module: nn.Module, volume_stats: bool = False) -> bool:
        return feat.can_run_fast(module) or reg.can_run_fast(module, volume_stats)

    def takes_cost_rows(
        self, regularizer: nn.Module, volume_stats: bool = False, fixed_stats: bool = False
    ) -> bool:
        # Folded BatchNorm only: per-volume statistics need the whole volume.
        return not volume_stats and reg.can_run_fast(regularizer, fixed_stats=fixed_stats)

    def before_volume(self) -> None:
        if self.release_heap:
            release_free_heap()

    def worker_pool(self) -> contextlib.AbstractContextManager[SingleThreadWorkers | None]:
        n = resolve_workers(self.workers)
        return SingleThreadWorkers(n) if n else contextlib.nullcontext(None)

    def features(
        self,
        feature_net: nn.Module,
        images: torch.Tensor,
        memory_format: torch.memory_format = torch.contiguous_format,
        beside_volume: bool = False,
        workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        if not feat.can_run_fast(feature_net):
            return _plain_features(feature_net, images, memory_format)
        tile = self.beside_volume_tile_pixels if beside_volume else self.tile_pixels
        pool = contextlib.nullcontext(workers) if workers is not None else self.worker_pool()
        with pool as w:
            return feat.fast_features(feature_net, images, memory_format, tile,
                                      self.channels_last, w)

    def regularize(
        self,
        regularizer: nn.Module,
        cost: torch.Tensor | VarianceRows,
        volume_stats: bool = False,
        stats: BatchNormStats | None = None,
        workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        if not reg.can_run_fast(regularizer, volume_stats, fixed_stats=stats is not None):
            return _plain_regularize(regularizer, cost, volume_stats, stats)
        lazy = isinstance(cost, VarianceRows)
        regularizer.check_cost(torch.empty(cost.shape, device="meta") if lazy else cost)
        if volume_stats:
            if stats is not None:
                raise ValueError("volume_stats and stats exclude each other")
            return reg.regularize_volume_stats(regularizer, cost.volume() if lazy else cost,
                                               self.channels_last)
        if stats is not None:
            regularizer.check_stats(stats)
        return reg.regularize_folded(regularizer, cost, self.channels_last, self.chunk_bytes,
                                     stats, workers, self.split_halo_share,
                                     self.chunk_min_rows)


def resolve_engine(name: str, device: torch.device | str) -> Engine:
    """The engine called ``name`` for tensors on ``device``.

    Args:
        name: ``"plain"`` (the modules' own forwards), ``"fast"`` (the fast CPU paths) or
            ``"auto"`` (``"fast"`` on CPU when the oneDNN probe passes, else ``"plain"``).
        device: where the model's tensors live (never touched: only its type is read).

    Returns:
        A :class:`PlainEngine` or a default :class:`FastEngine`.

    Raises:
        ValueError: an unknown ``name``; ``"fast"`` on a non-CPU device, or where the oneDNN
            probe (:func:`~cvptools.engine.fastconv.probe_onednn`) failed.

    Warns:
        RuntimeWarning: ``"auto"`` on CPU when the probe failed (naming the op and why);
            the plain engine is used.
    """
    if name not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {name!r}")
    if name == "plain":
        return PlainEngine()
    device = torch.device(device)
    if device.type != "cpu":
        if name == "fast":
            raise ValueError(
                f"engine='fast' runs on CPU only (its paths are made fast for CPU), got device "
                f"{device}; use engine='auto' or 'plain'"
            )
        return PlainEngine()
    probe = fastconv.probe_onednn()
    if not probe.ok:
        if name == "fast":
            raise ValueError(f"engine='fast' needs {probe.op}, which failed: {probe.reason}")
        warnings.warn(
            f"engine='auto': {probe.op} failed its check ({probe.reason}); "
            f"using the plain engine", RuntimeWarning, stacklevel=2,
        )
        return PlainEngine()
    return FastEngine()
