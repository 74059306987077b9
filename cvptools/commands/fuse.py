"""``cvptools fuse``: fuse a scene's depth maps into one coloured point cloud (PLY)."""

from __future__ import annotations

import argparse

__all__ = ["register", "run", "add_fusion_arguments", "fusion_from_args", "FUSION_FLAGS"]

#: Fields of :class:`~cvptools.pipeline.fuse.FusionParams` (and the preset) -> the flags of
#: :func:`add_fusion_arguments`.
FUSION_FLAGS = {
    "preset": "--preset", "conf": "--conf", "reproj_px": "--reproj-px",
    "rel_depth": "--rel-depth", "min_views": "--min-views", "num_src": "--num-src",
}

_DESCRIPTION = """\
Fuse the depth maps of one inferred scene (OUT/{scene} written by `cvptools infer`, or any
folder with depth_est/, confidence/, images/, cams/ and pair.txt) into a binary PLY with
x y z, normals and colours. A pixel is kept when its confidence exceeds --conf and at least
--min-views of its best --num-src source views (pair.txt) agree: the pixel reprojected through
the source depth map lands within --reproj-px pixels and within --rel-depth relative depth.
Kept depths are averaged over the agreeing views. Explicit flags override the --preset.
"""


def add_fusion_arguments(p: argparse.ArgumentParser) -> None:
    """Fusion threshold flags (None = the preset's value)."""
    from cvptools.pipeline.fuse import PRESETS

    desc = "; ".join(f"{k}: conf {v.conf}, reproj {v.reproj_px} px, rel {v.rel_depth}, "
                     f"views {v.min_views}" for k, v in PRESETS.items())
    g = p.add_argument_group("fusion")
    g.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help=f"threshold set ({desc}); default dtu (synthetic for synthetic scenes "
                        "in reconstruct/demo)")
    g.add_argument("--conf", type=float, default=None,
                   help="minimum confidence of a kept pixel (0..1)")
    g.add_argument("--reproj-px", type=float, default=None,
                   help="maximum forward-backward reprojection error (reference pixels)")
    g.add_argument("--rel-depth", type=float, default=None,
                   help="maximum relative depth difference |d' - d| / d (fraction, 0.01 = 1%%)")
    g.add_argument("--min-views", type=int, default=None,
                   help="source views that must agree (count; 0 disables the check)")
    g.add_argument("--num-src", type=int, default=None,
                   help="source views checked per reference, best first (count; default 10)")


def fusion_from_args(args, default_preset: str = "dtu"):
    """The :class:`~cvptools.pipeline.fuse.FusionParams` of the flags; errors name the
    flags."""
    from cvptools.cli import flag_errors
    from cvptools.pipeline.fuse import fusion_params

    with flag_errors(FUSION_FLAGS):
        return fusion_params(args.preset or default_preset, conf=args.conf,
                             reproj_px=args.reproj_px, rel_depth=args.rel_depth,
                             min_views=args.min_views, num_src=args.num_src)


def register(subparsers) -> None:
    """Add the ``fuse`` parser."""
    p = subparsers.add_parser(
        "fuse", help="fuse depth maps into a coloured point cloud (PLY)",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene_dir", metavar="OUT/SCENE", help="one scene's inference output")
    p.add_argument("--out", required=True, metavar="PLY",
                   help="output point cloud (.ply, written atomically)")
    add_fusion_arguments(p)
    p.add_argument("--no-normals", action="store_true", help="do not write per-point normals")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the fusion; returns the exit status."""
    from cvptools.cli import check_output_file, flag_errors
    from cvptools.pipeline.fuse import FuseSettings, fuse_depth_maps
    from cvptools.pipeline.infer import resolve_device

    check_output_file(args.out, "--out")
    params = fusion_from_args(args)
    with flag_errors({"device": "--device"}):
        settings = FuseSettings(normals=not args.no_normals,
                                device=resolve_device(args.device), progress=not args.quiet)
    r = fuse_depth_maps(args.scene_dir, args.out, params, settings)
    cand = sum(v["candidates"] for v in r.per_view.values())
    print(f"{r.num_points} points from {len(r.per_view)} views ({cand} confident pixels) -> "
          f"{r.path}")
    return 0
