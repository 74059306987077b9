"""Image pyramids and the feature network."""

from __future__ import annotations

import pytest
import torch

from cvptools.geometry.camera import scale_intrinsics
from cvptools.layers import (
    DEFAULT_FEATURE_CHANNELS,
    FeatureNet,
    FeaturePyramid,
    ImagePyramid,
    downsample_image,
    image_pyramid,
)


def test_downsample_is_the_2x2_block_mean():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 3, 4, 6, generator=g, dtype=torch.float64)
    got = downsample_image(x)
    assert got.shape == (2, 3, 3, 2, 3)
    for y in range(2):
        for u in range(3):
            want = x[..., 2 * y:2 * y + 2, 2 * u:2 * u + 2].mean((-1, -2))
            torch.testing.assert_close(got[..., y, u], want, rtol=0, atol=1e-12)


def test_pyramid_is_consistent_with_scale_intrinsics():
    """A linear ramp sampled at pixel centres stays a ramp at the rescaled pixel positions."""
    H, W = 16, 24
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    img = (0.3 * u + 0.7 * v + 1.0).expand(1, 1, H, W)
    K = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]], dtype=torch.float64)
    for level, x in enumerate(image_pyramid(img, 3)):
        # Pixel (u', v') of level l is the point K_l^-1-consistent with the input pixel below.
        Kl = scale_intrinsics(K, 0.5**level)
        h, w = x.shape[-2:]
        assert (h, w) == (H >> level, W >> level)
        vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                                torch.arange(w, dtype=torch.float64), indexing="ij")
        u0 = (uu - Kl[0, 2]) / Kl[0, 0]  # back to input pixel coordinates
        v0 = (vv - Kl[1, 2]) / Kl[1, 1]
        torch.testing.assert_close(x[0, 0], 0.3 * u0 + 0.7 * v0 + 1.0, rtol=0, atol=1e-12)


def test_pyramid_errors():
    with pytest.raises(ValueError, match="levels"):
        image_pyramid(torch.zeros(1, 3, 8, 8), 0)
    with pytest.raises(ValueError, match="even"):
        image_pyramid(torch.zeros(1, 3, 6, 10), 3)
    assert len(ImagePyramid(3)(torch.zeros(1, 3, 8, 8))) == 3


def test_feature_net_is_the_released_stack():
    net = FeatureNet()
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    acts = [m for m in net.modules() if isinstance(m, torch.nn.LeakyReLU)]
    assert [c.out_channels for c in convs] == list(DEFAULT_FEATURE_CHANNELS)
    assert len(convs) == len(acts) == 9
    assert all(c.kernel_size == (3, 3) and c.padding == (1, 1) and c.bias is not None
               for c in convs)
    assert all(a.negative_slope == 0.1 for a in acts)
    assert sum(p.numel() for p in net.parameters()) == 121_872
    assert net.out_channels == 16


def test_feature_net_matches_explicit_layers():
    torch.manual_seed(0)
    net = FeatureNet(channels=(8, 6, 4)).double()
    x = torch.rand(2, 3, 5, 7, dtype=torch.float64)
    y = x
    for conv in [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]:
        y = torch.nn.functional.conv2d(y, conv.weight, conv.bias, padding=1)
        y = torch.where(y > 0, y, 0.1 * y)
    torch.testing.assert_close(net(x), y, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="images"):
        net(x[0])
    with pytest.raises(ValueError, match="channels"):
        FeatureNet(channels=())


def test_feature_pyramid_runs_the_shared_net_per_level():
    torch.manual_seed(1)
    fnet = FeatureNet(channels=(4, 4)).double()
    fp = FeaturePyramid(2, fnet)
    images = torch.rand(2, 3, 3, 8, 12, dtype=torch.float64)
    out = fp(images)
    assert [tuple(o.shape) for o in out] == [(2, 3, 4, 8, 12), (2, 3, 4, 4, 6)]
    half = downsample_image(images)
    for b in range(2):
        for v in range(3):
            torch.testing.assert_close(out[1][b, v], fnet(half[b, v][None])[0])
            torch.testing.assert_close(out[0][b, v], fnet(images[b, v][None])[0])


def test_feature_net_has_one_plain_forward():
    """No fast-path switches on the layer: fast inference is the engine's."""
    net = FeatureNet()
    for attr in ("fast_inference", "tile_pixels", "channels_last", "_forward_fast",
                 "_can_run_fast"):
        assert not hasattr(net, attr), attr
    torch.manual_seed(2)
    x = torch.rand(1, 3, 6, 8)
    with torch.no_grad():
        assert torch.equal(net.eval()(x), net.layers(x))


def test_layers_do_not_import_the_engine():
    """The engine builds on the layers, never the reverse."""
    import subprocess
    import sys

    code = ("import sys, cvptools.layers; "
            "assert not [m for m in sys.modules if m.startswith('cvptools.engine')]")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
