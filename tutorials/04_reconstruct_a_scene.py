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
# # Tutorial 4: reconstruct a scene
#
# The previous tutorials looked inside the method; this one uses `cvptools` as a tool, end
# to end, on a scene with exact ground truth:
#
# 1. write a held-out synthetic scene to disk in the MVSNet layout;
# 2. reconstruct it with one command, `cvptools reconstruct` (depth inference, fusion into a
#    point cloud, evaluation), then do the same from Python;
# 3. look at the depth and confidence maps against the ground truth;
# 4. render the fused point cloud;
# 5. read the metrics: depth-map errors and the DTU point-cloud protocol;
# 6. point the same commands at DTU, Tanks and Temples, a COLMAP model, or the released
#    CVP-MVSNet checkpoint.
#
# It uses the bundled weights `cvptools/weights/cvp_synthetic.pt`, trained on synthetic
# scenes only on a CPU (how, and their accuracy on held-out scenes:
# `cvptools/weights/README.md`). **The numbers below are measured on this run**: they say
# how those weights do on this small scene, not how accurate CVP-MVSNet is. Rerun the
# tutorial with other weights (`--weights`, `load_model(path)`) to see theirs.
#
# It runs on a CPU in a couple of minutes (160x128 images, 8 views).

# %%
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Image, display

from cvptools import viz
from cvptools.data import MVSScene, read_pfm, read_ply_points
from cvptools.data.synthetic import TEST_SEEDS, write_scene
from cvptools.geometry import Camera
from cvptools.pipeline import InferSettings, ReconstructSettings, load_model, reconstruct_scene
from cvptools.pipeline.evaluate import format_table

warnings.filterwarnings("ignore", message="IProgress not found")  # tqdm without ipywidgets
# Everything goes to a temporary folder (set CVPTOOLS_TUTORIAL_DIR to keep the results).
KEEP = "CVPTOOLS_TUTORIAL_DIR" in os.environ
WORK = Path(os.environ["CVPTOOLS_TUTORIAL_DIR"]) if KEEP else Path(
    tempfile.mkdtemp(prefix="cvptools_tutorial4_"))
WORK.mkdir(parents=True, exist_ok=True)
# A temporary folder is removed at the end of the page; its name says nothing, so only a
# kept folder is printed.
print("working folder:", WORK if KEEP else "a temporary folder, removed at the end")

# %% [markdown]
# ## 1. A scene on disk
#
# `write_scene` renders a procedural DTU-like scene (`cvptools.data.synthetic`: mm units,
# depths of about 450-950 mm, cameras on a sphere cap) and writes it as any MVSNet-layout
# dataset is stored: `images/`, `cams/{id:08d}_cam.txt` (world-to-camera extrinsics,
# intrinsics in pixels, depth range), `pair.txt` (best source views per view), plus the
# ground truth `depths/`, `masks/`, `points.ply` and `scene.json` (seed, size and the
# evaluation box `bounds`).
#
# The seed is taken from `TEST_SEEDS`, a range no training or validation scene comes from,
# so the network has never seen this scene. The ground-truth cloud is sampled on a 1 mm
# grid (`point_spacing`, default 0.5 mm, which takes three times longer to generate): at
# this resolution a pixel covers about 2 mm of surface, and a point on the surface is
# never more than 0.7 mm from a grid point.

# %%
SEED = TEST_SEEDS[0]
SCENE = WORK / "scenes" / f"test_{SEED}"
OUT = WORK / "recon"
t0 = time.perf_counter()
write_scene(SCENE, SEED, width=160, height=128, num_views=8, point_spacing=1.0)
print(f"scene written in {time.perf_counter() - t0:.0f} s:")
for sub in sorted(SCENE.iterdir()):
    n = len(list(sub.iterdir())) if sub.is_dir() else None
    print(f"  {sub.name}{'/' if n is not None else ''}"
          + (f"  ({n} files)" if n is not None else f"  ({sub.stat().st_size // 1024} KiB)"))
