# ---
# jupyter:
#   jupytext:
#     formats: py:percent,ipynb
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Tutorial 3: CVP layers in your own depth network
#
# `cvptools.layers` holds the cost-volume-pyramid building blocks as separate pieces:
# image pyramids, plane and residual hypotheses, the variance cost volume, soft-argmax
# regression. `CVPMVSNet` is one way to put them together; this tutorial builds a
# *different* small network from the same pieces:
#
# - a feature extractor of our own (BatchNorm, a dilated convolution, 8 channels) instead
#   of the released 9-layer network,
# - a two-layer 3D CNN instead of the encoder-decoder regulariser,
# - exactly two levels: a 16-plane sweep at half resolution, then 8 residual hypotheses
#   in the ±2 px epipolar range at full resolution,
#
# trains it for a few dozen steps on synthetic scenes (CPU, about a minute) and looks inside:
# at its cost volume and its probabilities.

# %%
import time
import warnings

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display
from torch import nn

from cvptools import viz
from cvptools.data.synthetic import make_scene
from cvptools.geometry import Camera
from cvptools.layers import (
    ResidualHypotheses,
    image_pyramid,
    plane_hypotheses,
    soft_argmax_depth,
    upsample_depth,
    variance_cost_volume,
)
from cvptools.losses import multilevel_depth_loss
from cvptools.models import CVPOutput

warnings.filterwarnings("ignore", message="IProgress not found")  # tqdm without ipywidgets
_ = torch.manual_seed(0)

# %% [markdown]
# ## 1. The network
#
# Cameras travel as a `Camera` object: `cams.scale(0.5)` gives the half-resolution
# intrinsics with the package's half-pixel rule (never rescale `K` by hand),
# `cams.view(0)` is the reference, `cams[:, 1:]` the sources.


# %%
class SmallFeatures(nn.Module):
    """3x3 convs with BatchNorm; the third one dilated for a wider receptive field."""

    def __init__(self, channels: int = 8) -> None:
        super().__init__()

        def block(c_in, c_out, dilation=1):
            return nn.Sequential(
                nn.Conv2d(c_in, c_out, 3, padding=dilation, dilation=dilation, bias=False),
                nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))

        self.net = nn.Sequential(block(3, 16), block(16, 16), block(16, 16, dilation=2),
                                 nn.Conv2d(16, channels, 3, padding=1))
        self.out_channels = channels

    def forward(self, x):
        return self.net(x)


class SmallRegularizer(nn.Module):
    """Cost volume (B, C, M, H, W) -> logits (B, M, H, W)."""

    def __init__(self, channels: int = 8) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv3d(channels, 8, 3, padding=1, bias=False), nn.BatchNorm3d(8),
            nn.ReLU(inplace=True), nn.Conv3d(8, 1, 3, padding=1))

    def forward(self, cost):
        return self.net(cost).squeeze(1)


class TwoLevelMVS(nn.Module):
    """A plane sweep at half resolution, refined once with residual hypotheses."""

    def __init__(self, planes: int = 16, residuals: int = 8) -> None:
        super().__init__()
        self.features = SmallFeatures()
        # One regulariser per level this time (CVP-MVSNet shares one across levels).
        self.reg_coarse = SmallRegularizer()
        self.reg_fine = SmallRegularizer()
        self.planes = planes
        self.residual = ResidualHypotheses(residuals, pixel_radius=2.0)

    def level(self, images, cams, hypotheses, regularizer):
        B, V = images.shape[:2]
        f = self.features(images.flatten(0, 1)).unflatten(0, (B, V))
        cost = variance_cost_volume(f[:, 0], f[:, 1:], cams.view(0), cams[:, 1:], hypotheses)
        logits = regularizer(cost)
        depth, conf, prob = soft_argmax_depth(logits, hypotheses)
        return depth, conf, prob, logits, cost

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        B, V, _, H, W = images.shape
        cams = Camera(intrinsics, extrinsics, H, W)
        full, half = image_pyramid(images, 2)
        cams_half = cams.scale(0.5)
        planes = plane_hypotheses(depth_min, depth_max, self.planes)
        d1, c1, p1, l1, cost1 = self.level(half, cams_half, planes, self.reg_coarse)
        up = upsample_depth(d1)
        hyp0, rng = self.residual(up, cams.view(0), cams[:, 1:])
        d0, c0, p0, l0, cost0 = self.level(full, cams, hyp0, self.reg_fine)
        # CVPOutput is a plain dataclass: filling it lets the cvptools.viz plots read ours.
        out = CVPOutput(depth=d0, confidence=c0, depths=[d0, d1], confidences=[c0, c1],
                        hypotheses=[hyp0, planes], search_ranges=[rng, None],
                        upsampled=[up, None], logits=[l0, l1])
        return out, (cost1, p1)


