"""CPU forward-pass benchmark of CVPMVSNet: wall time, peak RSS, FLOPs and conv throughput.

Every case runs in a fresh subprocess (so its peak RSS is its own) in eval mode under
``torch.inference_mode``. ``--weights shipped`` (the default) times what users run:
``CVPMVSNet.pretrained()`` as shipped (its stored config: 96 coarse planes, per-level BatchNorm
statistics, selecting upsampling, ``precision="auto"``); ``--weights random`` times random
weights with running statistics, coarse M = 48 and 8 residual hypotheses. In the same
process every convolution of the forward is then timed as a bare ``torch.nn.functional`` conv
of the same shape (default layout, random inputs): "stack / network" is that time over the
network's, i.e. the network's throughput as a share of its own convolutions run bare.
Timings on a shared machine are noisy (docs/design.md sec. 7: about +-30%): compare ratios
measured in one run.
``--busy N`` also times every case with N busy-looping processes beside it and reports each
network's slowdown factor (busy / quiet time). ``--compare-to`` times another source tree
(e.g. ``git archive HEAD``) case by case in the same run; ``--against-released`` times a
stand-in for the released implementation (this package's legacy mode, which computes the
released numerics, run through the plain ``nn.Module`` paths the released code uses, 48
planes, fp32, glibc's allocator) alternated with this code, and reports the speed-up of each
round. ``--phases`` splits the forward's time into its phases and prints the time it would
take with both conv phases at the bare stack's throughput (:func:`conv_ceiling`). The header
names the CPU model, torch's CPU capability and whether bfloat16 is native.

Usage (from the repository root)::

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/forward.py
    .venv/bin/python benchmarks/forward.py --cases 640x480/5 --precision both --repeats 3
    .venv/bin/python benchmarks/forward.py --cases 640x480/5 --compare-to /tmp/cvptools-head
    .venv/bin/python benchmarks/forward.py --cases 640x480/5 --against-released --rounds 3

This is not a test; it prints a table and the targets it meets (see benchmarks/README.md)
and writes the results to ``benchmarks/results_forward.json`` (``--json``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

#: name -> (width, height, views, levels)
CASES: dict[str, tuple[int, int, int, int]] = {
    "160x128/3": (160, 128, 3, 2),
    "640x480/5": (640, 480, 5, 4),
    "1600x1184/5": (1600, 1184, 5, 5),
    "640x480/3": (640, 480, 3, 4),
    "640x480/10": (640, 480, 10, 4),
}
COARSE_PLANES = 48
RESIDUAL = 8
DEPTH_RANGE = (425.0, 905.0)  # DTU-like, mm

#: The one current results file of this benchmark.
RESULTS = Path(__file__).resolve().parent / "results_forward.json"
#: The released implementation on these machines (docs/design.md sec. 7): seconds, GiB.
RELEASED = {"160x128/3": (1.65, 0.70), "640x480/5": (12.5, 1.74), "1600x1184/5": (95.0, 7.4)}


# ----------------------------------------------------------------------------- scene
def scene(width: int, height: int, views: int):
    """A DTU-like ring rig (650 mm away, ~95 mm baselines, f = 1.8 W) over a textured slanted
    plane rendered analytically. Returns float32 network inputs (batch 1)."""
    import torch

    from cvptools.geometry.camera import look_at

    Ks, Es = [], []
    target = torch.zeros(3, dtype=torch.float64)
    down = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    f = 1.8 * width
    for i in range(views):
        ang = 2 * math.pi * i / views + 0.4
        r = 0.0 if i == 0 else 90.0 + 5.0 * (i % 3)
        c = torch.tensor([r * math.cos(ang), r * math.sin(ang), -650.0], dtype=torch.float64)
        Es.append(look_at(c, target, down))
        Ks.append(torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]],
                               dtype=torch.float64))
    n = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    n = n / n.norm()
    images = torch.empty(1, views, 3, height, width)
    rows = max(1, 2**16 // width)  # render in row blocks: little memory beside the images
    for i, (K, E) in enumerate(zip(Ks, Es)):
        R, t = E[:3, :3], E[:3, 3]
        ctr = -R.T @ t
        A = R.T @ torch.linalg.inv(K)
        for r0 in range(0, height, rows):
            v, u = torch.meshgrid(torch.arange(r0, min(height, r0 + rows), dtype=torch.float64),
                                  torch.arange(width, dtype=torch.float64), indexing="ij")
            ray = A @ torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)
            s = -(n @ ctr) / (n @ ray)
            X = ctr[:, None] + s * ray
            x, y = X[0], X[1]
            # Periods 4 .. 60 mm: texture at every pyramid level.
            g = (torch.sin(1.6 * x + 0.3 * y) + torch.sin(0.45 * y - 0.7 * x + 1)
                 + torch.sin(0.11 * x + 0.17 * y) + 0.5 * torch.sin(0.31 * (x + y)))
            rgb = torch.stack([0.5 + 0.12 * g, 0.5 + 0.1 * torch.sin(0.9 * y + 0.2 * x),
                               0.5 + 0.1 * g * torch.cos(0.05 * x)]).clamp(0, 1)
            images[0, i, :, r0:r0 + v.shape[0]] = rgb.reshape(3, v.shape[0], width).float()
    return (
        images,
        torch.stack(Ks).float()[None],
        torch.stack(Es).float()[None],
        torch.tensor([DEPTH_RANGE[0]]),
        torch.tensor([DEPTH_RANGE[1]]),
    )


# ----------------------------------------------------------------------------- FLOPs
def feature_flops(channels, h: int, w: int) -> int:
    """FLOPs (2 per multiply-add) of the 3x3 feature convs on one ``h x w`` image."""
    total, cin = 0, 3
    for c in channels:
        total += 2 * 9 * cin * c * h * w
        cin = c
    return total


def regularizer_flops(m: int, h: int, w: int, c: int = 16, base: int = 16) -> int:
    """FLOPs of CostRegularization3D on a ``(c, m, h, w)`` volume (transposed convs counted
    per input voxel, like torch.utils.flop_counter)."""
    b1, b2, b4 = base, 2 * base, 4 * base
    full, half = m * h * w, (m // 2) * (h // 2) * (w // 2)
    k = 2 * 27
    f = k * (c * b1 + b1 * b1) * full  # conv0, conv0a
    f += k * b1 * b2 * half  # conv1 (stride 2: output voxels)
    f += k * (2 * b2 * b2 + b2 * b4 + 2 * b4 * b4) * half  # conv2, 2a, 3, 4, 4a
    f += k * b4 * b2 * half  # conv5 (transposed, stride 1)
    f += k * b2 * b1 * half  # conv6 (transposed, stride 2: input voxels)
    f += k * b1 * 1 * full  # prob0
    return f


def network_flops(width, height, views, levels, channels=None,
                  coarse_planes: int = COARSE_PLANES) -> dict[str, int]:
    if channels is None:
        channels = (64, 64, 64, 32, 32, 32, 16, 16, 16)
    feat = reg = 0
    for level in range(levels):
        h, w = height >> level, width >> level
        feat += views * feature_flops(channels, h, w)
        m = coarse_planes if level == levels - 1 else RESIDUAL
        reg += regularizer_flops(m, h, w, channels[-1])
    return {"feature": feat, "regularizer": reg, "total": feat + reg}


# ----------------------------------------------------------------------------- worker
def _peak_rss_gib() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def _apply_channels_last(net, flag):
    """Run the fast engine in (or out of) channels-last layout: the model resolves its engine
    per forward, so its ``resolve_engine`` is wrapped. Trees without an engine set the old
    per-module switches."""
    if flag is None:
        return
    try:
        import dataclasses

        import cvptools.models.cvp as cvp
        from cvptools.engine import FastEngine
    except ImportError:
        for mod in (net.feature_net, net.regularizer):
            if hasattr(mod, "channels_last"):
                mod.channels_last = bool(flag)
        return
    inner = cvp.resolve_engine

    def resolve(name, device):
        engine = inner(name, device)
        if isinstance(engine, FastEngine):
            engine = dataclasses.replace(engine, channels_last=bool(flag))
        return engine

    cvp.resolve_engine = resolve  # this worker process only


def _calibrate(torch, net, cfg_cls, net_cls):
    """Unit-scale random weights with BatchNorm statistics of a 160x128 render (see
    tests/models/cvp_scenes.calibrate): realistic logits for the bf16 comparison."""
    torch.manual_seed(0)
    for m in net.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d, torch.nn.ConvTranspose3d)):
            torch.nn.init.kaiming_normal_(m.weight, a=0.1, nonlinearity="leaky_relu")
            if m.bias is not None:
                torch.nn.init.zeros_(m.bias)
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None
    small = net_cls(cfg_cls(levels=2, coarse_planes=COARSE_PLANES),
                    feature_net=net.feature_net, regularizer=net.regularizer)
    small.train()
    with torch.no_grad():
        small(*scene(160, 128, 3))
    net.eval()


def _bare_stack(torch, precision: str, channels_last: bool, repeats: int) -> dict:
    """Time plain nn.Conv2d / nn.Conv3d layers shaped like the network's big layers."""
    nn = torch.nn
    c2 = nn.Sequential(*[nn.Conv2d(64, 64, 3, padding=1) for _ in range(3)]).eval()
    c3 = nn.Sequential(*[nn.Conv3d(32, 32, 3, padding=1, bias=False) for _ in range(2)]).eval()
    x2 = torch.rand(1, 64, 240, 320)
    x3 = torch.rand(1, 32, 8, 120, 160)
    if channels_last:
        c2, x2 = c2.to(memory_format=torch.channels_last), x2.contiguous(
            memory_format=torch.channels_last)
        c3, x3 = c3.to(memory_format=torch.channels_last_3d), x3.contiguous(
            memory_format=torch.channels_last_3d)
    flops = 3 * 2 * 9 * 64 * 64 * 240 * 320 + 2 * 2 * 27 * 32 * 32 * 8 * 120 * 160
    ctx = (torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16"
           else torch.autocast("cpu", enabled=False))
    times = []
    with torch.inference_mode(), ctx:
        for i in range(repeats + 1):
            t = time.perf_counter()
            c2(x2)
            c3(x3)
            if i:
                times.append(time.perf_counter() - t)
    t = statistics.median(times)
    return {"stack_gflops": flops / t / 1e9, "stack_s": t, "stack_flops": flops}


