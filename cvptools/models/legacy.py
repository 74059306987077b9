"""Checkpoint-compatibility ("legacy") numerics of the released CVP-MVSNet implementation.

The implementation released with the paper differs from the paper (and from this package's
conventions, docs/design.md section 3) in a handful of numerical details, measured by running it
(docs/design.md section 4). Weights trained with it expect those details, so running them with the
paper-faithful :class:`~cvptools.models.CVPMVSNet` loses accuracy. :class:`LegacyOptions`
switches each detail on independently. :class:`~cvptools.models.CVPMVSNet` has one forward;
it consults its config's ``legacy`` options (a :class:`LegacyOptions`, all off for the paper)
at the four places where the numerics differ: the level intrinsics (:func:`level_cameras`),
the hypotheses (:func:`coarse_planes`, :func:`scalar_residual_hypotheses`), the variance
(:meth:`LegacyOptions.variance_options`) and the confidence
(:func:`truncated_window_confidence`). With all switches on (:meth:`LegacyOptions.all`) it
reproduces the released outputs (tested against the released implementation's outputs); with
every switch off it is the paper's network.

The network modules (:class:`~cvptools.layers.FeatureNet`,
:class:`~cvptools.layers.CostRegularization3D`) and their weights are the same in both modes;
only the geometry, cost and hypothesis arithmetic around them differs.

Example:
    >>> net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=48, legacy=True)).eval()
    >>> out = net(images, intrinsics, extrinsics, depth_min, depth_max)   # released numerics
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cvptools._validation import check_shape
from cvptools.geometry.camera import Camera
from cvptools.geometry.epipolar import SearchRange, depth_at_source_pixel, epipolar_geometry
from cvptools.layers.cost_volume import VarianceOptions
from cvptools.layers.hypotheses import plane_hypotheses

__all__ = [
    "LegacyOptions",
    "PAPER",
    "level_cameras",
    "coarse_planes",
    "scalar_depth_interval",
    "scalar_residual_hypotheses",
    "truncated_window_confidence",
    "TRAINING_INTERVAL",
]

#: The fixed residual hypothesis spacing Δ (scene unit, DTU mm) the released training used.
TRAINING_INTERVAL = 6.8085


@dataclass(frozen=True)
class LegacyOptions:
    """Which numerics of the released implementation to reproduce (all off = the paper's).

    Every switch is independent; :meth:`all` turns on everything the released code does.

    Attributes:
        variance: cost ``(f_0^2 + sum_i f_i^2) / n - ((f_0^2 + sum_i f_i) / n)^2``: the
            released code squares the reference volume in place before summing, so the
            squared reference feature also enters the mean term (docs/design.md 4.1). Not clamped
            at 0 (it can be negative). Off: the true variance ``E[f^2] - E[f]^2``.
        count_all_views: every source view counts at every pixel and hypothesis, ``n = V``,
            with whatever the zero-padded bilinear sample gives outside the source image (the
            released code has no validity mask). Off: a view counts only where its sample
            lies inside the image and in front of the camera (``n = 1 + sum_i w_i``).
        sampling: source coordinates are normalised with ``(W - 1) / 2`` but sampled with
            ``align_corners=False``, so pixel ``x`` is read at ``x W / (W - 1) - 0.5`` (same
            for ``y``; docs/design.md 4.2): a drift of up to half a pixel across the image.
            Off: ``align_corners=True`` (pixel ``x`` is read at ``x``).
        intrinsics_scaling: level ``l`` uses ``K[:2] / 2^l`` (no half-pixel term,
            docs/design.md 4.3). Off: :func:`~cvptools.geometry.scale_intrinsics`
            (``c' = s (c + 0.5) - 0.5``).
        plane_set: coarse planes ``d_min + k (d_max - d_min) / (M - 1)``, ``k = 0 .. M-1``
            (both ends included), computed in float64 from batch element 0's range and used
            for the whole batch (docs/design.md 4.4). Off: ``d_min + m (d_max - d_min) / M`` per
            batch element (``d_max`` excluded).
        scalar_interval: one residual spacing ``Δ`` per image and level: the mean over all
            pixels of ``|d' - d|``, where ``d'`` is the depth whose projection in *source view
            1* lies one hypothesis step further along the epipolar line (towards larger depth)
            than that of the upsampled depth ``d``; computed in float64, hypotheses
            ``D_up + k Δ`` formed in float64 and rounded to float32 (docs/design.md 4.5). Off: the
            paper's per-pixel spacing ``s_p / M`` from the ``±r`` px search range reduced
            over all source views.
        fixed_interval: a fixed ``Δ`` (scene unit) for every image and level instead of a
            measured one, as in the released training (:data:`TRAINING_INTERVAL` = 6.8085
            DTU mm). Implies scalar hypotheses ``D_up + k Δ``. ``None``: not fixed.
        unit_pixel_step: neighbouring residual hypotheses are one source pixel apart, so
            the ``M = 8`` hypotheses ``k = -4 .. 3`` cover -4 .. +3 px. Off: the paper's
            ``2 r / M`` px (0.5 px for ``r = 2``, ``M = 8``: -2 .. +1.5 px). Both modes use
            the same asymmetric index set ``-M/2 .. M/2 - 1``; only the step differs.
        unclamped_upsampling: the coarser depth is upsampled bicubically (x2,
            ``align_corners=False``) without clamping the overshoot. Off: clamped to the
            coarser map's per-image ``[min, max]`` (:func:`~cvptools.layers.upsample_depth`).
        confidence_window: the 4-hypothesis confidence window ``floor(k) - 1 .. floor(k) + 2``
            around the expected index ``k`` is truncated at the ends of the volume (missing
            hypotheses count 0, as a zero-padded window sum does). Off: the window is shifted
            to stay inside. Both use the finest level's probabilities and agree inside the
            volume (the released fixtures, whose expected index lies in 3.45 .. 3.51, match
            ``floor(k) - 1 .. floor(k) + 2`` exactly and rule out rounding ``k``); the
            truncation at the ends follows the zero-padded window sum of the MVSNet family
            and is not covered by the fixtures.
    """

    variance: bool = False
    count_all_views: bool = False
    sampling: bool = False
    intrinsics_scaling: bool = False
    plane_set: bool = False
    scalar_interval: bool = False
    fixed_interval: float | None = None
    unit_pixel_step: bool = False
    unclamped_upsampling: bool = False
    confidence_window: bool = False

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "fixed_interval":
                if v is not None and not (isinstance(v, (int, float)) and float(v) > 0):
                    raise ValueError(f"fixed_interval must be None or a number > 0, got {v!r}")
            elif not isinstance(v, bool):
                raise ValueError(f"LegacyOptions.{f.name} must be a bool, got {v!r}")
        if self.fixed_interval is not None:
            object.__setattr__(self, "fixed_interval", float(self.fixed_interval))

    @classmethod
    def all(cls, **overrides) -> LegacyOptions:
        """Every switch on: the released implementation's inference numerics.

        Keyword arguments override single fields, e.g. ``fixed_interval=6.8085`` for the
        released training's fixed spacing.
        """
        on = {f.name: True for f in dataclasses.fields(cls) if f.name != "fixed_interval"}
        on.update(overrides)
        return cls(**on)

    @classmethod
    def switches(cls) -> tuple[str, ...]:
        """Names of the boolean switches (``fixed_interval`` excluded)."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.name != "fixed_interval")

    @classmethod
    def coerce(cls, value: LegacyOptions | Mapping | bool | None) -> LegacyOptions | None:
        """Normalise what :class:`~cvptools.models.CVPConfig` accepts for ``legacy``.

        ``True`` -> :meth:`all`, ``False`` / ``None`` -> ``None`` (paper mode), a mapping (as
        written by ``CVPConfig.to_dict``) -> ``LegacyOptions(**mapping)``.

        Raises:
            ValueError: unknown keys or a value of another type.
        """
        if value is None or value is False:
            return None
        if value is True:
            return cls.all()
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(value) - names)
            if unknown:
                raise ValueError(f"unknown LegacyOptions keys: {unknown}")
            return cls(**dict(value))
        raise ValueError(
            f"legacy must be None, a bool, a LegacyOptions or a dict, got {type(value).__name__}"
        )

    @property
    def uses_scalar_interval(self) -> bool:
        """Whether residual hypotheses use one spacing per image (measured or fixed)."""
        return self.scalar_interval or self.fixed_interval is not None

    def variance_options(self) -> VarianceOptions:
        """The cost-volume variant of these switches (``variance``, ``count_all_views``,
        ``sampling``); hypotheses <= 0 are accepted when the spacing is scalar (the released
        code carries on where ``D_up - M/2 Δ`` reaches 0)."""
        return VarianceOptions(
            squared_reference_mean=self.variance,
            count_all_views=self.count_all_views,
            released_sampling=self.sampling,
            require_positive=not self.uses_scalar_interval,
        )

    def residual_radius(self, pixel_radius: float, num: int) -> float:
        """Residual search radius (source px) for ``num`` hypotheses: ``num / 2`` with
        ``unit_pixel_step`` (one pixel per step), else ``pixel_radius``."""
        return num / 2 if self.unit_pixel_step else float(pixel_radius)


#: All switches off: the paper's numerics.
PAPER = LegacyOptions()


# ---------------------------------------------------------------------------------- geometry
def level_cameras(cams: Camera, level: int, legacy_scaling: bool) -> Camera:
    """Cameras of pyramid level ``level`` (image halved ``level`` times).

    Args:
        cams: full-resolution cameras, any batch shape, image size ``(H, W)``.
        level: ``l >= 0``.
        legacy_scaling: ``True``: ``K[:2] / 2^l`` (released); ``False``: the half-pixel rule
            of :meth:`Camera.scale`.

    Returns:
        Cameras of image size ``(H / 2^l, W / 2^l)``.
    """
    if level == 0:
        return cams
    if not legacy_scaling:
        return cams.scale(0.5**level)
    K = cams.intrinsics.clone()
    K[..., :2, :] = K[..., :2, :] / 2**level
    return Camera(K, cams.extrinsics, cams.height >> level, cams.width >> level)


def coarse_planes(
    depth_min: torch.Tensor, depth_max: torch.Tensor, num: int, legacy: bool
) -> torch.Tensor:
    """Coarse fronto-parallel planes ``(B, M)`` in the dtype of ``depth_min``.

    Args:
        depth_min: ``(B,)`` near depth.
        depth_max: ``(B,)`` far depth.
        num: ``M``.
        legacy: ``True``: ``d_min + k (d_max - d_min) / (M - 1)`` from element 0's range for
            every element, in float64 then rounded; ``False``: :func:`plane_hypotheses`.
    """
    if not legacy:
        return plane_hypotheses(depth_min, depth_max, num)
    lo, hi = depth_min[:1].double(), depth_max[:1].double()
    k = torch.arange(num, dtype=torch.float64, device=depth_min.device)
    planes = lo[:, None] + k[None] * ((hi - lo) / (num - 1))[:, None]
    return planes.to(depth_min.dtype).expand(depth_min.shape[0], -1)


# ------------------------------------------------------------------------------- hypotheses
def scalar_depth_interval(
    depth: torch.Tensor, ref: Camera, src: Camera, pixel_step: float = 1.0
) -> torch.Tensor:
    """The released residual spacing ``Δ``: one value per image, from one source view.

    The mean over pixels of ``|d' - d|``, ``d'`` the depth on each pixel's ray whose
    projection in ``src`` lies ``pixel_step`` px further along the epipolar line (towards
    larger depth) than the projection at ``d``; computed in float64. Pixels where that depth
    is undefined (epipole, behind a camera) are left out of the mean; an image without any
    defined pixel gets ``Δ = 0`` (its hypotheses collapse onto the upsampled depth).

    Args:
        depth: ``(B, H, W)`` upsampled depth at this level.
        ref: reference cameras ``(B,)`` of this level.
        src: the source view the released code uses (view 1), cameras ``(B,)``.
        pixel_step: source pixels per hypothesis step (1 in the released code).

    Returns:
        ``(B,)`` float64 spacing in the scene unit.
    """
    d = depth.detach().double()
    geo = epipolar_geometry(d, ref.to(torch.float64), src.to(torch.float64))
    moved, ok = depth_at_source_pixel(geo, float(pixel_step))
    change = torch.where(ok, (moved - d).abs(), torch.zeros_like(d))
    return change.flatten(1).sum(1) / ok.flatten(1).sum(1).clamp_min(1)


def scalar_residual_hypotheses(
    depth: torch.Tensor, interval: torch.Tensor, num: int
) -> tuple[torch.Tensor, SearchRange]:
    """Hypotheses ``D_up + k Δ``, ``k = -M/2 .. M/2 - 1``, formed in float64 and rounded.

    Args:
        depth: ``(B, H, W)`` upsampled depth ``D_up``.
        interval: ``(B,)`` spacing ``Δ`` (scene unit).
        num: ``M`` (even).

    Returns:
        ``(B, M, H, W)`` hypotheses in ``depth``'s dtype and the equivalent
        :class:`SearchRange` (``D_up ± M/2 Δ``, so ``span / M = Δ``).
    """
    k = torch.arange(-num // 2, num // 2, dtype=torch.float64, device=depth.device)
    delta = interval.to(torch.float64)[:, None, None]
    d = depth.double()
    hyp = (d.unsqueeze(1) + k[None, :, None, None] * delta.unsqueeze(1)).to(depth.dtype)
    half = (num // 2) * delta
    with torch.no_grad():
        rng = SearchRange(
            (d - half).to(depth.dtype).detach(),
            (d + half).to(depth.dtype).detach(),
            torch.ones_like(depth, dtype=torch.bool),
        )
    return hyp, rng


def truncated_window_confidence(probability: torch.Tensor, window: int = 4) -> torch.Tensor:
    """Window confidence with the window truncated (not shifted) at the volume's ends.

    Sums ``P_j`` for ``j = floor(k) - (window/2 - 1) .. floor(k) + window/2``, ``k`` the
    expected index, counting indices outside ``0 .. M-1`` as 0 (a zero-padded window sum).

    Args:
        probability: ``(B, M, H, W)``.
        window: hypotheses in the window.

    Returns:
        ``(B, H, W)``.
    """
    check_shape(probability, "probability", ("B", "M", "H", "W"))
    M = probability.shape[1]
    idx = torch.arange(M, device=probability.device, dtype=probability.dtype)
    k = (probability * idx[None, :, None, None]).sum(1)
    start = torch.floor(k).long() - (window // 2 - 1)
    before, after = window // 2 - 1, window - window // 2
    padded = F.pad(probability.unsqueeze(1), (0, 0, 0, 0, before, after)).squeeze(1)
    sums = F.avg_pool3d(padded.unsqueeze(1), (window, 1, 1), stride=1).squeeze(1) * window
    # In the padded volume, window start j sits at index j + before.
    return sums.gather(1, (start + before).clamp(0, sums.shape[1] - 1).unsqueeze(1)).squeeze(1)
