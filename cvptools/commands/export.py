"""``cvptools export``: the network as an ONNX graph for one image size and view count."""

from __future__ import annotations

import argparse
from pathlib import Path

from cvptools.cli import CLIError, check_output_file, flag_errors
from cvptools.commands._common import add_force_argument, refuse_existing_output

__all__ = ["register", "run", "EXPORT_FLAGS"]

#: Library argument names -> the flags of this command.
EXPORT_FLAGS = {
    "height": "--size", "width": "--size", "views": "--views", "opset": "--opset",
    "weights": "--weights",
}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export",
        help="export the network as an ONNX graph (fixed image size and view count)",
        description=(
            "Write the CVP-MVSNet forward (the bundled weights, or --weights) as an ONNX "
            "graph for W x H images and N views, its pyramid levels resolved for that size. "
            "onnxruntime runs it on the CPU; docs/onnx.md lists its inputs and outputs. The "
            "file is written atomically. Needs the onnx extra (pip install 'cvptools[onnx]')."
        ),
    )
    p.add_argument("--onnx", required=True, type=Path, metavar="OUT.onnx",
                   help="output ONNX file")
    p.add_argument("--size", required=True, metavar="WxH",
                   help="input image size in pixels, W x H, each divisible by 2^levels")
    p.add_argument("--views", required=True, type=int,
                   help="views per depth map, reference included (count, >= 2)")
    p.add_argument("--weights", metavar="CKPT", default=None,
                   help="checkpoint file (cvptools .pt or a released CVP-MVSNet .ckpt); "
                        "default: the bundled weights cvptools/weights/cvp_synthetic.pt")
    p.add_argument("--opset", type=int, default=None,
                   help="ONNX opset (>= 16, for GridSample; default 18)")
    add_force_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cvptools.commands._common import parse_size

    width, height = parse_size(args.size)
    if args.views < 2:
        raise CLIError(f"--views must be >= 2 (a reference and a source view), got {args.views}")
    out = Path(args.onnx)
    check_output_file(out, "--onnx")
    refuse_existing_output(out, args.force)
    from cvptools.pipeline.export_onnx import DEFAULT_OPSET, export_onnx
    from cvptools.pipeline.infer import load_model

    try:
        with flag_errors(EXPORT_FLAGS):
            net = load_model(args.weights, device="cpu")
            levels = net.check_size(height, width)
            export_onnx(net, out, height, width, args.views,
                        DEFAULT_OPSET if args.opset is None else args.opset)
    except ImportError as exc:
        raise CLIError(str(exc)) from None
    print(f"wrote {out}: {width}x{height}, {args.views} views, {levels} levels "
          f"({out.stat().st_size / 2**20:.1f} MiB)")
    return 0