scene = MVSScene(SCENE)
dmin, dmax = scene.depth_range(0)
print(f"{scene.num_views} views; view 0: depths {dmin:.0f}-{dmax:.0f} mm, best sources "
      f"{scene.source_views(0, 4)}")

# %%
fig, axes = plt.subplots(2, 4, figsize=(8, 3.4), layout="constrained")
for vid, ax in zip(scene.view_ids, axes.flat):
    ax.imshow(scene.load_image(vid).permute(1, 2, 0).numpy())
    ax.set_title(f"view {vid}", fontsize=9)
    ax.set_axis_off()
plt.show()

# %% [markdown]
# ## 2. Reconstruct it from the command line
#
# `cvptools reconstruct SCENE_OR_DATASET --out OUT` chains the three stages that also exist
# as separate commands:
#
# | stage | command | writes |
# |---|---|---|
# | depth inference | `cvptools infer` | `OUT/{scene}/depth_est/*.pfm`, `confidence/*.pfm`, `previews/`, and the images and cameras at inference size |
# | fusion | `cvptools fuse` | `OUT/{scene}.ply`: points kept where the depth maps of several views agree |
# | evaluation | `cvptools evaluate` | `OUT/{scene}/metrics.json`, error-coloured clouds in `OUT/{scene}/eval/` |
#
# Evaluation happens only where ground truth exists: `depths/` for the depth maps,
# `points.ply` with `scene.json` (synthetic scenes) or `--dtu-eval` (DTU) for the cloud.
# For scenes with a `scene.json` the fusion uses the `synthetic` threshold preset (see
# `--preset` in `cvptools fuse --help`).
#
# `--threshold` is the distance (mm) under which a point counts as correct in the f-score.
# DTU's usual 0.5 mm is meant for 1600x1200 images; at 160x128 one pixel covers about 2 mm
# of surface, so this tutorial uses 2 mm. `--planes` sets the depth planes of the coarse
# plane sweep: the default 96 is the paper's setting for DTU at full resolution, while at
# this input's coarsest level (80x64) the 0.5 px rule of tutorial 1 asks for only about
# 20-30 (`cvptools plan SCENE` prints the count from the scene's cameras); 48, the count the
# bundled weights were trained with, is plenty and halves the work of the sweep. With no
# `--weights` the bundled weights are used; `--device auto` (the default) picks a GPU when
# there is one.

# %%
# Paths relative to the working folder, where the command runs.
cmd = ["cvptools", "reconstruct", str(SCENE.relative_to(WORK)), "--out",
       str(OUT.relative_to(WORK)), "--planes", "48", "--threshold", "2", "--quiet"]
print("$", shlex.join(cmd))
t0 = time.perf_counter()
# `python -m cvptools` is the same program as the `cvptools` script, in this interpreter.
proc = subprocess.run([sys.executable, "-m", *cmd], cwd=WORK, capture_output=True, text=True)
print(proc.stdout)
if proc.returncode:
    raise RuntimeError(f"cvptools reconstruct failed ({proc.returncode}):\n{proc.stderr}")
print(f"({time.perf_counter() - t0:.0f} s)")
# The inference settings and timings are recorded in OUT/{scene}/infer.json.
timing = json.loads((OUT / scene.name / "infer.json").read_text())["timing"]

# %% [markdown]
# What it left in `OUT`:

# %%
for p in sorted(OUT.rglob("*")):
    depth = len(p.relative_to(OUT).parts)
    if p.is_file() and depth <= 2:
        print(f"  {p.relative_to(OUT)}  ({p.stat().st_size // 1024} KiB)")
    elif p.is_dir() and depth == 2:
        print(f"  {p.relative_to(OUT)}/  ({len(list(p.iterdir()))} files)")

