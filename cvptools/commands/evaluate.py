"""``cvptools evaluate``: depth-map metrics and the DTU point-cloud protocol."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

__all__ = ["register", "run", "METRIC_FLAGS"]

#: Fields of :class:`~cvptools.pipeline.evaluate.CloudMetricSettings` and arguments of
#: :func:`~cvptools.pipeline.evaluate.evaluate_dtu` -> the flags.
METRIC_FLAGS = {
    "threshold": "--threshold", "spacing": "--spacing", "max_dist": "--max-dist",
    "seed": "--seed", "pattern": "--pattern",
}

_DESCRIPTION = """\
Three kinds of evaluation (combine them freely; at least one is needed):

  depth maps     --depth OUT/SCENE [--scene SCENE]
                 mean absolute error and share of pixels within 1, 2, 4 scene units (mm) on
                 the pixels with valid GT (SCENE/depths/, default: the scene recorded in
                 OUT/SCENE/infer.json), GT resized (nearest) and cropped like the inference.
  one cloud      --ply REC.ply (--gt GT.ply [--obs-mask ObsMask.mat] [--plane Plane.mat]
                                | --scene SYNTHETIC_SCENE)
                 a synthetic scene supplies points.ply and its evaluation box (scene.json);
                 a DTU scan's ground truth is not in its scene folder: use the next form.
  DTU scans      --dtu-root "SampleSet/MVS Data" --recon-dir DIR [--scans 1 4 ...]
                 [--pattern NAME]
                 the cloud of scan n is DIR/scan{n}.ply (what `cvptools reconstruct --out DIR`
                 writes) or else DIR/mvsnet{n:03d}_l3.ply (the DTU / MVSNet name); --pattern
                 sets one name, e.g. --pattern "mvsnet{scan:03d}_l3.ply". The data root
                 holds DTU's evaluation download: Points/stl/stl{n:03d}_total.ply,
                 ObsMask/ObsMask{n}_10.mat and ObsMask/Plane{n}.mat.

