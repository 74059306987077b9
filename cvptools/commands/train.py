"""``cvptools train``: train CVP-MVSNet (single process; DDP via ``python -m cvptools.train``)."""

from __future__ import annotations

import argparse

from cvptools.training.config import add_config_arguments, config_from_args, config_overrides

__all__ = ["register", "run", "add_arguments", "given_flags", "DESCRIPTION"]

DESCRIPTION = (
    "Train CVP-MVSNet on DTU (training layout), MVSNet-layout folders or synthetic scenes. "
    "Writes OUT/config.json, checkpoints (last.pt each epoch / every N steps / on SIGINT or "
    "SIGTERM, epoch_XXX.pt, best.pt), metrics.csv, tb/ and finally model.pt (weights for "
    "CVPMVSNet.load). --resume continues exactly where last.pt stopped. For several "
    "processes: torchrun --nproc_per_node N -m cvptools.train (same flags); --batch-size is "
    "the global batch. Exit status: 0 done, 2 usage error, 130 / 143 stopped by SIGINT / "
    "SIGTERM after writing last.pt."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """All flags of ``cvptools train`` (shared with ``python -m cvptools.train``)."""
    add_config_arguments(p)


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train CVP-MVSNet (resumable, DDP-ready)",
                              description=DESCRIPTION)
    add_arguments(p)
    p.set_defaults(func=run)


def given_flags(args: argparse.Namespace) -> dict[str, str]:
    """The :class:`~cvptools.training.config.TrainConfig` fields given as flags on the command
    line -> those flags (``num_views`` -> ``--num-views``), plus ``resume`` and ``out``.

    Errors about fields that came from ``--config FILE`` or the defaults keep the field name.
    """
    flags = {name: "--" + name.replace("_", "-") for name in config_overrides(args)}
    return {**flags, "resume": "--resume", "out": "--out"}


def run(args: argparse.Namespace) -> int:
    from cvptools.cli import CLIError, flag_errors, name_flags
    from cvptools.training.loop import Trainer, TrainingDiverged

    with flag_errors(given_flags(args)):
        trainer = _trainer(args, Trainer)
    try:
        result = trainer.fit()
    except TrainingDiverged as exc:
        raise CLIError(name_flags(str(exc), {"lr": "--lr", "grad_clip": "--grad-clip"})) from None
    if result.interrupted == "SIGINT":
        return 130
    if result.interrupted is not None:
        return 143
    return 0


def _trainer(args: argparse.Namespace, trainer_cls):
    """The trainer of the parsed flags (a new run, or ``--resume``)."""
    if args.resume is not None:
        overrides = config_overrides(args)
        if args.config:
            from cvptools.training.config import load_config

            overrides = {**load_config(args.config).to_dict(), **overrides}
        return trainer_cls(None, args.out, resume=args.resume, overrides=overrides,
                           progress=not args.no_progress, quiet=args.quiet)
    return trainer_cls(config_from_args(args), args.out, progress=not args.no_progress,
                       quiet=args.quiet)
