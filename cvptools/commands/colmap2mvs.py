"""``cvptools colmap2mvs``: convert an undistorted COLMAP sparse model into an MVSNet scene."""

from __future__ import annotations

import argparse
import sys

from cvptools.commands._common import add_overwrite_and_quiet

__all__ = ["register", "run", "FLAGS"]

#: Library argument names of :func:`cvptools.data.colmap.colmap_to_mvsnet` -> this command's
#: flags, for its error messages.
FLAGS = {"overwrite": "--overwrite", "num_src": "--num-src", "num_depth": "--num-depth",
         "relax": "--relax"}


def register(subparsers) -> None:
    """Add the ``colmap2mvs`` parser to ``subparsers``."""
    p = subparsers.add_parser(
        "colmap2mvs",
        help="convert a COLMAP sparse model (PINHOLE/SIMPLE_PINHOLE) to MVSNet layout",
        description=(
            "Convert an undistorted COLMAP sparse model (cameras/images/points3D, .bin or "
            ".txt) and its images into an MVSNet-layout scene: OUT/images/{id:08d}.ext, "
            "OUT/cams/{id:08d}_cam.txt, OUT/pair.txt. Models with distortion are refused: run "
            "`colmap image_undistorter` first and pass its sparse/ and images/ folders."
        ),
    )
    p.add_argument("sparse_dir", metavar="SPARSE_DIR",
                   help="COLMAP model folder (e.g. dense/sparse or sparse/0)")
    p.add_argument("images_dir", metavar="IMAGES_DIR",
                   help="folder the model's image names are relative to (e.g. dense/images)")
    p.add_argument("out", metavar="OUT", help="scene folder to write")
    p.add_argument("--num-src", type=int, default=10,
                   help="source views kept per reference view in pair.txt (count; default 10)")
    p.add_argument("--symlink", action="store_true",
                   help="symlink the images instead of copying them")
    p.add_argument("--num-depth", type=int, default=192,
                   help="depth planes written to the cam files (count; default 192)")
    p.add_argument("--relax", type=float, default=0.1,
                   help="relative margin on the 1%%..99%% sparse-depth range (fraction of the "
                        "depth; default 0.1)")
    add_overwrite_and_quiet(p, "scene in OUT")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the conversion; returns the exit status."""
    from cvptools.cli import flag_errors
    from cvptools.data.colmap import colmap_to_mvsnet

    with flag_errors(FLAGS):
        scene = colmap_to_mvsnet(
            args.sparse_dir,
            args.images_dir,
            args.out,
            num_src=args.num_src,
            link="symlink" if args.symlink else "copy",
            relax=args.relax,
            num_depth=args.num_depth,
            overwrite=args.overwrite,
            progress=not args.quiet,
        )
    print(f"wrote {scene.num_views} views to {scene.root}", file=sys.stdout)
    return 0
