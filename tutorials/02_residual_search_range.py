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
# # Tutorial 2: residual search ranges
#
# Below its coarsest level CVP-MVSNet does not sweep planes. Each pixel keeps the upsampled
# depth $d_p$ of the coarser level and searches only a small range around it. The range is
# defined in the *source images* (docs/design.md section 1, item 6): project the pixel's 3D point
# into a source view, step $\pm 2$ px along the epipolar line, and intersect the two stepped
# pixels' rays with the reference ray. The two depths bound the span $s_p$, and the $M = 8$
# residual hypotheses $d_p + m\, s_p / M$, $m = -4 \dots 3$, are then 0.5 px apart: exactly
# the spacing tutorial 1 found to be enough.
#
# This tutorial draws that rule on renderings of a synthetic scene at every pyramid level,
# maps the per-pixel range, shows how it shrinks from coarse to fine, and compares the ways
# of combining several source views.

# %%
import warnings

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from cvptools import viz
from cvptools.data.synthetic import make_scene
from cvptools.geometry import residual_search_range
from cvptools.layers import upsample_depth
from cvptools.losses import depth_pyramid

warnings.filterwarnings("ignore", message="IProgress not found")  # tqdm without ipywidgets
scene = make_scene(5, width=160, height=128, num_views=5, point_spacing=None)
cams = scene.cameras(torch.float64)
order = [j for j, _ in scene.pairs[0]]  # source views of view 0, best first
ref = cams[0:1]
srcs = [cams[j:j + 1] for j in order]
depth = scene.depths[0].double()
print("source views, best first:", order)

# %% [markdown]
# ## 1. The ±2 px rule on the images
#
# Three reference pixels (crosses, left) and, in the best source view (right), their
# epipolar lines, the projections of their true 3D points (white dots) and the ±2 px
# segments (thick, outlined; only 4 px long, so small at this scale: zoomed below).

# %%
pixels = np.array([[52.0, 70.0], [100.0, 40.0], [120.0, 96.0]])
fig = viz.plot_epipolar_search(scene.images[0], scene.images[order[0]], pixels, depth, ref,
                               srcs[0], pixel_radius=2.0)
display(fig)

# %% [markdown]
# The first point at each level of a 3-level pyramid, zoomed to ±10 px around its
# projection, now with the projections of the 8 residual hypotheses (white ticks, 0.5 px
# apart). The segment is always 4 px long in that level's pixels, so it covers twice the
# scene, and twice the depth, at each coarser level.

# %% tags=["figure-epipolar_pyramid"]
fig = viz.plot_epipolar_search_pyramid(scene.images[0], scene.images[order[0]], pixels[0],
                                       depth, ref, srcs[0], levels=3, num_hypotheses=8,
                                       zoom=10)
display(fig)

# %%
res = [viz.epipolar_search(tuple(0.5**lv * (pixels[0] + 0.5) - 0.5), depth[70, 52],
                           ref[0].scale(0.5**lv), srcs[0][0].scale(0.5**lv))
       for lv in range(3)]
for lv, r in enumerate(res):
    print(f"level {lv}: depth {r.depth[0]:.1f} mm, ±2 px -> [{r.lower[0]:.1f}, "
          f"{r.upper[0]:.1f}] mm, span {r.span[0]:.1f} mm, hypotheses "
          f"{r.span[0] / 8:.2f} mm apart")

# %% [markdown]
# Note the asymmetry: the far bound is further from the depth than the near one, since
# depth grows like $1/\text{disparity}$. The hypotheses themselves are placed symmetrically
# around $d_p$ with spacing $s_p / M$ (docs/design.md section 1, item 5).
#
# ## 2. The per-pixel range map
#
# `plot_search_range_map` runs `residual_search_range` on every pixel of each level (depths
# from the ground-truth depth pyramid, averaged over the four source views): the span $s_p$
# and the hypothesis spacing $s_p / M$, in mm.

# %% tags=["figure-search_range_map"]
fig = viz.plot_search_range_map(depth, ref, srcs, pixel_radius=2.0, num_hypotheses=8,
                                levels=3)
display(fig)

# %% [markdown]
# The span grows with depth (far pixels move less per mm) and is largest where the baseline
# to the source views is seen most end-on. Sky pixels have no depth and no range (grey).
#
# ## 3. Shrinking from coarse to fine