def _same_shape_stack(torch, net, width: int, height: int, views: int, levels: int,
                      precision: str, repeats: int) -> dict:
    """Time every convolution of one forward of ``net`` as bare ``torch.nn.functional`` convs
    of the same shapes (default layout, separate bias and activation left out), on random
    inputs: what the same convolutions cost without the network around them."""
    F = torch.nn.functional
    convs2d = [m for m in net.feature_net.modules() if isinstance(m, torch.nn.Conv2d)]
    reg = net.regularizer
    ctx = (torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16"
           else torch.autocast("cpu", enabled=False))
    times = []
    with torch.inference_mode(), ctx:
        for i in range(repeats + 1):
            t = time.perf_counter()
            for level in range(levels):
                h, w = height >> level, width >> level
                for conv in convs2d:  # every view's feature network
                    x = torch.rand(views, conv.in_channels, h, w)
                    F.conv2d(x, conv.weight, conv.bias, padding=1)
                m = net.config.coarse_planes if level == levels - 1 else RESIDUAL
                shape = [m, h, w]
                for spec in reg.BLOCKS:
                    conv = getattr(reg, spec.name)[0]
                    x = torch.rand(1, conv.in_channels, *shape)
                    if spec.transposed:
                        F.conv_transpose3d(x, conv.weight, None, spec.stride, 1,
                                           spec.stride - 1)
                        shape = [n * spec.stride for n in shape]
                    else:
                        F.conv3d(x, conv.weight, None, spec.stride, 1)
                        shape = [(n + 1) // spec.stride if spec.stride > 1 else n
                                 for n in shape]
                head = getattr(reg, reg.HEAD)
                F.conv3d(torch.rand(1, head.in_channels, *shape), head.weight, head.bias,
                         1, 1)
            if i:
                times.append(time.perf_counter() - t)
    return {"same_shape_stack_s": statistics.median(times)}


