"""Checkpoint-compatibility ("legacy") numerics of the released CVP-MVSNet implementation.

The implementation released with the paper differs from the paper (and from this package's
conventions, DESIGN.md section 3) in a handful of numerical details, measured by running it
(DESIGN.md section 4). Weights trained with it expect those details, so running them with the
paper-faithful :class:`~cvptools.models.CVPMVSNet` loses accuracy. :class:`LegacyOptions`
switches each detail on independently; with all switches on (:meth:`LegacyOptions.all`),
:func:`legacy_forward` reproduces the released outputs (checked against
``fixtures/official_cvp`` on CPU: depths within 6e-4 scene units, regulariser logits within
6e-7 relative, confidence within 2e-7, coarse and residual hypotheses bit-exact from the same
upsampled depth). With every switch off it computes what the default network computes.

The network modules (:class:`~cvptools.layers.FeatureNet`,
:class:`~cvptools.layers.CostRegularization3D`) and their weights are the same in both modes;
only the geometry, cost and hypothesis arithmetic around them differs.

Example:
    >>> net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=48, legacy=True)).eval()
    >>> out = net(images, intrinsics, extrinsics, depth_min, depth_max)   # released numerics
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import (
    convert_points_to_homogeneous,
    normalize_pixel_coordinates,
)

from cvptools._validation import check_batch, check_shape
from cvptools.geometry.camera import DEPTH_EPS, Camera
from cvptools.geometry.epipolar import SearchRange, depth_at_source_pixel, epipolar_geometry
from cvptools.geometry.warping import relative_projection
from cvptools.layers.hypotheses import ResidualHypotheses, plane_hypotheses, upsample_depth
from cvptools.layers.pyramid import image_pyramid
from cvptools.layers.regression import soft_argmax_depth

if TYPE_CHECKING:
    from cvptools.models.cvp import CVPConfig, CVPMVSNet, CVPOutput

__all__ = [
    "LegacyOptions",
    "legacy_config",
    "legacy_forward",
    "level_cameras",
    "coarse_planes",
    "legacy_warp",
    "legacy_cost_volume",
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
            squared reference feature also enters the mean term (DESIGN.md 4.1). Not clamped
            at 0 (it can be negative). Off: the true variance ``E[f^2] - E[f]^2``.
        count_all_views: every source view counts at every pixel and hypothesis, ``n = V``,
            with whatever the zero-padded bilinear sample gives outside the source image (the
            released code has no validity mask). Off: a view counts only where its sample
            lies inside the image and in front of the camera (``n = 1 + sum_i w_i``).
        sampling: source coordinates are normalised with ``(W - 1) / 2`` but sampled with
            ``align_corners=False``, so pixel ``x`` is read at ``x W / (W - 1) - 0.5`` (same
            for ``y``; DESIGN.md 4.2): a drift of up to half a pixel across the image.
            Off: ``align_corners=True`` (pixel ``x`` is read at ``x``).
        intrinsics_scaling: level ``l`` uses ``K[:2] / 2^l`` (no half-pixel term,
            DESIGN.md 4.3). Off: :func:`~cvptools.geometry.scale_intrinsics`
            (``c' = s (c + 0.5) - 0.5``).
        plane_set: coarse planes ``d_min + k (d_max - d_min) / (M - 1)``, ``k = 0 .. M-1``
            (both ends included), computed in float64 from batch element 0's range and used
            for the whole batch (DESIGN.md 4.4). Off: ``d_min + m (d_max - d_min) / M`` per
            batch element (``d_max`` excluded).
        scalar_interval: one residual spacing ``Δ`` per image and level: the mean over all
            pixels of ``|d' - d|``, where ``d'`` is the depth whose projection in *source view
            1* lies one hypothesis step further along the epipolar line (towards larger depth)
            than that of the upsampled depth ``d``; computed in float64, hypotheses
            ``D_up + k Δ`` formed in float64 and rounded to float32 (DESIGN.md 4.5). Off: the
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


def legacy_config(**overrides) -> CVPConfig:
    """A :class:`~cvptools.models.CVPConfig` for released weights: 48 coarse planes, 8
    residual hypotheses, every legacy switch on; keyword arguments override fields."""
    from cvptools.models.cvp import CVPConfig

    base = {"coarse_planes": 48, "residual_hypotheses": 8, "legacy": LegacyOptions.all()}
    base.update(overrides)
    return CVPConfig(**base)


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


def _project(
    ref: Camera, src: Camera, depth_hypotheses: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~cvptools.geometry.project_reference_rays` without its positivity check.

    Scalar spacings can push ``D_up - M/2 Δ`` to or below 0 where the coarse depth is poor;
    the released code carries on there, so this does too: such points are behind the
    reference camera and sample nothing when they are also behind the source camera.
    """
    H, W = ref.image_size
    d = depth_hypotheses
    if d.dim() == 2:
        check_shape(d, "depth_hypotheses", ("B", "M"))
        d = d[:, :, None, None].expand(-1, -1, H, W)
    else:
        check_shape(d, "depth_hypotheses", ("B", "M", H, W))
    check_batch(ref.batch_shape[0], d.shape[0], "depth_hypotheses")
    A, b = relative_projection(ref, src)
    A, b = A.to(d.dtype), b.to(d.dtype)
    grid = convert_points_to_homogeneous(ref.pixel_grid().to(d.dtype))  # (H, W, 3)
    rays = torch.einsum("bij,hwj->bhwi", A, grid)
    x = d.unsqueeze(-1) * rays.unsqueeze(1) + b[:, None, None, None, :]  # (B, M, H, W, 3)
    z = x[..., 2]
    front = z > DEPTH_EPS
    pix = x[..., :2] / torch.where(front, z, torch.ones_like(z)).unsqueeze(-1)
    return torch.where(front.unsqueeze(-1), pix, torch.full_like(pix, -1e4)), front


