"""Reconstruction of real photo sets (Strecha fountain-P11, Middlebury temple and dino rings).

Each set is imported (``cvptools.data.strecha`` / ``cvptools.data.middlebury``), reconstructed
with the bundled weights (``reconstruct_scene``: inference with ``--views`` views per
reference, fusion), and measured without ground truth (``cvptools.pipeline.consistency``):
seconds per view, geometric consistency (share of valid pixels on which >= 2 of their
``--sources`` best source views agree within 1 px and 1 % depth, the fusion test),
photometric error (mean |RGB difference| in [0, 1] of the ``--views - 1`` sources the network
used, warped into the reference at the estimated depth), fused points, and the effect of a
confidence threshold on consistency. Pictures go to ``--figures``: ``real_<scene>.png`` (the
fused cloud rendered from a reference camera) and ``real_<scene>_depth.png`` (image, depth,
confidence, agreeing source views of one view).

The sets live outside the repository (``../shared/data/real`` beside it by default, see its
README); nothing of them is copied into the repository.

Example:
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/real_scenes.py
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
#: The one current results file of this benchmark.
RESULTS = Path(__file__).resolve().parent / "results_real_scenes.json"
#: name -> (folder in the data root, importer, output size (H, W) or None, figure view).
SCENES = {
    "temple": ("templeSparseRing", "middlebury", None, 0),
    "dino": ("dinoSparseRing", "middlebury", None, 0),
    "fountain": ("fountain-P11", "strecha", (512, 768), 5),
}


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else ``platform.processor()``)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def convert(name: str, data: Path, work: Path, size, scale: float):
    from cvptools.data.middlebury import middlebury_to_mvsnet
    from cvptools.data.strecha import strecha_to_mvsnet

    folder, kind, default_size, _ = SCENES[name]
    if size is None and scale != 1.0:
        h, w = default_size or (480, 640)  # the Middlebury sets are 640x480
        size = (round(h * scale), round(w * scale))
    size = default_size if size is None else size
    fn = strecha_to_mvsnet if kind == "strecha" else middlebury_to_mvsnet
    return fn(data / folder, work / "scenes" / name, size=size, overwrite=True)


def depth_figure(vc, image: np.ndarray, path: Path, conf_line: float) -> None:
    """Image, depth, confidence and agreeing source views of one view, in one row."""
    from matplotlib.figure import Figure

    from cvptools.viz import plot_confidence, plot_depth

    fig = Figure(figsize=(16, 3.4), layout="constrained")
    axes = fig.subplots(1, 4)
    axes[0].imshow(image)
    axes[0].set_title(f"view {vc.view}")
    axes[0].set_axis_off()
    plot_depth(vc.depth.numpy(), ax=axes[1], unit="m", title="estimated depth")
    plot_confidence(vc.confidence.numpy(), ax=axes[2])
    im = axes[3].imshow(vc.count.numpy(), cmap="viridis", vmin=0, vmax=max(vc.num_sources, 1),
                        interpolation="nearest")
    fig.colorbar(im, ax=axes[3], ticks=range(vc.num_sources + 1)).set_label(
        "agreeing source views [count]")
    high = (vc.confidence > conf_line) & (vc.count < 2) & (vc.depth > 0)
    share = float(high.float().mean())
    axes[3].set_title(f"agreeing sources ({100 * share:.0f}% of pixels: conf > {conf_line:g}, "
                      "< 2 agree)", fontsize=9)
    axes[3].set_axis_off()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)


def render_cloud(ply: Path, scene_out: Path, view: int, path: Path) -> str:
    """Render the fused cloud from ``view``'s camera; returns the backend used."""
    from cvptools.data.io import read_cam_txt
    from cvptools.data.ply import read_ply_points
    from cvptools.data.scene import image_file_size
    from cvptools.geometry.camera import Camera
    from cvptools.viz import pyvista_available, render_point_cloud_png

    pts, rgb, _ = read_ply_points(ply)
    if len(pts) > 400_000:  # a rendering, not a measurement: a seeded subset
        keep = np.random.default_rng(0).choice(len(pts), 400_000, replace=False)
        pts, rgb = pts[keep], rgb[keep]
    cam = read_cam_txt(scene_out / "cams" / f"{view:08d}_cam.txt")
    h, w = image_file_size(scene_out / "images" / f"{view:08d}.png")
    camera = Camera(torch.from_numpy(cam.intrinsics), torch.from_numpy(cam.extrinsics), h, w)
    if w < 640:  # a picture of at least 640 px wide (the half-pixel rule, Camera.scale)
        camera = camera.scale(640 / w)
    backend = "pyvista (EGL)" if pyvista_available() else "matplotlib (no OpenGL context)"
    render_point_cloud_png(path, pts, colors=rgb, view=camera, point_size=2.0)
    return backend


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "real"),
                   help="folder holding fountain-P11/, templeSparseRing/, dinoSparseRing/")
    p.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "cvptools_real"),
                   help="scratch folder for the imported scenes and the outputs")
    p.add_argument("--scenes", default=",".join(SCENES),
                   help=f"comma-separated subset of {', '.join(SCENES)}")
    p.add_argument("--size", default=None,
                   help="WxH input size for every scene (default: fountain 768x512, the "
                        "Middlebury sets at their 640x480)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="factor on the default sizes (e.g. 0.25 for a quick run on a slow "
                        "machine)")
    p.add_argument("--views", type=int, default=3,
                   help="views per reference incl. itself (3: the reference and its two ring "
                        "or sweep neighbours)")
    p.add_argument("--sources", type=int, default=10,
                   help="source views (pair.txt, best first) of the consistency test, as in "
                        "fusion; the photometric error uses the --views - 1 the network used")
    p.add_argument("--resume", action="store_true",
                   help="keep finished depth maps in --work (their timing is kept too)")
    p.add_argument("--thresholds", default="0,0.5,0.8,0.9,0.95",
                   help="confidence thresholds of the consistency table")
    p.add_argument("--figures", default=str(ROOT / "docs" / "figures"),
                   help="where real_<scene>.png and real_<scene>_depth.png go")
    p.add_argument("--json", default=str(RESULTS), help="results file ('-': not written)")
    args = p.parse_args()

    from cvptools.models import CVPMVSNet
    from cvptools.pipeline.consistency import scene_consistency, view_consistency
    from cvptools.pipeline.fuse import DepthMapSet, FusionParams
    from cvptools.pipeline.infer import InferSettings
    from cvptools.pipeline.reconstruct import ReconstructSettings, reconstruct_scene
    from cvptools.runtime import tune_cpu_allocator

    tune_cpu_allocator()
    data, work, figures = Path(args.data), Path(args.work), Path(args.figures)
    size = None
    if args.size:
        w, h = (int(x) for x in args.size.lower().split("x"))
        size = (h, w)
    thresholds = [float(t) for t in args.thresholds.split(",")]
    fusion = FusionParams(conf=0.8, reproj_px=1.0, rel_depth=0.01, min_views=2, num_src=10)
    net = CVPMVSNet.pretrained().eval()
    machine = {"cpu": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
               "torch": torch.__version__, "threads": torch.get_num_threads()}
    results = {"machine": machine, "args": vars(args), "views": args.views,
               "fusion": {"conf": fusion.conf, "reproj_px": fusion.reproj_px,
                          "rel_depth": fusion.rel_depth, "min_views": fusion.min_views},
               "scenes": {}}
    for name in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        if not (data / SCENES[name][0]).is_dir():
            print(f"{name}: {data / SCENES[name][0]} not found, skipped")
            continue
        t0 = time.perf_counter()
        scene = convert(name, data, work, size, args.scale)
        convert_s = time.perf_counter() - t0
        settings = ReconstructSettings(
            infer=InferSettings(num_views=args.views, overwrite=not args.resume,
                                progress=False),
            fusion=fusion, evaluate=False)
        rep = reconstruct_scene(scene, work / "out", net, settings)
        out_dir = rep.inference.out_dir
        t0 = time.perf_counter()
        maps = DepthMapSet(out_dir)
        cons = scene_consistency(maps, thresholds, num_src=args.sources, min_views=2,
                                 photometric=False)
        photo = scene_consistency(maps, thresholds, num_src=args.views - 1, min_views=2)
        for row, prow in zip(cons.rows, photo.rows):
            row["photometric"] = prow["photometric"]
        cons_s = time.perf_counter() - t0
        view = SCENES[name][3]
        vc = view_consistency(maps, view, num_src=args.sources, photometric=False)
        image = maps.image(view, tuple(vc.depth.shape)).permute(1, 2, 0).numpy()
        depth_figure(vc, image, figures / f"real_{name}_depth.png", 0.8)
        backend = render_cloud(rep.ply, out_dir, view, figures / f"real_{name}.png")
        h, w = rep.inference.plan.size
        results["scenes"][name] = {
            "views": scene.num_views, "input_size": f"{w}x{h}",
            "seconds_per_view": rep.seconds_per_view, "convert_seconds": convert_s,
            "fuse_seconds": rep.fuse_seconds, "consistency_seconds": cons_s,
            "fused_points": rep.num_points, "consistency": cons.rows,
            "render_backend": backend,
        }
        r0 = cons.rows[0]
        print(f"{name}: {scene.num_views} views at {w}x{h}, {rep.seconds_per_view:.1f} s/view, "
              f"consistency {100 * r0['consistent']:.1f}%, photometric {r0['photometric']:.4f}, "
              f"{rep.num_points} fused points, render {backend}", flush=True)
        if args.json != "-":  # after every scene, so an interrupted run keeps what it measured
            Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nCPU: {machine['cpu']}, torch {machine['torch']} CPU capability "
          f"{machine['cpu_capability']}, {machine['threads']} threads\n")
    print("| scene | views | input | s / view | consistent | photometric | fused points |")
    print("|---|---|---|---|---|---|---|")
    for name, r in results["scenes"].items():
        r0 = r["consistency"][0]
        print(f"| {name} | {r['views']} | {r['input_size']} | {r['seconds_per_view']:.1f} | "
              f"{100 * r0['consistent']:.1f}% | {r0['photometric']:.3f} | "
              f"{r['fused_points']:,} |")
    print("\n| scene | confidence > | pixels kept | consistent | photometric |")
    print("|---|---|---|---|---|")
    for name, r in results["scenes"].items():
        for row in r["consistency"]:
            print(f"| {name} | {row['conf']:g} | {100 * row['kept']:.1f}% | "
                  f"{100 * row['consistent']:.1f}% | {row['photometric']:.3f} |")


if __name__ == "__main__":
    main()