net = TwoLevelMVS()
print(f"{sum(p.numel() for p in net.parameters()):,} parameters")

# %% [markdown]
# ## 2. Training data
#
# Three small synthetic scenes (80x64, 5 views, exact depth). Every view serves as a
# reference with its two best source views (`scene.pairs`), giving 15 samples; a fourth
# scene is held out.

# %%
W_, H_ = 80, 64


def samples(scene):
    out = []
    for ref_id in range(scene.num_views):
        ids = [ref_id] + [j for j, _ in scene.pairs[ref_id][:2]]
        out.append(dict(
            images=scene.images[ids], intrinsics=scene.intrinsics[ids].float(),
            extrinsics=scene.extrinsics[ids].float(), depth=scene.depths[ref_id],
            mask=scene.masks[ref_id], depth_min=scene.depth_min[ref_id].float(),
            depth_max=scene.depth_max[ref_id].float()))
    return out


t0 = time.perf_counter()
train = [s for seed in range(100, 103)
         for s in samples(make_scene(seed, W_, H_, num_views=5, point_spacing=None))]
test_scene = make_scene(20001, W_, H_, num_views=5, point_spacing=None)
test = samples(test_scene)
print(f"{len(train)} training samples, {len(test)} test samples "
      f"({time.perf_counter() - t0:.0f} s to render)")


def batch(items):
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


# %% [markdown]
# ## 3. Training
#
# The paper's loss: the L1 depth error on valid pixels, summed over levels
# (`multilevel_depth_loss` builds the ground-truth pyramid itself). Adam with batches of 4
# and a learning rate of 3e-3 (the paper uses 1e-3 over many epochs; we have 48 steps).

# %%
def run(model, b):
    out, _ = model(b["images"], b["intrinsics"], b["extrinsics"], b["depth_min"],
                   b["depth_max"])
    return out


def test_error(model):
    model.eval()
    with torch.no_grad():
        b = batch(test)
        out = run(model, b)
        err = (out.depth - b["depth"]).abs()[b["mask"]]
    model.train()
    return float(err.mean())


opt = torch.optim.Adam(net.parameters(), lr=3e-3)
gen = torch.Generator().manual_seed(0)
losses, test_errors = [], [(0, test_error(net))]
t0 = time.perf_counter()
steps = 48
for step in range(1, steps + 1):
    idx = torch.randperm(len(train), generator=gen)[:4]
    b = batch([train[i] for i in idx])
    out = run(net, b)
    loss = multilevel_depth_loss(out.depths, b["depth"])  # depth 0 = no ground truth
    opt.zero_grad()
    loss.backward()
    opt.step()
    losses.append(loss.item())
    if step % 16 == 0:
        test_errors.append((step, test_error(net)))
        print(f"step {step:3d}: loss {np.mean(losses[-16:]):7.2f} mm, "
              f"test mean |error| {test_errors[-1][1]:6.2f} mm")
print(f"{steps} steps in {time.perf_counter() - t0:.0f} s")

# %%
fig, ax = plt.subplots(figsize=(6, 3.2), layout="constrained")
ax.plot(range(1, steps + 1), losses, color="0.6", lw=1, label="training loss (sum of levels)")
ax.plot(*zip(*test_errors), "o-", color="tab:red", label="test mean |error|, level 0")
ax.set_xlabel("step")
ax.set_ylabel("mm")
ax.set_yscale("log")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# A few dozen steps are far from a trained network, but the error already falls well below
# what the untrained network produced. For real training use `cvptools train`.
#
# ## 4. Inside the network
#
# Run the held-out sample of view 0 and look at the depth, the error, the confidence, the
# cost volume and the probabilities.

