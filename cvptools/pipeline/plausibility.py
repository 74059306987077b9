"""Does a depth map's range bracket the scene? A photometric sharpness test per reference view.

A depth map the source views confirm sits at a sharp minimum of the photometric error: moving
a textured pixel's depth by a few percent either way misaligns the warped sources and raises
the error. When the depth range given to the network (``cam.txt``'s depth line) misses the
scene, the network still returns a confident depth inside that range, but it is not where the
sources agree, and nudging it changes the error little or lowers it. The test compares, per
pixel, the error at the estimated depth ``d`` with the smaller of the errors at
``d (1 - step)`` and ``d (1 + step)``::

    ratio = (err(d) + ERROR_EPS) / (min(err(d (1 - step)), err(d (1 + step))) + ERROR_EPS)

where ``err`` is :func:`cvptools.pipeline.consistency.photometric_error` (mean over the source
views) of the *contrast-normalised* images (:func:`normalise_contrast`: grey minus its local
mean, over its local standard deviation), so that the light changing between views, which
raw RGB differences mostly measure, does not hide the misalignment. The view's ratio is the
median over the *voting* pixels: those whose reference-image gradient magnitude (Sobel,
grey = mean of the channels, image units per px) exceeds :data:`GRADIENT_THRESHOLD` and whose
three warps are valid. Textureless pixels warp to a low error at any depth (ratio near 1
whatever the depth), so they do not vote; a view with fewer than :data:`MIN_TEXTURED_SHARE` of
its pixels voting is ``"undetermined"``. Otherwise the view is ``"plausible"`` when the median
ratio is below :data:`RATIO_THRESHOLD`, else ``"implausible"``.

This catches what the end-plane check of :class:`~cvptools.models.CVPMVSNet` does not: with
the bundled weights a range entirely nearer or farther than the scene leaves little
probability on the first and last planes and a high confidence, yet the depth is wrong.
The test judges the depth, not the range: depth maps that are wrong for another reason fail
it too. On the Middlebury templeSparseRing at 320x240, whose box-derived range is right, 9 of
16 views are implausible (median ratio 0.89): the bundled weights give poor depth there (7.5%
of the pixels geometrically consistent at 640x480); all 11 views of fountain-P11 at 384x256
are plausible (0.46-0.70).

Thresholds, chosen on the validation split (:data:`cvptools.data.synthetic.VAL_SEEDS`) with
the bundled weights, are documented at each constant. The cost is three warps of each source
view at the estimated depth (no network pass): about 0.5 s of one CPU core per 640x480 view
with 4 source views.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from cvptools._validation import check_shape, check_tensor
from cvptools.geometry.camera import Camera
from cvptools.pipeline.consistency import REDUCTIONS, photometric_error

__all__ = [
    "CONTRAST_FLOOR",
    "CONTRAST_WINDOW",
    "DEPTH_STEP",
    "ERROR_EPS",
    "GRADIENT_THRESHOLD",
    "MIN_TEXTURED_SHARE",
    "RATIO_THRESHOLD",
    "VERDICTS",
    "RangePlausibility",
    "depth_sharpness",
    "normalise_contrast",
    "range_plausibility",
    "scene_verdict",
]

#: Relative depth offset of the two comparison depths ``d (1 -+ step)``.
DEPTH_STEP = 0.03

#: Side of the square window of :func:`normalise_contrast` (px, odd).
CONTRAST_WINDOW = 7

#: Added to the local standard deviation in :func:`normalise_contrast` (image units, five
#: 8-bit grey levels), so flat regions stay near 0 instead of amplifying their noise.
CONTRAST_FLOOR = 0.02

#: Added to both errors of the ratio (normalised units) so that a pixel matched exactly at
#: both depths gives a ratio of 1, not 0 / 0.
ERROR_EPS = 1e-3

#: Sobel gradient magnitude of the grey reference image (image units per px, about 2.5
#: 8-bit grey levels per px) above which a pixel votes: quantisation and sensor noise of flat
#: regions stay below it. On the validation scenes (see :data:`RATIO_THRESHOLD`) the
#: exact depth's ratio (median over the scenes) is 0.44-0.50 above it and 0.52-0.58 below
#: (synthetic texture is faint there, not absent); at least 64% of each view's pixels vote.
GRADIENT_THRESHOLD = 0.01

#: Median ratio below which a view is plausible. Validation: 9 scenes of
#: :data:`cvptools.data.synthetic.VAL_SEEDS` (10000-10008) at 160x128, reference view 0 and
#: its 4 best source views, depth from the bundled weights with 96 planes. The ratio is
#: 0.39-0.53 with the cams' true range (0.38-0.52 at the exact depth), 1.19-1.56 with a range
#: entirely too near (``[0.3, 0.6] * depth_min``) and 1.11-1.14 with one entirely too far
#: (``[1.5, 3] * depth_max``); 0.75 lies between the two groups (their geometric midpoint is
#: 0.77). A range covering only the nearer half of the scene gives 0.50-0.78 (3 of 9 views
#: implausible). Fewer source views raise the ratio of a correct depth (0.65 with 2 sources on
#: a test scene).
RATIO_THRESHOLD = 0.75

#: Share of a view's pixels that must vote for a verdict; fewer give ``"undetermined"``. The
#: smallest share on the validation views is 0.14 (range too near: most warps leave the
#: source images), so every validation view gets a verdict.
MIN_TEXTURED_SHARE = 0.05

#: The verdicts of :class:`RangePlausibility`.
VERDICTS = ("plausible", "implausible", "undetermined")


@dataclass(frozen=True)
class RangePlausibility:
    """The range check of one reference view (:func:`range_plausibility`).

    Attributes:
        ratio: median over the voting pixels of ``err(d) / min(err(d (1 - step)),
            err(d (1 + step)))`` (module docstring); NaN when no pixel votes. Below 1: the
            depth sits at a photometric minimum.
        textured_share: share of the view's pixels that voted (textured, all three warps
            valid), in ``[0, 1]``.
        voting_pixels: their number.
        verdict: ``"plausible"``, ``"implausible"`` or ``"undetermined"`` (too few voting
            pixels), one of :data:`VERDICTS`.
    """

    ratio: float
    textured_share: float
    voting_pixels: int
    verdict: str

    def to_dict(self) -> dict:
        """JSON form (NaN ratio as None)."""
        ratio = self.ratio if self.ratio == self.ratio else None
        return {"ratio": ratio, "textured_share": self.textured_share,
                "voting_pixels": self.voting_pixels, "verdict": self.verdict}


def _check_fraction(value: float, name: str, lo_open: bool = True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (0 < v < 1 if lo_open else 0 <= v <= 1):
        bounds = "(0, 1)" if lo_open else "[0, 1]"
        raise ValueError(f"{name} must be in {bounds}, got {value!r}")
    return v


def normalise_contrast(
    images: torch.Tensor, window: int = CONTRAST_WINDOW, floor: float = CONTRAST_FLOOR
) -> torch.Tensor:
    """Grey images with their local mean removed and their local contrast scaled to 1.

    ``n = (g - mean_w(g)) / (std_w(g) + floor)`` with ``g`` the mean over the channels and
    ``mean_w``, ``std_w`` over a ``window x window`` box (reflected at the border): invariant to
    a gain and an offset of the brightness that vary slowly across the image.

    Args:
        images: ``(B, C, H, W)`` images, values in ``[0, 1]``.
        window: box side (px, odd, ``>= 3``).
        floor: added to the standard deviation (image units, ``> 0``).

    Returns:
        ``(B, 1, H, W)`` normalised images (unitless), on the images' device and dtype.
    """
    import kornia

    check_shape(images, "images", ("B", "C", "H", "W"))
    if isinstance(window, bool) or not isinstance(window, int) or window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd int >= 3, got {window!r}")
    if not float(floor) > 0:
        raise ValueError(f"floor must be > 0, got {floor!r}")
    grey = images.mean(1, keepdim=True)
    box = (window, window)
    mean = kornia.filters.box_blur(grey, box, border_type="reflect")
    var = (kornia.filters.box_blur(grey * grey, box, border_type="reflect") - mean * mean)
    return (grey - mean) / (var.clamp_min(0).sqrt() + float(floor))


def depth_sharpness(
    ref_image: torch.Tensor,
    ref: Camera,
    depth: torch.Tensor,
    src_images: Sequence[torch.Tensor],
    src_cameras: Sequence[Camera],
    *,
    step: float = DEPTH_STEP,
    min_gradient: float = GRADIENT_THRESHOLD,
    reduce: str = "mean",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel sharpness ratio of the photometric error at ``depth`` and where it votes.

    Args:
        ref_image: ``(B, C, H, W)`` reference images, values in ``[0, 1]``.
        ref: reference cameras, batch shape ``(B,)``, image size ``(H, W)``.
        depth: ``(B, H, W)`` estimated depths (scene unit; 0 / non-finite = invalid).
        src_images: per source view ``(B, C, H_s, W_s)``, values in ``[0, 1]``.
        src_cameras: per source view cameras ``(B,)`` of size ``(H_s, W_s)``.
        step: relative depth offset of the comparison depths, in ``(0, 1)``.
        min_gradient: Sobel gradient magnitude of the grey reference (image units per px,
            ``>= 0``) above which a pixel votes.
        reduce: how :func:`~cvptools.pipeline.consistency.photometric_error` combines the
            sources, ``"mean"`` or ``"min"``.

    Returns:
        ``ratio`` ``(B, H, W)`` (``(err(d) + ERROR_EPS) / (min(err(d (1 - step)),
        err(d (1 + step))) + ERROR_EPS)``, ``err`` of the :func:`normalise_contrast` images,
        1 where not voting) and ``votes`` ``(B, H, W)``
        bool (gradient above ``min_gradient`` and all three warps valid); on ``depth``'s
        device, in the images' dtype.

    Raises:
        ValueError: bad shapes or arguments (named), as for ``photometric_error``.
    """
    import kornia

    step = _check_fraction(step, "step")
    try:
        min_gradient = float(min_gradient)
    except (TypeError, ValueError):
        raise ValueError(f"min_gradient must be a number >= 0, got {min_gradient!r}") from None
    if not min_gradient >= 0:
        raise ValueError(f"min_gradient must be >= 0, got {min_gradient!r}")
    if reduce not in REDUCTIONS:
        raise ValueError(f"reduce must be one of {REDUCTIONS}, got {reduce!r}")
    check_tensor(ref_image, "ref_image")
    check_shape(ref_image, "ref_image", ("B", "C", "H", "W"))
    check_tensor(depth, "depth")
    if len(src_images) != len(src_cameras) or not len(src_images):
        raise ValueError(f"src_images ({len(src_images)}) and src_cameras "
                         f"({len(src_cameras)}) must be as many, at least one")
    ref_n = normalise_contrast(ref_image)
    src_n = []
    for k, img in enumerate(src_images):
        check_tensor(img, f"src_images[{k}]")
        check_shape(img, f"src_images[{k}]", (ref_image.shape[0], ref_image.shape[1],
                                              "H_s", "W_s"))
        src_n.append(normalise_contrast(img))
    errors = []
    for f in (1.0, 1.0 - step, 1.0 + step):
        errors.append(photometric_error(ref_n, ref, depth * f, src_n, src_cameras, reduce))
    (e0, v0), (em, vm), (ep, vp) = errors
    grey = ref_image.mean(1, keepdim=True)
    grad = kornia.filters.spatial_gradient(grey, mode="sobel", normalized=True)  # (B,1,2,H,W)
    magnitude = grad[:, 0].square().sum(1).sqrt()  # (B, H, W)
    votes = v0 & vm & vp & (magnitude > min_gradient)
    ratio = (e0 + ERROR_EPS) / (torch.minimum(em, ep) + ERROR_EPS)
    return torch.where(votes, ratio, torch.ones_like(ratio)), votes


