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
# # Tutorial 1: depth sampling versus image resolution
#
# A plane sweep tests depth hypotheses by warping a source image onto the reference view.
# How many hypotheses are worth testing? CVP-MVSNet's answer (docs/design.md section 1, items 6-7):
# **depth samples whose projections in the source image are closer than about 0.5 px carry no
# new information**, because the source image only holds one sample per pixel and bilinear
# sampling merely blends neighbouring pixels in between.
#
# This tutorial
#
# 1. samples the matching cost of real pixels of a synthetic scene along their epipolar lines,
#    too densely and too sparsely, and shows where accuracy stops improving;
# 2. tabulates the depth interval and plane count that 0.5 px spacing needs at each pyramid
#    level of a DTU-like rig;
# 3. shows how `num_depth_planes` and `plan_pyramid` reproduce the paper's settings.
#
# Everything runs on the CPU in well under a minute (160x128 images).

# %%
import warnings

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from cvptools import viz
from cvptools.data.synthetic import DTU_FOCAL, make_scene
from cvptools.geometry import (
    Camera,
    crop_intrinsics,
    depth_interval_for_pixel_shift,
    num_depth_planes,
    plan_pyramid,
    project_reference_rays,
    warp_to_reference,
)

warnings.filterwarnings("ignore", message="IProgress not found")  # tqdm without ipywidgets
_ = torch.manual_seed(0)
# One light for all views: every surface point has the same colour in every image, so raw RGB
# is a fair matching feature here (the network's learned features cope with lighting changes).
scene = make_scene(3, width=160, height=128, num_views=5, point_spacing=None,
                   light_variation=False)
cams = scene.cameras(torch.float64)
src_id = scene.pairs[0][0][0]  # the best source view of the reference view 0
ref, src = cams[0:1], cams[src_id:src_id + 1]
print(f"reference 0, source {src_id}; depth range "
      f"{scene.depth_min[0]:.0f}-{scene.depth_max[0]:.0f} mm")

# %%
fig = viz.plot_depth_summary(scene.depths[0], image=scene.images[0])
display(fig)

# %% [markdown]
# ## 1. One pixel's cost along its epipolar line
#
# Any single pixel can be treated as a 1x1 image by cropping the reference camera
# (`crop_intrinsics`): then `warp_to_reference` samples the source image along that pixel's
# ray at as many depths as we like. For a 5x5 patch around the pixel (a stand-in for the
# receptive field of the feature network) the two-view variance cost is
# $C(d) = \frac{1}{2}\overline{(I_0 - I_1(d))^2}$ per channel and pixel of the patch.
#
# `depth_interval_for_pixel_shift` converts image displacement into depth: it gives the
# depth step that moves the projection by 0.5 px at the pixel's true depth.

# %%
R = 2  # patch radius (5x5)


def patch_cameras(pixels: torch.Tensor):
    """(N,) 5x5-patch cameras and 1x1 pixel cameras of the reference, (N,) source cameras."""
    n = len(pixels)
    v, u = pixels[:, 0].double(), pixels[:, 1].double()
    K = ref.intrinsics.expand(n, 3, 3)
    E = ref.extrinsics.expand(n, 4, 4)
    patch = Camera(crop_intrinsics(K, v - R, u - R), E, 2 * R + 1, 2 * R + 1)
    pixel = Camera(crop_intrinsics(K, v, u), E, 1, 1)
    srcs = Camera(src.intrinsics.expand(n, 3, 3), src.extrinsics.expand(n, 4, 4),
                  src.height, src.width)
    return patch, pixel, srcs


