"""``cvptools convert-checkpoint``: a released CVP-MVSNet checkpoint -> a cvptools checkpoint."""

from __future__ import annotations

import argparse
from pathlib import Path

from cvptools.cli import CLIError
from cvptools.commands._common import add_force_argument, refuse_existing_output

__all__ = ["register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "convert-checkpoint",
        help="convert a checkpoint of the released CVP-MVSNet code to the cvptools format",
        description=(
            "Read a checkpoint written by the released CVP-MVSNet training ({'epoch', 'model', "
            "'optimizer'}), check every tensor against the network (unknown, missing or "
            "misshapen keys are errors), and write {'config', 'state_dict'} for "
            "CVPMVSNet.load / cvptools infer. The file is written atomically."
        ),
    )
    p.add_argument("src", type=Path, help="released checkpoint (.ckpt)")
    p.add_argument("dst", type=Path, help="output cvptools checkpoint (.pt)")
    p.add_argument(
        "--legacy", action=argparse.BooleanOptionalAction, default=True,
        help="store the released numerics (every legacy switch on, default) or, with "
             "--no-legacy, the paper's numerics in the converted config",
    )
    p.add_argument(
        "--levels", default="auto",
        help="pyramid levels stored in the config: an int >= 1 or 'auto' (coarsest level "
             "near 80x64 px; default auto)",
    )
    p.add_argument(
        "--coarse-planes", type=int, default=48,
        help="fronto-parallel planes at the coarsest level, an even count (default 48, as "
             "released)",
    )
    add_force_argument(p)
    p.set_defaults(func=run)


def _levels(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        raise CLIError(f"--levels must be an int >= 1 or 'auto', got {text!r}") from None
    if n < 1:
        raise CLIError(f"--levels must be an int >= 1 or 'auto', got {text!r}")
    return n


def run(args: argparse.Namespace) -> int:
    from cvptools.models.released import convert_released_checkpoint

    src, dst = Path(args.src), Path(args.dst)
    if not src.is_file():
        raise FileNotFoundError(f"checkpoint not found: {src}")
    refuse_existing_output(dst, args.force)
    levels = _levels(str(args.levels))
    net = convert_released_checkpoint(
        src, dst, legacy=bool(args.legacy), levels=levels, coarse_planes=args.coarse_planes
    )
    n = sum(t.numel() for t in net.parameters())
    mode = "legacy (released numerics)" if net.config.legacy is not None else "paper numerics"
    print(f"wrote {dst}: {n:,} parameters, {mode}, levels {net.config.levels}, "
          f"{net.config.coarse_planes} coarse planes")
    return 0