#: What ``--phases`` times: (module, attribute, phase). The model calls each through its
#: engine or its module's globals, so wrapping the attribute times every call of a forward.
#: ``VarianceRows.fill`` runs inside the regulariser's windows, on its workers.
PHASE_TARGETS = (
    ("cvptools.engine.engines", "FastEngine.features", "features"),
    ("cvptools.engine.engines", "PlainEngine.features", "features"),
    ("cvptools.engine.engines", "FastEngine.regularize", "regulariser"),
    ("cvptools.engine.engines", "PlainEngine.regularize", "regulariser"),
    ("cvptools.models.cvp", "variance_cost_volume", "cost volume"),
    ("cvptools.layers.cost_volume", "VarianceRows.fill", "cost volume"),
    ("cvptools.models.cvp", "select_depth_candidates", "depth selection"),
    ("cvptools.layers.hypotheses", "ResidualHypotheses.forward", "residual ranges"),
)


@contextlib.contextmanager
def phase_timer(targets=PHASE_TARGETS, clock=time.perf_counter):
    """Wall seconds per phase of what runs inside, each call's own time only: a phase called
    inside another (a source view's features made while the cost volume reads them) counts
    to itself, not to its caller. A call on another thread (a worker) counts as wall time its
    seconds divided by the number of threads that ran that phase inside the same phase of the
    calling thread (the workers run side by side), taken from that phase. ``targets``:
    (module name or object, dotted attribute, phase); attributes a tree lacks are skipped.
    Yields the dict it fills."""
    import importlib
    import threading

    spent: dict[str, float] = {}
    stack: list[str] = []  # the calling thread's
    owner = threading.get_ident()
    lock = threading.Lock()
    on_workers: dict[tuple[str, str | None], dict[int, float]] = {}
    undo = []

    def timed(inner, phase):
        def call(*a, **k):
            me = threading.get_ident()
            if me != owner:
                t = clock()
                try:
                    return inner(*a, **k)
                finally:
                    dt = clock() - t
                    with lock:
                        seen = on_workers.setdefault((phase, stack[-1] if stack else None), {})
                        seen[me] = seen.get(me, 0.0) + dt
            stack.append(phase)
            t = clock()
            try:
                return inner(*a, **k)
            finally:
                dt = clock() - t
                stack.pop()
                spent[phase] = spent.get(phase, 0.0) + dt
                if stack:
                    spent[stack[-1]] -= dt
                elif on_workers:  # the outermost call ended: its workers' share
                    for (ph, parent), per_thread in on_workers.items():
                        wall = sum(per_thread.values()) / len(per_thread)
                        spent[ph] = spent.get(ph, 0.0) + wall
                        if parent is not None:
                            spent[parent] -= wall
                    on_workers.clear()
        return call

    try:
        for mod, attr, phase in targets:
            try:
                obj = importlib.import_module(mod) if isinstance(mod, str) else mod
                *path, name = attr.split(".")
                for part in path:
                    obj = getattr(obj, part)
                inner = getattr(obj, name)
            except (ImportError, AttributeError):
                continue
            undo.append((obj, name, vars(obj).get(name)))
            setattr(obj, name, timed(inner, phase))
            spent.setdefault(phase, 0.0)
        yield spent
    finally:
        for obj, name, own in reversed(undo):
            if own is None:  # inherited: drop the override
                delattr(obj, name)
            else:
                setattr(obj, name, own)


