"""Image pyramids and the shared 2D feature network of CVP-MVSNet."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cvptools._validation import check_shape

__all__ = [
    "DEFAULT_FEATURE_CHANNELS",
    "downsample_image",
    "image_pyramid",
    "ImagePyramid",
    "FeatureNet",
    "FeaturePyramid",
]

#: Output channels of the 9 convolutions of the released feature network (docs/design.md sec. 2).
DEFAULT_FEATURE_CHANNELS: tuple[int, ...] = (64, 64, 64, 32, 32, 32, 16, 16, 16)


def downsample_image(images: torch.Tensor) -> torch.Tensor:
    """Halve ``(..., C, H, W)`` images by 2x2 averaging.

    Identical to bilinear resizing by 0.5 with ``align_corners=False``, and consistent with
    :meth:`cvptools.geometry.Camera.scale` (pixel ``c`` maps to ``0.5 (c + 0.5) - 0.5``).
    ``H`` and ``W`` must be even.
    """
    H, W = images.shape[-2:]
    if H % 2 or W % 2:
        raise ValueError(f"images must have even height and width to halve, got {H}x{W}")
    lead = images.shape[:-3]
    x = images.reshape(-1, *images.shape[-3:])
    return F.avg_pool2d(x, 2).reshape(*lead, images.shape[-3], H // 2, W // 2)


def image_pyramid(images: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """``levels`` images per input, level 0 the input and level ``l`` halved ``l`` times.

    Args:
        images: ``(..., C, H, W)``; ``H, W`` divisible by ``2^(levels-1)``.
        levels: number of levels ``L + 1`` (>= 1).

    Returns:
        List of ``(..., C, H / 2^l, W / 2^l)`` tensors, finest first.
    """
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    out = [images]
    for _ in range(levels - 1):
        out.append(downsample_image(out[-1]))
    return out


class ImagePyramid(nn.Module):
    """Module form of :func:`image_pyramid`.

    Args:
        levels: number of levels ``L + 1``.
    """

    def __init__(self, levels: int) -> None:
        super().__init__()
        self.levels = int(levels)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """``(..., C, H, W)`` -> list of ``levels`` tensors, finest first."""
        return image_pyramid(images, self.levels)


class FeatureNet(nn.Module):
    """The shared per-level feature extractor: 3x3 convs, each followed by LeakyReLU.

    No downsampling inside: the pyramid comes from resizing the image. The default is the
    released network (channels 3-64-64-64-32-32-32-16-16-16, LeakyReLU(0.1) after every conv,
    the last included).

    Args:
        in_channels: image channels (3).
        channels: output channels of each conv; the last is the feature dimension ``F``.
        negative_slope: LeakyReLU slope.

    Shape:
        ``(N, in_channels, H, W)`` -> ``(N, channels[-1], H, W)``.

    The forward is the plain ``nn.Module`` computation (training, autograd, any device); fast
    CPU inference (fused oneDNN conv + LeakyReLU in ``channels_last``, spatial tiles) is
    :meth:`cvptools.engine.Engine.features`.
    """

    def __init__(
        self,
        in_channels: int = 3,
        channels: Sequence[int] = DEFAULT_FEATURE_CHANNELS,
        negative_slope: float = 0.1,
    ) -> None:
        super().__init__()
        if len(channels) < 1:
            raise ValueError("channels must name at least one conv layer")
        layers: list[nn.Module] = []
        c_in = in_channels
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, padding=1), nn.LeakyReLU(negative_slope, True)]
            c_in = c
        self.layers = nn.Sequential(*layers)
        self.out_channels = int(channels[-1])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Features of ``(N, in_channels, H, W)`` images: ``(N, F, H, W)``."""
        check_shape(images, "images", ("N", "C", "H", "W"))
        return self.layers(images)


class FeaturePyramid(nn.Module):
    """Runs one :class:`FeatureNet` on every level of every view.

    Args:
        levels: number of pyramid levels ``L + 1``.
        feature_net: the shared extractor (a default :class:`FeatureNet` when omitted); any
            module mapping ``(N, 3, H, W)`` to ``(N, F, H, W)`` works.

    Shape:
        images ``(B, V, 3, H, W)`` -> list over levels (finest first) of ``(B, V, F, H_l, W_l)``.
    """

    def __init__(self, levels: int, feature_net: nn.Module | None = None) -> None:
        super().__init__()
        self.pyramid = ImagePyramid(levels)
        self.feature_net = feature_net if feature_net is not None else FeatureNet()

    def level_features(self, images: torch.Tensor) -> torch.Tensor:
        """Features of one level: ``(B, V, 3, h, w)`` -> ``(B, V, F, h, w)``."""
        B, V = images.shape[:2]
        f = self.feature_net(images.flatten(0, 1))
        return f.view(B, V, *f.shape[1:])

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        check_shape(images, "images", ("B", "V", 3, "H", "W"))
        return [self.level_features(x) for x in self.pyramid(images)]