# %% [markdown]
# ## 3. The same from Python
#
# `cvptools.pipeline` holds the functions behind the commands: `load_model` (the bundled
# weights by default, or `load_model("released.ckpt", legacy=True)`), `infer_scene`,
# `fuse_depth_maps`, `evaluate_depth_dir`, `evaluate_point_cloud`, and `reconstruct_scene`
# for all of them. Inference is *resumable*: a view whose depth and confidence files exist is
# skipped, so this call reuses the command's depth maps and only fuses and evaluates again.
# The settings must be the command's (the model's configuration is recorded in
# `infer.json`): with others, e.g. another `planes` or `num_views`, it refuses to mix
# results and asks for `overwrite=True` (recompute) or another output folder.

# %%
device = "cuda" if torch.cuda.is_available() else "cpu"
model = load_model(planes=48, device=device)  # bundled weights, pyramid levels "auto"
t0 = time.perf_counter()
settings = ReconstructSettings(InferSettings(num_views=5, progress=False), threshold=2.0)
report = reconstruct_scene(SCENE, OUT, model, settings)
inf = report.inference
print(f"{len(inf.computed)} views computed, {len(inf.skipped)} reused; input "
      f"{inf.plan.size[1]}x{inf.plan.size[0]} px, {inf.plan.levels} pyramid levels")
print(f"fusion: {report.num_points} points in {report.fuse_seconds:.1f} s "
      f"(thresholds {report.extra['fusion']})")
print(f"({time.perf_counter() - t0:.0f} s)")

# %% [markdown]
# ## 4. Depth and confidence maps
#
# Each view's depth map is a PFM of camera-frame depth in the scene unit (mm) at inference
# resolution; the confidence is the probability mass the network puts on the four depth
# hypotheses around its estimate (0-1). 160x128 is divisible by $2^2$, so the inference
# grid is the image grid and the ground truth compares pixel for pixel (for other sizes
# `cvptools evaluate` resizes and crops the ground truth as the images were).

# %%
RES = OUT / scene.name


def load_view(vid: int):
    """Estimated depth, confidence and ground truth (H, W) of one view."""
    est = read_pfm(RES / "depth_est" / f"{vid:08d}.pfm")
    conf = read_pfm(RES / "confidence" / f"{vid:08d}.pfm")
    return est, conf, scene.load_depth(vid).numpy()


views = [0, 4]
fig, axes = plt.subplots(len(views), 4, figsize=(15, 3.2 * len(views)), layout="constrained")
for row, vid in zip(axes, views):
    est, conf, gt = load_view(vid)
    ok = gt > 0
    lo, hi = float(gt[ok].min()), float(gt[ok].max())  # one colour range for both maps
    viz.plot_depth(est, ax=row[0], vmin=lo, vmax=hi, title=f"view {vid}: estimated depth")
    viz.plot_depth(gt, ax=row[1], vmin=lo, vmax=hi, title="ground-truth depth")
    viz.plot_error(est, gt, ax=row[2])
    viz.plot_confidence(conf, ax=row[3])
plt.show()

# %% [markdown]
# A confidence map is useful when the error falls as the confidence rises: fusion's
# `--conf` threshold relies on that. Pooling the pixels of all views by confidence measures
# whether it holds for the weights in use:

# %%
est_all, conf_all, gt_all = (np.concatenate([a.ravel() for a in arrays]) for arrays in
                             zip(*(load_view(v) for v in scene.view_ids)))
ok = (gt_all > 0) & np.isfinite(est_all)
err, c = np.abs(est_all[ok] - gt_all[ok]), conf_all[ok]
edges = [0.0, 0.25, 0.5, 0.75, 0.9, 1.0001]
rows = {}
for a, b in zip(edges[:-1], edges[1:]):
    sel = (c >= a) & (c < b)
    if sel.any():
        rows[f"conf {a:.2f}-{min(b, 1):.2f}"] = {
            "share": 100 * sel.mean(), "mae": err[sel].mean(),
            "w2": 100 * (err[sel] < 2).mean()}
