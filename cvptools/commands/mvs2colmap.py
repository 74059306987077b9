"""``cvptools mvs2colmap``: write one scene's depth maps as a COLMAP dense workspace."""

from __future__ import annotations

import argparse

from cvptools.commands._common import add_overwrite_and_quiet

__all__ = ["register", "run", "FLAGS"]

#: Library argument names of
#: :func:`cvptools.pipeline.colmap_workspace.write_colmap_workspace` -> this command's flags.
FLAGS = {"min_confidence": "--min-confidence", "num_src": "--num-src",
         "sparse_points": "--sparse-points", "pixel_convention": "--pixel-convention",
         "overwrite": "--overwrite"}

_DESCRIPTION = """\
Write the depth maps of one inferred scene (OUT/{scene} written by `cvptools infer` or
`reconstruct`: depth_est/, confidence/, images/, cams/, pair.txt) as a COLMAP dense workspace:
images/, sparse/ (PINHOLE cameras, poses, sparse points sampled from the depth maps),
stereo/depth_maps/ and stereo/normal_maps/ (NAME.geometric.bin and NAME.photometric.bin),
stereo/fusion.cfg and stereo/patch-match.cfg. Then fuse and mesh in COLMAP:

  colmap stereo_fusion --workspace_path WORKSPACE --workspace_format COLMAP \\
      --input_type geometric --output_path WORKSPACE/fused.ply
  colmap poisson_mesher --input_path WORKSPACE/fused.ply \\
      --output_path WORKSPACE/meshed-poisson.ply

Pixels below --min-confidence are written as 0 (no depth). The principal point is written in
the convention of COLMAP's dense code (--pixel-convention dense), where fusion puts every
pixel exactly where cvptools does.
"""


def register(subparsers) -> None:
    """Add the ``mvs2colmap`` parser to ``subparsers``."""
    from cvptools.pipeline.colmap_workspace import PIXEL_CONVENTIONS

    p = subparsers.add_parser(
        "mvs2colmap", help="write a scene's depth maps as a COLMAP dense workspace",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("result_dir", metavar="OUT/SCENE",
                   help="one scene's inference output (depth_est/, confidence/, images/, "
                        "cams/, pair.txt)")
    p.add_argument("out", metavar="WORKSPACE", help="COLMAP workspace folder to write")
    p.add_argument("--min-confidence", type=float, default=0.0,
                   help="keep a pixel's depth when its confidence is at least this (0..1; "
                        "default 0: every finite positive depth)")
    p.add_argument("--num-src", type=int, default=10,
                   help="source views per image in patch-match.cfg and for the sparse points' "
                        "tracks, best first from pair.txt (count; default 10)")
    p.add_argument("--sparse-points", type=int, default=1000,
                   help="pixels sampled per view for the sparse model (count, approximate; "
                        "default 1000)")
    p.add_argument("--pixel-convention", choices=sorted(PIXEL_CONVENTIONS), default="dense",
                   help="principal point as COLMAP's patch-match/fusion read it (dense, "
                        "default) or as its sparse model defines it (sparse: + 0.5 px)")
    add_overwrite_and_quiet(p, "workspace in WORKSPACE")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Write the workspace; returns the exit status."""
    from cvptools.cli import flag_errors
    from cvptools.pipeline.colmap_workspace import write_colmap_workspace

    with flag_errors(FLAGS):
        r = write_colmap_workspace(
            args.result_dir, args.out, min_confidence=args.min_confidence,
            num_src=args.num_src, sparse_points=args.sparse_points,
            pixel_convention=args.pixel_convention, overwrite=args.overwrite,
            progress=not args.quiet,
        )
    pixels = sum(r.depth_pixels.values())
    print(f"wrote {len(r.image_names)} views ({pixels} depth pixels, {r.num_points3D} sparse "
          f"points) to {r.root}; fuse with: colmap stereo_fusion --workspace_path {r.root} "
          f"--workspace_format COLMAP --input_type geometric --output_path "
          f"{r.root / 'fused.ply'}")
    return 0