def conv_ceiling(total_s: float, phases: dict[str, float], flops: dict[str, int],
                 gflops: float) -> float:
    """Seconds a forward would take if its feature network and regulariser phases were their
    convolutions alone at ``gflops`` (the bare stack's throughput) and every other phase took
    what it took (``total_s`` minus those two phases): a bound on what faster convolutions
    can give."""
    rest = total_s - phases.get("features", 0.0) - phases.get("regulariser", 0.0)
    return rest + (flops["feature"] + flops["regularizer"]) / (gflops * 1e9)


def accuracy_worker(spec: dict) -> dict:
    """bf16 vs fp32 depth of the same calibrated weights, in units of the finest spacing."""
    import torch

    from cvptools.models import CVPConfig, CVPMVSNet

    torch.set_num_threads(spec["threads"])
    width, height, views, levels = CASES[spec["case"]]
    cfg = CVPConfig(levels=levels, coarse_planes=COARSE_PLANES, residual_hypotheses=RESIDUAL)
    net = CVPMVSNet(cfg)
    _calibrate(torch, net, CVPConfig, CVPMVSNet)
    bf = CVPMVSNet(CVPConfig(**{**cfg.to_dict(), "precision": "bf16"})).eval()
    bf.load_state_dict(net.state_dict())
    inputs = scene(width, height, views)
    outs = []
    for model in (net, bf):
        _apply_channels_last(model, spec["channels_last"])
        with torch.inference_mode():
            outs.append(model(*inputs))
    spacing = outs[0].search_ranges[0].span / RESIDUAL
    rel = ((outs[1].depth - outs[0].depth).abs() / spacing).flatten()
    rel = rel[torch.randperm(rel.numel(), generator=torch.Generator().manual_seed(0))[:2**20]]
    return {"bf16_vs_fp32_median": float(rel.median()),
            "bf16_vs_fp32_p90": float(rel.quantile(0.9)),
            "spacing_median": float(spacing.median())}


def released_equivalent(cfg_cls, net_cls, levels: int):
    """The stand-in for the released implementation: ``legacy=True`` (the released numerics,
    docs/design.md sec. 4) on the plain engine (``engine="plain"``: the modules' own
    ``nn.Conv2d``, ``nn.Conv3d`` + ``BatchNorm3d`` + ReLU forwards, as released), fp32, in
    eval mode. Its peak RSS and time match docs/design.md sec. 7 (benchmarks/HISTORY.md)."""
    return net_cls(cfg_cls(levels=levels, coarse_planes=COARSE_PLANES,
                           residual_hypotheses=RESIDUAL, legacy=True, engine="plain")).eval()


def worker(spec: dict) -> dict:
    import torch

    import cvptools
    from cvptools.models import CVPConfig, CVPMVSNet

    if spec.get("mode") == "accuracy":
        return accuracy_worker(spec)
    released = spec.get("mode") == "released"
    if released:  # the released code tunes nothing
        spec = {**spec, "allocator": "default", "precision": "fp32", "channels_last": None}
    torch.set_num_threads(spec["threads"])
    if spec.get("allocator", "tuned") == "tuned":
        try:  # as the cvptools command line does (absent from older trees: then default)
            from cvptools.runtime import tune_cpu_allocator
        except ImportError:
            pass
        else:
            tune_cpu_allocator()
    elif spec.get("allocator") == "recycle":
        from cvptools.runtime import tune_cpu_allocator

        tune_cpu_allocator(mmap_threshold=None)
    width, height, views, levels = CASES[spec["case"]]
    torch.manual_seed(0)
    if released:
        net = released_equivalent(CVPConfig, CVPMVSNet, levels)
    elif spec.get("weights") == "shipped":
        kw = {"engine": spec["engine"]} if spec.get("engine") else {}
        if spec["precision"] != "shipped":
            kw["precision"] = spec["precision"]
        net = CVPMVSNet.pretrained(levels=levels, **kw)
        _apply_channels_last(net, spec["channels_last"])
    else:
        kw = {"engine": spec["engine"]} if spec.get("engine") else {}  # older trees lack it
        prec = "fp32" if spec["precision"] == "shipped" else spec["precision"]
        cfg = CVPConfig(levels=levels, coarse_planes=COARSE_PLANES,
                        residual_hypotheses=RESIDUAL, precision=prec, **kw)
        net = CVPMVSNet(cfg).eval()
        _apply_channels_last(net, spec["channels_last"])
    try:  # the arithmetic the network runs in here (older trees: the config's own)
        from cvptools.engine.precision import resolve_precision

        computes = resolve_precision(net.config.precision, "cpu")
    except ImportError:
        computes = net.config.precision
    inputs = scene(width, height, views)
    times, cpu = [], []
    phases = {}
    with torch.inference_mode():
        out = None
        for i in range(spec["repeats"] + 1):  # the first run warms up
            out = None  # a pipeline writes and drops each output before the next view
            timer = phase_timer() if i and spec.get("phases") else contextlib.nullcontext({})
            with timer as spent:
                t, c = time.perf_counter(), time.process_time()
                out = net(*inputs)
                if i:
                    times.append(time.perf_counter() - t)
                    cpu.append(time.process_time() - c)
            for k, v in spent.items():
                phases.setdefault(k, []).append(v)
    rss = _peak_rss_gib()
    res = {
        "case": spec["case"],
        "precision": "released-equivalent" if released else spec["precision"],
        "median_s": statistics.median(times),
        "times": times,
        "cpu_s": statistics.median(cpu),
        "peak_rss_gib": rss,
        "flops": network_flops(width, height, views, levels,
                               coarse_planes=net.config.coarse_planes),
        "weights": "released-equivalent" if released else spec.get("weights", "random"),
        "busy": spec.get("busy", 0),
        "cvptools": os.path.dirname(cvptools.__file__),
        "threads": torch.get_num_threads(),
    }
    res["gflops"] = res["flops"]["total"] / res["median_s"] / 1e9
    if phases:  # per phase the median over the timed forwards; "other": the rest of the median
        res["phases"] = {k: statistics.median(v) for k, v in phases.items()}
    cl = True if spec["channels_last"] is None else spec["channels_last"]  # the engine's default
    res["computes"] = computes
    res.update(_bare_stack(torch, computes, cl, max(3, spec["repeats"])))
    res["fraction_of_stack"] = res["gflops"] / res["stack_gflops"]
    del out
    if not released:
        res.update(_same_shape_stack(torch, net, width, height, views, levels, computes,
                                     max(1, spec["repeats"])))
        res["of_same_shape_stack"] = res["same_shape_stack_s"] / res["median_s"]
    return res


