"""``cvptools infer``: depth and confidence maps of every view of scenes (resumable)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cvptools.pipeline.infer import InferSettings

__all__ = ["register", "run", "add_model_arguments", "add_input_arguments", "model_from_args",
           "size_from_args", "settings_from_args", "MODEL_FLAGS", "INPUT_FLAGS"]

#: Arguments of :func:`~cvptools.pipeline.infer.load_model` (and the
#: :class:`~cvptools.models.CVPConfig` fields it sets) -> the flags of
#: :func:`add_model_arguments`.
MODEL_FLAGS = {
    "weights": "--weights", "legacy": "--legacy", "levels": "--levels", "planes": "--planes",
    "coarse_planes": "--planes", "precision": "--precision", "upsampling": "--upsampling",
    "device": "--device",
}

#: Fields of :class:`~cvptools.pipeline.infer.InferSettings` -> the flags of
#: :func:`add_input_arguments`.
INPUT_FLAGS = {
    "num_views": "--views", "size": "--size", "crop": "--crop", "overwrite": "--overwrite",
    "device": "--device", "range_check": "--no-range-check",
}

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

After each view, a range check tests whether the depth sits at a photometric minimum of the
source views; when most views of a scene fail it, one warning names the scene and its cam.txt
depth range (a range that misses the scene still gives confident depth). --no-range-check
turns it off; it never changes the depth maps.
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
    g.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="arithmetic of the convolutions (geometry stays float32): auto = bf16 "
                        "where the device computes it natively (CPU with AMX or AVX512-BF16, "
                        "CUDA with bfloat16), else fp32 (default auto)")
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
    g.add_argument("--no-range-check", action="store_true",
                   help="skip the per-view test that warns when the cams' depth range misses "
                        "the scene (a few warps per view; default: on)")
    g.add_argument("--quiet", action="store_true", help="no progress bars")


def size_from_args(args) -> tuple[int, int] | None:
    """``(height, width)`` from ``--size WxH`` (None when not given)."""
    if args.size is None:
        return None
    from cvptools.commands._common import parse_size

    w, h = parse_size(args.size)
    return h, w


def settings_from_args(args: argparse.Namespace) -> InferSettings:
    """The :class:`~cvptools.pipeline.infer.InferSettings` of the input flags (``device``
    left None: :func:`model_from_args` resolves it); errors name the flags."""
    from cvptools.cli import flag_errors
    from cvptools.pipeline.infer import InferSettings

    with flag_errors(INPUT_FLAGS):
        return InferSettings(num_views=args.views, size=size_from_args(args), crop=args.crop,
                             overwrite=args.overwrite, progress=not args.quiet,
                             weights_name=args.weights,
                             range_check=not args.no_range_check)


def model_from_args(args):
    """``(model, device, rank, world_size)`` from the network flags and torchrun's env;
    errors name the flags."""
    from cvptools.cli import flag_errors
    from cvptools.pipeline.infer import distributed_env, load_model, resolve_device

    rank, world, local = distributed_env()
    with flag_errors(MODEL_FLAGS):
        device = resolve_device(args.device, local)
        model = load_model(args.weights, legacy=args.legacy, levels=args.levels,
                           planes=args.planes, precision=args.precision, device=device,
                           upsampling=getattr(args, "upsampling", None))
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
    import dataclasses

    from cvptools.cli import flag_errors
    from cvptools.commands.reconstruct import open_scenes_or_hint
    from cvptools.pipeline.infer import describe_execution, infer_scene

    settings = settings_from_args(args)  # the flags first, then the scenes, then the network
    scenes = open_scenes_or_hint(args.scene)
    model, device, rank, world = model_from_args(args)
    settings = dataclasses.replace(settings, device=device)
    if rank == 0:
        print(f"running on {describe_execution(model, device)}", flush=True)
    for scene in scenes:
        with flag_errors(INPUT_FLAGS):
            r = infer_scene(scene, args.out, model, settings, rank=rank, world_size=world,
                            threads=getattr(args, "thread_governor", None))
        if rank == 0:
            h, w = r.plan.size
            speed = f", {r.seconds_per_view:.2f} s/view" if r.computed else ""
            print(f"{r.scene}: {len(r.computed)} views computed{speed}, {len(r.skipped)} "
                  f"already done, {w}x{h} px, {r.plan.levels} levels -> {r.out_dir}")
    return 0
