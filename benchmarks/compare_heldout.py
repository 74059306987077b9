"""Paired comparison of two ``heldout_depth.py --json`` tables on the scenes both hold.

For the first 10 scenes, the rest and all of them it prints each table's pooled mean absolute
error and share within 2 mm, and the ratio of the pooled errors (A / B). Over all shared
scenes it bootstraps that ratio (scenes drawn with replacement, ``--draws`` times, seeded) and
prints its 2.5 / 50 / 97.5 percentiles and the share of draws above ``1 + --margin``: whether
A's error is within the margin of B's beyond the scenes' spread.

Example:
    python benchmarks/heldout_depth.py --scenes 50 --json /tmp/a.json
    python benchmarks/heldout_depth.py --scenes 50 --norm-stats volume \\
        --propagation-passes 3 --json /tmp/b.json
    python benchmarks/compare_heldout.py /tmp/a.json /tmp/b.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def pooled(rows: list[dict]) -> tuple[float, float]:
    """Pixel-weighted ``(MAE mm, share within 2 mm)`` of ``heldout_depth`` scene rows."""
    n = sum(r["valid_pixels"] for r in rows)
    return (sum(r["abs_error_sum"] for r in rows) / n,
            sum(r["within_2"] * r["valid_pixels"] for r in rows) / n)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path, help="heldout_depth.py --json table A")
    p.add_argument("b", type=Path, help="heldout_depth.py --json table B (the reference)")
    p.add_argument("--draws", type=int, default=20000, help="bootstrap draws")
    p.add_argument("--margin", type=float, default=0.02, help="relative margin on the MAE")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    args = p.parse_args()
    tables = []
    for path in (args.a, args.b):
        if not path.is_file():
            p.error(f"no such table: {path}")
        tables.append({r["seed"]: r for r in json.loads(path.read_text())["scenes"]})
    seeds = sorted(set(tables[0]) & set(tables[1]))
    if not seeds:
        p.error("the two tables share no scene seed")
    print(f"{'scenes':>10} {'n':>3} {'A mm':>7} {'A <2mm':>7} {'B mm':>7} {'B <2mm':>7} "
          f"{'A / B':>7}")
    for name, sel in (("first 10", seeds[:10]), ("after 10", seeds[10:]), ("all", seeds)):
        if not sel:
            continue
        (ma, wa), (mb, wb) = (pooled([t[s] for s in sel]) for t in tables)
        print(f"{name:>10} {len(sel):>3} {ma:>7.3f} {100 * wa:>6.2f}% {mb:>7.3f} "
              f"{100 * wb:>6.2f}% {ma / mb:>7.4f}")
    err = np.array([[t[s]["abs_error_sum"] for s in seeds] for t in tables])
    rng = np.random.default_rng(args.seed)
    idx = rng.integers(0, len(seeds), size=(args.draws, len(seeds)))
    ratio = err[0][idx].sum(1) / err[1][idx].sum(1)
    lo, mid, hi = np.percentile(ratio, [2.5, 50, 97.5])
    print(f"bootstrap of A / B over {len(seeds)} scenes ({args.draws} draws): "
          f"2.5% {lo:.4f}, median {mid:.4f}, 97.5% {hi:.4f}; "
          f"share above {1 + args.margin:g}: {(ratio > 1 + args.margin).mean():.4f}")


if __name__ == "__main__":
    main()