def check_flops() -> int:
    """Compare the analytic count with torch.utils.flop_counter on two small cases."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from cvptools.models import CVPConfig, CVPMVSNet

    worst = 0.0
    for width, height, views, levels in [(160, 128, 3, 2), (64, 48, 2, 3)]:
        net = CVPMVSNet(CVPConfig(levels=levels, coarse_planes=COARSE_PLANES)).eval()
        with FlopCounterMode(display=False) as counter, torch.enable_grad():
            net(*scene(width, height, views))  # autograd on: the plain F.conv* path
        counted = counter.get_total_flops()
        analytic = network_flops(width, height, views, levels)["total"]
        rel = abs(counted - analytic) / analytic
        worst = max(worst, rel)
        print(f"{width}x{height}/{views} {levels} levels: FlopCounterMode {counted:.4e}, "
              f"analytic {analytic:.4e} (convs only), relative difference {rel:.1e}")
    # The counter also sees the geometry's small matmuls: a few 1e-5 more.
    return 0 if worst < 1e-3 else 1


# ----------------------------------------------------------------------------- parent
def run_case(case, precision, args, src=None, mode="time", busy: int = 0) -> dict:
    spec = {"case": case, "precision": precision, "repeats": args.repeats,
            "threads": args.threads, "channels_last": args.channels_last, "mode": mode,
            "allocator": args.allocator, "engine": args.engine, "weights": args.weights,
            "busy": busy, "phases": args.phases and mode == "time"}
    with busy_processes(busy):
        return _run_worker(case, precision, spec, src)


@contextlib.contextmanager
def busy_processes(n: int):
    """``n`` processes spinning a core each while the block runs (a competing load)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        if procs:
            time.sleep(0.5)  # let them start spinning
        yield
    finally:
        for pr in procs:
            pr.kill()
            pr.wait()


def _run_worker(case, precision, spec, src) -> dict:
    args = argparse.Namespace(threads=spec["threads"])
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    if src:
        env["PYTHONPATH"] = os.path.abspath(src) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(spec)],
        env=env, capture_output=True, text=True,
    )
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-3:]
        return {"case": case, "precision": precision, "error": " | ".join(tail)}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _pool(runs: list[dict]) -> dict:
    """One result from several workers of the same case: times pooled, peak RSS the max."""
    if len(runs) == 1 or any("error" in r for r in runs):
        return next((r for r in runs if "error" in r), runs[0])
    out = dict(runs[-1])
    out["times"] = [t for r in runs for t in r["times"]]
    out["median_s"] = statistics.median(out["times"])
    out["cpu_s"] = statistics.median(r["cpu_s"] for r in runs)
    out["peak_rss_gib"] = max(r["peak_rss_gib"] for r in runs)
    out["stack_gflops"] = statistics.median(r["stack_gflops"] for r in runs)
    out["gflops"] = out["flops"]["total"] / out["median_s"] / 1e9
    out["fraction_of_stack"] = out["gflops"] / out["stack_gflops"]
    if all("same_shape_stack_s" in r for r in runs):
        out["same_shape_stack_s"] = statistics.median(r["same_shape_stack_s"] for r in runs)
        out["of_same_shape_stack"] = out["same_shape_stack_s"] / out["median_s"]
    if all("phases" in r for r in runs):
        out["phases"] = {k: statistics.median(r["phases"].get(k, 0.0) for r in runs)
                         for k in runs[0]["phases"]}
    out["rounds"] = len(runs)
    return out


