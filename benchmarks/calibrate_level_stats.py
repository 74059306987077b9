"""Calibrate per-level BatchNorm statistics of a checkpoint on synthetic training scenes.

Renders ``--scenes`` training seeds (``cvptools.data.synthetic.TRAIN_SEEDS``, never the
validation or test seeds) with the held-out protocol of ``benchmarks/heldout_depth.py`` (a
``--rig-views`` camera rig, reference ``--ref-view`` with its ``--views - 1`` best sources, at
``--size``), runs :func:`cvptools.models.calibrate_level_stats` on them and writes the
checkpoint again with the statistics and ``norm_stats="level"`` (every other entry of the
file kept, plus a ``level_stats_calibration`` record of what was used).

Example (how the bundled weights' statistics were made)::

    python benchmarks/calibrate_level_stats.py --scenes 8 --size 640x480 \\
        --out cvptools/weights/cvp_synthetic.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from cvptools.data.synthetic import SPLIT_SEEDS, make_scene
from cvptools.models import CVPMVSNet, calibrate_level_stats
from cvptools.models.cvp import BUNDLED_WEIGHTS


def samples(seeds, width: int, height: int, rig_views: int, ref: int, views: int):
    """Network inputs (batch 1) of the rendered training scenes, one at a time."""
    for seed in seeds:
        t = time.perf_counter()
        scene = make_scene(seed, width=width, height=height, num_views=rig_views,
                           point_spacing=None)
        ids = [ref, *[s for s, _ in scene.pairs[ref]][: views - 1]]
        print(f"seed {seed}: rendered in {time.perf_counter() - t:.0f} s", flush=True)
        yield (scene.images[ids][None], scene.intrinsics[ids][None].float(),
               scene.extrinsics[ids][None].float(), scene.depth_min[ref:ref + 1].float(),
               scene.depth_max[ref:ref + 1].float())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=str(BUNDLED_WEIGHTS), help="checkpoint to calibrate")
    p.add_argument("--out", required=True, help="where the calibrated checkpoint goes")
    p.add_argument("--scenes", type=int, default=8, help="training seeds rendered")
    p.add_argument("--size", default="640x480", help="WxH in pixels")
    p.add_argument("--views", type=int, default=5, help="views per sample incl. reference")
    p.add_argument("--rig-views", type=int, default=10, help="cameras rendered per scene")
    p.add_argument("--ref-view", type=int, default=4, help="reference view id in the rig")
    args = p.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    seeds = SPLIT_SEEDS["train"][: args.scenes]
    payload = torch.load(args.weights, map_location="cpu", weights_only=True)
    net = CVPMVSNet.load(args.weights)
    stats = calibrate_level_stats(
        net, samples(seeds, w, h, args.rig_views, args.ref_view, args.views), progress=True
    )
    out = CVPMVSNet(dataclasses.replace(net.config, norm_stats="level"))
    out.load_state_dict(net.state_dict())
    extra = {k: v for k, v in payload.items() if k not in ("config", "state_dict")}
    extra["level_stats_calibration"] = {
        "split": "train", "seeds": list(seeds), "size": args.size, "views": args.views,
        "rig_views": args.rig_views, "ref_view": args.ref_view, "levels": len(stats),
    }
    out.save(args.out, **extra)
    print(f"{args.out}: {len(stats)} levels calibrated on {len(seeds)} training scenes")


if __name__ == "__main__":
    main()
