"""``cvptools adapt``: fine-tune the network on your own scenes without ground truth."""

from __future__ import annotations

import argparse

__all__ = ["register", "run", "FLAGS", "DESCRIPTION"]

DESCRIPTION = """\
Adapt CVP-MVSNet to SCENE_OR_DATASET (MVSNet-layout scenes: images/, cams/, pair.txt, or
folders of them) with no ground truth: the network is fine-tuned so that the source views,
warped onto each reference at its predicted depth, match it (SSIM + L1 on the image and its
gradients, the best source per pixel, at every pyramid level) and its depth is smooth inside
image regions; with --pseudo-steps a second round adds the depths that pass the fusion's
cross-view geometric check as labels. Ground-truth depths in the folders are never read.

Writes the weights to OUT (for infer / reconstruct --weights) and keeps the run in
OUT's name with .run (config.json, last.pt, metrics.csv, pseudo_labels.pt). --resume
continues exactly where last.pt stopped. Exit status: 0 done, 2 usage error, 130 / 143
stopped by SIGINT / SIGTERM after writing last.pt. See docs/adapt.md for how long to run it.
"""

#: :class:`~cvptools.training.adapt.AdaptConfig` fields -> flags.
FLAGS = {
    "scenes": "SCENE_OR_DATASET", "weights": "--weights", "steps": "--steps",
    "pseudo_steps": "--pseudo-steps", "height": "--height", "width": "--width",
    "num_views": "--views", "batch_size": "--batch-size", "lr": "--lr",
    "grad_clip": "--grad-clip", "levels": "--levels", "coarse_planes": "--planes",
    "seed": "--seed", "smoothness": "--smoothness", "pseudo": "--pseudo-weight",
    "occlusion": "--occlusion", "min_views": "--min-views", "label_sources": "--label-sources",
    "checkpoint_every": "--checkpoint-every", "device": "--device", "run_dir": "--run-dir",
    "resume": "--resume", "out": "--out",
}

def register(subparsers) -> None:
    p = subparsers.add_parser("adapt", help="fine-tune on your own scenes without ground truth "
                                            "(self-supervised, resumable)",
                              description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenes", nargs="+", metavar="SCENE_OR_DATASET",
                   help="MVSNet-layout scene folder(s), or folders of scenes")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="adapted weights to write (.pt, CVPMVSNet.save format)")
    p.add_argument("--weights", default=None, metavar="CKPT",
                   help="starting weights (default: the bundled synthetic-scene weights)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="optimiser steps of the photometric round (count; default 100)")
    p.add_argument("--pseudo-steps", type=int, default=None, metavar="N",
                   help="optimiser steps of the pseudo-label round after it (count; default 0 "
                        "= none)")
    p.add_argument("--height", type=int, default=None, metavar="PX",
                   help="adaptation image height (px, divisible by 2^levels; default 128)")
    p.add_argument("--width", type=int, default=None, metavar="PX",
                   help="adaptation image width (px, divisible by 2^levels; default 160)")
    p.add_argument("--views", dest="num_views", type=int, default=None, metavar="N",
                   help="views per sample incl. the reference (count; default 3)")
    p.add_argument("--batch-size", type=int, default=None, metavar="N",
                   help="samples per step (count; default 1)")
    p.add_argument("--lr", type=float, default=None, metavar="X",
                   help="Adam learning rate (default 2e-4)")
    p.add_argument("--grad-clip", type=float, default=None, metavar="X",
                   help="max global gradient L2 norm, 0 = off (default 1)")
    p.add_argument("--levels", type=int, default=None, metavar="N",
                   help="pyramid levels during adaptation (count; default 2)")
    p.add_argument("--planes", dest="coarse_planes", type=int, default=None, metavar="N",
                   help="coarse depth planes during adaptation (count, even; default 48)")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="seed of the view order (default 0)")
    p.add_argument("--smoothness", type=float, default=None, metavar="X",
                   help="weight of the edge-aware smoothness term (default 0.01)")
    p.add_argument("--pseudo-weight", dest="pseudo", type=float, default=None, metavar="X",
                   help="weight of the pseudo-label term, error in coarse plane spacings "
                        "(default 0.05)")
    p.add_argument("--occlusion", choices=("min", "mean"), default=None,
                   help="combine source views per pixel by their minimum error (default) or "
                        "the mean over those that see the pixel")
    p.add_argument("--min-views", type=int, default=None, metavar="N",
                   help="pseudo-labels: source views that must agree (count; default 2)")
    p.add_argument("--label-sources", type=int, default=None, metavar="N",
                   help="pseudo-labels: source views checked (count; default 4)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="write last.pt every N steps (count; 0 = round change and signals "
                        "only; default 10)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None,
                   help="auto (CUDA when available), cpu or cuda (default auto)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="run folder for checkpoints and metrics (default: OUT with .run)")
    p.add_argument("--resume", nargs="?", const="last", default=None, metavar="CKPT",
                   help="continue exactly from the run folder's last.pt (or the given file); "
                        "the saved settings are used")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)


def _given(args: argparse.Namespace) -> dict:
    """The AdaptConfig fields given on the command line."""
    import dataclasses

    from cvptools.training.adapt import AdaptConfig

    names = {f.name for f in dataclasses.fields(AdaptConfig)} - {"scenes"}
    return {k: getattr(args, k) for k in FLAGS if k in names and getattr(args, k) is not None}


def run(args: argparse.Namespace) -> int:
    from cvptools.cli import check_output_file, flag_errors
    from cvptools.pipeline.fuse import consistency_check
    from cvptools.training.adapt import AdaptConfig, Adapter

    check_output_file(args.out, "--out")
    with flag_errors(FLAGS):
        given = _given(args)
        cfg = None if args.resume is not None else AdaptConfig(scenes=tuple(args.scenes),
                                                                 **given)
        adapter = Adapter(cfg, args.out, run_dir=args.run_dir, resume=args.resume,
                          consistency_check=consistency_check,
                          overrides={**given, "scenes": tuple(args.scenes)},
                          progress=not args.no_progress, quiet=args.quiet)
        result = adapter.fit()
    if result.interrupted == "SIGINT":
        return 130
    if result.interrupted is not None:
        return 143
    return 0