def phase_rows(r: dict, released: dict | None = None) -> list[str]:
    """Markdown rows of one result's ``phases`` (seconds, share of the forward, conv
    GFLOP/s of the two conv phases, the rest as "other") and its ``ceiling_s``
    (:func:`conv_ceiling`), with the speed-up that ceiling would give against the
    released-equivalent of the same run."""
    ph, total, fl = r["phases"], r["median_s"], r["flops"]
    conv = {"features": fl["feature"], "regulariser": fl["regularizer"]}
    rows = []
    for name, sec in [*ph.items(), ("other", total - sum(ph.values())), ("total", total)]:
        f = conv.get(name, fl["total"] if name == "total" else None)
        rows.append(f"| {r['case']} | {name} | {sec:.2f} | {100 * sec / total:.0f}% | "
                    + (f"{f / 1e9:.0f} | {f / sec / 1e9:.0f} |" if f and sec > 0 else "- | - |"))
    ceiling = r["ceiling_s"]
    best = "-" if released is None else f"{released['ratio'] * total / ceiling:.2f}x"
    rows.append(f"| {r['case']} | ceiling: both conv phases at the bare stack's "
                f"{r['stack_gflops']:.0f} GFLOP/s, the rest as measured | {ceiling:.2f} | "
                f"{100 * ceiling / total:.0f}% | speed-up against the released-equivalent: "
                f"{best} | |")
    return rows


def _fmt_row(r, base=None) -> str:
    if "error" in r:
        return f"| {r['case']} | {r['precision']} | failed: {r['error']} |"
    rel = RELEASED.get(r["case"])
    cells = [
        r["case"], r["precision"], f"{r['median_s']:.2f}", f"{r['cpu_s']:.1f}",
        f"{r['peak_rss_gib']:.2f}",
        f"{r['flops']['total'] / 1e9:.0f}", f"{r['gflops']:.0f}",
        f"{r['same_shape_stack_s']:.2f}" if "same_shape_stack_s" in r else "-",
        f"{100 * r['of_same_shape_stack']:.0f}%" if "of_same_shape_stack" in r else "-",
        f"{rel[0] / r['median_s']:.1f}x / {rel[1] / r['peak_rss_gib']:.1f}x" if rel else "-",
    ]
    if base is not None:
        if "error" in base:
            cells.append("baseline failed")
        else:
            cells.append(f"{base['median_s'] / r['median_s']:.2f}x / "
                         f"{base['cpu_s'] / r['cpu_s']:.2f}x / "
                         f"{base['peak_rss_gib'] / r['peak_rss_gib']:.2f}x")
    if "bf16_vs_fp32_median" in r:
        cells.append(f"{r['bf16_vs_fp32_median']:.3f}")
    return "| " + " | ".join(cells) + " |"


#: case -> minimum speed-up against the released-equivalent of the same run, by the CPU's
#: torch capability (AVX-512 machines have the wider vector units the targets assume).
SPEEDUP_TARGETS = {"640x480/5": {"AVX512": 2.0, "AVX2": 1.5}, "1600x1184/5": {"*": 2.5}}
#: case -> peak RSS limit (GiB).
RSS_TARGETS = {"640x480/5": 0.9, "1600x1184/5": 3.5}


def against_released(ours: list[dict], equivalent: list[dict]) -> dict | None:
    """This code against the released-equivalent of the same rounds (alternated workers).

    Returns the median over rounds of the per-round time ratio (equivalent / ours: each round
    runs both in one phase of the host), the pooled times and the peak-RSS ratio, and the time
    at the released reference speed: ``RELEASED time / ratio``, i.e. what this code takes when
    the host runs the released code in docs/design.md sec. 7's time. None when a run failed or the
    case has no reference.
    """
    case = ours[0]["case"] if ours else None
    if (case not in RELEASED or not equivalent or len(ours) != len(equivalent)
            or any("error" in r for r in ours + equivalent)):
        return None
    ratios = [e["median_s"] / o["median_s"] for o, e in zip(ours, equivalent)]
    ratio = statistics.median(ratios)
    return {
        "case": case, "precision": ours[0]["precision"], "ratio": ratio, "round_ratios": ratios,
        "ours_s": statistics.median(t for r in ours for t in r["times"]),
        "equivalent_s": statistics.median(t for r in equivalent for t in r["times"]),
        "rss_ratio": (max(e["peak_rss_gib"] for e in equivalent)
                      / max(o["peak_rss_gib"] for o in ours)),
        "at_released_speed_s": RELEASED[case][0] / ratio,
    }


