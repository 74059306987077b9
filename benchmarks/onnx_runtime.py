"""CPU time per view of the exported ONNX graph under onnxruntime beside the PyTorch forward.

For each case ``WxH/V`` the bundled network (``CVPMVSNet.pretrained()``, float32) is
exported with :func:`cvptools.pipeline.export_onnx.export_onnx` and run by onnxruntime's CPU
provider on the synthetic DTU-like scene of ``benchmarks/forward.py``; the same inputs run
through PyTorch with the plain engine (the function the graph records) and the default
engine (``"auto"``: the fast CPU paths). Runs alternate between the three, so the machine's
load shifts them alike; each reports the median seconds per view (one reference view = one
forward). The depth columns give onnxruntime's agreement with the plain PyTorch forward.
The header names the CPU model and ``torch.backends.cpu.get_cpu_capability()``.

Usage (from the repository root)::

    .venv/bin/python benchmarks/onnx_runtime.py --cases 320x256/5,640x480/5 --repeats 3

Writes ``benchmarks/results_onnx.json`` (``--json``). Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from forward import scene  # noqa: E402  (the benchmark scene, one definition)

from cvptools._atomic import atomic_write_text  # noqa: E402
from cvptools.engine.precision import cpu_model  # noqa: E402
from cvptools.models import CVPMVSNet  # noqa: E402
from cvptools.pipeline.export_onnx import (  # noqa: E402
    INPUT_NAMES,
    export_onnx,
    onnx_inputs,
    onnx_session,
    run_onnx,
)

__all__ = ["main", "run_case"]

RESULTS = Path(__file__).resolve().parent / "results_onnx.json"


def _parse_case(text: str) -> tuple[int, int, int]:
    try:
        size, views = text.split("/")
        w, h = (int(x) for x in size.lower().split("x"))
        return w, h, int(views)
    except ValueError:
        raise SystemExit(f"--cases: expected WxH/V, got {text!r}") from None


def run_case(width: int, height: int, views: int, repeats: int, threads: int) -> dict:
    """Export, then alternate onnxruntime / PyTorch plain / PyTorch default runs."""
    net = CVPMVSNet.pretrained(precision="fp32")
    plain = net.with_config(engine="plain")
    images, K, E, dmin, dmax = scene(width, height, views)
    inputs = onnx_inputs(images[0], K[0], E[0], dmin, dmax)
    tensors = [torch.from_numpy(inputs[n]) for n in INPUT_NAMES]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cvp.onnx"
        t0 = time.perf_counter()
        export_onnx(net, path, height, width, views)
        export_s = time.perf_counter() - t0
        size_mib = path.stat().st_size / 2**20
        t0 = time.perf_counter()
        session = onnx_session(path, threads)
        load_s = time.perf_counter() - t0
        times: dict[str, list[float]] = {"onnxruntime": [], "torch_plain": [], "torch_auto": []}

        def torch_run(model):
            with torch.inference_mode():
                return model(*tensors).depth.numpy()

        runs = {"onnxruntime": lambda: run_onnx(session, inputs)[0],
                "torch_plain": lambda: torch_run(plain), "torch_auto": lambda: torch_run(net)}
        outputs = {name: fn() for name, fn in runs.items()}  # warm-up, and the depths
        for _ in range(repeats):
            for name, fn in runs.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    ref = outputs["torch_plain"]
    rel = np.abs(outputs["onnxruntime"] - ref) / np.abs(ref)
    return {
        "case": f"{width}x{height}/{views}", "levels": net.check_size(height, width),
        "export_s": round(export_s, 2), "onnx_mib": round(size_mib, 2),
        "session_s": round(load_s, 2),
        "seconds_per_view": {k: round(statistics.median(v), 3) for k, v in times.items()},
        "runs": {k: [round(x, 3) for x in v] for k, v in times.items()},
        "depth_rel_median": float(np.median(rel)), "depth_rel_max": float(rel.max()),
        "depth_within_1e-3": float((rel <= 1e-3).mean()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default="320x256/5,640x480/5", help="WxH/V, comma-separated")
    p.add_argument("--repeats", type=int, default=3, help="timed runs of each (count)")
    p.add_argument("--threads", type=int, default=None,
                   help="threads for both runtimes (count; default torch's intra-op count)")
    p.add_argument("--json", type=Path, default=RESULTS, help="results file")
    args = p.parse_args(argv)
    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    import onnxruntime

    header = {
        "cpu": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": threads, "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
        "python": platform.python_version(), "cores": os.cpu_count(),
    }
    print(f"CPU: {header['cpu']}, torch CPU capability {header['cpu_capability']}, "
          f"{threads} threads; torch {header['torch']}, onnxruntime {header['onnxruntime']}")
    results = []
    print(f"{'case':>11} {'levels':>6} {'export s':>9} {'onnxruntime s/view':>19} "
          f"{'torch plain s/view':>19} {'torch auto s/view':>18} {'depth within 1e-3':>18}")
    for text in args.cases.split(","):
        r = run_case(*_parse_case(text), args.repeats, threads)
        results.append(r)
        s = r["seconds_per_view"]
        print(f"{r['case']:>11} {r['levels']:>6} {r['export_s']:>9.1f} {s['onnxruntime']:>19.2f} "
              f"{s['torch_plain']:>19.2f} {s['torch_auto']:>18.2f} "
              f"{r['depth_within_1e-3']:>17.2%}", flush=True)
        # after every case: a long run interrupted later keeps what it measured
        atomic_write_text(args.json, json.dumps({**header, "results": results}, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
