"""``cvptools plan``: the depth-sampling plan (levels, sizes, plane count, intervals) of a rig."""

from __future__ import annotations

import argparse
import math

import torch

from cvptools.geometry import (
    Camera,
    depth_interval_for_pixel_shift,
    num_depth_planes,
    plan_pyramid,
    pyramid_sizes,
)

__all__ = ["register", "run", "dtu_like_rig"]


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
    p = subparsers.add_parser(
        "plan",
        help="print the depth-sampling plan of a DTU-like rig",
        description=(
            "Print, per pyramid level, the image size, the coarse plane count that keeps "
            "neighbouring planes ~0.5 px apart, and the depth interval of a 0.5 px shift."
        ),
    )
    p.add_argument("--size", default="640x480", help="input size WxH in pixels (default 640x480)")
    p.add_argument("--depth-min", type=float, default=425.0, help="near depth, mm (default 425)")
    p.add_argument("--depth-max", type=float, default=905.0, help="far depth, mm (default 905)")
    p.add_argument(
        "--baseline-deg", type=float, default=10.0,
        help="angle between reference and source viewing directions, degrees (default 10)",
    )
    p.set_defaults(func=run)


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` into ``(width, height)``; ValueError naming the text otherwise."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must look like 640x480 (WxH), got {text!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"--size must be positive, got {text!r}")
    return w, h


def run(args: argparse.Namespace) -> int:
    width, height = parse_size(args.size)
    if not 0 < args.depth_min < args.depth_max:
        raise ValueError("need 0 < --depth-min < --depth-max")
    levels = plan_pyramid(height, width)
    ref, src = dtu_like_rig(height, width, args.baseline_deg)
    dmin = torch.tensor([args.depth_min], dtype=torch.float64)
    dmax = torch.tensor([args.depth_max], dtype=torch.float64)
    print(f"rig: DTU-like, {width}x{height}, depth {args.depth_min:g}-{args.depth_max:g} mm, "
          f"baseline {args.baseline_deg:g} deg -> {levels} pyramid levels")
    print(f"{'level':>5} {'size':>10} {'planes@0.5px':>13} {'0.5px step (mm)':>16}")
    for lvl, (h, w) in enumerate(pyramid_sizes(height - height % 2 ** (levels - 1),
                                              width - width % 2 ** (levels - 1), levels)):
        s = 0.5 ** lvl
        r, c = ref.scale(s), src.scale(s)
        planes = int(num_depth_planes(r, c, dmin, dmax)[0])
        mid = torch.full((1, r.height, r.width), (args.depth_min + args.depth_max) / 2,
                         dtype=torch.float64)
        step = float(depth_interval_for_pixel_shift(mid, r, c).nanmedian())
        print(f"{lvl:>5} {f'{w}x{h}':>10} {planes:>13} {step:>16.3f}")
    print("coarsest level: plane sweep; finer levels: 8 residual hypotheses over +-2 px")
    return 0
