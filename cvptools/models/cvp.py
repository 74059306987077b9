"""The complete CVP-MVSNet network (paper-faithful by default)."""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn

from cvptools._validation import (
    check_batch,
    check_positive,
    check_same_device,
    check_shape,
    check_tensor,
)
from cvptools.geometry.camera import Camera
from cvptools.geometry.epipolar import SearchRange
from cvptools.geometry.sampling import plan_pyramid
from cvptools.layers.candidates import select_depth_candidates
from cvptools.layers.cost_volume import variance_cost_volume
from cvptools.layers.hypotheses import ResidualHypotheses, plane_hypotheses, upsample_depth
from cvptools.layers.pyramid import DEFAULT_FEATURE_CHANNELS, FeatureNet, image_pyramid
from cvptools.layers.regression import soft_argmax_depth
from cvptools.layers.regularization import CostRegularization3D, per_sample_batch_stats

if TYPE_CHECKING:
    from cvptools.models.legacy import LegacyOptions

__all__ = [
    "CVPConfig", "CVPOutput", "CVPMVSNet", "PRECISIONS", "NORM_STATS", "BF16_FLOAT32_LEVELS",
    "BUNDLED_WEIGHTS", "UPSAMPLINGS",
]

#: Accepted values of :attr:`CVPConfig.precision`.
PRECISIONS = ("fp32", "bf16")
def _work_dtype(t: torch.Tensor) -> torch.dtype:
    """float64 for float64 inputs (exactness checks), float32 otherwise (incl. bf16)."""
    return torch.float64 if t.dtype == torch.float64 else torch.float32


#: Coarsest pyramid levels kept in float32 when ``precision="bf16"`` (see CVPConfig).
BF16_FLOAT32_LEVELS = 2
#: The weights :meth:`CVPMVSNet.pretrained` loads (trained on synthetic scenes).
BUNDLED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "cvp_synthetic.pt"
#: Accepted values of :attr:`CVPConfig.upsampling`.
UPSAMPLINGS = ("bicubic", "select")
#: Accepted values of :attr:`CVPConfig.norm_stats`.
NORM_STATS = ("running", "volume")


