"""The complete CVP-MVSNet network: one pyramid loop for paper and released numerics."""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from cvptools._atomic import atomic_path
from cvptools._validation import (
    check_batch,
    check_camera_matrices,
    check_image_range,
    check_positive,
    check_same_device,
    check_shape,
    check_tensor,
)
from cvptools.engine import Engine, SingleThreadWorkers, resolve_engine
from cvptools.engine.precision import resolve_precision
from cvptools.geometry.camera import Camera
from cvptools.geometry.epipolar import SearchRange
from cvptools.geometry.tracing import is_tracing
from cvptools.layers.candidates import select_depth_candidates
from cvptools.layers.cost_volume import VarianceRows, variance_cost_volume
from cvptools.layers.hypotheses import ResidualHypotheses, upsample_depth
from cvptools.layers.level_stats import LevelNormStats
from cvptools.layers.pyramid import FeatureNet, image_pyramid
from cvptools.layers.regression import soft_argmax_depth
from cvptools.layers.regularization import CostRegularization3D
from cvptools.models.checkpoint import (
    read_checkpoint,
    read_released_checkpoint,
    rename_released_state,
)
from cvptools.models.config import BF16_FLOAT32_LEVELS, CVPConfig, legacy_config
from cvptools.models.legacy import (
    PAPER,
    LegacyOptions,
    coarse_planes,
    level_cameras,
    scalar_depth_interval,
    scalar_residual_hypotheses,
    truncated_window_confidence,
)

__all__ = ["CVPOutput", "CVPMVSNet", "BUNDLED_WEIGHTS", "RANGE_EDGE_SHARE"]

#: Share of the coarsest level's probability mass on the first and last plane above which
#: :meth:`CVPMVSNet.forward` warns that the depth range does not bracket the scene.
RANGE_EDGE_SHARE = 0.5

#: The weights :meth:`CVPMVSNet.pretrained` loads (trained on synthetic scenes).
BUNDLED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "cvp_synthetic.pt"


def _work_dtype(t: torch.Tensor) -> torch.dtype:
    """float64 for float64 inputs (exactness checks), float32 otherwise (incl. bf16)."""
    return torch.float64 if t.dtype == torch.float64 else torch.float32


@dataclass
class CVPOutput:
    """What :meth:`CVPMVSNet.forward` returns. Lists are indexed by level (0 = finest).

    Attributes:
        depth: ``(B, H, W)`` final depth at input resolution (scene unit).
        confidence: ``(B, H, W)`` probability mass of the 4 hypotheses around the estimate
            at the finest level.
        depths: per level ``(B, H_l, W_l)`` depth estimates.
        confidences: per level ``(B, H_l, W_l)``.
        hypotheses: per level: ``(B, M)`` planes at the coarsest, ``(B, M, H_l, W_l)`` else.
        search_ranges: per level the :class:`~cvptools.geometry.SearchRange` of the residual
            hypotheses (``None`` at the coarsest level).
        upsampled: per level the upsampled coarser depth the level refines (``None`` coarsest).
        logits: per level the regulariser output ``(B, M, H_l, W_l)``.
    """

    depth: torch.Tensor
    confidence: torch.Tensor
    depths: list[torch.Tensor] = field(default_factory=list)
    confidences: list[torch.Tensor] = field(default_factory=list)
    hypotheses: list[torch.Tensor] = field(default_factory=list)
    search_ranges: list[SearchRange | None] = field(default_factory=list)
    upsampled: list[torch.Tensor | None] = field(default_factory=list)
    logits: list[torch.Tensor] = field(default_factory=list)

    @property
    def levels(self) -> int:
        """Number of pyramid levels."""
        return len(self.depths)


