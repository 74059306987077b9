"""Configuration of :class:`~cvptools.models.CVPMVSNet`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cvptools.engine import ENGINES
from cvptools.engine.precision import PRECISION_NAMES
from cvptools.geometry.sampling import plan_pyramid
from cvptools.layers.pyramid import DEFAULT_FEATURE_CHANNELS
from cvptools.models.legacy import LegacyOptions

__all__ = [
    "CVPConfig", "PRECISIONS", "NORM_STATS", "BF16_FLOAT32_LEVELS", "UPSAMPLINGS",
    "legacy_config",
]

#: Accepted values of :attr:`CVPConfig.precision`.
PRECISIONS = PRECISION_NAMES

#: Coarsest pyramid levels kept in float32 when ``precision="bf16"`` (see CVPConfig).
BF16_FLOAT32_LEVELS = 2
#: Accepted values of :attr:`CVPConfig.upsampling`.
UPSAMPLINGS = ("bicubic", "select")
#: Accepted values of :attr:`CVPConfig.norm_stats`.
NORM_STATS = ("running", "volume", "level")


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
        precision: ``"auto"`` (bf16 where the device computes it natively: a CPU with AMX
            or AVX512-BF16, a CUDA device with bfloat16; fp32 elsewhere, see
            :func:`cvptools.engine.precision.resolve_precision`), ``"fp32"`` or ``"bf16"``
            (autocast of the convolutions; warping, variance, soft-argmax and geometry stay
            in float32; warns where bfloat16 is emulated). In bf16 the coarsest
            :data:`BF16_FLOAT32_LEVELS` levels (at most ``levels - 1``) still run in float32:
            the coarse plane sweep decides which match a pixel refines, and bf16 rounding of
            its features flips ambiguous matches; they are ~8% of the convolution work.
        norm_stats: statistics the regulariser's BatchNorm uses in eval mode: ``"running"``
            (the stored running averages, standard and as released) or ``"volume"`` (each
            cost volume's own statistics, per sample, running averages left untouched). The
            one regulariser serves plane-sweep and residual levels, whose cost volumes have
            different statistics, so a single running average fits neither well until
            training has converged; ``"volume"`` normalises every level as in training.
            ``"level"``: fixed statistics calibrated per pyramid level on training scenes
            (:func:`~cvptools.models.calibrate_level_stats`, stored with the weights in
            ``CVPMVSNet.level_stats``): as accurate as ``"volume"`` where the calibration
            fits, and the fast engine folds them into its convolutions and streams the
            volume.
        upsampling: how a finer level gets its starting depth: ``"bicubic"`` (the paper) or
            ``"select"``: bicubic, then at coarse depth discontinuities the best-matching of
            the pixel's 25 coarse neighbours (:func:`~cvptools.layers.select_depth_candidates`,
            scored on the 2 best-matching of the first ``selection_views`` source views),
            against the foreground fattening at object boundaries that no residual search can
            undo. ``"select"`` keeps a level's features of the reference and those sources
            while the level runs (``(1 + selection_views) F H W`` floats; the other sources'
            features are made for the cost volume only); its measured effect and cost are in
            ``cvptools/weights/README.md``.
        propagation_passes: with ``"select"``, passes of the same selection run at each
            refined level on that level's own depth estimate (factor 1, radius 2), each moving
            a blurred boundary up to 2 px towards the better match (1, the bundled weights'
            choice on the validation split). The level's output depth is the propagated one;
            its confidence is that of the soft-argmax. 0: none.
        selection_views: with ``"select"``, how many source views (the first, i.e. the
            best-ranked of the view selection) score the candidates (4, >= 1). With up to
            that many sources every source is used; beyond it the selection's memory stays
            flat in the number of views.
        legacy: ``None`` (paper numerics) or a :class:`~cvptools.models.legacy.LegacyOptions`
            reproducing the released implementation's numerics (``True`` = all switches,
            a dict as written by :meth:`to_dict` is accepted).
        engine: how the convolution stacks run (:func:`cvptools.engine.resolve_engine`):
            ``"auto"`` (the fast inference paths on CPU where their oneDNN ops work, the
            modules' own forwards elsewhere), ``"plain"`` (always the modules' own forwards)
            or ``"fast"`` (the fast CPU paths, an error elsewhere). Training and anything
            with autograd on always runs the plain modules; results agree to float rounding.
    """

    levels: int | str = "auto"
    coarse_planes: int = 96
    residual_hypotheses: int = 8
    pixel_radius: float = 2.0
    range_reduction: str = "mean"
    feature_channels: tuple[int, ...] = DEFAULT_FEATURE_CHANNELS
    confidence_window: int = 4
    precision: str = "auto"
    norm_stats: str = "running"
    upsampling: str = "bicubic"
    propagation_passes: int = 1
    selection_views: int = 4
    legacy: LegacyOptions | None = None
    engine: str = "auto"

    def __post_init__(self) -> None:
        self.legacy = LegacyOptions.coerce(self.legacy)
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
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
        if type(self.selection_views) is not int or self.selection_views < 1:
            raise ValueError(
                f"selection_views must be an int >= 1, got {self.selection_views!r}"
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


def legacy_config(**overrides) -> CVPConfig:
    """A :class:`CVPConfig` for released weights: 48 coarse planes, 8 residual hypotheses,
    every legacy switch on; keyword arguments override fields."""
    base = {"coarse_planes": 48, "residual_hypotheses": 8, "legacy": LegacyOptions.all()}
    base.update(overrides)
    return CVPConfig(**base)