def patch_cost(pixels: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
    """(N, K) variance cost of each pixel's patch at (N, K) depths."""
    patch, _, srcs = patch_cameras(pixels)
    src_img = scene.images[src_id].double()[None].expand(len(pixels), -1, -1, -1)
    warped, _ = warp_to_reference(src_img, patch, srcs, depths)  # (N, 3, K, 5, 5)
    ref_patch = torch.stack([scene.images[0][:, v - R:v + R + 1, u - R:u + R + 1]
                             for v, u in pixels.tolist()]).double()
    return ((warped - ref_patch[:, :, None]) ** 2).mean((1, 3, 4)) / 2


# A well-textured pixel with valid depth.
img = scene.images[0]
texture = torch.zeros(128, 160)
texture[1:-1, 1:-1] = ((img[:, 1:-1, 2:] - img[:, 1:-1, :-2]).abs().sum(0)
                       + (img[:, 2:, 1:-1] - img[:, :-2, 1:-1]).abs().sum(0))
inside = torch.zeros_like(scene.masks[0])
inside[R + 2:-R - 2, R + 2:-R - 2] = True
good = (texture > 0.3) & scene.masks[0] & inside
cand = torch.nonzero(good)  # (v, u) rows
# For the picture, pick among 40 textured pixels the one whose dense cost has the clearest
# minimum at the true depth (section 2 then looks at 120 pixels without choosing).
trial = cand[torch.randperm(len(cand), generator=torch.Generator().manual_seed(1))[:40]]
gts_t = scene.depths[0][trial[:, 0], trial[:, 1]].double()
_, px_t, src_t = patch_cameras(trial)
half_t = depth_interval_for_pixel_shift(gts_t.view(-1, 1, 1), px_t, src_t, pixels=0.5)[:, 0, 0]
steps_t = torch.linspace(-16, 16, 161, dtype=torch.float64)  # in units of 0.5 px
cost_t = patch_cost(trial, gts_t[:, None] + steps_t[None] * half_t[:, None])
at_truth = (steps_t[cost_t.argmin(1)].abs() <= 0.5)
contrast = (cost_t.median(1).values - cost_t.amin(1)) / cost_t.median(1).values
pick = int(torch.where(at_truth, contrast, torch.zeros_like(contrast)).argmax())
pixel = trial[pick][None]
gt = gts_t[pick]
_, one_px, srcs1 = patch_cameras(pixel)
half_px = float(half_t[pick])
print(f"pixel (u, v) = ({int(pixel[0, 1])}, {int(pixel[0, 0])}), true depth {gt:.1f} mm; "
      f"0.5 px of displacement = {half_px:.2f} mm of depth")

# %%
span = 8 * 2 * half_px  # +-8 px around the truth
dense = torch.linspace(float(gt) - span, float(gt) + span, 641, dtype=torch.float64)[None]
cost_dense = patch_cost(pixel, dense)[0]
proj, _ = project_reference_rays(one_px, srcs1, dense)
pos = proj[0, :, 0, 0]
along = ((pos - pos[0]) * (pos[-1] - pos[0]) / (pos[-1] - pos[0]).norm()).sum(-1)
warped_px, _ = warp_to_reference(scene.images[src_id].double()[None], one_px, srcs1, dense)

fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.6), layout="constrained")
for ch, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
    a.plot(along, warped_px[0, ch, :, 0, 0], color=colour, lw=1)
crossings = np.floor(pos.numpy()).astype(int)
edges = np.nonzero((np.diff(crossings, axis=0) != 0).any(1))[0]
for e in edges:
    a.axvline(float(along[e]), color="0.85", lw=0.6, zorder=0)
a.set_xlabel("position along the epipolar line [source px]")
a.set_ylabel("sampled source colour (R, G, B)")
a.set_title("bilinear sampling: straight pieces between pixel-grid crossings (grey)",
            fontsize=9)
b.plot(dense[0], cost_dense, "-", color="0.6", lw=3, label="0.025 px steps (dense)")
for step_px, style in ((0.5, "o-"), (3.0, "s--")):
    n = int(8 / step_px)
    d = (gt + torch.arange(-n, n + 1, dtype=torch.float64) * 2 * half_px * step_px + 0.37
         * half_px)[None]
    b.plot(d[0], patch_cost(pixel, d)[0], style, ms=4, lw=1, label=f"{step_px:g} px steps")
b.axvline(float(gt), color="tab:red", ls=":", label="true depth")
b.set_xlabel("depth [mm]")
b.set_ylabel("variance cost")
b.set_title("the cost of one pixel's 5x5 patch", fontsize=9)
b.legend(fontsize=7)
plt.show()

# %% [markdown]
# The left panel is the whole story of bilinear sampling: between two pixel-grid crossings
# the sampled colour is a straight blend of the same four source pixels. Samples much closer
# than half a pixel lie on the same straight pieces, so they are predictable from their
# neighbours; the 0.5 px samples (right) already trace the dense cost curve and find its
# minimum, while 3 px steps can step right over it.
#
# ## 2. How accuracy depends on the sampling step
#
# Now for 120 textured pixels: sample each pixel's cost with a step of `s` px (random phase),
# take the best sample, refine it with a parabola through its neighbours (what a soft-argmax
# does in spirit) and measure the depth error, in pixels of image displacement.

# %%
gen = np.random.default_rng(0)
pixels = cand[gen.choice(len(cand), 120, replace=False)]
n_px = len(pixels)
gts = scene.depths[0][pixels[:, 0], pixels[:, 1]].double()
_, px_cams, src_cams = patch_cameras(pixels)
half = depth_interval_for_pixel_shift(gts.view(-1, 1, 1), px_cams, src_cams, pixels=0.5)[:, 0, 0]
phase = torch.rand(n_px, dtype=torch.float64)
rows = []
for step_px in (0.1, 0.25, 0.5, 1.0, 2.0, 4.0):
    n = int(8 / step_px)
    k = torch.arange(-n, n + 1, dtype=torch.float64)
    depths = gts[:, None] + (k[None] + phase[:, None]) * (2 * half * step_px)[:, None]
    c = patch_cost(pixels, depths)
    i = c.argmin(1).clamp(1, depths.shape[1] - 2)
    c0, c1, c2 = (c.gather(1, (i + o)[:, None])[:, 0] for o in (-1, 0, 1))
    curv = c0 - 2 * c1 + c2
    offset = torch.where(curv > 1e-12, 0.5 * (c0 - c2) / curv, torch.zeros_like(curv))
    best = depths.gather(1, i[:, None])[:, 0] + offset.clamp(-1, 1) * 2 * half * step_px
    err_px = ((best - gts) / (2 * half)).abs()
    rows.append((step_px, depths.shape[1], float(err_px.median()),
                 float((err_px < 0.5).double().mean())))