print(format_table(rows, [("share", "pixels [%]", ".1f"), ("mae", "MAE [mm]", ".2f"),
                          ("w2", "< 2 mm [%]", ".1f")]))

# %% [markdown]
# ## 5. The fused point cloud
#
# `OUT/{scene}.ply` is a binary PLY with positions, normals and colours. Fusion keeps a
# pixel when its confidence passes `--conf` and at least `--min-views` source views agree
# with it (reprojection within `--reproj-px`, depth within `--rel-depth`); agreeing depths
# are averaged.
#
# `viz.render_point_cloud_png` renders off-screen with pyvista and falls back to matplotlib
# where no OpenGL context can be made. Given a `view` camera, the picture is exactly that
# pinhole camera's view, so the cloud can be compared with the photograph and with the
# ground-truth cloud `points.ply` from the same viewpoint.

# %%
pts, rgb, _ = read_ply_points(OUT / f"{scene.name}.ply")
gt_pts, gt_rgb, _ = read_ply_points(SCENE / "points.ply")
print(f"fused cloud: {len(pts)} points; ground truth: {len(gt_pts)} points")
cam0 = scene.load_camera(0)
pics = {"reference image": None}
if len(pts):
    pics["fused cloud"] = viz.render_point_cloud_png(
        WORK / "fused.png", pts, colors=rgb, view=cam0.scale(3), point_size=3)
pics["ground-truth cloud"] = viz.render_point_cloud_png(
    WORK / "gt.png", gt_pts, colors=gt_rgb, view=cam0.scale(3), point_size=2)
fig, axes = plt.subplots(1, len(pics), figsize=(3.6 * len(pics), 2.9), layout="constrained")
for ax, (name, png) in zip(axes, pics.items()):
    img = (scene.load_image(0).permute(1, 2, 0).numpy() if png is None
           else plt.imread(png))
    ax.imshow(img)
    ax.set_title(name, fontsize=10)
    ax.set_axis_off()
plt.show()

# %% [markdown]
# From further away, with the cameras drawn as frustums: a camera of our own, beside the
# rig, looking at the middle between the cameras and the cloud (`Camera` takes any
# intrinsics and world-to-camera extrinsics). The evaluation also wrote two clouds coloured
# by each point's distance to the other cloud, `eval/cloud_accuracy.ply` (the thinned
# reconstruction against the ground truth) and `eval/cloud_completeness.ply` (the ground
# truth against the reconstruction).

# %%
def look_at(eye, target, width: int, height: int, focal: float) -> Camera:
    """A pinhole camera at ``eye`` (mm) looking at ``target``, world z up, OpenCV axes."""
    eye, target = np.asarray(eye, dtype=float), np.asarray(target, dtype=float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])  # rows: camera x (right), y (down), z (forward)
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, -R @ eye
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    return Camera(torch.tensor(K), torch.tensor(E), height, width)


cams = [scene.load_camera(v) for v in scene.view_ids]
centres = torch.stack([c.centers for c in cams]).double().numpy()
middle = (centres.mean(0) + gt_pts.mean(0)) / 2
side = np.array([1.0, -0.3, 0.25]) / np.linalg.norm([1.0, -0.3, 0.25])
beside = look_at(middle + 1500 * side, middle, 640, 480, focal=1250.0)
clouds = {"ground truth, cameras": (gt_pts, gt_rgb)}
if len(pts):
    clouds = {"fused cloud, cameras": (pts, rgb), **clouds}
fig, axes = plt.subplots(1, len(clouds), figsize=(4.4 * len(clouds), 3.4),
                         layout="constrained", squeeze=False)
for i, (ax, (name, (xyz, colour))) in enumerate(zip(axes[0], clouds.items())):
    png = viz.render_point_cloud_png(WORK / f"beside_{i}.png", xyz, colors=colour,
                                     cameras=cams, view=beside, frustum_depth=80, point_size=2)
    ax.imshow(plt.imread(png))
    ax.set_title(name, fontsize=10)
    ax.set_axis_off()
