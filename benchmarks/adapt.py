"""Self-supervised adaptation on a shifted synthetic family: depth error before and after.

The family: scenes of :func:`cvptools.data.synthetic.make_scene` from the test seeds (never
trained on) under *flat, dim lighting*, ``I' = offset + gain * I`` for every view alike
(default ``0.3 + 0.25 I``: a quarter of the contrast, stored 8-bit, so ~64 grey levels),
a lighting the bundled weights never saw. Adaptation uses only the images of the
``--adapt-seeds`` scenes (their ground truth is in the folders but never read); the step
count is chosen among ``--steps-grid`` (and 0) on the ``--val-seed`` scene; the table
reports the ``--test-seeds`` scenes, each view a reference once, GT-valid pixels pooled.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/adapt.py            # ~20 min on 2 cores

Writes ``benchmarks/results_adapt.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cvptools._atomic import atomic_write_text  # noqa: E402
from cvptools.data.scene import MVSScene  # noqa: E402
from cvptools.data.synthetic import TEST_SEEDS, make_scene, write_scene  # noqa: E402
from cvptools.models.cvp import BUNDLED_WEIGHTS, CVPMVSNet  # noqa: E402
from cvptools.pipeline.fuse import consistency_check  # noqa: E402
from cvptools.training.adapt import AdaptConfig, Adapter  # noqa: E402
from cvptools.training.metrics import DepthMetricSums  # noqa: E402


def write_shifted(path: Path, seed: int, width: int, height: int, views: int, gain: float,
                  offset: float) -> Path:
    """One scene of the shifted family in MVSNet layout (with GT for evaluation only)."""
    sc = make_scene(seed, width=width, height=height, num_views=views, point_spacing=None)
    sc = dataclasses.replace(sc, images=(offset + gain * sc.images).clamp(0, 1))
    return write_scene(path, sc)


@torch.no_grad()
def evaluate(weights: Path, scenes: list[Path], num_views: int, levels: int) -> dict:
    """MAE (mm) and within-1/2/4 mm over the GT-valid pixels of every view of ``scenes``."""
    net = CVPMVSNet.load(weights).with_config(levels=levels).eval()
    sums = DepthMetricSums((1.0, 2.0, 4.0))
    for root in scenes:
        sc = MVSScene(root)
        for vid in sc.view_ids:
            s = sc.sample(vid, num_views - 1)
            out = net(s["images"][None], s["intrinsics"][None], s["extrinsics"][None],
                      s["depth_min"][None], s["depth_max"][None])
            sums.update(out.depth, s["depth"][None], s["mask"][None])
    r = sums.result()
    return {"mae_mm": r["mae"], "within_1mm": r["within_1"], "within_2mm": r["within_2"],
            "within_4mm": r["within_4"], "pixels": r["pixels"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="80x64", help="WxH of render, adaptation and evaluation")
    ap.add_argument("--scene-views", type=int, default=6, help="views rendered per scene")
    ap.add_argument("--views", type=int, default=3, help="views per sample incl. reference")
    ap.add_argument("--adapt-seeds", default="10,11", help="test-seed indices adapted on")
    ap.add_argument("--val-seed", type=int, default=12, help="test-seed index choosing steps")
    ap.add_argument("--test-seeds", default="13,14", help="test-seed indices reported")
    ap.add_argument("--steps-grid", default="12,24", help="candidate step counts, increasing")
    ap.add_argument("--gain", type=float, default=0.25, help="lighting gain of the family")
    ap.add_argument("--offset", type=float, default=0.3, help="lighting offset of the family")
    ap.add_argument("--lr", type=float, default=AdaptConfig.lr, help="Adam learning rate")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results_adapt.json"))
    ap.add_argument("--workdir", default=None, help="scratch folder (default: a temp dir)")
    args = ap.parse_args(argv)
    W, H = (int(v) for v in args.size.lower().split("x"))
    grid = [int(s) for s in args.steps_grid.split(",")]
    work = Path(args.workdir or tempfile.mkdtemp(prefix="cvp_adapt_"))
    work.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    timing = {}

    def seeds(text: str) -> list[int]:
        return [TEST_SEEDS[int(i)] for i in text.split(",")]

    t = time.perf_counter()
    groups = {"adapt": seeds(args.adapt_seeds), "val": [TEST_SEEDS[args.val_seed]],
              "test": seeds(args.test_seeds)}
    folders: dict[str, list[Path]] = {}
    for name, ss in groups.items():
        folders[name] = [work / f"{name}_{s}" for s in ss]
        for s, f in zip(ss, folders[name]):
            if not (f / "pair.txt").is_file():
                write_shifted(f, s, W, H, args.scene_views, args.gain, args.offset)
    timing["render_s"] = time.perf_counter() - t

    levels = 2
    t = time.perf_counter()
    val = {0: evaluate(BUNDLED_WEIGHTS, folders["val"], args.views, levels)}
    timing["eval_s"] = time.perf_counter() - t
    cfg = AdaptConfig(scenes=tuple(str(f) for f in folders["adapt"]), steps=grid[0],
                      height=H, width=W, num_views=args.views, lr=args.lr, levels=levels,
                      checkpoint_every=0)
    out = work / "adapted.pt"
    run_dir = work / "adapt.run"
    shutil.rmtree(run_dir, ignore_errors=True)
    kept: dict[int, Path] = {0: BUNDLED_WEIGHTS}
    timing["adapt_s"] = 0.0
    history = []
    for i, steps in enumerate(grid):
        t = time.perf_counter()
        res = Adapter(cfg.replace(steps=steps), out, run_dir=run_dir,
                      resume=None if i == 0 else "last", consistency_check=consistency_check,
                      progress=False).fit()
        timing["adapt_s"] += time.perf_counter() - t
        kept[steps] = work / f"adapted_{steps}.pt"
        shutil.copyfile(out, kept[steps])
        val[steps] = evaluate(kept[steps], folders["val"], args.views, levels)
        history.append({"steps": steps, "first_photometric": res.first_loss,
                        "last_photometric": res.last_loss,
                        "range_end_share": res.range_end_share, "val": val[steps]})
        print(f"steps {steps}: photometric {res.first_loss:.4f} -> {res.last_loss:.4f}, val "
              f"MAE {val[steps]['mae_mm']:.3f} mm, <=2 mm {100 * val[steps]['within_2mm']:.1f}%",
              file=sys.stderr)
    best = min(val, key=lambda k: val[k]["mae_mm"])
    t = time.perf_counter()
    before = {f.name: evaluate(BUNDLED_WEIGHTS, [f], args.views, levels)
              for f in folders["test"]}
    after = {f.name: evaluate(kept[best], [f], args.views, levels) for f in folders["test"]}
    before["pooled"] = evaluate(BUNDLED_WEIGHTS, folders["test"], args.views, levels)
    after["pooled"] = evaluate(kept[best], folders["test"], args.views, levels)
    timing["test_eval_s"] = time.perf_counter() - t
    timing["total_s"] = time.perf_counter() - t_all
    real = ("skipped: cvptools.pipeline.consistency (the reference-free real-photo metric) "
            "does not exist yet")
    if importlib.util.find_spec("cvptools.pipeline.consistency") is not None:
        real = "not run: cvptools.pipeline.consistency exists; rerun with its metric wired in"
    result = {
        "command": "OMP_NUM_THREADS=2 .venv/bin/python benchmarks/adapt.py " + " ".join(
            argv if argv is not None else sys.argv[1:]),
        "family": f"make_scene test seeds, images {args.offset} + {args.gain} * I (flat dim "
                  "lighting, all views alike), 8-bit",
        "size": f"{W}x{H}", "scene_views": args.scene_views, "views": args.views,
        "levels": levels, "adapt_seeds": groups["adapt"], "val_seed": groups["val"],
        "test_seeds": groups["test"], "lr": args.lr, "steps_grid": grid,
        "chosen_steps": best, "val": {str(k): v for k, v in val.items()},
        "history": history, "test_before": before, "test_after": after,
        "real_photos": real, "timing_s": timing, "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
    }
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    b, a = before["pooled"], after["pooled"]
    print(f"test pooled: MAE {b['mae_mm']:.3f} -> {a['mae_mm']:.3f} mm, <=2 mm "
          f"{100 * b['within_2mm']:.1f}% -> {100 * a['within_2mm']:.1f}% (steps {best}); "
          f"{timing['total_s']:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
