"""``cvptools demo``: reconstruct a held-out synthetic scene with the bundled weights."""

from __future__ import annotations

import argparse

__all__ = ["register", "run", "DEMO_FLAGS"]

#: Fields of :class:`~cvptools.pipeline.demo.DemoSettings` and arguments of
#: :func:`~cvptools.pipeline.demo.run_demo` -> the flags.
DEMO_FLAGS = {
    "weights": "--weights", "size": "--size", "num_views": "--views", "planes": "--planes",
    "coarse_planes": "--planes", "threshold": "--threshold", "device": "--device",
}


def register(subparsers) -> None:
    """Add the ``demo`` parser."""
    from cvptools.pipeline.demo import DEMO_SIZE, DEMO_VIEWS

    p = subparsers.add_parser(
        "demo", help="reconstruct and evaluate a held-out synthetic scene (bundled weights)",
        description=(
            "Generate the synthetic demo scene (a seed never used for training), reconstruct "
            "it with the bundled weights (infer + fuse), evaluate depth maps and point cloud "
            "against the exact ground truth, render a picture of the cloud and print a short "
            "table. Everything goes to OUT (scene/, recon/, pointcloud.png, metrics.json); "
            "re-running reuses the scene and the finished views."
        ),
    )
    p.add_argument("--out", default="cvptools_demo", metavar="DIR",
                   help="output folder (default ./cvptools_demo)")
    p.add_argument("--weights", default=None, metavar="CKPT",
                   help="checkpoint instead of the bundled weights")
    p.add_argument("--size", default=f"{DEMO_SIZE[0]}x{DEMO_SIZE[1]}", metavar="WxH",
                   help=f"image size of the scene in pixels (default "
                        f"{DEMO_SIZE[0]}x{DEMO_SIZE[1]})")
    p.add_argument("--views", type=int, default=DEMO_VIEWS,
                   help=f"cameras in the scene (count; default {DEMO_VIEWS})")
    p.add_argument("--planes", type=int, default=96,
                   help="coarse depth planes (count, even; default 96)")
    p.add_argument("--threshold", type=float, default=2.0,
                   help="f-score threshold (mm; default 2, about two pixels' footprint at "
                        "320x256)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default auto)")
    p.add_argument("--overwrite", action="store_true",
                   help="regenerate the scene and recompute every view")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns the exit status."""
    from cvptools.cli import flag_errors
    from cvptools.commands._common import parse_size
    from cvptools.pipeline.demo import DemoSettings, run_demo

    size = parse_size(args.size)
    with flag_errors(DEMO_FLAGS):
        settings = DemoSettings(size=size, num_views=args.views, planes=args.planes,
                                device=args.device, threshold=args.threshold,
                                overwrite=args.overwrite, progress=not args.quiet)
        run_demo(args.out, args.weights, settings)
    return 0