print("step [px]  samples  median error [px]  share within 0.5 px")
for step_px, m, med, share in rows:
    print(f"{step_px:9.2f}  {m:7d}  {med:17.3f}  {share:19.2f}")

# %% tags=["figure-sampling_accuracy"]
fig, ax = plt.subplots(figsize=(5.5, 3.4), layout="constrained")
ax.plot([r[0] for r in rows], [r[2] for r in rows], "o-")
ax.axvline(0.5, color="k", ls=":", lw=1)
ax.set_xscale("log", base=2)
ax.set_xlabel("sampling step along the epipolar line [px]")
ax.set_ylabel("median depth error [px]")
ax.set_title("finer than ~0.5 px buys nothing", fontsize=10)
plt.show()

# %% [markdown]
# The error is flat for every step up to about half a pixel and grows beyond: sampling more
# densely than 0.5 px costs time and memory and gains nothing.
#
# ## 3. Interval and plane count at each pyramid level (DTU-like rig)
#
# DTU's cameras have a focal length of about 2892 px at 1600 px width, and its depth range is
# 425-935 mm. Build that rig at 640x480 from the synthetic scene's poses and ask, per level,
# how many fronto-parallel planes give 0.5 px spacing (`num_depth_planes`, averaging the
# epipolar segment length over pixels and source views).

# %%
DTU_RANGE = (425.0, 935.0)


def dtu_rig(width: int, height: int) -> Camera:
    """(V,) cameras: the scene's poses with DTU's focal length and a centred principal point."""
    f = DTU_FOCAL * width / 1600
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]],
                     dtype=torch.float64)
    return Camera(K.expand(scene.num_views, 3, 3), scene.extrinsics, height, width)


rig = dtu_rig(640, 480)
sources = [rig[j:j + 1] for j in range(1, scene.num_views)]
table = viz.sampling_table(rig[0:1], sources, *DTU_RANGE, levels=4)
print("level   size     planes  interval [mm]")
for r in table:
    print(f"{r['level']:5d}  {r['width']:4d}x{r['height']:<4d} {r['planes']:6d}  "
          f"{r['interval']:12.2f}")

# %% tags=["figure-sampling_vs_resolution"]
fig = viz.plot_sampling_vs_resolution(rig[0:1], sources, *DTU_RANGE, levels=4)
display(fig)

# %% [markdown]
# Each halving of the resolution halves the displacement of a given depth step and so halves
# the planes needed: a full-resolution sweep at 640x480 would need several hundred planes,
# the 80x60 coarsest level only about 40. That is why CVP-MVSNet sweeps planes only at the
# coarsest level and refines with a few residual hypotheses per level (tutorial 2).
#
# ## 4. How `plan_pyramid` and `num_depth_planes` choose the paper's settings
#
# `plan_pyramid` picks the number of levels that brings the coarsest level nearest 80x64;
# `num_depth_planes` then gives the coarse plane count for 0.5 px spacing there.

# %%
print("input       levels  coarsest  planes@0.5px  planes@0.25px")
for width, height in ((160, 128), (640, 480), (800, 576), (1600, 1184)):
    levels = plan_pyramid(height, width)
    r = dtu_rig(width, height)
    s = 0.5 ** (levels - 1)
    coarse = r.scale(s)
    lo, hi = (torch.tensor([v], dtype=torch.float64) for v in DTU_RANGE)
    srcs_c = [coarse[j:j + 1] for j in range(1, scene.num_views)]
    m_half = int(num_depth_planes(coarse[0:1], srcs_c, lo, hi, pixel_interval=0.5)[0])
    m_quarter = int(num_depth_planes(coarse[0:1], srcs_c, lo, hi, pixel_interval=0.25)[0])
    print(f"{width:4d}x{height:<5d} {levels:6d}  {coarse.width:3d}x{coarse.height:<4d} "
          f"{m_half:12d}  {m_quarter:13d}")

# %% [markdown]
# The levels match the paper exactly (160x128: 2, 640x480 and 800x576: 4, 1600x1184: 5).
# The coarse plane count at 0.5 px comes out at about 40-50 for every input size, because
# the coarsest level is always about 80x64: the paper trains with 48 planes (0.5 px) and evaluates
# with 96 (about 0.25 px, a safety margin for wider baselines). These numbers depend on the
# rig: with your own cameras, run `cvptools plan --size WxH` or `num_depth_planes` on them.