def targets(results: list[dict], released: list[dict] = (),
            slowdowns: list[dict] = ()) -> list[tuple[str, str, bool | None]]:
    """(target, measured, met) for the targets the run has data for: speed-ups against the
    released-equivalent of the same run (:func:`against_released`), peak memory, memory flat
    in the views, slowdown beside busy processes (``slowdowns``) and the share of a bare
    conv stack's throughput."""
    import torch

    capability = torch.backends.cpu.get_cpu_capability()
    get = {(r["case"], r["precision"]): r for r in results if "error" not in r}
    out = []
    for a in released:
        want = SPEEDUP_TARGETS.get(a["case"], {})
        limit = want.get(capability, want.get("*", want.get("AVX2")))
        if limit is not None:
            out.append((f"{a['precision']} {a['case']}: >= {limit:g}x the released-equivalent "
                        f"({capability})", f"{a['ratio']:.2f}x", a["ratio"] >= limit))
    for (case, prec), r in sorted(get.items()):
        limit = RSS_TARGETS.get(case)
        if limit is not None:
            out.append((f"{prec} {case}: peak RSS <= {limit:g} GiB", f"{r['peak_rss_gib']:.2f} GiB",
                        r["peak_rss_gib"] <= limit))
    for prec in ("fp32", "bf16", "shipped", "auto"):
        a, b = get.get(("640x480/3", prec)), get.get(("640x480/10", prec))
        if a and b:
            ratio = b["peak_rss_gib"] / a["peak_rss_gib"]
            out.append((f"{prec} peak RSS 10 views <= 1.15x 3 views", f"{ratio:.2f}x",
                        ratio <= 1.15))
    for r in slowdowns:
        q, b = r.get("quiet_s"), r.get("busy_s")
        rq, rb = r.get("released_quiet_s"), r.get("released_busy_s")
        if q and b and rq and rb:
            out.append((f"{r['precision']} {r['case']} beside {r['busy']} busy process(es): "
                        "slowdown <= the released-equivalent's",
                        f"{b / q:.2f}x vs {rb / rq:.2f}x", b / q <= rb / rq))
    for (case, prec), r in sorted(get.items()):
        if "of_same_shape_stack" in r:
            out.append((f"{prec} {case}: network throughput >= 80% of its own convolutions "
                        "run as a bare stack (same shapes)",
                        f"{100 * r['of_same_shape_stack']:.0f}% ({r['same_shape_stack_s']:.2f} s "
                        f"stack / {r['median_s']:.2f} s network)",
                        r["of_same_shape_stack"] >= 0.8))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default=",".join(CASES),
                   help=f"comma-separated cases WIDTHxHEIGHT/VIEWS from {list(CASES)}")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed runs per case after one warm-up run (median reported; >= 1)")
    p.add_argument("--precision", choices=("shipped", "auto", "fp32", "bf16", "both"),
                   default="shipped",
                   help="network precision (CVPConfig.precision; shipped: the weights' stored "
                        "one, fp32 for random weights); both = fp32 and bf16")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                   help="run the fast engine in channels-last layout or not (default: the "
                        "engine's, on)")
    p.add_argument("--engine", choices=("auto", "plain", "fast"), default=None,
                   help="CVPConfig.engine of the timed network (default: the config's, auto)")
    p.add_argument("--threads", type=int, default=2, help="torch / OpenMP threads (cores)")
    p.add_argument("--weights", choices=("shipped", "random"), default="shipped",
                   help="shipped: CVPMVSNet.pretrained() with its stored config (what users "
                        "run); random: random weights, running statistics, M=48 (default "
                        "shipped)")
    p.add_argument("--busy", type=int, default=0, metavar="N",
                   help="also time every case (and the released-equivalent) with N "
                        "busy-looping processes beside it; reports slowdown factors")
    p.add_argument("--allocator", choices=("tuned", "recycle", "default"), default="default",
                   help="tuned: cvptools.runtime.tune_cpu_allocator() in each worker, as the "
                        "cvptools CLI does (16 MiB mmap threshold, 1 GiB trim threshold); "
                        "recycle: tune_cpu_allocator(mmap_threshold=None) (nothing mmapped); "
                        "default: glibc's, what a Python program gets (the default)")
    p.add_argument("--compare-to", metavar="DIR", default=None,
                   help="another source tree holding cvptools/ (e.g. an export of git HEAD): "
                        "each case also runs with it, and speed / memory ratios are printed")
    p.add_argument("--against-released", action="store_true",
                   help="also time the released-equivalent (legacy numerics on the plain "
                        "nn.Module paths, fp32, glibc's allocator) of each case that "
                        "docs/design.md sec. 7 measured, alternated with this code, and "
                        "report the time targets at the released reference speed")
    p.add_argument("--rounds", type=int, default=1,
                   help="with --compare-to / --against-released: alternate the runs this "
                        "many times per case (a fresh worker of --repeats forwards each); "
                        "times are pooled. The host's speed drifts over minutes, so "
                        "alternating is what makes the ratio fair")
    p.add_argument("--phases", action="store_true",
                   help="time the forward's phases (features, cost volume, regulariser, depth "
                        "selection, residual ranges) and print the time the forward would "
                        "take with every convolution at the bare stack's throughput")
    p.add_argument("--no-accuracy", action="store_true",
                   help="skip the bf16-vs-fp32 depth comparison (a separate process with "
                        "calibrated random weights: one fp32 and one bf16 forward)")
    p.add_argument("--json", metavar="FILE", default=str(RESULTS),
                   help="where the results go as JSON (default: benchmarks/results_forward.json, "
                        "the one current file of this benchmark; '-': not written)")
    p.add_argument("--check-flops", action="store_true",
                   help="only compare the analytic FLOP count with torch.utils.flop_counter")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    if args.check_flops:
        return check_flops()
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        p.error(f"unknown cases {unknown}; choose from {list(CASES)}")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    if args.rounds < 1:
        p.error("--rounds must be >= 1")
    precisions = ["fp32", "bf16"] if args.precision == "both" else [args.precision]
    if args.weights == "shipped" and args.precision == "shipped":
        precisions = ["shipped"]
    if args.busy < 0:
        p.error("--busy must be >= 0")
    header = ("| case | precision | time s | CPU s | peak RSS GiB | GFLOP | GFLOP/s "
              "| same-shape conv stack s | stack / network | vs released (time / RSS) |")
    if args.compare_to:
        header += " vs --compare-to (time / CPU / RSS) |"
    if "bf16" in precisions and not args.no_accuracy:
        header += " bf16-fp32 / spacing |"
    from cvptools.engine.precision import describe_cpu

    planes = "as shipped" if args.weights == "shipped" else f"M={COARSE_PLANES}/{RESIDUAL}"
    print(f"# CVPMVSNet forward on {describe_cpu()}; {args.threads} threads, weights "
          f"{args.weights} ({planes}), repeats {args.repeats}, channels-last "
          f"{args.channels_last}, allocator {args.allocator}")
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    results, bases, equivalents, released = [], [], [], []
    busy_runs: dict[tuple[str, str], list[dict]] = {}
    slowdowns: list[dict] = []
    for case in cases:
        runs = {prec: ([], []) for prec in precisions}  # (baseline runs, our runs)
        equiv: list[dict] = []
        for _ in range(args.rounds):  # alternated, so each round sees one phase of the host
            if args.against_released and case in RELEASED:
                equiv.append(run_case(case, "fp32", args, mode="released"))
            for prec in precisions:
                if args.compare_to:
                    runs[prec][0].append(run_case(case, prec, args, args.compare_to))
                runs[prec][1].append(run_case(case, prec, args))
        if args.busy:
            for _ in range(args.rounds):
                if case in RELEASED:
                    r_e = run_case(case, "fp32", args, mode="released", busy=args.busy)
                for prec in precisions:
                    r_o = run_case(case, prec, args, busy=args.busy)
                    busy_runs.setdefault((case, prec), []).append(r_o)
                if case in RELEASED:
                    busy_runs.setdefault((case, "released"), []).append(r_e)
            for prec in precisions:
                quiet_ours, busy_ours = _pool(runs[prec][1]), _pool(busy_runs[(case, prec)])
                row = {"case": case, "precision": prec, "busy": args.busy,
                       "quiet_s": quiet_ours.get("median_s"), "busy_s": busy_ours.get("median_s")}
                if equiv and (case, "released") in busy_runs:
                    qe, be = _pool(equiv), _pool(busy_runs[(case, "released")])
                    row.update(released_quiet_s=qe.get("median_s"),
                               released_busy_s=be.get("median_s"))
                slowdowns.append(row)
        if equiv:
            equivalents.append(_pool(equiv))
            print(_fmt_row(equivalents[-1]), flush=True)
        for prec in precisions:
            base = _pool(runs[prec][0]) if args.compare_to else None
            r = _pool(runs[prec][1])
            if equiv:
                a = against_released(runs[prec][1], equiv)
                if a is not None:
                    released.append(a)
            if prec == "bf16" and not args.no_accuracy and "error" not in r:
                acc = run_case(case, prec, args, mode="accuracy")
                r.update({k: v for k, v in acc.items() if k.startswith(("bf16", "spacing"))})
            results.append(r)
            bases.append(base)
            print(_fmt_row(r, base), flush=True)
    if released:
        print()
        print("| case | precision | this code s | released-equivalent s | ratio per round "
              "| ratio (median) | RSS ratio | at released speed s |")
        print("|---|---|---|---|---|---|---|---|")
        for a in released:
            rounds = ", ".join(f"{x:.2f}" for x in a["round_ratios"])
            print(f"| {a['case']} | {a['precision']} | {a['ours_s']:.2f} | "
                  f"{a['equivalent_s']:.2f} | {rounds} | {a['ratio']:.2f}x | "
                  f"{a['rss_ratio']:.2f}x | {a['at_released_speed_s']:.2f} |")
    timed = [r for r in results if "phases" in r]
    if timed:
        print()
        print("| case | phase | s | share | conv GFLOP | GFLOP/s |")
        print("|---|---|---|---|---|---|")
        for r in timed:
            r["ceiling_s"] = conv_ceiling(r["median_s"], r["phases"], r["flops"],
                                          r["stack_gflops"])
            a = next((a for a in released if a["case"] == r["case"]
                      and a["precision"] == r["precision"]), None)
            for row in phase_rows(r, a):
                print(row)
    if slowdowns:
        print()
        print(f"| case | precision | quiet s | with {args.busy} busy s | slowdown "
              f"| released-equivalent quiet s | busy s | slowdown |")
        print("|---|---|---|---|---|---|---|---|")
        for r in slowdowns:
            def sl(q, b):
                return f"{b / q:.2f}x" if q and b else "-"
            rq, rb = r.get("released_quiet_s"), r.get("released_busy_s")
            print(f"| {r['case']} | {r['precision']} | {r['quiet_s']:.2f} | {r['busy_s']:.2f} "
                  f"| {sl(r['quiet_s'], r['busy_s'])} | {rq or 0:.2f} | {rb or 0:.2f} "
                  f"| {sl(rq, rb)} |")
    print()
    print("| target | measured | met |")
    print("|---|---|---|")
    for name, measured, met in targets(results, released, slowdowns):
        print(f"| {name} | {measured} | {'-' if met is None else ('yes' if met else 'no')} |")
    if args.json and args.json != "-":
        from cvptools._atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(
            {"cpu": describe_cpu(), "args": vars(args), "results": results,
             "baseline": bases, "released_equivalent": equivalents,
             "against_released": released, "busy": slowdowns}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
