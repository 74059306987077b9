"""``cvptools convert``: import a calibrated photo set (Strecha, Middlebury) as an MVSNet scene."""

from __future__ import annotations

import argparse
import sys

from cvptools.commands._common import add_overwrite_and_quiet, parse_size

__all__ = ["register", "run", "FLAGS", "FORMATS"]

#: Library argument names of the importers -> this command's flags, for their messages.
FLAGS = {"size": "--size", "max_size": "--max-size", "num_src": "--views",
         "num_depth": "--num-depth", "min_baseline": "--min-baseline",
         "overwrite": "--overwrite", "margin": "--margin", "ratio": "--depth-ratio",
         "depth_ratio": "--depth-ratio", "depth_range": "--depth-range"}

#: Values of ``--from``.
FORMATS = ("strecha", "middlebury")


def register(subparsers) -> None:
    """Add the ``convert`` parser to ``subparsers``."""
    p = subparsers.add_parser(
        "convert",
        help="import a calibrated photo set (Strecha .camera, Middlebury *_par.txt) as an "
             "MVSNet scene",
        description=(
            "Import a calibrated photo set in its original format into an MVSNet-layout "
            "scene: OUT/images/{id:08d}.ext, OUT/cams/{id:08d}_cam.txt (with depth ranges), "
            "OUT/pair.txt, OUT/image_names.txt. strecha: SRC holds gt_dense_cameras/*.camera "
            "and images/; the depth range comes from where the cameras' principal rays meet. "
            "middlebury: SRC holds one *_par.txt, README.txt (bounding box) and the images; "
            "the depth range comes from the bounding box. Source views need a baseline."
        ),
    )
    p.add_argument("--from", dest="format", required=True, choices=FORMATS,
                   help="the set's format")
    p.add_argument("src", metavar="SRC", help="the set's folder (middlebury: or its par file)")
    p.add_argument("out", metavar="OUT", help="scene folder to write")
    p.add_argument("--size", default=None, metavar="WxH",
                   help="resize every image to WxH (px; intrinsics rescaled with the "
                        "half-pixel rule); default: keep the size")
    p.add_argument("--max-size", type=int, default=None, metavar="PX",
                   help="scale images down so the longest side is at most PX (px)")
    p.add_argument("--views", type=int, default=10, metavar="N",
                   help="source views listed per reference view in pair.txt (count; "
                        "default 10)")
    p.add_argument("--min-baseline", type=float, default=0.02,
                   help="smallest source baseline, a fraction of the scene distance "
                        "(default 0.02)")
    p.add_argument("--num-depth", type=int, default=192,
                   help="depth planes written to the cam files (count; default 192)")
    p.add_argument("--margin", type=float, default=0.05,
                   help="middlebury: depth-range margin on each side, a fraction of the "
                        "bounding box's depth span (default 0.05)")
    p.add_argument("--depth-ratio", type=float, default=2.0,
                   help="strecha: the range is [D / r, D * r] around the scene distance D "
                        "(factor; default 2)")
    p.add_argument("--depth-range", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="strecha: one depth range for every view (the set's unit, metres), "
                        "instead of the rig rule")
    add_overwrite_and_quiet(p, "scene in OUT")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the import; returns the exit status."""
    from cvptools.cli import CLIError, flag_errors

    size = None if args.size is None else parse_size(args.size)[::-1]  # (height, width)
    common = dict(size=size, max_size=args.max_size, num_src=args.views,
                  min_baseline=args.min_baseline, num_depth=args.num_depth,
                  overwrite=args.overwrite, progress=not args.quiet)
    with flag_errors(FLAGS):
        if args.format == "strecha":
            from cvptools.data.strecha import strecha_to_mvsnet

            scene = strecha_to_mvsnet(args.src, args.out, depth_ratio=args.depth_ratio,
                                      depth_range=args.depth_range, **common)
        else:
            if args.depth_range is not None:
                raise CLIError("--depth-range applies to --from strecha only (middlebury "
                               "takes the range from the bounding box)")
            from cvptools.data.middlebury import middlebury_to_mvsnet

            scene = middlebury_to_mvsnet(args.src, args.out, margin=args.margin, **common)
    print(f"wrote {scene.num_views} views to {scene.root}", file=sys.stdout)
    return 0