plt.show()

# %%
acc_pts, acc_rgb, _ = read_ply_points(RES / "eval" / "cloud_accuracy.ply")
if len(acc_pts):
    vmax = 4 * report.cloud["threshold"]  # the colour scale evaluate_point_cloud used
    print(f"eval/cloud_accuracy.ply from view 0: distance to the ground truth, 0-{vmax:g} mm "
          "(turbo colour map; grey: outside the evaluation box)")
    png = viz.render_point_cloud_png(WORK / "accuracy.png", acc_pts, colors=acc_rgb,
                                     view=cam0.scale(3), point_size=3)
    display(Image(filename=str(png)))

# %% [markdown]
# ## 6. The metrics
#
# **Depth maps** (every view, pixels with valid ground truth pooled): mean absolute error
# (MAE), the share of pixels within 1, 2 and 4 mm (a missing estimate counts as a miss),
# and the coverage (share of pixels with an estimate).
#
# **Point cloud**, DTU's protocol: the cloud is thinned to a 0.2 mm minimum spacing;
# *accuracy* is the mean distance of its points (inside the evaluation box) to the ground
# truth, *completeness* the mean distance of the ground-truth points to the reconstruction,
# *overall* their mean; precision and recall are the shares within `--threshold`, and the
# f-score is their harmonic mean. Distances of 20 mm or more (`--max-dist`) are dropped
# from the two means as outliers, so a poor reconstruction can still show a moderate
# accuracy: the "used" counts below say how many points entered each mean.

# %%
d, cl = report.depth, report.cloud
print(format_table(
    {"depth maps": {"mae": d["mae"], "w1": 100 * d["within_1"], "w2": 100 * d["within_2"],
                    "w4": 100 * d["within_4"], "cov": 100 * d["coverage"]}},
    [("mae", "MAE [mm]", ".2f"), ("w1", "< 1 mm [%]", ".1f"), ("w2", "< 2 mm [%]", ".1f"),
     ("w4", "< 4 mm [%]", ".1f"), ("cov", "coverage [%]", ".1f")]))
print()
if cl is not None:
    t = cl["threshold"]
    print(format_table(
        {"point cloud": {k: cl[k] for k in ("accuracy", "completeness", "overall")}
         | {k: 100 * cl[k] for k in ("precision", "recall", "fscore")}},
        [("accuracy", "acc [mm]", ".3f"), ("completeness", "comp [mm]", ".3f"),
         ("overall", "overall [mm]", ".3f"), ("precision", f"prec@{t:g} [%]", ".1f"),
         ("recall", f"recall@{t:g} [%]", ".1f"), ("fscore", f"f@{t:g} [%]", ".1f")]))
    print(f"\naccuracy used {cl['num_acc_used']} of {cl['num_in_mask']} in-box points "
          f"(of {cl['num_reduced']} after thinning); completeness used "
          f"{cl['num_comp_used']} of {cl['num_above_plane']} ground-truth points")
else:
    print("no point-cloud metrics (empty reconstruction?)")

# %% [markdown]
# The same numbers are in `OUT/{scene}/metrics.json` (`OUT/metrics.json` holds every
# scene and the means over scenes), and the evaluation can be rerun on its own, e.g. with
# another threshold (run in the working folder):
#
# ```bash
# cvptools evaluate --depth recon/test_20000                     # depth maps, per view
# cvptools evaluate --ply recon/test_20000.ply --scene scenes/test_20000 --threshold 4 \
#     --json metrics_4mm.json
# ```

# %%
metrics = json.loads((RES / "metrics.json").read_text())
print("metrics.json:", ", ".join(sorted(metrics)))
# (the inference timing is the command's: the last run reused every view)
print(f"inference {timing['seconds_per_view']:.2f} s/view on {timing['device']}, fusion "
      f"{metrics['fuse_seconds']:.1f} s, evaluation {metrics['eval_seconds']:.1f} s")

