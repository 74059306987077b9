"""``cvptools plan``: the depth-sampling plan and the cost of inferring a scene (or a rig)."""

from __future__ import annotations

import argparse
import math

import torch

from cvptools.commands._common import parse_size
from cvptools.geometry import (
    Camera,
    depth_interval_for_pixel_shift,
    num_depth_planes,
    plan_pyramid,
    pyramid_sizes,
)

__all__ = ["register", "run", "dtu_like_rig", "PLAN_FLAGS"]

#: Arguments of :func:`~cvptools.pipeline.plan.plan_scene` -> this command's flags.
PLAN_FLAGS = {"num_views": "--views", "size": "--size", "levels": "--levels",
              "coarse_planes": "--planes", "gflops": "--gflops"}

_DESCRIPTION = """\
Print, per pyramid level, the image size, the depth hypotheses the network evaluates there,
the plane count that keeps neighbouring planes ~0.5 px apart over the whole depth range, and
the depth step of a 0.5 px shift; then the estimated cost of one depth map.

  cvptools plan SCENE [--views 5] [--size WxH] [--planes 96]
      reads the scene's cams/ and pair.txt (focal length, baselines to the best source
      views, depth ranges; medians over up to 8 reference views) and plans exactly what
      `cvptools infer SCENE` does with the same flags. Any scene unit works (mm, metres).
  cvptools plan [--size 640x480] [--depth-min 425 --depth-max 905] [--baseline-deg 10]
      a two-camera rig with DTU's field of view, looking from the middle of the depth range
      with --baseline-deg between the viewing directions (units: those of the depths).

Estimates: time = convolution FLOPs of the network / --gflops (default: the rate measured
for `cvptools infer` with the bundled weights, fp32, on 2 vCPUs of an Intel Xeon with AVX-512
and AMX; give your machine's rate, e.g. a GPU's); memory = peak resident memory of a CPU run,
a line fitted to measured peaks (0.82 GiB at 640x480, 3.05 GiB at 1600x1184).
"""


