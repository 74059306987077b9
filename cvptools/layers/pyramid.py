"""Image pyramids and the shared 2D feature network of CVP-MVSNet."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cvptools._validation import check_shape
from cvptools.layers import _fastconv as fc

__all__ = [
    "DEFAULT_FEATURE_CHANNELS",
    "downsample_image",
    "image_pyramid",
    "ImagePyramid",
    "FeatureNet",
    "FeaturePyramid",
]

#: Output channels of the 9 convolutions of the released feature network (DESIGN.md sec. 2).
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

    Inference (eval mode with autograd off, ``fast_inference`` True) computes the same
    features up to float rounding with less time and memory: each conv fused with its
    LeakyReLU (oneDNN on CPU) in ``channels_last`` layout, at most ``tile_pixels`` pixels per
    call (images one after another, large images in spatial tiles with a halo of one pixel
    per conv, which reproduces the untiled result exactly). Training runs the plain layers.

    Attributes:
        fast_inference: use the inference path when possible (class default True).
        channels_last: run the inference path in ``channels_last`` layout (True).
        tile_pixels: most pixels per conv call in the inference path (tile window including
            its halo); ``None`` runs the whole batch at once.
    """

    fast_inference: bool = True
    channels_last: bool = True
    tile_pixels: int | None = 2**16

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

    def forward(
        self, images: torch.Tensor, memory_format: torch.memory_format = torch.contiguous_format
    ) -> torch.Tensor:
        """Features of ``(N, C, H, W)`` images: ``(N, F, H, W)``.

        ``memory_format`` is the layout of the result (``torch.channels_last`` saves the
        inference path, which computes in that layout, a transposing copy when the caller
        reads pixels' channels together, as the warping does).
        """
        check_shape(images, "images", ("N", "C", "H", "W"))
        if self._can_run_fast():
            return self._forward_fast(images, memory_format)
        return self.layers(images).contiguous(memory_format=memory_format)

    # ------------------------------------------------------------------ inference path
    def _can_run_fast(self) -> bool:
        if not self.fast_inference or self.training or torch.is_grad_enabled():
            return False
        mods = list(self.layers)
        if len(mods) % 2:
            return False
        for conv, act in zip(mods[::2], mods[1::2]):
            if not (
                isinstance(conv, nn.Conv2d) and isinstance(act, nn.LeakyReLU)
                and conv.kernel_size == (3, 3) and conv.padding == (1, 1)
                and conv.stride == (1, 1) and conv.dilation == (1, 1) and conv.groups == 1
                and conv.padding_mode == "zeros"
            ):
                return False
        return True

    def _forward_fast(self, images: torch.Tensor, out_format: torch.memory_format) -> torch.Tensor:
        N, _, H, W = images.shape
        dtype = fc.autocast_dtype(images)
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        mods = list(self.layers)
        params = [
            (c.weight.to(dtype).contiguous(memory_format=fmt),
             None if c.bias is None else c.bias.to(dtype), a.negative_slope)
            for c, a in zip(mods[::2], mods[1::2])
        ]

        def run(x: torch.Tensor) -> torch.Tensor:
            x = x.to(dtype).contiguous(memory_format=fmt)
            for w, b, slope in params:
                x = fc.conv(x, w, b, act="leaky_relu", slope=slope)
            return x

        budget = self.tile_pixels
        if budget is None or N * H * W <= budget:
            return run(images).contiguous(memory_format=out_format)
        out = fc.empty_mapped((N, self.out_channels, H, W), dtype, images.device, out_format)
        tile = fc.plan_tiles(H, W, 1, budget, len(params))
        if tile is None:  # whole images, as many per call as fit
            step = max(1, budget // (H * W))
            for n in range(0, N, step):
                out[n:n + step] = run(images[n:n + step])
            return out
        for n in range(N):
            for y0, y1, ys, ye in fc.windows(H, tile[0], len(params)):
                for x0, x1, xs, xe in fc.windows(W, tile[1], len(params)):
                    f = run(images[n:n + 1, :, y0:y1, x0:x1])
                    out[n:n + 1, :, ys:ye, xs:xe] = f[..., ys - y0:ye - y0, xs - x0:xe - x0]
                    del f
        return out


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