# %% [markdown]
# ## 7. Your own data
#
# Every command reads the MVSNet layout (`images/`, `cams/`, `pair.txt` per scene), one
# scene or a folder of scenes, so the steps above carry over unchanged. Check the flags with
# `cvptools COMMAND --help` (or the [CLI reference](../cli.md)).
#
# ### DTU
#
# The MVSNet-preprocessed test set (`DTU_TEST_ROOT/scan1/{images,cams,pair.txt}`, ...) at its
# full 1600x1200 is cropped to 1600x1184 (centred) and run with 5 pyramid levels; `--size`
# resizes first, e.g. `--size 800x600` on a small GPU. Fusion uses the `dtu` preset by
# default. DTU's evaluation data (`SampleSet/MVS Data`, holding `Points/stl/` and
# `ObsMask/`) gives accuracy, completeness and overall as DTU's protocol defines them
# (observation masks, ground plane), and the f-score at `--threshold` (default 0.5 mm):
#
# ```bash
# cvptools infer DTU_TEST_ROOT --out OUT                    # every scan*/ folder, resumable
# cvptools fuse OUT/scan1 --out OUT/mvsnet001_l3.ply       # once per scan
# cvptools evaluate --dtu-root "SampleSet/MVS Data" --recon-dir OUT --scans 1 \
#     --pattern "mvsnet{scan:03d}_l3.ply" --json OUT/dtu.json
# ```
#
# or all at once, the clouds then named `OUT/scan{n}.ply` and the metrics of every scan and
# their mean in `OUT/metrics.json`:
#
# ```bash
# cvptools reconstruct DTU_TEST_ROOT --out OUT --dtu-eval "SampleSet/MVS Data"
# ```
#
# (`cvptools evaluate --dtu-root ... --recon-dir OUT` evaluates these clouds with the default
# `--pattern`: it reads `scan{n}.ply`, else MVSNet's `mvsnet{n:03d}_l3.ply` as above.)
#
# Without `--scans` the evaluation runs the 22 standard test scans. Several GPUs share the
# views of each scene under torchrun: `torchrun --nproc_per_node 4 -m cvptools infer ...`.
#
# ### Tanks and Temples
#
# The MVSNet-preprocessed scenes (`TNT_ROOT/intermediate/Family/{images,cams,pair.txt}`, ...)
# have no public ground truth, so only inference and fusion run; the `tanks` preset keeps
# lower-confidence pixels and asks for more agreeing views:
#
# ```bash
# cvptools reconstruct TNT_ROOT/intermediate --out OUT --preset tanks
# ```
#
# ### A COLMAP model
#
# Undistort first (only PINHOLE and SIMPLE_PINHOLE cameras are accepted), convert, then
# reconstruct. The converter takes each view's depth range from the sparse points and picks
# the source views from their shared points:
#
# ```bash
# colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path DENSE
# cvptools colmap2mvs DENSE/sparse DENSE/images MY_SCENE
# cvptools reconstruct MY_SCENE --out OUT
# ```
#
# COLMAP's unit is arbitrary, so distance thresholds in scene units (such as
# `cvptools evaluate --threshold`) need that scale in mind; fusion's thresholds (pixels and
# relative depth) do not depend on it.
#
# ### The released CVP-MVSNet checkpoint
#
# `--weights` takes a checkpoint of the released CVP-MVSNet code as well as cvptools' own;
# `--legacy` runs it with the released implementation's numerics (released checkpoints get
# them by default) and its own plane count:
#
# ```bash
# cvptools reconstruct DTU_TEST_ROOT --out OUT --weights released.ckpt --legacy \
#     --dtu-eval "SampleSet/MVS Data"
# cvptools convert-checkpoint released.ckpt released.pt     # optional: a cvptools .pt file
# ```
#
# In Python: `load_model("released.ckpt", legacy=True)`.

# %%
if not KEEP:  # the outputs were only for this page
    shutil.rmtree(WORK, ignore_errors=True)