# %%
net.eval()
b = batch(test[:1])
with torch.no_grad():
    out, (cost1, prob1) = net(b["images"], b["intrinsics"], b["extrinsics"], b["depth_min"],
                              b["depth_max"])
fig = viz.plot_depth_summary(out.depth[0], b["depth"][0], out.confidence[0],
                             image=b["images"][0, 0], mask=b["mask"][0])
display(fig)

# %% [markdown]
# The coarse cost volume has shape (B, C, M, H, W) = (1, 8, 16, 32, 40): for every pixel and
# plane the variance of the 8 feature channels across the three views. Its channel mean
# along one image row is a picture of the plane sweep: a valley where the
# features agree. The regulariser turns it into a probability per plane.

# %%
print("coarse cost volume", tuple(cost1.shape), "probabilities", tuple(prob1.shape))
row = 16
planes = out.hypotheses[1][0]
gt_half = b["depth"][0].reshape(32, 2, 40, 2).mean((1, 3))
fig, (a, c) = plt.subplots(1, 2, figsize=(11, 3.4), layout="constrained")
extent = (-0.5, 39.5, float(planes[-1]), float(planes[0]))
im = a.imshow(cost1[0].mean(0)[:, row].numpy(), aspect="auto", extent=extent, cmap="magma_r")
fig.colorbar(im, ax=a, label="mean variance cost")
a.plot(np.arange(40), gt_half[row].numpy(), "c.", ms=4, label="true depth")
a.set_xlabel("u [px] (level 1)")
a.set_ylabel("plane depth [mm]")
a.set_title(f"cost volume, image row {row}", fontsize=9)
a.legend(fontsize=7, loc="lower right")
im = c.imshow(prob1[0][:, row].numpy(), aspect="auto", extent=extent, cmap="viridis",
              vmin=0, vmax=1)
fig.colorbar(im, ax=c, label="probability")
c.plot(np.arange(40), out.depths[1][0, row].numpy(), "w-", lw=1, label="soft-argmax depth")
c.set_xlabel("u [px] (level 1)")
c.set_title("probability volume, same row", fontsize=9)
c.legend(fontsize=7, loc="lower right")
plt.show()

# %% [markdown]
# And one pixel through both levels with `viz.plot_depth_hypotheses`, which reads the
# `CVPOutput` our network filled in: the 16 planes at level 1, then 8 residual hypotheses
# around the upsampled depth, each coloured by its probability.

# %% tags=["figure-depth_hypotheses"]
pixel = (44, 30)
fig = viz.plot_depth_hypotheses(out, pixel, gt_depth=b["depth"][0])
display(fig)

# %% [markdown]
# Swapping pieces is the point of the layer package: replace `SmallFeatures` with any module
# mapping (N, 3, H, W) to (N, F, H, W), use a different regulariser, or pass them to the
# full model: `CVPMVSNet(config, feature_net=SmallFeatures(), regularizer=...)`.

# %% [markdown]
# ## 5. Coming from kornia
#
# Every `cvptools.geometry` function that takes cameras also takes kornia's
# `PinholeCamera` (`Camera.from_kornia` / `Camera.to_kornia` convert exactly; both
# libraries put pixel centres at integers and use world-to-camera extrinsics). The layers
# take `Camera` objects with a `(B, N)` source batch, so kornia cameras are converted once at
# the boundary. Two conventions differ (see the [kornia page](../kornia.md)):
# `PinholeCamera.scale` moves the principal point as `cx' = s cx` (kornia issue 4263),
# `Camera.scale` as `s (cx + 0.5) - 0.5`; and `warp_frame_depth` takes one `K` for both
# frames (kornia issue 642), while `warp_to_reference` uses each camera's own.

# %%
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.depth import warp_frame_depth

from cvptools.geometry import project_reference_rays, residual_search_range, warp_to_reference