def legacy_warp(
    src_features: torch.Tensor,
    ref: Camera,
    src: Camera,
    depth_hypotheses: torch.Tensor,
    legacy_sampling: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp source features to the reference grid at each hypothesis, either sampling rule.

    Args:
        src_features: ``(B, C, H_s, W_s)``.
        ref: reference cameras ``(B,)`` of image size ``(H, W)``.
        src: source cameras ``(B,)`` of image size ``(H_s, W_s)``.
        depth_hypotheses: ``(B, M)`` or ``(B, M, H, W)`` depths (scene unit; not checked
            for positivity, see :func:`_project`).
        legacy_sampling: ``True``: normalise by ``(W - 1) / 2``, sample with
            ``align_corners=False`` (pixel ``x`` read at ``x W / (W - 1) - 0.5``);
            ``False``: ``align_corners=True`` (as :func:`~cvptools.geometry.warp_to_reference`).

    Returns:
        ``volume`` ``(B, C, M, H, W)`` as ``grid_sample`` returns it (zero padded, *not*
        masked) and ``valid`` ``(B, M, H, W)``: the point is in front of the source camera
        and the position actually read lies inside ``[0, W_s - 1] x [0, H_s - 1]``.
    """
    check_shape(src_features, "src_features", ("B", "C", src.height, src.width))
    B = src_features.shape[0]
    H, W = ref.image_size
    Hs, Ws = src.image_size
    pix, front = _project(ref, src, depth_hypotheses)
    M = pix.shape[1]
    if legacy_sampling:
        read = pix * pix.new_tensor([Ws / max(Ws - 1, 1), Hs / max(Hs - 1, 1)]) - 0.5
    else:
        read = pix
    u, v = read[..., 0], read[..., 1]
    valid = front & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    norm = normalize_pixel_coordinates(pix, Hs, Ws).to(src_features.dtype)
    sampled = F.grid_sample(
        src_features,
        norm.reshape(B, M * H, W, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=not legacy_sampling,
    )
    return sampled.view(B, -1, M, H, W), valid


def legacy_cost_volume(
    ref_features: torch.Tensor,
    src_features: torch.Tensor,
    ref: Camera,
    srcs: Camera,
    depth_hypotheses: torch.Tensor,
    options: LegacyOptions,
) -> torch.Tensor:
    """Variance cost volume with the ``variance``, ``count_all_views`` and ``sampling`` switches.

    With all three off this equals :func:`~cvptools.layers.variance_cost_volume`. Source views
    are streamed (two running sums), as there.

    Args:
        ref_features: ``(B, C, H, W)``.
        src_features: ``(B, N, C, H_s, W_s)``.
        ref: reference cameras ``(B,)`` at this level.
        srcs: source cameras ``(B, N)`` at this level.
        depth_hypotheses: ``(B, M)`` or ``(B, M, H, W)``.
        options: the legacy switches.

    Returns:
        ``(B, C, M, H, W)``.
    """
    check_shape(ref_features, "ref_features", ("B", "C", ref.height, ref.width))
    check_shape(src_features, "src_features", ("B", "N", ref_features.shape[1], "H", "W"))
    B, N = src_features.shape[:2]
    check_batch(ref_features.shape[0], B, "src_features")
    M = depth_hypotheses.shape[1]
    H, W = ref.image_size
    ref_vol = ref_features.unsqueeze(2)
    ref_sq = ref_vol * ref_vol
    # The released code squares the reference in place, so the square also enters the sum.
    total = (ref_sq if options.variance else ref_vol).expand(-1, -1, M, -1, -1).clone()
    total_sq = ref_sq.expand(-1, -1, M, -1, -1).clone()
    count = None if options.count_all_views else torch.ones(
        B, 1, M, H, W, dtype=ref_features.dtype, device=ref_features.device
    )
    for i in range(N):
        warped, valid = legacy_warp(
            src_features[:, i], ref, srcs.view(i), depth_hypotheses, options.sampling
        )
        if count is not None:
            warped = warped * valid.unsqueeze(1).to(warped.dtype)
            count.add_(valid.unsqueeze(1))
        total.add_(warped)
        total_sq.addcmul_(warped, warped)
        del warped, valid
    n = float(N + 1) if count is None else count
    mean = total.div_(n)
    cost = total_sq.div_(n).addcmul_(mean, mean, value=-1)
    # Only a true variance is clamped (rounding); the released formula can be negative.
    return cost if options.variance else cost.clamp_min_(0)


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


# ---------------------------------------------------------------------------------- forward
def _autocast(precision: str, device: torch.device):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def legacy_forward(
    net: CVPMVSNet,
    images: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
) -> CVPOutput:
    """:meth:`CVPMVSNet.forward <cvptools.models.CVPMVSNet.forward>` under
    ``net.config.legacy`` (a :class:`LegacyOptions`).

    Same arguments, checks and output as the default forward; the feature network and the
    regulariser are ``net``'s own modules. Per level: cameras (``intrinsics_scaling``),
    hypotheses (``plane_set`` at the coarsest; ``scalar_interval`` / ``fixed_interval`` /
    ``unit_pixel_step`` and ``unclamped_upsampling`` at finer levels), cost
    (``variance``, ``count_all_views``, ``sampling``), soft-argmax depth and confidence
    (``confidence_window``).

    Args:
        net: the network.
        images: ``(B, V, 3, H, W)`` RGB in [0, 1] (no normalisation, as released).
        intrinsics: ``(B, V, 3, 3)`` at input resolution.
        extrinsics: ``(B, V, 4, 4)`` world-to-camera.
        depth_min: ``(B,)``.
        depth_max: ``(B,)``.

    Returns:
        :class:`~cvptools.models.CVPOutput`; for scalar spacings ``search_ranges[l]`` is
        ``D_up ± M/2 Δ`` so ``search_ranges[l].span / M`` is the spacing ``Δ``.
    """
    from cvptools.models.cvp import CVPOutput

    opts: LegacyOptions = net.config.legacy
    cfg = net.config
    net.validate_inputs(images, intrinsics, extrinsics, depth_min, depth_max)
    B, V, _, H, W = images.shape
    levels = net.check_size(H, W)
    geo_dtype = torch.float32 if intrinsics.dtype != torch.float64 else torch.float64
    cams = Camera(intrinsics.to(geo_dtype), extrinsics.to(geo_dtype), H, W)
    pyramid = image_pyramid(images.float(), levels)
    M_res = cfg.residual_hypotheses
    step_px = 1.0 if opts.unit_pixel_step else 2.0 * cfg.pixel_radius / M_res
    per_level: dict[int, tuple] = {}
    depth = None
    for level in range(levels - 1, -1, -1):
        cams_l = level_cameras(cams, level, opts.intrinsics_scaling)
        ref_l, srcs_l = cams_l.view(0), cams_l[:, 1:]
        x = pyramid[level]
        with _autocast(cfg.precision, x.device):
            f = net.feature_net(x.flatten(0, 1))
        feats = f.float().view(B, V, *f.shape[1:])
        del f
        if depth is None:
            hyp = coarse_planes(
                depth_min.to(geo_dtype), depth_max.to(geo_dtype), cfg.coarse_planes,
                opts.plane_set,
            )
            rng, up = None, None
        else:
            if opts.unclamped_upsampling:
                up = F.interpolate(
                    depth.unsqueeze(1), scale_factor=2, mode="bicubic", align_corners=False
                ).squeeze(1)
            else:
                up = upsample_depth(depth)
            if opts.uses_scalar_interval:
                if opts.fixed_interval is not None:
                    delta = torch.full((B,), opts.fixed_interval, dtype=torch.float64,
                                       device=up.device)
                else:
                    delta = scalar_depth_interval(up, ref_l, srcs_l.view(0), step_px)
                hyp, rng = scalar_residual_hypotheses(up, delta, M_res)
            else:
                # The default network's own module, with the radius of the chosen step.
                hyp, rng = ResidualHypotheses(M_res, step_px * M_res / 2, cfg.range_reduction)(
                    up, ref_l, srcs_l
                )
        cost = legacy_cost_volume(feats[:, 0], feats[:, 1:], ref_l, srcs_l, hyp, opts)
        del feats
        with _autocast(cfg.precision, cost.device):
            logits = net.regularizer(cost)
        logits = logits.float()
        del cost
        depth, conf, prob = soft_argmax_depth(logits, hyp, cfg.confidence_window)
        if opts.confidence_window:
            conf = truncated_window_confidence(prob, cfg.confidence_window)
        del prob
        per_level[level] = (depth, conf, hyp, rng, up, logits)
    out = CVPOutput(depth=None, confidence=None)  # type: ignore[arg-type]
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