Point clouds follow DTU: the reconstruction is reduced to --spacing mm (seeded random order),
accuracy = mean distance of the in-mask reduced points to the GT, completeness = mean distance
of the above-plane GT points to the reconstruction, both without distances >= --max-dist;
overall = their mean; precision / recall / f-score at --threshold.
"""


def register(subparsers) -> None:
    """Add the ``evaluate`` parser."""
    p = subparsers.add_parser(
        "evaluate", help="depth-map and point-cloud (DTU protocol) metrics",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = p.add_argument_group("depth maps")
    g.add_argument("--depth", metavar="OUT/SCENE", help="one scene's inference output")
    g.add_argument("--scene", metavar="SCENE",
                   help="the scene with ground truth (depths/, or points.ply + scene.json)")
    g = p.add_argument_group("point cloud")
    g.add_argument("--ply", metavar="REC", help="reconstructed point cloud (.ply)")
    g.add_argument("--gt", metavar="GT", help="ground-truth point cloud (.ply)")
    g.add_argument("--obs-mask", metavar="MAT", help="DTU ObsMask{scan}_10.mat")
    g.add_argument("--plane", metavar="MAT", help="DTU Plane{scan}.mat")
    g = p.add_argument_group("DTU")
    g.add_argument("--dtu-root", metavar="DIR",
                   help="DTU evaluation data (with Points/stl/ and ObsMask/)")
    g.add_argument("--recon-dir", metavar="DIR", help="folder of the reconstructions")
    g.add_argument("--scans", type=int, nargs="+", default=None,
                   help="scan numbers (default: the 22 evaluation scans)")
    g.add_argument("--pattern", default=None,
                   help="reconstruction file name per scan, a Python format string with "
                        "{scan} (default: scan{scan}.ply as written by `cvptools "
                        "reconstruct`, else mvsnet{scan:03d}_l3.ply)")
    g = p.add_argument_group("metric settings")
    g.add_argument("--threshold", type=float, default=0.5,
                   help="f-score threshold tau (scene unit, mm; default 0.5)")
    g.add_argument("--spacing", type=float, default=0.2,
                   help="minimum spacing of the reduced reconstruction (mm; default 0.2)")
    g.add_argument("--max-dist", type=float, default=20.0,
                   help="distances at or beyond this are outliers (mm; default 20)")
    g.add_argument("--seed", type=int, default=0, help="seed of the reduction order")
    g.add_argument("--json", metavar="FILE", help="write all metrics as JSON (atomically)")
    g.add_argument("--error-ply", metavar="PREFIX",
                   help="write error-coloured clouds PREFIX_accuracy.ply and "
                        "PREFIX_completeness.ply (DTU: PREFIX/scan{n}_*.ply)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the evaluation; returns the exit status."""
    from cvptools.cli import check_output_file, flag_errors
    from cvptools.pipeline.evaluate import (
        CloudMetricSettings,
        evaluate_depth_dir,
        evaluate_dtu,
        evaluate_point_cloud,
        format_table,
        write_json,
    )

    if not (args.depth or args.ply or args.dtu_root):
        raise ValueError("nothing to evaluate: give --depth, --ply or --dtu-root (see --help)")
    check_output_file(args.json, "--json")
    with flag_errors(METRIC_FLAGS):
        settings = CloudMetricSettings(threshold=args.threshold, spacing=args.spacing,
                                       max_dist=args.max_dist, seed=args.seed)
    results: dict = {}
    cloud_cols = [("accuracy", "acc [mm]", ".3f"), ("completeness", "comp [mm]", ".3f"),
                  ("overall", "overall [mm]", ".3f"), ("precision", "prec [%]", ".1f"),
                  ("recall", "recall [%]", ".1f"), ("fscore", f"f@{args.threshold:g} [%]",
                                                     ".1f")]

    def pct(d: dict) -> dict:
        return {k: (100 * v if k in ("precision", "recall", "fscore") and v is not None
                    else v) for k, v in d.items()}

    if args.depth:
        d = evaluate_depth_dir(args.depth, args.scene)
        results["depth"] = d
        rows = {f"view {k}": v for k, v in d["views"].items()}
        rows["mean (pixels)"] = d["mean"]
        cols = [("mae", "MAE", ".3f"), ("within_1", "<1", ".3f"), ("within_2", "<2", ".3f"),
                ("within_4", "<4", ".3f"), ("coverage", "coverage", ".3f")]
        print("depth maps (errors in scene units; shares 0..1)")
        print(format_table(rows, cols))
    if args.ply:
        gt, bounds = args.gt, None
        if gt is None:
            if not args.scene:
                raise ValueError("--ply needs --gt GT.ply or --scene SYNTHETIC_SCENE")
            gt = Path(args.scene) / "points.ply"
            meta = Path(args.scene) / "scene.json"
            if not gt.is_file():
                raise FileNotFoundError(_no_gt_cloud(Path(args.scene), gt))
            if meta.is_file():
                try:
                    bounds = json.loads(meta.read_text()).get("bounds")
                except ValueError:
                    raise ValueError(f"{meta}: not valid JSON") from None
        m = evaluate_point_cloud(args.ply, gt, args.obs_mask, args.plane, bounds, settings,
                                 error_ply_prefix=args.error_ply, progress=not args.quiet)
        results["cloud"] = m.summary()
        print(format_table({Path(args.ply).name: pct(m.summary())}, cloud_cols))
    if args.dtu_root:
        from cvptools.data.datasets import DTU_TEST_SCANS

        if not args.recon_dir:
            raise ValueError("--dtu-root needs --recon-dir")
        scans = args.scans or list(DTU_TEST_SCANS)
        with flag_errors(METRIC_FLAGS):
            r = evaluate_dtu(args.recon_dir, args.dtu_root, scans, settings,
                             pattern=args.pattern, error_dir=args.error_ply,
                             progress=not args.quiet)
        results["dtu"] = r
        rows = {f"scan{n}": pct(v) for n, v in r["scans"].items()}
        rows["mean"] = pct(r["mean"])
        print(format_table(rows, cloud_cols))
    if args.json:
        write_json(args.json, results)
        print(f"metrics -> {args.json}")
    return 0


def _no_gt_cloud(scene: Path, gt: Path) -> str:
    """The message for ``--scene`` without ``points.ply``, naming the DTU flags for a scan."""
    text = (f"{gt}: the scene has no GT point cloud (--scene supplies one only for synthetic "
            "scenes)")
    m = re.fullmatch(r"scan(\d+)", scene.resolve().name)
    if m:
        n = int(m.group(1))
        text += (f"; DTU scan {n} is evaluated against DTU's evaluation data: --dtu-root "
                 f"'SampleSet/MVS Data' --recon-dir DIR --scans {n}, or --gt "
                 f"Points/stl/stl{n:03d}_total.ply --obs-mask ObsMask/ObsMask{n}_10.mat "
                 f"--plane ObsMask/Plane{n}.mat")
    else:
        text += "; pass the ground truth with --gt GT.ply"
    return text
