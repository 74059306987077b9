"""In-process A/B of CVPMVSNet forwards: this tree against a baseline tree, alternated.

``forward.py --compare-to`` runs each tree in its own worker process, so the two can land in
different phases of a shared host (its speed drifts by 30% or more within minutes). Here both
trees are imported into one process and their forwards alternate (A B, B A, A B, ...): each
pair sees the same phase, and the median of the pairwise time ratios is much steadier than a
ratio of medians. The baseline's ``cvptools/`` is copied to a temporary directory under the
package name ``cvpbase`` (its absolute imports rewritten to match); the two networks share
weights (the baseline loads this tree's random state dict). Peak memory is not comparable
here (both trees live in one process): use ``forward.py`` for memory.

Usage (from the repository root)::

    git archive HEAD cvptools | tar -x -C /tmp/base      # a baseline tree
    .venv/bin/python benchmarks/ab_forward.py /tmp/base --case 640x480/5 --pairs 8
    .venv/bin/python benchmarks/ab_forward.py /tmp/base --case 640x480/5 --precision bf16
    .venv/bin/python benchmarks/ab_forward.py --against-released --case 640x480/5 --pairs 8

Prints each forward's time and page faults, the medians, and the median pairwise ratio
(baseline time / this tree's time: above 1 means this tree is faster). With
``--against-released`` the baseline is ``forward.released_equivalent`` (the released numerics
on the plain ``nn.Module`` paths, fp32) instead of another tree, and the time at the released
reference speed (docs/design.md sec. 7 time / that ratio) is printed too. Not a test.
"""

from __future__ import annotations

import argparse
import re
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from forward import (  # noqa: E402
    CASES,
    COARSE_PLANES,
    RELEASED,
    RESIDUAL,
    released_equivalent,
    scene,
)

ALIAS = "cvpbase"


def import_baseline(tree: Path, into: Path):
    """``tree/cvptools`` imported as package :data:`ALIAS` (a rewritten copy under ``into``)."""
    src = tree / "cvptools"
    if not (src / "__init__.py").is_file():
        raise FileNotFoundError(f"{src}/__init__.py not found: give a tree holding cvptools/")
    dst = into / ALIAS
    shutil.copytree(src, dst)
    word = re.compile(r"\bcvptools\b")
    for f in dst.rglob("*.py"):
        f.write_text(word.sub(ALIAS, f.read_text()))
    sys.path.insert(0, str(into))
    import importlib

    return importlib.import_module(f"{ALIAS}.models")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("baseline", type=Path, nargs="?", default=None,
                   help="a source tree holding cvptools/")
    p.add_argument("--against-released", action="store_true",
                   help="the baseline is the released-equivalent of this tree (no tree given)")
    p.add_argument("--case", default="640x480/5", choices=list(CASES))
    p.add_argument("--pairs", type=int, default=8, help="alternated pairs of forwards (>= 1)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    if args.pairs < 1:
        p.error("--pairs must be >= 1")
    if (args.baseline is None) == (not args.against_released):
        p.error("give a baseline tree or --against-released (one of the two)")
    if args.against_released and args.case not in RELEASED:
        p.error(f"--against-released needs a case with a released time: {list(RELEASED)}")

    import torch

    from cvptools.models import CVPConfig, CVPMVSNet
    from cvptools.runtime import tune_cpu_allocator

    tune_cpu_allocator()  # as the cvptools command line does (both trees share the process)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        width, height, views, levels = CASES[args.case]
        kw = dict(levels=levels, coarse_planes=COARSE_PLANES, residual_hypotheses=RESIDUAL,
                  precision=args.precision)
        torch.manual_seed(0)
        new = CVPMVSNet(CVPConfig(**kw)).eval()
        if args.against_released:  # other numerics: the depths differ by design
            old = released_equivalent(CVPConfig, CVPMVSNet, levels)
        else:
            base = import_baseline(args.baseline, Path(tmp))
            old = base.CVPMVSNet(base.CVPConfig(**kw)).eval()
        old.load_state_dict(new.state_dict())
        inputs = scene(width, height, views)
        times: dict[str, list[float]] = {"baseline": [], "this": []}
        with torch.inference_mode():
            diff = float((old(*inputs).depth - new(*inputs).depth).abs().max())  # warm-up
            what = "released-equivalent" if args.against_released else str(args.baseline)
            print(f"# {args.case} {args.precision} against {what}, {args.threads} threads; "
                  f"max |depth difference| {diff:.3g}")
            for i in range(args.pairs):
                order = [("baseline", old), ("this", new)]
                for name, net in order if i % 2 == 0 else order[::-1]:
                    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                    t = time.perf_counter()
                    out = net(*inputs)
                    times[name].append(time.perf_counter() - t)
                    del out
                    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
                    print(f"  {name:8s} {times[name][-1]:7.3f} s  {faults:8d} page faults",
                          flush=True)
    ratios = [b / t for b, t in zip(times["baseline"], times["this"])]
    for name, ts in times.items():
        print(f"{name:8s} median {statistics.median(ts):.3f} s, min {min(ts):.3f} s")
    ratio = statistics.median(ratios)
    print(f"baseline / this, median of {len(ratios)} pairs: {ratio:.3f}x "
          f"(pairs range {min(ratios):.2f}-{max(ratios):.2f})")
    if args.against_released:
        ref = RELEASED[args.case][0]
        print(f"at the released reference speed ({ref:g} s / ratio): {ref / ratio:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
