"""``cvptools infer``: depth and confidence maps of every view of scenes (resumable)."""

from __future__ import annotations

import argparse

__all__ = ["register", "run", "add_model_arguments", "add_input_arguments", "model_from_args",
           "size_from_args"]

_DESCRIPTION = """\
Estimate a depth map and a confidence map for every reference view of SCENE_OR_DATASET:
one MVSNet-layout scene (images/, cams/, pair.txt; also scenes made by colmap2mvs), a folder
of scenes (DTU test layout scan*/, Tanks and Temples), or a folder of such folders.

Writes OUT/{scene}/depth_est/{id:08d}.pfm (depth, scene unit), confidence/{id:08d}.pfm
(probability mass around the estimate, 0..1), previews/*.png, and the images and cameras at
inference resolution (images/, cams/, pair.txt) that `cvptools fuse` needs. Every file is
written atomically; running the command again resumes (views with both PFMs are skipped unless
--overwrite). Under torchrun (e.g. `torchrun --nproc_per_node 2 -m cvptools infer ...`) rank r
handles the views r::world_size; only rank 0 prints.

Sizes not divisible by 2^levels are cropped to the largest size that is (centred by default,
see --crop), with the principal point shifted accordingly; --size resizes first (intrinsics
rescaled with the half-pixel rule).
"""


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """Flags choosing the network: weights, numerics, hypotheses, precision, device."""
    g = p.add_argument_group("network")
    g.add_argument("--weights", metavar="CKPT", default=None,
                   help="checkpoint file (cvptools .pt or a released CVP-MVSNet .ckpt); "
                        "default: the bundled weights cvptools/weights/cvp_synthetic.pt")
    g.add_argument("--legacy", action="store_true",
                   help="use the released implementation's numerics (for released checkpoints, "
                        "which get them by default anyway)")
    g.add_argument("--levels", default="auto",
                   help="pyramid levels including the input (count), or 'auto' to keep the "
                        "coarsest level near 80x64 px (default auto)")
    g.add_argument("--planes", type=int, default=None,
                   help="depth planes of the coarse plane sweep (count, even; default 96, or "
                        "the checkpoint's own with legacy numerics)")
    g.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="arithmetic of the convolutions (geometry stays float32; default fp32)")
    g.add_argument("--upsampling", choices=("bicubic", "select"), default=None,
                   help="how finer levels start: bicubic (the paper) or select (best-matching "
                        "coarse neighbour at depth discontinuities, then propagated within "
                        "each level); default: the checkpoint's (select for the bundled weights)")
    g.add_argument("--device", default="auto",
                   help="auto (CUDA when available), cpu, cuda or cuda:N (default auto)")


def add_input_arguments(p: argparse.ArgumentParser) -> None:
    """Flags choosing the network inputs and resumption."""
    g = p.add_argument_group("inputs")
    g.add_argument("--views", type=int, default=5,
                   help="views per depth map, reference included (count; default 5; sources "
                        "repeat when pair.txt lists fewer)")
    g.add_argument("--size", default=None, metavar="WxH",
                   help="resize the images to W x H pixels before inference (default: keep)")
    g.add_argument("--crop", choices=("center", "top-left"), default="center",
                   help="where to crop sizes not divisible by 2^levels (default center)")
    g.add_argument("--overwrite", action="store_true",
                   help="recompute finished views (and accept changed settings)")
    g.add_argument("--quiet", action="store_true", help="no progress bars")


def size_from_args(args) -> tuple[int, int] | None:
    """``(height, width)`` from ``--size WxH`` (None when not given)."""
    if args.size is None:
        return None
    from cvptools.commands.plan import parse_size

    w, h = parse_size(args.size)
    return h, w


def model_from_args(args):
    """``(model, device, rank, world_size)`` from the network flags and torchrun's env."""
    from cvptools.pipeline.infer import distributed_env, load_model, resolve_device

    rank, world, local = distributed_env()
    device = resolve_device(args.device, local)
    model = load_model(args.weights, args.legacy, args.levels, args.planes, args.precision,
                       device, upsampling=getattr(args, "upsampling", None))
    return model, device, rank, world


def register(subparsers) -> None:
    """Add the ``infer`` parser."""
    p = subparsers.add_parser(
        "infer", help="depth and confidence maps of every view of scenes",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", metavar="SCENE_OR_DATASET",
                   help="a scene folder or a folder of scenes")
    p.add_argument("--out", required=True, metavar="OUT",
                   help="output root; each scene goes to OUT/{scene}/")
    add_input_arguments(p)
    add_model_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run inference; returns the exit status."""
    from cvptools.pipeline.infer import infer_scene, open_scenes

    size = size_from_args(args)
    scenes = open_scenes(args.scene)  # validate every scene before loading the network
    model, device, rank, world = model_from_args(args)
    for scene in scenes:
        r = infer_scene(scene, args.out, model, args.views, size, args.crop, device,
                        args.overwrite, rank, world, not args.quiet,
                        weights_name=args.weights)
        if rank == 0:
            h, w = r.plan.size
            speed = f", {r.seconds_per_view:.2f} s/view" if r.computed else ""
            print(f"{r.scene}: {len(r.computed)} views computed{speed}, {len(r.skipped)} "
                  f"already done, {w}x{h} px, {r.plan.levels} levels -> {r.out_dir}")
    return 0