def dtu_like_rig(height: int, width: int, baseline_deg: float = 10.0, distance: float = 650.0):
    """Two cameras of a DTU-like rig (focal scaled from DTU's 2892 px at 1600 px width).

    Returns ``(ref, src)`` float64 cameras with batch shape ``(1,)``, looking at the origin from
    ``distance`` (scene unit, mm) with ``baseline_deg`` degrees between their viewing directions.
    """
    f = 2892.0 * width / 1600.0
    K = torch.tensor(
        [[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64
    )

    def look_from(angle: float) -> torch.Tensor:
        a = math.radians(angle)
        R = torch.tensor(
            [[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]],
            dtype=torch.float64,
        )
        E = torch.eye(4, dtype=torch.float64)
        E[:3, :3] = R
        E[:3, 3] = torch.tensor([0, 0, distance], dtype=torch.float64)
        return E

    ref = Camera(K[None], look_from(0.0)[None], height, width)
    src = Camera(K[None], look_from(baseline_deg)[None], height, width)
    return ref, src


def register(subparsers) -> None:
    """Add the ``plan`` parser."""
    from cvptools.pipeline.plan import MEASURED_GFLOPS

    p = subparsers.add_parser(
        "plan", help="depth-sampling plan and cost estimate of a scene (or a DTU-like rig)",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", metavar="SCENE", nargs="?", default=None,
                   help="an MVSNet-layout scene (images/, cams/, pair.txt); omit for a rig")
    p.add_argument("--size", default=None, metavar="WxH",
                   help="with SCENE: resize the images to W x H px first, as infer --size "
                        "(default: keep); without: the rig's image size (default 640x480)")
    p.add_argument("--views", type=int, default=5,
                   help="views per depth map, reference included (count; default 5)")
    p.add_argument("--levels", default="auto",
                   help="pyramid levels including the input (count), or auto (default)")
    p.add_argument("--planes", type=int, default=96,
                   help="coarse planes the network sweeps (count; default 96, as infer)")
    p.add_argument("--gflops", type=float, default=MEASURED_GFLOPS,
                   help=f"convolution rate the time estimate assumes (GFLOP/s; default "
                        f"{MEASURED_GFLOPS:g}, measured for infer on 2 CPU cores)")
    g = p.add_argument_group("rig (without SCENE)")
    g.add_argument("--depth-min", type=float, default=None,
                   help="near depth, scene unit (default 425, DTU's mm)")
    g.add_argument("--depth-max", type=float, default=None,
                   help="far depth, scene unit (default 905)")
    g.add_argument("--baseline-deg", type=float, default=None,
                   help="angle between reference and source viewing directions, degrees "
                        "(default 10)")
    p.set_defaults(func=run)


def _config(args):
    from cvptools.cli import flag_errors
    from cvptools.models import CVPConfig

    if args.views < 2:
        raise ValueError(f"--views must be >= 2, got {args.views}")
    if not (math.isfinite(args.gflops) and args.gflops > 0):
        raise ValueError(f"--gflops must be finite and > 0, got {args.gflops}")
    with flag_errors(PLAN_FLAGS):
        return CVPConfig(coarse_planes=args.planes)


def _levels(args) -> int | str:
    if args.levels == "auto":
        return "auto"
    try:
        n = int(args.levels)
    except ValueError:
        raise ValueError(f"--levels must be 'auto' or an integer, got {args.levels!r}") from None
    if n < 1:
        raise ValueError(f"--levels must be >= 1, got {n}")
    return n


def _print_levels(rows) -> None:
    """``rows``: ``(level, (H, W), hypotheses, planes needed, 0.5 px step)``."""
    print(f"{'level':>5} {'size':>10} {'hypotheses':>10} {'planes@0.5px':>13} "
          f"{'0.5px step':>11}")
    for lvl, (h, w), hyp, planes, step in rows:
        print(f"{lvl:>5} {f'{w}x{h}':>10} {hyp:>10} {planes:>13} {step:>11.4g}")


def _print_cost(flops: dict, views: int, gflops: float, memory_gib: float,
                total_views: int | None = None) -> None:
    from cvptools.pipeline.plan import MEASURED_GFLOPS

    seconds = flops["total"] / (gflops * 1e9)
    rate = (f"{gflops:g} GFLOP/s" + (" (measured: cvptools infer, bundled weights, fp32, 2 "
                                     "vCPUs of a Xeon with AVX-512 and AMX)"
                                     if gflops == MEASURED_GFLOPS else ""))
    print(f"cost per depth map ({views} views): {flops['total'] / 1e9:.0f} GFLOP "
          f"(features {flops['features'] / 1e9:.0f}, regulariser "
          f"{flops['regularizer'] / 1e9:.0f}) -> ~{_duration(seconds)} at {rate}")
    print(f"peak memory (CPU, estimate): ~{memory_gib:.2f} GiB")
    if total_views:
        print(f"the scene's {total_views} depth maps: ~{_duration(seconds * total_views)}")


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.2g} s" if seconds < 10 else f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _run_scene(args) -> int:
    from cvptools.cli import flag_errors
    from cvptools.commands.infer import size_from_args
    from cvptools.pipeline.plan import plan_scene

    given = [f for f, v in (("--depth-min", args.depth_min), ("--depth-max", args.depth_max),
                            ("--baseline-deg", args.baseline_deg)) if v is not None]
    if given:
        raise ValueError(f"{', '.join(given)} describe a rig; with SCENE the depth range and "
                         "the baselines come from its cam files")
    cfg = _config(args)
    with flag_errors(PLAN_FLAGS):
        p = plan_scene(args.scene, args.views, size_from_args(args), _levels(args), cfg,
                       gflops=args.gflops)
    (sh, sw), (h, w) = p.input.source_size, p.input.size
    print(f"scene {p.scene}: {p.total_views} views of {sw}x{sh} px -> input {w}x{h} px, "
          f"{p.input.levels} pyramid levels")
    lo, hi = p.depth_range
    print(f"cameras (medians over views {', '.join(map(str, p.reference_views))}): focal "
          f"{p.focal:.4g} px, baseline to the best source view {p.baseline:.4g}, depth "
          f"{lo:.4g}-{hi:.4g} (the scene's unit)")
    _print_levels([(lv.level, lv.size, lv.hypotheses, lv.planes_needed, lv.step)
                   for lv in p.levels])
    coarse = p.levels[-1]
    print(f"coarsest level: {coarse.hypotheses} planes swept (the 0.5 px rule asks for "
          f"{coarse.planes_needed}); finer levels: {cfg.residual_hypotheses} residual "
          "hypotheses over +-2 px")
    _print_cost(p.flops, p.num_views, p.gflops, p.memory_gib, p.total_views)
    return 0


def _run_rig(args) -> int:
    from cvptools.pipeline.plan import estimate_memory_gib, network_flops

    width, height = parse_size(args.size or "640x480")
    dmin = 425.0 if args.depth_min is None else args.depth_min
    dmax = 905.0 if args.depth_max is None else args.depth_max
    angle = 10.0 if args.baseline_deg is None else args.baseline_deg
    if not 0 < dmin < dmax:
        raise ValueError("need 0 < --depth-min < --depth-max")
    if not 0 < angle < 90:
        raise ValueError(f"--baseline-deg must be in (0, 90), got {angle}")
    cfg = _config(args)
    levels = _levels(args)
    levels = plan_pyramid(height, width) if levels == "auto" else levels
    distance = (dmin + dmax) / 2
    ref, src = dtu_like_rig(height, width, angle, distance)
    lo = torch.tensor([dmin], dtype=torch.float64)
    hi = torch.tensor([dmax], dtype=torch.float64)
    print(f"rig: DTU's field of view, {width}x{height}, depth {dmin:g}-{dmax:g}, two cameras "
          f"{angle:g} deg apart at distance {distance:g} (the middle of the range) -> "
          f"{levels} pyramid levels")
    f = 2 ** (levels - 1)
    h0, w0 = height - height % f, width - width % f
    rows = []
    for lvl, (h, w) in enumerate(pyramid_sizes(h0, w0, levels)):
        s = 0.5 ** lvl
        r, c = ref.scale(s), src.scale(s)
        planes = int(num_depth_planes(r, c, lo, hi)[0])
        mid = torch.full((1, r.height, r.width), distance, dtype=torch.float64)
        step = float(depth_interval_for_pixel_shift(mid, r, c).nanmedian())
        hyp = cfg.coarse_planes if lvl == levels - 1 else cfg.residual_hypotheses
        rows.append((lvl, (h, w), hyp, planes, step))
    _print_levels(rows)
    print(f"coarsest level: plane sweep; finer levels: {cfg.residual_hypotheses} residual "
          "hypotheses over +-2 px")
    _print_cost(network_flops(h0, w0, args.views, levels, cfg), args.views, args.gflops,
                estimate_memory_gib(h0, w0))
    return 0


def run(args: argparse.Namespace) -> int:
    """Print the plan; returns the exit status."""
    return _run_scene(args) if args.scene is not None else _run_rig(args)
