"""``cvptools reconstruct``: infer + fuse (+ evaluate where ground truth exists)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

__all__ = ["register", "run", "print_reports", "colmap_workspace_hint", "open_scenes_or_hint",
           "EVAL_FLAGS"]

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


def print_reports(reports: dict, threshold: float = 0.5,
                  out_root: str | Path | None = None) -> None:
    """Where each scene's cloud went, then one table row per scene: points, speed, depth
    and cloud metrics, with their units.

    Args:
        reports: ``{scene: SceneReport}`` of :func:`~cvptools.pipeline.reconstruct.
            reconstruct_scenes`.
        threshold: the f-score threshold the reports were computed with (scene unit).
        out_root: the output root; names ``out_root/metrics.json`` when it was written.
    """
    from cvptools.pipeline.evaluate import format_table

    rows = {}
    for name, r in reports.items():
        print(f"{name}: {r.num_points} points -> {r.ply}")
        row = {"points": r.num_points, "spv": r.seconds_per_view}
        if r.depth:
            row.update(mae=r.depth["mae"], w1=100 * r.depth.get("within_1", math.nan),
                       w2=100 * r.depth.get("within_2", math.nan))
        if r.cloud:
            row.update(acc=r.cloud["accuracy"], comp=r.cloud["completeness"],
                       ov=r.cloud["overall"], f=_pct(r.cloud["fscore"]))
        rows[name] = row
    cols = [("points", "points", "d"), ("spv", "infer [s/view]", ".2f"),
            ("mae", "depth MAE [u]", ".2f"), ("w1", "<1u [%]", ".1f"), ("w2", "<2u [%]", ".1f"),
            ("acc", "acc [u]", ".3f"), ("comp", "comp [u]", ".3f"),
            ("ov", "overall [u]", ".3f"), ("f", f"f@{threshold:g}u [%]", ".1f")]
    print(format_table(rows, cols))
    print("u: the scene's unit (mm for DTU and the synthetic scenes); <1u, <2u: share of "
          "GT pixels within 1 and 2 u; f: f-score at --threshold; '-': no ground truth")
    if out_root is not None and (Path(out_root) / "metrics.json").is_file() and any(
            r.depth or r.cloud for r in reports.values()):
        print(f"metrics -> {Path(out_root) / 'metrics.json'}")


def _pct(v) -> float:
    return math.nan if v is None else 100 * v


#: COLMAP model folders of a workspace, relative to it, with the images folder their image
#: names are relative to (None: not known from the layout); undistorted (dense) models first,
#: as colmap2mvs needs PINHOLE cameras.
_COLMAP_MODELS = (("dense/sparse", "dense/images"), ("dense/0/sparse", "dense/0/images"),
                  ("sparse/0", "images"), ("sparse", "images"), (".", None))


def colmap_workspace_hint(path: str | Path) -> str | None:
    """How to convert ``path`` when it is a COLMAP workspace (or model folder), else None.

    A folder counts as a COLMAP model when it holds ``cameras.{bin,txt}`` and
    ``images.{bin,txt}``; the first of :data:`_COLMAP_MODELS` found under ``path`` is named.
    """
    root = Path(path)
    for model, images in _COLMAP_MODELS:
        d = root / model
        if all((d / f"{n}.bin").is_file() or (d / f"{n}.txt").is_file()
               for n in ("cameras", "images")):
            m = d if model != "." else root
            im = "IMAGES_DIR" if images is None else root / images
            return (f"{root} is a COLMAP workspace, not an MVSNet-layout scene: convert it "
                    f"first with `cvptools colmap2mvs {m} {im} SCENE` (undistorted "
                    "PINHOLE cameras; run `colmap image_undistorter` first for models with "
                    "distortion), then run this on SCENE")
    return None


def open_scenes_or_hint(path: str | Path) -> list:
    """The scenes at ``path`` (:func:`cvptools.pipeline.infer.open_scenes`), validated before
    any network is loaded.

    Raises:
        CLIError: ``path`` holds no MVSNet-layout scene but is a COLMAP workspace: the
            reader's message with :func:`colmap_workspace_hint`'s command appended.
        FileNotFoundError: anything else the reader refuses.
    """
    from cvptools.cli import CLIError
    from cvptools.pipeline.infer import open_scenes

    try:
        return open_scenes(path)
    except FileNotFoundError as exc:
        hint = colmap_workspace_hint(path)
        if hint is None:
            raise
        raise CLIError(f"{exc}; {hint}") from None


def run(args: argparse.Namespace) -> int:
    """Run the reconstruction; returns the exit status."""
    import dataclasses

    from cvptools.cli import flag_errors
    from cvptools.commands.fuse import fusion_from_args
    from cvptools.commands.infer import INPUT_FLAGS, model_from_args, settings_from_args
    from cvptools.pipeline.reconstruct import ReconstructSettings, reconstruct_scenes

    infer = settings_from_args(args)  # the flags first, then the scenes, then the network
    fusion = None
    if args.preset or any(v is not None for v in (args.conf, args.reproj_px, args.rel_depth,
                                                  args.min_views, args.num_src)):
        fusion = fusion_from_args(args)
    with flag_errors(EVAL_FLAGS):
        settings = ReconstructSettings(infer, fusion=fusion, evaluate=not args.no_eval,
                                       threshold=args.threshold, dtu_eval=args.dtu_eval)
    scenes = open_scenes_or_hint(args.scene)
    model, device, rank, world = model_from_args(args)
    settings = dataclasses.replace(settings, infer=dataclasses.replace(infer, device=device))
    with flag_errors({**INPUT_FLAGS, **EVAL_FLAGS}):
        reports = reconstruct_scenes(scenes, args.out, model, settings, rank=rank,
                                     world_size=world,
                                     threads=getattr(args, "thread_governor", None))
    if rank == 0:
        print_reports(reports, settings.threshold, None if args.no_eval else args.out)
    return 0