@dataclass
class CVPConfig:
    """Configuration of :class:`CVPMVSNet`.

    Attributes:
        levels: pyramid levels ``L + 1`` including the input, or ``"auto"`` to choose per
            input with :func:`cvptools.geometry.plan_pyramid` (coarsest near 80x64).
        coarse_planes: fronto-parallel planes ``M`` at the coarsest level (48 for training,
            96 for evaluation as in the paper); even.
        residual_hypotheses: per-pixel hypotheses at finer levels (8); even.
        pixel_radius: residual search radius along the epipolar line, source px (2).
        range_reduction: how source views combine into the search range (``"mean"``,
            ``"min"``, ``"max"``).
        feature_channels: output channels of the 9 feature convs (last = feature dim ``F``).
        confidence_window: hypotheses summed for the confidence (4).
        precision: ``"fp32"`` or ``"bf16"`` (autocast of the convolutions; warping, variance,
            soft-argmax and geometry stay in float32). In bf16 the coarsest
            :data:`BF16_FLOAT32_LEVELS` levels (at most ``levels - 1``) still run in float32:
            the coarse plane sweep decides which match a pixel refines, and bf16 rounding of
            its features flips ambiguous matches (at 640x480 / 4 levels the median depth
            change vs fp32 drops from 0.64 to 0.07 of the finest hypothesis spacing), for
            ~8% of the convolution work.
        norm_stats: statistics the regulariser's BatchNorm uses in eval mode: ``"running"``
            (the stored running averages, standard and as released) or ``"volume"`` (each
            cost volume's own statistics, per sample, running averages left untouched). The
            one regulariser serves plane-sweep and residual levels, whose cost volumes have
            different statistics, so a single running average fits neither well until
            training has converged; ``"volume"`` normalises every level as in training.
        upsampling: how a finer level gets its starting depth: ``"bicubic"`` (the paper) or
            ``"select"``: bicubic, then at coarse depth discontinuities the best-matching of
            the pixel's 25 coarse neighbours (:func:`~cvptools.layers.select_depth_candidates`,
            scored on the 2 best-matching source views), against the foreground fattening at
            object boundaries that no residual search can undo. ``"select"`` keeps a level's
            features of all views at once (memory grows with V by ``V F H W`` floats) and
            costs ~1 s per 640x480 view on 2 cores, propagation passes included; on 10
            held-out synthetic scenes at 640x480 it cuts the mean depth error of the bundled
            weights from 2.94 to 1.84 mm (see ``cvptools/weights/README.md``).
        propagation_passes: with ``"select"``, passes of the same selection run at each
            refined level on that level's own depth estimate (factor 1, radius 2), each moving
            a blurred boundary up to 2 px towards the better match (3). The level's output
            depth is the propagated one; its confidence is that of the soft-argmax. 0: none.
        legacy: ``None`` (paper numerics) or a :class:`~cvptools.models.legacy.LegacyOptions`
            reproducing the released implementation's numerics (``True`` = all switches,
            a dict as written by :meth:`to_dict` is accepted).
    """

    levels: int | str = "auto"
    coarse_planes: int = 96
    residual_hypotheses: int = 8
    pixel_radius: float = 2.0
    range_reduction: str = "mean"
    feature_channels: tuple[int, ...] = DEFAULT_FEATURE_CHANNELS
    confidence_window: int = 4
    precision: str = "fp32"
    norm_stats: str = "running"
    upsampling: str = "bicubic"
    propagation_passes: int = 3
    legacy: LegacyOptions | None = None

    def __post_init__(self) -> None:
        if self.legacy is not None:  # lazy: legacy.py builds on this module's layers
            from cvptools.models.legacy import LegacyOptions

            self.legacy = LegacyOptions.coerce(self.legacy)
        if self.levels != "auto" and (not isinstance(self.levels, int) or self.levels < 1):
            raise ValueError(f"levels must be 'auto' or an int >= 1, got {self.levels!r}")
        for name in ("coarse_planes", "residual_hypotheses"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 2 or v % 2:
                raise ValueError(f"{name} must be an even int >= 2, got {v!r}")
        if not self.pixel_radius > 0:
            raise ValueError(f"pixel_radius must be > 0, got {self.pixel_radius}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.upsampling not in UPSAMPLINGS:
            raise ValueError(f"upsampling must be one of {UPSAMPLINGS}, got {self.upsampling!r}")
        if type(self.propagation_passes) is not int or self.propagation_passes < 0:
            raise ValueError(
                f"propagation_passes must be an int >= 0, got {self.propagation_passes!r}"
            )
        if self.norm_stats not in NORM_STATS:
            raise ValueError(f"norm_stats must be one of {NORM_STATS}, got {self.norm_stats!r}")
        self.feature_channels = tuple(int(c) for c in self.feature_channels)

    def to_dict(self) -> dict:
        """Plain-dict form (JSON-serialisable)."""
        d = dataclasses.asdict(self)
        d["feature_channels"] = list(self.feature_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CVPConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown CVPConfig keys: {unknown}")
        return cls(**d)

    def resolve_levels(self, height: int, width: int) -> int:
        """The level count for an input of ``height x width``."""
        return plan_pyramid(height, width) if self.levels == "auto" else int(self.levels)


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
        config: a :class:`CVPConfig` (defaults: levels auto, 96 / 8 hypotheses).
        feature_net: optional replacement feature extractor ``(N, 3, H, W) -> (N, F, H, W)``.
        regularizer: optional replacement 3D CNN ``(B, F, M, H, W) -> (B, M, H, W)``.

    In inference (autograd off) each view's features are computed when the cost volume needs
    them and the layers take their faster tiled paths (see :class:`~cvptools.layers.FeatureNet`
    and :class:`~cvptools.layers.CostRegularization3D`): same results up to float rounding,
    with peak memory independent of the number of views.

    Input sizes: ``H`` and ``W`` must be divisible by ``2^levels`` (every level halves, and
    the 3D CNN's stride-2 stage needs an even coarsest size). Other sizes are refused with a
    message naming the nearest valid crop; the network never pads silently.

    Example:
        >>> net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=48)).eval()
        >>> out = net(images, intrinsics, extrinsics, depth_min, depth_max)
        >>> out.depth.shape   # (B, H, W)
    """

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
        self.residual = ResidualHypotheses(
            cfg.residual_hypotheses, cfg.pixel_radius, cfg.range_reduction
        )

    # ------------------------------------------------------------------ helpers
    def _autocast(self, device: torch.device, low_precision: bool = True):
        if low_precision and self.config.precision == "bf16":
            return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _features(self, images: torch.Tensor, low_precision: bool = True) -> torch.Tensor:
        """``(B, V, 3, h, w)`` -> float32 (float64 for float64 images) ``(B, V, F, h, w)``."""
        B, V = images.shape[:2]
        with self._autocast(images.device, low_precision):
            if isinstance(self.feature_net, FeatureNet) and not torch.is_grad_enabled():
                # The warping samples channels_last features: no transposing copy back and forth.
                f = self.feature_net(images.flatten(0, 1), memory_format=torch.channels_last)
            else:
                f = self.feature_net(images.flatten(0, 1))
        return f.to(_work_dtype(images)).view(B, V, *f.shape[1:])

    def _regularize(self, cost: torch.Tensor, low_precision: bool = True) -> torch.Tensor:
        if self.config.norm_stats == "volume" and not self.training:
            return self._regularize_volume_stats(cost, low_precision)
        with self._autocast(cost.device, low_precision):
            logits = self.regularizer(cost)
        return logits.to(_work_dtype(cost))

    def _regularize_volume_stats(
        self, cost: torch.Tensor, low_precision: bool = True
    ) -> torch.Tensor:
        """Eval-mode regularisation with each sample's own BatchNorm statistics."""
        with self._autocast(cost.device, low_precision):
            if isinstance(self.regularizer, CostRegularization3D):  # its fast inference path
                logits = self.regularizer.forward_volume_stats(cost)
            else:
                logits = per_sample_batch_stats(self.regularizer, cost)
        return logits.to(_work_dtype(cost))

    @staticmethod
    def validate_inputs(
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> None:
        """The shape, range and device checks of :meth:`forward` (``ValueError`` on failure)."""
        check_shape(images, "images", ("B", "V", 3, "H", "W"))
        B, V = images.shape[:2]
        if V < 2:
            raise ValueError(f"images must hold a reference and >= 1 source view, got V={V}")
        check_shape(intrinsics, "intrinsics", (B, V, 3, 3))
        check_shape(extrinsics, "extrinsics", (B, V, 4, 4))
        for name, t in (("depth_min", depth_min), ("depth_max", depth_max)):
            check_tensor(t, name)
            check_shape(t, name, ("B",))
            check_batch(B, t.shape[0], name)
            check_positive(t, name)
        if not bool((depth_max > depth_min).all()):
            raise ValueError("depth_max must be greater than depth_min (are they swapped?)")
        check_same_device(
            ("images", images), ("intrinsics", intrinsics), ("extrinsics", extrinsics),
            ("depth_min", depth_min), ("depth_max", depth_max),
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
            :class:`CVPOutput`.
        """
        if self.config.legacy is not None:
            from cvptools.models.legacy import legacy_forward

            return legacy_forward(self, images, intrinsics, extrinsics, depth_min, depth_max)
        self.validate_inputs(images, intrinsics, extrinsics, depth_min, depth_max)
        B, V, _, H, W = images.shape
        levels = self.check_size(H, W)
        cfg = self.config
        geo_dtype = torch.float32 if intrinsics.dtype != torch.float64 else torch.float64
        cams = Camera(intrinsics.to(geo_dtype), extrinsics.to(geo_dtype), H, W)
        pyramid = image_pyramid(images.to(_work_dtype(images)), levels)
        out = CVPOutput(depth=None, confidence=None)  # type: ignore[arg-type]
        per_level: dict[int, tuple] = {}
        depth = None
        fp32_levels = min(BF16_FLOAT32_LEVELS, levels - 1)  # only matters for bf16
        for level in range(levels - 1, -1, -1):
            lp = level < levels - fp32_levels
            cams_l = cams.scale(0.5**level) if level else cams
            ref_l = cams_l.view(0)
            srcs_l = cams_l[:, 1:]
            # Inference computes each view's features when the cost volume needs them.
            feats = self._features(pyramid[level], lp) if torch.is_grad_enabled() else None
            if depth is None:
                hyp = plane_hypotheses(
                    depth_min.to(geo_dtype), depth_max.to(geo_dtype), cfg.coarse_planes
                )
                rng, up = None, None
            else:
                up = upsample_depth(depth)
                hyp, rng = self.residual(up, ref_l, srcs_l)
                if cfg.upsampling == "select":
                    if feats is None:  # all views at once: scored here, warped below
                        feats = self._features(pyramid[level], lp)
                    chosen = select_depth_candidates(
                        up, depth, feats[:, 0], feats[:, 1:], ref_l, srcs_l, rng.span
                    )
                    if chosen is not up:
                        up = chosen
                        hyp, rng = self.residual(up, ref_l, srcs_l)
            passes = cfg.propagation_passes if rng is not None and cfg.upsampling == "select" else 0
            if passes:
                ref_f, src_f = feats[:, 0], feats[:, 1:]  # kept for the passes below
            if feats is not None:
                cost = variance_cost_volume(feats[:, 0], feats[:, 1:], ref_l, srcs_l, hyp)
            else:  # one view at a time: peak memory does not grow with V
                x = pyramid[level]
                cost = variance_cost_volume(
                    self._features(x[:, :1], lp)[:, 0],
                    (self._features(x[:, i:i + 1], lp)[:, 0] for i in range(1, V)),
                    ref_l, srcs_l, hyp,
                )
                del x
            del feats
            logits = self._regularize(cost, lp)
            del cost
            depth, conf, _ = soft_argmax_depth(logits, hyp, cfg.confidence_window)
            if passes:
                for _ in range(passes):
                    depth = select_depth_candidates(
                        depth, depth, ref_f, src_f, ref_l, srcs_l, rng.span
                    )
                del ref_f, src_f
            per_level[level] = (depth, conf, hyp, rng, up, logits)
        for level in range(levels):
            d, c, h, r, u, lg = per_level[level]
            out.depths.append(d)
            out.confidences.append(c)
            out.hypotheses.append(h)
            out.search_ranges.append(r)
            out.upsampled.append(u)
            out.logits.append(lg)
        out.depth, out.confidence = out.depths[0], out.confidences[0]
        return out

    # ------------------------------------------------------------------ weights
    def save(self, path: str | Path, **extra) -> None:
        """Save config and weights atomically as ``{"config", "state_dict", **extra}``."""
        from cvptools._atomic import atomic_path

        payload = {"config": self.config.to_dict(), "state_dict": self.state_dict(), **extra}
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)

    @classmethod
    def load(cls, path: str | Path, map_location: str | torch.device = "cpu") -> CVPMVSNet:
        """Load a checkpoint written by :meth:`save` (or a training checkpoint).

        Raises:
            FileNotFoundError: missing file.
            ValueError: unreadable or incompatible checkpoint (the message names the file).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint not found: {path}")
        try:
            payload = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as exc:  # torch raises many types for corrupt files
            kind = exc.__class__.__name__
            raise ValueError(f"{path}: not a readable checkpoint ({kind})") from None
        if not isinstance(payload, dict) or "state_dict" not in payload:
            raise ValueError(f"{path}: not a cvptools checkpoint (no 'state_dict')")
        config = CVPConfig.from_dict(payload.get("config", {}))
        net = cls(config)
        try:
            net.load_state_dict(payload["state_dict"], strict=True)
        except RuntimeError:
            theirs, ours = set(payload["state_dict"]), set(net.state_dict())
            missing, unexpected = sorted(ours - theirs), sorted(theirs - ours)
            detail = (
                f"{len(missing)} missing (first {missing[0]!r})" if missing
                else f"{len(unexpected)} unexpected (first {unexpected[0]!r})" if unexpected
                else "shape of " + next(
                    (repr(k) for k, v in net.state_dict().items()
                     if tuple(payload["state_dict"][k].shape) != tuple(v.shape)), "a tensor"
                ) + " differs"
            )
            raise ValueError(f"{path}: weights do not match the network: {detail}") from None
        return net

    @classmethod
    def from_released_checkpoint(cls, path: str | Path, **config_overrides) -> CVPMVSNet:
        """A checkpoint of the released implementation, in legacy mode and eval mode.

        See :func:`cvptools.models.released.from_released_checkpoint` (the key table, the
        errors); ``config_overrides`` are :class:`CVPConfig` fields (``legacy=False`` for
        paper numerics).
        """
        from cvptools.models.released import from_released_checkpoint

        return from_released_checkpoint(path, **config_overrides)

    @classmethod
    def pretrained(cls, **overrides) -> CVPMVSNet:
        """The weights bundled in ``cvptools/weights/`` (trained on synthetic scenes).

        Keyword arguments override fields of the stored config (e.g. ``coarse_planes=96``,
        ``levels="auto"``, ``precision="bf16"``). Returns the network in eval mode.
        """
        net = cls.load(BUNDLED_WEIGHTS)
        if overrides:
            cfg = dataclasses.replace(net.config, **overrides)
            tuned = cls(cfg)
            tuned.load_state_dict(net.state_dict())
            net = tuned
        return net.eval()
