"""Depth accuracy of a checkpoint on held-out synthetic test scenes (issue 5's validation table).

For each of ``--scenes`` test seeds (``cvptools.data.synthetic.TEST_SEEDS``, never used for
training; inference settings were chosen looking at some of them, see the weights README)
or, with ``--split val``, validation seeds (``VAL_SEEDS``, the split to choose checkpoints
and settings on), a scene is rendered at ``--size`` and the network estimates the depth of
one reference view from it and its ``--views - 1`` best source views (pair.txt order). Metrics are
computed on GT-valid pixels: mean absolute error (mm) and the share within 1, 2 and 4 mm,
plus the same split at depth discontinuities (``depth_edge_mask``: pixels within
``--edge-band`` px of a GT depth jump over ``--edge-jump`` mm) and on the surfaces elsewhere.

Example:
    python benchmarks/heldout_depth.py --scenes 10 --size 640x480 --views 5 --planes 96
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cvptools.data.synthetic import SPLIT_SEEDS, make_scene
from cvptools.models import CVPMVSNet
from cvptools.pipeline.evaluate import depth_edge_mask, depth_metrics

#: The one current results file of this benchmark.
RESULTS = Path(__file__).resolve().parent / "results_heldout_640x480.json"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="checkpoint (default: bundled weights)")
    p.add_argument("--scenes", type=int, default=10, help="number of test scenes")
    p.add_argument("--split", default="test", choices=("test", "val"),
                   help="scene seeds: TEST_SEEDS (report) or VAL_SEEDS (choose)")
    p.add_argument("--size", default="640x480", help="WxH in pixels")
    p.add_argument("--views", type=int, default=5, help="views per sample incl. reference")
    p.add_argument("--planes", type=int, default=96, help="coarse planes")
    p.add_argument("--levels", default="auto", help="pyramid levels or 'auto'")
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    p.add_argument("--upsampling", default=None, choices=("bicubic", "select"),
                   help="CVPConfig.upsampling (default: the checkpoint's)")
    p.add_argument("--selection-views", type=int, default=None,
                   help="CVPConfig.selection_views (default: the checkpoint's)")
    p.add_argument("--norm-stats", default=None, choices=("running", "volume", "level"),
                   help="CVPConfig.norm_stats (default: the checkpoint's)")
    p.add_argument("--propagation-passes", type=int, default=None,
                   help="CVPConfig.propagation_passes (default: the checkpoint's)")
    p.add_argument("--rig-views", type=int, default=10, help="cameras rendered per scene")
    p.add_argument("--ref-view", type=int, default=4,
                   help="reference view id in the rig (default 4, the stored tables' choice)")
    p.add_argument("--edge-band", type=int, default=4,
                   help="half-width (px) of the band around GT depth discontinuities")
    p.add_argument("--edge-jump", type=float, default=10.0,
                   help="GT depth range (mm) within a band window that counts as a discontinuity")
    p.add_argument("--json", default=None,
                   help=f"where the per-scene and pooled table goes (default or '-': not "
                        f"written; {RESULTS.name} holds the bundled weights' table with "
                        f"entries that one run does not write)")
    p.add_argument("--engine", default=None, choices=("auto", "plain", "fast"),
                   help="CVPConfig.engine (default: the checkpoint's)")
    p.add_argument("--allocator", default="tuned", choices=("tuned", "default"),
                   help="tuned: cvptools.runtime.tune_cpu_allocator(), as the cvptools command "
                        "line does; default: glibc's own")
    args = p.parse_args()
    if args.allocator == "tuned":
        try:  # absent from older trees
            from cvptools.runtime import tune_cpu_allocator
        except ImportError:
            pass
        else:
            tune_cpu_allocator()
    w, h = (int(x) for x in args.size.split("x"))
    levels = args.levels if args.levels == "auto" else int(args.levels)
    overrides = dict(levels=levels, coarse_planes=args.planes, precision=args.precision)
    if args.upsampling:
        overrides["upsampling"] = args.upsampling
    if args.norm_stats:
        overrides["norm_stats"] = args.norm_stats
    if args.selection_views is not None:
        overrides["selection_views"] = args.selection_views
    if args.propagation_passes is not None:
        overrides["propagation_passes"] = args.propagation_passes
    if args.engine:
        overrides["engine"] = args.engine
    seeds = SPLIT_SEEDS[args.split]
    if not 1 <= args.scenes <= len(seeds):
        p.error(f"--scenes must be in 1..{len(seeds)}, got {args.scenes}")
    if args.weights:
        net = CVPMVSNet.load(args.weights)
        import dataclasses

        tuned = CVPMVSNet(dataclasses.replace(net.config, **overrides))
        tuned.load_state_dict(net.state_dict())
        net = tuned.eval()
    else:
        net = CVPMVSNet.pretrained(**overrides)
    rows, pooled_err, pooled_n, pooled_within = [], 0.0, 0, np.zeros(3)
    split = {"edge": [0.0, 0], "surface": [0.0, 0]}  # abs error sum, pixels
    t_net = 0.0
    print(f"{'seed':>6} {'mae mm':>8} {'<1mm':>7} {'<2mm':>7} {'<4mm':>7} {'s/view':>7} "
          f"{'edge px':>7} {'mae edge':>8} {'mae surf':>8}")
    for i in range(args.scenes):
        seed = seeds[i]
        scene = make_scene(seed, width=w, height=h, num_views=args.rig_views, point_spacing=None)
        ref = args.ref_view
        srcs = [s for s, _ in scene.pairs[ref]][: args.views - 1]
        ids = [ref, *srcs]
        images = scene.images[ids][None]
        K = scene.intrinsics[ids][None].float()
        E = scene.extrinsics[ids][None].float()
        dmin = scene.depth_min[ref : ref + 1].float()
        dmax = scene.depth_max[ref : ref + 1].float()
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = net(images, K, E, dmin, dmax)
        dt = time.perf_counter() - t0
        t_net += dt
        m = depth_metrics(out.depth[0], scene.depths[ref])
        edges = depth_edge_mask(scene.depths[ref], args.edge_band, args.edge_jump)
        for name, mask in (("edge", edges), ("surface", ~edges)):
            part = depth_metrics(out.depth[0], scene.depths[ref], mask=mask)
            split[name][0] += part["abs_error_sum"]
            split[name][1] += part["valid_pixels"]
            m[f"mae_{name}"] = part["mae"]
        m["edge_share"] = float(edges.sum() / max(m["valid_pixels"], 1))
        rows.append({"seed": seed, "seconds": dt, **m})
        n = m["valid_pixels"]
        pooled_n += n
        pooled_err += m["abs_error_sum"]
        pooled_within += n * np.array([m["within_1"], m["within_2"], m["within_4"]])
        print(f"{seed:>6} {m['mae']:>8.3f} {m['within_1']:>7.3f} {m['within_2']:>7.3f} "
              f"{m['within_4']:>7.3f} {dt:>7.2f} {m['edge_share']:>7.3f} "
              f"{m['mae_edge']:>8.3f} {m['mae_surface']:>8.3f}", flush=True)
    pooled = {
        "mae": pooled_err / max(pooled_n, 1),
        "within_1": pooled_within[0] / max(pooled_n, 1),
        "within_2": pooled_within[1] / max(pooled_n, 1),
        "within_4": pooled_within[2] / max(pooled_n, 1),
        "seconds_per_view": t_net / max(args.scenes, 1),
        "edge_share": split["edge"][1] / max(pooled_n, 1),
        "mae_edge": split["edge"][0] / max(split["edge"][1], 1),
        "mae_surface": split["surface"][0] / max(split["surface"][1], 1),
        "edge_error_share": split["edge"][0] / max(pooled_err, 1e-12),
    }
    print(f"{'pooled':>6} {pooled['mae']:>8.3f} {pooled['within_1']:>7.3f} "
          f"{pooled['within_2']:>7.3f} {pooled['within_4']:>7.3f} "
          f"{pooled['seconds_per_view']:>7.2f} {pooled['edge_share']:>7.3f} "
          f"{pooled['mae_edge']:>8.3f} {pooled['mae_surface']:>8.3f}")
    print(f"pixels within {args.edge_band} px of a depth jump > {args.edge_jump:g} mm: "
          f"{100 * pooled['edge_share']:.1f}% of the valid pixels, "
          f"{100 * pooled['edge_error_share']:.1f}% of the absolute error")
    if args.json and args.json != "-":
        from cvptools._atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps({"args": vars(args), "scenes": rows,
                                                 "pooled": pooled}, indent=2))


if __name__ == "__main__":
    main()
