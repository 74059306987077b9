"""``cvptools reconstruct``: infer + fuse (+ evaluate where ground truth exists)."""

from __future__ import annotations

import argparse

__all__ = ["register", "run", "print_reports", "EVAL_FLAGS"]

#: Evaluation fields of :class:`~cvptools.pipeline.reconstruct.ReconstructSettings` -> flags.
EVAL_FLAGS = {"threshold": "--threshold", "dtu_eval": "--dtu-eval"}

_DESCRIPTION = """\
Run `cvptools infer` on every scene of SCENE_OR_DATASET, fuse each scene into OUT/{scene}.ply
and, where ground truth exists, evaluate: depth maps against SCENE/depths/, point clouds
against SCENE/points.ply (synthetic scenes; evaluated inside scene.json's bounds) or, with
--dtu-eval, DTU's Points/stl and ObsMask files for scenes named scan{n}. Metrics go to
OUT/{scene}/metrics.json and OUT/metrics.json; error-coloured clouds to OUT/{scene}/eval/.
Resumable like infer (finished views are skipped); fusion and evaluation are redone.
"""


def register(subparsers) -> None:
    """Add the ``reconstruct`` parser."""
    from cvptools.commands.fuse import add_fusion_arguments
    from cvptools.commands.infer import add_input_arguments, add_model_arguments

    p = subparsers.add_parser(
        "reconstruct", help="infer, fuse and evaluate scenes in one command",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", metavar="SCENE_OR_DATASET",
                   help="a scene folder or a folder of scenes")
    p.add_argument("--out", required=True, metavar="OUT", help="output root")
    add_input_arguments(p)
    add_model_arguments(p)
    add_fusion_arguments(p)
    g = p.add_argument_group("evaluation")
    g.add_argument("--no-eval", action="store_true", help="skip the evaluation")
    g.add_argument("--threshold", type=float, default=0.5,
                   help="f-score threshold (scene unit, mm; default 0.5)")
    g.add_argument("--dtu-eval", metavar="DIR", default=None,
                   help="DTU evaluation data (Points/stl/, ObsMask/) for scan{n} scenes")
    p.set_defaults(func=run)


def print_reports(reports: dict) -> None:
    """One table row per scene: points, speed, depth and cloud metrics."""
    from cvptools.pipeline.evaluate import format_table

    rows = {}
    for name, r in reports.items():
        row = {"points": r.num_points, "spv": r.seconds_per_view}
        if r.depth:
            row.update(mae=r.depth["mae"], w1=100 * r.depth.get("within_1", float("nan")),
                       w2=100 * r.depth.get("within_2", float("nan")))
        if r.cloud:
            row.update(acc=r.cloud["accuracy"], comp=r.cloud["completeness"],
                       ov=r.cloud["overall"], f=100 * r.cloud["fscore"])
        rows[name] = row
    cols = [("points", "points", "d"), ("spv", "s/view", ".2f"), ("mae", "depth MAE", ".2f"),
            ("w1", "<1 [%]", ".1f"), ("w2", "<2 [%]", ".1f"),
            ("acc", "acc", ".3f"), ("comp", "comp", ".3f"),
            ("ov", "overall", ".3f"), ("f", "f-score [%]", ".1f")]
    print(format_table(rows, cols))


def run(args: argparse.Namespace) -> int:
    """Run the reconstruction; returns the exit status."""
    import dataclasses

    from cvptools.cli import flag_errors
    from cvptools.commands.fuse import fusion_from_args
    from cvptools.commands.infer import INPUT_FLAGS, model_from_args, settings_from_args
    from cvptools.pipeline.infer import open_scenes
    from cvptools.pipeline.reconstruct import ReconstructSettings, reconstruct_scenes

    infer = settings_from_args(args)  # the flags first, then the scenes, then the network
    fusion = None
    if args.preset or any(v is not None for v in (args.conf, args.reproj_px, args.rel_depth,
                                                  args.min_views, args.num_src)):
        fusion = fusion_from_args(args)
    with flag_errors(EVAL_FLAGS):
        settings = ReconstructSettings(infer, fusion=fusion, evaluate=not args.no_eval,
                                       threshold=args.threshold, dtu_eval=args.dtu_eval)
    scenes = open_scenes(args.scene)  # validate every scene before loading the network
    model, device, rank, world = model_from_args(args)
    settings = dataclasses.replace(settings, infer=dataclasses.replace(infer, device=device))
    with flag_errors({**INPUT_FLAGS, **EVAL_FLAGS}):
        reports = reconstruct_scenes(scenes, args.out, model, settings, rank=rank,
                                     world_size=world)
    if rank == 0:
        print_reports(reports)
    return 0