def range_plausibility(
    ref_image: torch.Tensor,
    ref: Camera,
    depth: torch.Tensor,
    src_images: Sequence[torch.Tensor],
    src_cameras: Sequence[Camera],
    *,
    step: float = DEPTH_STEP,
    min_gradient: float = GRADIENT_THRESHOLD,
    ratio_threshold: float = RATIO_THRESHOLD,
    min_textured_share: float = MIN_TEXTURED_SHARE,
    reduce: str = "mean",
) -> RangePlausibility:
    """Whether one reference view's depth sits at a photometric minimum (module docstring).

    Args:
        ref_image: ``(1, C, H, W)`` reference image, values in ``[0, 1]``.
        ref: reference camera, batch shape ``(1,)``, image size ``(H, W)``.
        depth: ``(1, H, W)`` estimated depth (scene unit; 0 / non-finite = invalid).
        src_images: per source view ``(1, C, H_s, W_s)``, values in ``[0, 1]``.
        src_cameras: per source view cameras ``(1,)`` of size ``(H_s, W_s)``.
        step, min_gradient, reduce: see :func:`depth_sharpness`.
        ratio_threshold: median ratio below which the view is plausible (``> 0``).
        min_textured_share: share of the pixels that must vote for a verdict, in ``[0, 1]``.

    Returns:
        A :class:`RangePlausibility`.

    Raises:
        ValueError: a batch other than 1, bad shapes or arguments (named).
    """
    check_tensor(ref_image, "ref_image")
    if ref_image.dim() != 4 or ref_image.shape[0] != 1:
        raise ValueError(f"ref_image must have shape (1, C, H, W) (one reference view), "
                         f"got {tuple(ref_image.shape)}")
    try:
        ratio_threshold = float(ratio_threshold)
    except (TypeError, ValueError):
        raise ValueError(f"ratio_threshold must be a number > 0, "
                         f"got {ratio_threshold!r}") from None
    if not ratio_threshold > 0:
        raise ValueError(f"ratio_threshold must be > 0, got {ratio_threshold!r}")
    share_min = _check_fraction(min_textured_share, "min_textured_share", lo_open=False)
    ratio, votes = depth_sharpness(ref_image, ref, depth, src_images, src_cameras, step=step,
                                   min_gradient=min_gradient, reduce=reduce)
    n = int(votes.sum())
    share = n / votes.numel()
    median = float(ratio[votes].double().median()) if n else float("nan")
    if n == 0 or share < share_min:
        verdict = "undetermined"
    else:
        verdict = "plausible" if median < ratio_threshold else "implausible"
    return RangePlausibility(median, share, n, verdict)


def scene_verdict(verdicts: Sequence[str]) -> str:
    """The verdict of a scene from its views': the one more than half of them share, else
    ``"undetermined"`` (also for no views).

    Args:
        verdicts: the :attr:`RangePlausibility.verdict` of each checked view.

    Returns:
        One of :data:`VERDICTS`.

    Raises:
        ValueError: a verdict not in :data:`VERDICTS`.
    """
    verdicts = list(verdicts)
    for k, v in enumerate(verdicts):
        if v not in VERDICTS:
            raise ValueError(f"verdicts[{k}] must be one of {VERDICTS}, got {v!r}")
    for v in ("implausible", "plausible"):
        if 2 * verdicts.count(v) > len(verdicts):
            return v
    return "undetermined"