class CVPMVSNet(nn.Module):
    """CVP-MVSNet: depth by a coarse plane sweep refined by per-pixel residual search.

    Args:
        config: a :class:`~cvptools.models.CVPConfig` (defaults: levels auto, 96 / 8
            hypotheses, paper numerics, ``engine="auto"``).
        feature_net: optional replacement feature extractor ``(N, 3, H, W) -> (N, F, H, W)``.
        regularizer: optional replacement 3D CNN ``(B, F, M, H, W) -> (B, M, H, W)``.

    One forward serves the paper's numerics and the released implementation's
    (``config.legacy``, a :class:`~cvptools.models.LegacyOptions` consulted for the level
    intrinsics, the hypotheses, the variance and the confidence). The convolution stacks run
    on the engine ``config.engine`` names (:mod:`cvptools.engine`). In inference (autograd
    off) each source view's features are computed when the cost volume needs them (those of
    the ``config.selection_views`` sources the selecting upsampling scores are kept for the
    level), so peak memory does not grow with the number of views; where the engine's
    regulariser reads a cost volume where it needs it (:meth:`Engine.takes_cost_rows
    <cvptools.engine.Engine.takes_cost_rows>`) the volume is a
    :class:`~cvptools.layers.VarianceRows`, so no level's whole volume is held.

    In training mode the regulariser's BatchNorm normalises with each batch's statistics
    (updating the running averages, as released) unless :attr:`train_level_stats` is True:
    then with the calibrated per-level statistics of ``norm_stats="level"``, fixed, so
    fine-tuning fits the weights to the statistics the fast inference path folds.

    Input sizes: ``H`` and ``W`` must be divisible by ``2^levels`` (every level halves, and
    the 3D CNN's stride-2 stage needs an even coarsest size). Other sizes are refused with a
    message naming the nearest valid crop; the network never pads silently.

    Example:
        >>> net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=48)).eval()
        >>> out = net(images, intrinsics, extrinsics, depth_min, depth_max)
        >>> out.depth.shape   # (B, H, W)
    """

    #: Training mode: normalise the regulariser with the fixed per-level statistics
    #: (``level_stats``, which must be calibrated) instead of each batch's (class docstring).
    train_level_stats: bool = False

    def __init__(
        self,
        config: CVPConfig | None = None,
        feature_net: nn.Module | None = None,
        regularizer: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.config = config if config is not None else CVPConfig()
        cfg = self.config
        self.feature_net = feature_net if feature_net is not None else FeatureNet(
            3, cfg.feature_channels
        )
        channels = getattr(self.feature_net, "out_channels", cfg.feature_channels[-1])
        self.regularizer = (
            regularizer if regularizer is not None else CostRegularization3D(channels)
        )
        # Per-level BatchNorm statistics for norm_stats="level" (empty until calibrated).
        self.level_stats = (LevelNormStats(self.regularizer)
                            if isinstance(self.regularizer, CostRegularization3D) else None)
        radius = self.numerics.residual_radius(cfg.pixel_radius, cfg.residual_hypotheses)
        self.residual = ResidualHypotheses(cfg.residual_hypotheses, radius, cfg.range_reduction)

    @property
    def numerics(self) -> LegacyOptions:
        """The config's legacy options, or all switches off (the paper) when it has none."""
        return self.config.legacy or PAPER

    # ------------------------------------------------------------------ helpers
    def _norm_rule(self) -> str:
        """The regulariser's BatchNorm statistics in the current mode: ``"running"`` (eval
        mode: the running averages; training mode: each batch's), ``"volume"`` or
        ``"level"`` (:attr:`CVPConfig.norm_stats` in eval mode, :attr:`train_level_stats`
        in training mode)."""
        if self.training:
            return "level" if self.train_level_stats else "running"
        return self.config.norm_stats

    def _autocast(self, device: torch.device, low_precision: bool):
        """bfloat16 autocast where ``low_precision`` (the forward resolved the config's
        precision to bf16 for this level), else none."""
        if low_precision:
            return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _features(
        self, engine: Engine, images: torch.Tensor, low_precision: bool,
        beside_volume: bool = False, workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        """``(B, V, 3, h, w)`` -> float32 (float64 for float64 images) ``(B, V, F, h, w)``,
        channels-last per view (the layout the warping reads fastest)."""
        B, V = images.shape[:2]
        with self._autocast(images.device, low_precision):
            f = engine.features(
                self.feature_net, images.flatten(0, 1), memory_format=torch.channels_last,
                beside_volume=beside_volume, workers=workers,
            )
        return f.to(_work_dtype(images)).view(B, V, *f.shape[1:])

    def _regularize(
        self, engine: Engine, cost: torch.Tensor | VarianceRows, low_precision: bool,
        step: int = 0,
        workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor:
        """Logits ``(B, M, H, W)`` of a cost volume of pyramid step ``step`` (0 = coarsest).
        In eval mode, with ``norm_stats="volume"`` every BatchNorm uses each sample's own
        statistics, with ``"level"`` the calibrated ones of that step; in training mode the
        batch's, or the step's calibrated ones where :attr:`train_level_stats`."""
        norm = self._norm_rule()
        stats = self.level_stats.level(step) if norm == "level" else None
        with self._autocast(cost.device, low_precision):
            logits = engine.regularize(self.regularizer, cost, volume_stats=norm == "volume",
                                       stats=stats, workers=workers)
        return logits.to(_work_dtype(cost))

    def _residual_hypotheses(
        self, up: torch.Tensor, ref: Camera, srcs: Camera
    ) -> tuple[torch.Tensor, SearchRange]:
        """Residual hypotheses ``(B, M, H, W)`` around the upsampled depth and their range:
        per pixel (the paper) or one spacing per image (the released code)."""
        opts, cfg = self.numerics, self.config
        if not opts.uses_scalar_interval:
            return self.residual(up, ref, srcs)
        if opts.fixed_interval is not None:
            delta = torch.full(
                (up.shape[0],), opts.fixed_interval, dtype=torch.float64, device=up.device
            )
        else:
            step = 1.0 if opts.unit_pixel_step else 2.0 * cfg.pixel_radius / cfg.residual_hypotheses
            delta = scalar_depth_interval(up, ref, srcs.view(0), step)
        return scalar_residual_hypotheses(up, delta, cfg.residual_hypotheses)

    @staticmethod
    def validate_inputs(
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> None:
        """The shape, range, camera and device checks of :meth:`forward`.

        Images must be finite RGB in ``[0, 1]`` (up to
        :data:`~cvptools._validation.IMAGE_RANGE_ATOL`); every camera must pass
        :func:`~cvptools._validation.check_camera_matrices` (finite, last rows ``(0, 0, 0, 1)``
        and ``(0, 0, 1)``, positive focal lengths, an orthonormal rotation block with det +1).
        Costs one min/max reduction over the images and a check of ``B x V`` small matrices.
        The checks of values (range, images, cameras) are skipped while a graph exporter
        records (:func:`~cvptools.geometry.tracing.is_tracing`).

        Raises:
            ValueError: naming the argument (and, for cameras, the batch and view index).
        """
        tracing = is_tracing()
        check_shape(images, "images", ("B", "V", 3, "H", "W"))
        B, V = images.shape[:2]
        if B < 1:
            raise ValueError(f"images must hold a batch of B >= 1 samples, got B={B}")
        if V < 2:
            raise ValueError(f"images must hold a reference and >= 1 source view, got V={V}")
        if images.shape[3] < 1 or images.shape[4] < 1:
            raise ValueError(f"images must not be empty, got shape {tuple(images.shape)}")
        check_shape(intrinsics, "intrinsics", (B, V, 3, 3))
        check_shape(extrinsics, "extrinsics", (B, V, 4, 4))
        for name, t in (("depth_min", depth_min), ("depth_max", depth_max)):
            check_tensor(t, name)
            check_shape(t, name, ("B",))
            check_batch(B, t.shape[0], name)
            if not tracing:
                check_positive(t, name)
        if not tracing and not bool((depth_max > depth_min).all()):
            raise ValueError("depth_max must be greater than depth_min (are they swapped?)")
        check_same_device(
            ("images", images), ("intrinsics", intrinsics), ("extrinsics", extrinsics),
            ("depth_min", depth_min), ("depth_max", depth_max),
        )
        if tracing:  # an exported graph cannot raise on its inputs' values
            return
        check_image_range(images, "images")
        check_camera_matrices(intrinsics, extrinsics)

    @staticmethod
    def _warn_if_range_misses_scene(
        prob: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor
    ) -> None:
        """``RuntimeWarning`` when more than :data:`RANGE_EDGE_SHARE` of a sample's coarse
        probability mass ``prob`` ``(B, M, h, w)`` lies on the first or last plane: the scene
        is probably nearer than ``depth_min`` or farther than ``depth_max``, and the depth
        there is clamped to the range. One reduction over two planes, one transfer."""
        if prob.shape[1] < 3:  # with 2 planes every pixel sits on the first or the last
            return
        with torch.no_grad():
            edges = prob.detach()[:, [0, -1]].mean(dim=(2, 3)).cpu().tolist()  # (B, 2)
        bad = [b for b, (first, last) in enumerate(edges) if first + last > RANGE_EDGE_SHARE]
        if not bad:
            return
        b = max(bad, key=lambda i: sum(edges[i]))
        first, last = edges[b]
        side = ("nearer than depth_min" if first >= last else "farther than depth_max")
        warnings.warn(
            f"depth range may not bracket the scene: in batch element {b} ({len(bad)} of "
            f"{len(edges)} affected) {first:.0%} of the coarsest level's probability mass "
            f"sits on the first plane (depth_min = {float(depth_min[b]):g}) and {last:.0%} on "
            f"the last (depth_max = {float(depth_max[b]):g}); the scene looks {side}: widen "
            "depth_min / depth_max",
            RuntimeWarning,
            stacklevel=5,  # the caller of net(...): forward, _call_impl, _wrapped_call_impl
        )

    def check_size(self, height: int, width: int) -> int:
        """Levels for an input size; ``ValueError`` when the size does not fit the pyramid."""
        levels = self.config.resolve_levels(height, width)
        f = 2**levels
        if height % f or width % f:
            raise ValueError(
                f"image size {width}x{height} must be divisible by 2^levels = {f} for "
                f"{levels} levels; crop to {width - width % f}x{height - height % f} "
                f"(adjusting the intrinsics with Camera.crop) or choose other levels"
            )
        return levels

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> CVPOutput:
        """Depth of the reference view (view 0).

        Args:
            images: ``(B, V, 3, H, W)`` RGB in [0, 1], view 0 the reference, V >= 2.
            intrinsics: ``(B, V, 3, 3)`` at input resolution (px).
            extrinsics: ``(B, V, 4, 4)`` world-to-camera.
            depth_min: ``(B,)`` near bound of the reference depth range (scene unit).
            depth_max: ``(B,)`` far bound.

        Returns:
            :class:`CVPOutput`; with scalar residual spacings (released numerics)
            ``search_ranges[l]`` is ``D_up ± M/2 Δ``, so its ``span / M`` is the spacing.

        Raises:
            ValueError: from :meth:`validate_inputs` (shapes, B >= 1, images in [0, 1],
                cameras, depth range, devices) or :meth:`check_size`.

        Warns:
            RuntimeWarning: in eval mode, at most once per call, when more than
                :data:`RANGE_EDGE_SHARE` of a sample's coarsest-level probability mass sits on
                the first and last plane (``depth_min`` / ``depth_max`` do not bracket the
                scene). Training data brings its own ranges, so training mode skips it.
            RuntimeWarning: ``precision="bf16"`` on a device without native bfloat16
                (:func:`~cvptools.engine.resolve_precision`), from one line of this method, so
                once per process under Python's default warning filters.
        """
        self.validate_inputs(images, intrinsics, extrinsics, depth_min, depth_max)
        B, V, _, H, W = images.shape
        levels = self.check_size(H, W)
        if self._norm_rule() == "level" and (
                self.level_stats is None or self.level_stats.levels == 0):
            raise ValueError(
                "per-level statistics (norm_stats='level', or train_level_stats in training) "
                "need calibration (net.level_stats is empty): "
                "run cvptools.models.calibrate_level_stats(net, samples) or use "
                "norm_stats='volume'"
            )
        cfg, opts = self.config, self.numerics
        engine = resolve_engine(cfg.engine, images.device)
        geo_dtype = torch.float32 if intrinsics.dtype != torch.float64 else torch.float64
        cams = Camera(intrinsics.to(geo_dtype), extrinsics.to(geo_dtype), H, W)
        pyramid = image_pyramid(images.to(_work_dtype(images)), levels)
        grad = torch.is_grad_enabled()
        # Resolved once per forward: one call site for its emulated-bf16 warning.
        bf16 = resolve_precision(cfg.precision, images.device) == "bf16"
        fp32_levels = min(BF16_FLOAT32_LEVELS, levels - 1)  # only matters for bf16
        per_level: dict[int, tuple] = {}
        depth = None
        # One pool of workers for the whole forward (feature tiles, cost volume, regulariser
        # windows, selection): each worker thread holds its own heap arena.
        with engine.worker_pool() as workers:
            run_blocks = None if workers is None else workers.map
            for level in range(levels - 1, -1, -1):
                lp = bf16 and level < levels - fp32_levels
                cams_l = level_cameras(cams, level, opts.intrinsics_scaling)
                ref_l, srcs_l = cams_l.view(0), cams_l[:, 1:]
                x = pyramid.pop()  # this level's images; the coarser ones are not kept
                select = cfg.upsampling == "select" and depth is not None
                # The selection scores on the first `keep` sources; their features and the
                # reference's stay for the level. Without autograd the other sources' features
                # are made for the cost volume only (see _source_features).
                keep = min(V - 1, cfg.selection_views) if select else 0
                feats = self._features(engine, x if grad else x[:, :1 + keep], lp,
                                       workers=workers)
                ref_f, kept_f, kept_cams = feats[:, 0], feats[:, 1:1 + keep], srcs_l[:, :keep]
                if depth is None:
                    hyp = coarse_planes(
                        depth_min.to(geo_dtype), depth_max.to(geo_dtype), cfg.coarse_planes,
                        opts.plane_set,
                    )
                    rng, up = None, None
                else:
                    up = upsample_depth(depth, clamp=not opts.unclamped_upsampling)
                    hyp, rng = self._residual_hypotheses(up, ref_l, srcs_l)
                    if select:
                        chosen = select_depth_candidates(
                            up, depth, ref_f, kept_f, ref_l, kept_cams, rng.span,
                            run_blocks=run_blocks,
                        )
                        if chosen is not up:
                            up = chosen
                            hyp, rng = self._residual_hypotheses(up, ref_l, srcs_l)
                src_f = (feats[:, 1:] if grad
                         else self._source_features(engine, x, lp, feats[:, 1:], hyp.shape[1],
                                                    workers))
                engine.before_volume()
                norm = self._norm_rule()
                if (not grad and not is_tracing() and isinstance(src_f, (torch.Tensor, list))
                        and engine.takes_cost_rows(self.regularizer, norm == "volume",
                                                   norm == "level")):
                    # Computed where the regulariser reads it: no whole volume is held.
                    cost = VarianceRows(ref_f, src_f, ref_l, srcs_l, hyp,
                                        opts.variance_options(), run_blocks)
                else:
                    cost = variance_cost_volume(ref_f, src_f, ref_l, srcs_l, hyp,
                                                opts.variance_options(), run_blocks)
                passes = cfg.propagation_passes if select else 0
                del x, src_f, feats
                if not passes:
                    del ref_f, kept_f
                engine.before_volume()  # the cost volume's freed rays and blocks go back
                logits = self._regularize(engine, cost, lp, step=levels - 1 - level,
                                          workers=workers)
                del cost
                depth, conf, prob = soft_argmax_depth(logits, hyp, cfg.confidence_window)
                if level == levels - 1 and not self.training and not is_tracing():
                    self._warn_if_range_misses_scene(prob, depth_min, depth_max)
                if opts.confidence_window:
                    conf = truncated_window_confidence(prob, cfg.confidence_window)
                del prob
                for _ in range(passes):  # the same selection on this level's own estimate
                    depth = select_depth_candidates(
                        depth, depth, ref_f, kept_f, ref_l, kept_cams, rng.span,
                        run_blocks=run_blocks,
                    )
                if passes:
                    del ref_f, kept_f
                per_level[level] = (depth, conf, hyp, rng, up, logits)
        out = CVPOutput(depth=per_level[0][0], confidence=per_level[0][1])
        for level in range(levels):
            d, c, h, r, u, lg = per_level[level]
            out.depths.append(d)
            out.confidences.append(c)
            out.hypotheses.append(h)
            out.search_ranges.append(r)
            out.upsampled.append(u)
            out.logits.append(lg)
        return out

    def _source_features(
        self, engine: Engine, images: torch.Tensor, low_precision: bool, made: torch.Tensor,
        planes: int, workers: SingleThreadWorkers | None = None,
    ) -> torch.Tensor | list[torch.Tensor] | Iterable[torch.Tensor]:
        """Each source view's features ``(B, F, h, w)`` of ``(B, V, 3, h, w)`` images for a
        cost volume of ``planes`` hypotheses: those of the first ``K`` sources from ``made``
        ``(B, K, F, h, w)``, then the others'. With every source made (``K = V - 1``),
        ``made`` itself: the cost volume then takes every view inside each block of rows.

        Where the engine allows it (``engine.views_at_once``) and the other views' features
        (``extra F`` floats a pixel; the volume makes each block's rays when it needs them)
        take no more memory than what a streamed volume keeps beside its result (a sum
        ``(F, M, h, w)``, a count ``(1, M, h, w)`` and one view: ``(F + 1) M + F``), they are
        all made at once and returned as a list: the cost volume then takes every view inside
        each block of rows. Otherwise a generator makes each when the volume reads it, beside
        its sums, so only one of them exists at a time."""
        F, K = made.shape[2], made.shape[1]
        extra = images.shape[1] - 1 - K
        if not extra:
            return made
        if engine.views_at_once and extra * F <= (F + 1) * planes + F:
            engine.before_volume()  # the selection's freed temporaries go back first
            rest = self._features(engine, images[:, 1 + K:], low_precision, workers=workers)
            return list(made.unbind(1)) + list(rest.unbind(1))
        return self._streamed_features(engine, images, low_precision, made, workers)

    def _streamed_features(
        self, engine: Engine, images: torch.Tensor, low_precision: bool, made: torch.Tensor,
        workers: SingleThreadWorkers | None = None,
    ) -> Iterable[torch.Tensor]:
        """The generator of :meth:`_source_features`: the first ``K`` from ``made``, each other
        source's features made when read, beside the cost volume's sums."""
        for i in range(made.shape[1]):
            yield made[:, i]
        for i in range(1 + made.shape[1], images.shape[1]):
            engine.before_volume()  # the previous view's freed temporaries go back first
            yield self._features(engine, images[:, i:i + 1], low_precision, True,
                                 workers)[:, 0]

    # ------------------------------------------------------------------ weights
    def save(self, path: str | Path, **extra) -> None:
        """Save config and weights atomically as ``{"config", "state_dict", **extra}``."""
        payload = {"config": self.config.to_dict(), "state_dict": self.state_dict(), **extra}
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)

    def _load_weights(self, state_dict: dict, path: str | Path) -> None:
        """``load_state_dict(strict=True)`` with a ``ValueError`` naming the file and the first
        missing, unexpected or misshapen key."""
        try:
            self.load_state_dict(state_dict, strict=True)
        except RuntimeError:
            theirs, ours = set(state_dict), set(self.state_dict())
            missing, unexpected = sorted(ours - theirs), sorted(theirs - ours)
            detail = (
                f"{len(missing)} missing (first {missing[0]!r})" if missing
                else f"{len(unexpected)} unexpected (first {unexpected[0]!r})" if unexpected
                else "shape of " + next(
                    (repr(k) for k, v in self.state_dict().items()
                     if tuple(state_dict[k].shape) != tuple(v.shape)), "a tensor"
                ) + " differs"
            )
            raise ValueError(f"{path}: weights do not match the network: {detail}") from None

    @classmethod
    def load(cls, path: str | Path, map_location: str | torch.device = "cpu") -> CVPMVSNet:
        """Load a checkpoint written by :meth:`save` (or a training checkpoint).

        Raises:
            FileNotFoundError: missing file.
            ValueError: unreadable or incompatible checkpoint (the message names the file).
        """
        payload = read_checkpoint(path, map_location)
        if not isinstance(payload, dict) or "state_dict" not in payload:
            raise ValueError(f"{path}: not a cvptools checkpoint (no 'state_dict')")
        config, state = payload.get("config", {}), payload["state_dict"]
        if not isinstance(config, dict) or not isinstance(state, dict):
            raise ValueError(f"{path}: not a cvptools checkpoint ('config' and 'state_dict' "
                             f"must be dicts, got {type(config).__name__}, "
                             f"{type(state).__name__})")
        if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
            raise ValueError(f"{path}: 'state_dict' must map names to tensors")
        try:
            config = CVPConfig.from_dict(config)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: invalid config: {exc}") from None
        net = cls(config)
        net._load_weights(payload["state_dict"], path)
        return net

    @classmethod
    def from_released_checkpoint(
        cls, path: str | Path, map_location: str | torch.device = "cpu", **config_overrides
    ) -> CVPMVSNet:
        """A checkpoint of the released implementation, in eval mode.

        The config defaults to the released inference settings
        (:func:`~cvptools.models.config.legacy_config`: 48 coarse planes, 8 residual
        hypotheses, every :class:`~cvptools.models.LegacyOptions` switch on, levels
        ``"auto"``); ``config_overrides`` replace :class:`CVPConfig` fields, e.g.
        ``levels=5``, ``legacy=False`` (paper numerics),
        ``legacy=LegacyOptions.all(fixed_interval=6.8085)``. The key table is
        :data:`cvptools.models.checkpoint.RELEASED_KEY_MAP`.

        Raises:
            FileNotFoundError: no such file.
            ValueError: unreadable, not the released layout, or an unknown, missing or
                misshapen key (the message names the file and the released key).
        """
        state, _ = read_released_checkpoint(path, map_location)
        net = cls(legacy_config(**config_overrides))
        try:
            mapped = rename_released_state(state, net.state_dict())
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        net.load_state_dict(mapped, strict=True)
        return net.eval()

    def with_config(self, **overrides) -> CVPMVSNet:
        """A new network of the same class with :class:`CVPConfig` fields replaced and the
        same weights (copied), in the same train / eval mode and with the same
        :attr:`train_level_stats`; ``self`` is left unchanged.

        Raises:
            ValueError: an unknown field or an invalid value (see :class:`CVPConfig`).
        """
        names = {f.name for f in dataclasses.fields(CVPConfig)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown CVPConfig fields: {unknown}")
        net = type(self)(dataclasses.replace(self.config, **overrides))
        net.load_state_dict(self.state_dict(), strict=True)
        net.train_level_stats = self.train_level_stats
        return net.train(self.training)

    @classmethod
    def pretrained(cls, **overrides) -> CVPMVSNet:
        """The weights bundled in ``cvptools/weights/`` (trained on synthetic scenes).

        Keyword arguments override fields of the stored config (e.g. ``coarse_planes=96``,
        ``levels="auto"``, ``precision="bf16"``). Returns the network in eval mode.
        """
        net = cls.load(BUNDLED_WEIGHTS)
        return (net.with_config(**overrides) if overrides else net).eval()