s, ids = test_scene, [0, 4, 1]  # view 0 and its two best source views
one = torch.ones(1, dtype=torch.float64)


def kornia_camera(i, K=None):
    K4 = torch.eye(4, dtype=torch.float64)[None].clone()
    K4[0, :3, :3] = s.intrinsics[i] if K is None else K
    return PinholeCamera(K4, s.extrinsics[i][None], H_ * one, W_ * one)


k_ref, k_srcs = kornia_camera(ids[0]), [kornia_camera(i) for i in ids[1:]]
cx_kornia = float(k_ref.scale(torch.tensor(0.5)).cx)
cx_ours = float(Camera.from_kornia(k_ref).scale(0.5).intrinsics[0, 0, 2])
print(f"half resolution cx: kornia scale {cx_kornia:.3f}, Camera.scale {cx_ours:.3f}")

# A plane sweep with the cvptools cost volume on RGB "features", from kornia cameras.
ref = Camera.from_kornia(k_ref)
srcs = Camera.stack([Camera.from_kornia(k) for k in k_srcs], dim=1)  # (B, N) = (1, 2)
images = s.images[ids][None].double()
planes = torch.linspace(float(s.depth_min[0]), float(s.depth_max[0]), 48,
                        dtype=torch.float64)[None]
cost = variance_cost_volume(images[:, 0], images[:, 1:], ref, srcs, planes)
# No learned features here: average the cost over 7x7 windows, then take the best plane.
smooth = torch.nn.functional.avg_pool2d(cost.mean(1), 7, stride=1, padding=3,
                                        count_include_pad=False)
wta = planes[0][smooth[0].argmin(0)]
print(f"cost volume {tuple(cost.shape)}; winner-take-all median |error| "
      f"{float((wta - s.depths[0]).abs().median()):.1f} mm (plane spacing "
      f"{float(planes[0, 1] - planes[0, 0]):.1f} mm)")
rng = residual_search_range(s.depths[0][None], k_ref, k_srcs)  # kornia cameras directly
print(f"±2 px residual range at the true depth: median span {float(rng.span.median()):.1f} mm")

# %% [markdown]
# The two warps at the true depth. With the source camera given the reference's `K` (the
# case `warp_frame_depth` models) they agree to float64 rounding. With each camera's own
# `K` (they differ here by about a pixel), `warp_frame_depth` projects into the source image
# with the reference's `K` and samples it where the source camera does not see the point;
# `warp_to_reference` uses the source's `K`.

# %%
depth = s.depths[0][None, None].double()  # (1, 1, H, W)
src_img = images[:, 1]
K_ref = s.intrinsics[ids[0]]
k_src_sameK = kornia_camera(ids[1], K=K_ref)
src_T_ref = k_src_sameK.extrinsics @ torch.linalg.inv(k_ref.extrinsics)
ours_same, valid = warp_to_reference(src_img, k_ref, k_src_sameK, depth)
theirs = warp_frame_depth(src_img, depth, src_T_ref, K_ref[None])
m = valid[:, 0].unsqueeze(1).expand_as(theirs)
print(f"same K: max |cvptools - kornia| on valid pixels = "
      f"{float((ours_same[:, :, 0] - theirs)[m].abs().max()):.1e}")
ours, _ = warp_to_reference(src_img, k_ref, k_srcs[0], depth)
pix_own, _ = project_reference_rays(k_ref, k_srcs[0], depth)  # where the source sees it
pix_one, _ = project_reference_rays(k_ref, k_src_sameK, depth)  # warp_frame_depth's pixels
shift = (pix_own - pix_one).norm(dim=-1)
print(f"own K: warp_frame_depth samples the source {float(shift.mean()):.2f} px "
      f"(up to {float(shift.max()):.2f} px) away from the point's projection")

fig, axes = plt.subplots(1, 3, figsize=(10, 2.6), layout="constrained")
for a, img, title in zip(axes, (images[0, 0], ours[0, :, 0], theirs[0]),
                         ("reference image", "warp_to_reference (own K)",
                          "warp_frame_depth (one K)")):
    a.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
    a.set_title(title, fontsize=9)
    a.set_axis_off()
plt.show()