# %%
per_level = viz.search_range_pyramid(depth, ref, srcs, levels=3)
print("level   size     mean span [mm]  median spacing [mm]  ratio to the finer level")
spans = []
for lv, (d_l, rng) in enumerate(per_level):
    s = rng.span[0][rng.valid[0]]
    spans.append(float(s.mean()))
    h, w = d_l.shape
    ratio = f"{spans[-1] / spans[-2]:.2f}" if lv else "-"
    print(f"{lv:5d}  {w:4d}x{h:<4d} {spans[-1]:14.2f}  {float(s.median()) / 8:19.2f}  {ratio:>8}")

# %% [markdown]
# Each finer level halves the range (the pixel halves), so after $L$ refinements the search
# has narrowed by $2^L$ while every level tests the same 8 hypotheses.
#
# Is the range wide enough? At level 0 the network searches around the *upsampled* coarse
# estimate, not the truth. Taking the level-1 ground truth, upsampling it like the network
# does (`upsample_depth`), and checking whether the true depth lies inside
# $d_p \pm s_p / 2$:

# %%
(d0, ok0), (d1, ok1) = depth_pyramid(depth[None], None, 2)
up = upsample_depth(torch.where(ok1, d1, d1[ok1].mean()))
rng0 = residual_search_range(up, ref, srcs)  # a list of (1,) source cameras works too
half = rng0.span / 2
inside = ((depth[None] - up).abs() <= half) & ok0 & rng0.valid
valid = ok0 & rng0.valid
print(f"true depth inside d_p ± s_p/2 for {float(inside.sum() / valid.sum()):.1%} of pixels")
err_px = ((depth[None] - up).abs() / (rng0.span / 4))[valid]  # in px (s_p covers 4 px)
print(f"upsampling error: median {float(err_px.median()):.2f} px, 95th percentile "
      f"{float(err_px.quantile(0.95)):.2f} px")

# %% [markdown]
# Almost every pixel's truth lies inside the searched range; the exceptions sit on depth
# edges, where upsampling blends foreground and background. Those are the pixels whose
# error the next level cannot fully repair.
#
# ## 4. Combining source views: mean, min or max
#
# Every source view gives its own bounds. `residual_search_range(..., reduction=...)`
# averages the bounds (`"mean"`, the default), or takes the view with the narrowest
# (`"min"`) or widest (`"max"`) span. Narrow means fine steps in the view with the widest
# baseline (most informative view, but the other views are then sampled more densely than
# 0.5 px); wide means at least 0.5 px in every view (a safe, coarser search).

# %%
stats = {}
for reduction in ("mean", "min", "max"):
    r = residual_search_range(depth[None], ref, srcs, reduction=reduction)
    s = r.span[0][r.valid[0] & (depth > 0)]
    stats[reduction] = s
    print(f"{reduction:>4}: span mean {float(s.mean()):6.2f} mm, min {float(s.min()):6.2f}, "
          f"max {float(s.max()):6.2f}")
per_view = []
for j, s_cam in zip(order, srcs):
    r = residual_search_range(depth[None], ref, s_cam)
    per_view.append(r.span[0][r.valid[0] & (depth > 0)].mean())
    print(f"  view {j} alone: mean span {float(per_view[-1]):6.2f} mm")

# %%
fig, ax = plt.subplots(figsize=(6.5, 3.4), layout="constrained")
bins = np.linspace(0, float(stats["max"].quantile(0.99)), 60)
for reduction, colour in (("min", "tab:blue"), ("mean", "tab:green"), ("max", "tab:red")):
    ax.hist(stats[reduction].numpy(), bins=bins, histtype="step", lw=1.5, color=colour,
            label=f"{reduction} (mean {float(stats[reduction].mean()):.1f} mm)")
ax.set_xlabel("search span s_p at level 0 [mm]")
ax.set_ylabel("pixels")
ax.set_title("how the source views are combined", fontsize=10)
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# The spans of the different views differ by a factor of a few (their baselines differ), so
# the choice matters: `"min"` searches most finely but may put the true depth outside the
# range when the coarse estimate is off; `"max"` is the most robust. CVP-MVSNet's
# `CVPConfig(range_reduction=...)` exposes the choice; the default `"mean"` sits in between.
