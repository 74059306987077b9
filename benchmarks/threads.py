"""`cvptools infer` with fixed thread counts and `--threads auto`, quiet and beside busy jobs.

Renders one synthetic scene (``cvptools synth``, cached in ``--cache``) and runs
``cvptools infer`` on it in a fresh process per case, as a user would: each thread setting
(``--threads`` values, e.g. ``2,1,auto``) with ``--busy`` processes spinning a core each
beside it (``0`` = quiet). Cases alternate within each of ``--rounds`` rounds. It prints the
median seconds per view (``infer``'s own network timing over the views of the scene), the
slowdown of each setting beside the busy processes against its own quiet time, and against
the quiet time of the first setting (what the machine gives without competition).

Example::

    python benchmarks/threads.py --size 320x256 --scene-views 12 --threads 2,1,auto --busy 0,1
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from forward import busy_processes  # noqa: E402  (the competing load forward.py measures with)


def cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cvptools", *args], capture_output=True,
                          text=True, env=env, cwd=ROOT)


SPEED = re.compile(r"(\d+) views computed, ([0-9.]+) s/view")


def run_case(scene: Path, out: Path, threads: str, views: int, busy: int) -> dict:
    """One ``cvptools infer`` run; seconds per view as it reports them."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    with busy_processes(busy):
        t = time.perf_counter()
        r = cli("infer", str(scene), "--out", str(out), "--views", str(views), "--overwrite",
                "--no-range-check", "--quiet", "--threads", threads, env=env)
        wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"infer --threads {threads} failed:\n{r.stderr}")
    m = SPEED.search(r.stdout)
    if m is None:
        raise RuntimeError(f"no timing in the output of infer:\n{r.stdout}")
    return {"threads": threads, "busy": busy, "views": int(m.group(1)),
            "s_per_view": float(m.group(2)), "wall_s": wall}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="320x256", help="scene size WxH (default 320x256)")
    p.add_argument("--scene-views", type=int, default=12, help="views of the scene (12)")
    p.add_argument("--views", type=int, default=5, help="infer --views (5)")
    p.add_argument("--threads", default="2,1,auto", help="settings, comma-separated")
    p.add_argument("--busy", default="0,1", help="busy process counts, comma-separated")
    p.add_argument("--rounds", type=int, default=1, help="rounds of all cases (1)")
    p.add_argument("--cache", default=None, help="folder for the rendered scene")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from cvptools.engine import describe_cpu

    settings = [s.strip() for s in args.threads.split(",") if s.strip()]
    busies = [int(b) for b in args.busy.split(",")]
    cache = Path(args.cache or tempfile.mkdtemp(prefix="cvp_threads_"))
    scene = cache / f"scene_{args.size}_{args.scene_views}"
    if not (scene / "pair.txt").is_file():
        r = cli("synth", str(scene.parent / (scene.name + "_tmp")), "--size", args.size,
                "--views", str(args.scene_views), "--point-spacing", "2", "--quiet")
        if r.returncode != 0:
            raise RuntimeError(f"synth failed:\n{r.stderr}")
        (next((scene.parent / (scene.name + "_tmp")).iterdir())).rename(scene)
    print(f"# cvptools infer on {describe_cpu()}; {os.cpu_count()} CPUs; scene {args.size}, "
          f"{args.scene_views} views, --views {args.views}", flush=True)
    runs = []
    with tempfile.TemporaryDirectory() as out:
        for rnd in range(args.rounds):
            for busy in busies:
                for threads in settings:
                    r = run_case(scene, Path(out) / "o", threads, args.views, busy)
                    r["round"] = rnd
                    runs.append(r)
                    print(f"round {rnd} busy {busy} threads {threads}: "
                          f"{r['s_per_view']:.2f} s/view", flush=True)
    med = {(t, b): statistics.median(r["s_per_view"] for r in runs
                                     if r["threads"] == t and r["busy"] == b)
           for t in settings for b in busies}
    quiet_best = med[(settings[0], 0)] if 0 in busies else None
    print("\n| --threads | " + " | ".join(f"busy {b} s/view" for b in busies)
          + " | busy / own quiet | busy / quiet with --threads " + settings[0] + " |")
    print("|---|" + "---|" * (len(busies) + 2))
    for t in settings:
        cells = [f"{med[(t, b)]:.2f}" for b in busies]
        worst = max(busies)
        own = f"{med[(t, worst)] / med[(t, 0)]:.2f}x" if 0 in busies else "-"
        ref = f"{med[(t, worst)] / quiet_best:.2f}x" if quiet_best else "-"
        print(f"| {t} | " + " | ".join(cells) + f" | {own} | {ref} |")
    if args.json:
        from cvptools._atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps({"cpu": describe_cpu(), "args": vars(args),
                                                 "runs": runs}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
