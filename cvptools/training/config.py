"""Training configuration: one dataclass, saved as JSON next to every checkpoint.

The command line (``cvptools train`` and ``python -m cvptools.train``) builds a
:class:`TrainConfig` from an optional JSON file (``--config FILE``) and flags that override its
fields; :func:`add_config_arguments` and :func:`config_from_args` are shared by both entry
points so they accept the same flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from cvptools._atomic import atomic_write_text

__all__ = [
    "TrainConfig",
    "config_from_dict",
    "config_to_dict",
    "DATASETS",
    "TRAIN_PRECISIONS",
    "VAL_NORM_STATS",
    "TRAIN_NORM_STATS",
    "DEVICES",
    "add_config_arguments",
    "config_from_args",
    "load_config",
]

#: Dataset kinds: DTU training layout, MVSNet-layout scene folders, synthetic scenes from
#: :mod:`cvptools.data.synthetic`, analytic textured planes (tiny smoke-test data).
DATASETS = ("dtu", "mvsnet", "synthetic", "planes")
#: ``fp32``; ``bf16`` (autocast of the network's convolutions, CPU or CUDA; on CPU the 3D
#: convolutions' weight gradients are computed in float32, see
#: :mod:`cvptools.layers._bf16_conv3d`); ``amp`` (CUDA float16 autocast of the convolutions
#: with a gradient scaler); ``fp64`` (exactness checks).
TRAIN_PRECISIONS = ("fp32", "bf16", "amp", "fp64")
#: Accepted values of :attr:`TrainConfig.val_norm_stats`.
VAL_NORM_STATS = ("running", "volume", "level")
#: Accepted values of :attr:`TrainConfig.train_norm_stats`.
TRAIN_NORM_STATS = ("batch", "level")
#: ``auto`` = CUDA when available, else CPU.
DEVICES = ("auto", "cpu", "cuda")

_Config = TypeVar("_Config")


def config_to_dict(config: object) -> dict:
    """A config dataclass as a plain JSON-serialisable dict (tuples become lists).

    Args:
        config: a dataclass instance whose fields hold JSON values or tuples of them
            (:class:`TrainConfig`, :class:`~cvptools.training.adapt.AdaptConfig`).

    Returns:
        ``{field name: value}``, every tuple field as a list.
    """
    d = dataclasses.asdict(config)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


def config_from_dict(cls: type[_Config], d: object, where: str, what: str) -> _Config:
    """The inverse of :func:`config_to_dict`: ``cls(**d)``, refusing what is not a config.

    Fields missing from ``d`` keep their defaults; ``cls`` validates the values.

    Args:
        cls: the config dataclass (:class:`TrainConfig`, ...).
        d: the decoded JSON value.
        where: what the messages start with (a file name, ``"resume"``, ...).
        what: the config's name in the messages, e.g. ``"training config"``.

    Returns:
        The config.

    Raises:
        ValueError: ``d`` is not a dict (``"{where}: a {what} must be a JSON object"``) or
            has keys that are not fields of ``cls`` (``"{where}: unknown {what} keys
            [...]"``), or ``cls`` refuses a value.
    """
    if not isinstance(d, dict):
        article = "an" if what[:1] in "aeiou" else "a"
        raise ValueError(f"{where}: {article} {what} must be a JSON object")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{where}: unknown {what} keys {unknown}")
    return cls(**d)


@dataclass
class TrainConfig:
    """Everything that determines a training run (defaults: the paper's recipe,
    docs/design.md sec. 1, item 9).

    Attributes:
        dataset: one of :data:`DATASETS`.
        data_root: dataset folder (``dtu``: the DTU training layout root; ``mvsnet``: one or
            more MVSNet-layout scene folders or folders of scenes). Unused by ``synthetic`` and
            ``planes``.
        val_root: ``mvsnet`` only: validation scene folder(s); empty = no validation.
        dtu_light: DTU lighting: ``"random"`` (per item, seeded by seed/epoch/index),
            ``"all"`` (7x the items) or ``"0"`` .. ``"6"``.
        dtu_train_scans / dtu_val_scans: scan numbers; empty = the MVSNet split lists.
        train_scenes / val_scenes: ``synthetic`` / ``planes``: number of scenes per split
            (train and validation seeds are disjoint ranges).
        scene_views: ``synthetic``: views rendered per scene (each is a reference once).
        cache_dir: ``synthetic``: folder caching generated scenes; empty = ``OUT/cache``.
        height / width: training image size in pixels (160x128 in the paper). Must be
            divisible by ``2^levels``.
        levels: pyramid levels (2).
        coarse_planes: coarse plane count ``M`` (48).
        residual_hypotheses: residual hypotheses per finer level (8).
        num_views: views per sample, reference included (3).
        batch_size: GLOBAL batch per optimiser step, summed over DDP ranks and accumulated
            micro-batches (16). Each micro-batch holds ``batch_size / (world * accumulate)``.
        accumulate: micro-batches per optimiser step on each rank (1). The step's loss is the
            mean of the micro-batch losses.
        epochs: epochs to train (27).
        lr: Adam learning rate (1e-3).
        milestones: epochs (0-based, counted in completed epochs) after which the learning
            rate is multiplied by ``gamma`` (MultiStepLR; 10, 12, 14, 20).
        gamma: learning-rate factor at each milestone (0.5).
        weight_decay: Adam weight decay (0).
        grad_clip: max global gradient L2 norm; 0 = no clipping.
        augment: photometric augmentation (brightness / contrast / gamma per view, seeded by
            seed, epoch and item).
        seed: seed of weights initialisation, data order and augmentation.
        num_workers: DataLoader worker processes (0 = load in the main process).
        precision: one of :data:`TRAIN_PRECISIONS`.
        device: one of :data:`DEVICES`.
        sync_bn: DDP only: convert BatchNorm to SyncBatchNorm (CUDA only).
        checkpoint_every: also write ``last.pt`` every N optimiser steps (0 = epoch ends only).
        log_every: write a ``train`` row to ``metrics.csv`` / TensorBoard every N steps.
        max_steps_per_epoch: cap on optimiser steps per epoch (0 = the whole split).
        max_val_samples: cap on validation samples (0 = the whole split).
        thresholds: validation thresholds in scene units (mm for DTU): share of GT-valid
            pixels with ``|error| <= t``.
        val_norm_stats: BatchNorm statistics of the network in eval mode, i.e. of validation
            (and so of ``best.pt``'s choice) and of the exported ``model.pt``: ``"running"``
            (running averages, as released) or ``"volume"`` (each cost volume's own, see
            :attr:`cvptools.models.CVPConfig.norm_stats`), or ``"level"`` (the fixed per-level
            statistics; only with ``train_norm_stats="level"``, which trains with them).
            Training steps are unaffected. (After a ``"batch"`` run, per-level statistics are
            calibrated on the trained weights: :func:`cvptools.models.calibrate_level_stats`.)
        train_norm_stats: BatchNorm statistics of the regulariser in training steps:
            ``"batch"`` (each batch's, as released) or ``"level"`` (the per-level statistics
            ``init_weights`` was calibrated with, kept fixed, so the weights are fine-tuned to
            the statistics the fast inference path folds into its convolutions;
            :attr:`cvptools.models.CVPMVSNet.train_level_stats`). ``"level"`` needs
            ``init_weights`` with calibrated statistics.
        init_weights: fresh runs only: start from these network weights instead of a random
            initialisation (fine-tuning): a file written by :meth:`CVPMVSNet.save` (e.g. a
            run's ``model.pt``), a training checkpoint, or ``"bundled"`` for the package's
            synthetic-scene weights. The architecture must match; optimiser, schedule and
            data order start fresh; the file's per-level BatchNorm statistics are kept with
            ``train_norm_stats="level"`` and dropped otherwise. Empty = random initialisation.
    """

    dataset: str = "synthetic"
    data_root: str = ""
    val_root: str = ""
    dtu_light: str = "random"
    dtu_train_scans: tuple[int, ...] = ()
    dtu_val_scans: tuple[int, ...] = ()
    train_scenes: int = 200
    val_scenes: int = 5
    scene_views: int = 10
    cache_dir: str = ""
    height: int = 128
    width: int = 160
    levels: int = 2
    coarse_planes: int = 48
    residual_hypotheses: int = 8
    num_views: int = 3
    batch_size: int = 16
    accumulate: int = 1
    epochs: int = 27
    lr: float = 1e-3
    milestones: tuple[int, ...] = (10, 12, 14, 20)
    gamma: float = 0.5
    weight_decay: float = 0.0
    grad_clip: float = 0.0
    augment: bool = False
    seed: int = 0
    num_workers: int = 0
    precision: str = "fp32"
    device: str = "auto"
    sync_bn: bool = False
    checkpoint_every: int = 0
    log_every: int = 1
    max_steps_per_epoch: int = 0
    max_val_samples: int = 0
    thresholds: tuple[float, ...] = field(default=(1.0, 2.0, 4.0))
    val_norm_stats: str = "running"
    train_norm_stats: str = "batch"
    init_weights: str = ""

    def __post_init__(self) -> None:
        self.milestones = tuple(int(m) for m in self.milestones)
        self.thresholds = tuple(float(t) for t in self.thresholds)
        self.dtu_train_scans = tuple(int(s) for s in self.dtu_train_scans)
        self.dtu_val_scans = tuple(int(s) for s in self.dtu_val_scans)
        self.dtu_light = str(self.dtu_light)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        need(self.dataset in DATASETS, f"dataset must be one of {DATASETS}, got {self.dataset!r}")
        need(self.precision in TRAIN_PRECISIONS,
             f"precision must be one of {TRAIN_PRECISIONS}, got {self.precision!r}")
        need(self.device in DEVICES, f"device must be one of {DEVICES}, got {self.device!r}")
        need(self.val_norm_stats in VAL_NORM_STATS,
             f"val_norm_stats must be one of {VAL_NORM_STATS}, got {self.val_norm_stats!r}")
        need(self.train_norm_stats in TRAIN_NORM_STATS,
             f"train_norm_stats must be one of {TRAIN_NORM_STATS}, "
             f"got {self.train_norm_stats!r}")
        need(self.val_norm_stats != "level" or self.train_norm_stats == "level",
             "val_norm_stats='level' needs train_norm_stats='level' (statistics calibrated "
             "for other weights would not fit the trained ones)")
        need(self.train_norm_stats != "level" or bool(self.init_weights),
             "train_norm_stats='level' needs init_weights: weights with calibrated per-level "
             "statistics")
        need(self.dtu_light in ("random", "all") + tuple(str(i) for i in range(7)),
             f"dtu_light must be 'random', 'all' or 0..6, got {self.dtu_light!r}")
        for name in ("height", "width", "levels", "num_views", "batch_size", "accumulate",
                     "epochs", "log_every", "train_scenes", "scene_views"):
            v = getattr(self, name)
            need(isinstance(v, int) and v >= 1, f"{name} must be an int >= 1, got {v!r}")
        need(self.num_views >= 2, f"num_views must be >= 2 (reference + sources), got "
             f"{self.num_views}")
        for name in ("coarse_planes", "residual_hypotheses"):
            v = getattr(self, name)
            need(isinstance(v, int) and v >= 2 and v % 2 == 0,
                 f"{name} must be an even int >= 2, got {v!r}")
        f = 2 ** self.levels
        need(self.height % f == 0 and self.width % f == 0,
             f"image size {self.width}x{self.height} must be divisible by 2^levels = {f}")
        for name in ("val_scenes", "num_workers", "checkpoint_every", "max_steps_per_epoch",
                     "max_val_samples"):
            v = getattr(self, name)
            need(isinstance(v, int) and v >= 0, f"{name} must be an int >= 0, got {v!r}")
        need(self.lr > 0, f"lr must be > 0, got {self.lr}")
        need(self.gamma > 0, f"gamma must be > 0, got {self.gamma}")
        need(self.weight_decay >= 0, f"weight_decay must be >= 0, got {self.weight_decay}")
        need(self.grad_clip >= 0, f"grad_clip must be >= 0 (0 = off), got {self.grad_clip}")
        need(list(self.milestones) == sorted(self.milestones),
             f"milestones must be increasing, got {self.milestones}")
        need(all(t > 0 for t in self.thresholds) and len(self.thresholds) > 0,
             f"thresholds must be positive, got {self.thresholds}")
        need(self.batch_size % self.accumulate == 0,
             f"batch_size {self.batch_size} must be divisible by accumulate {self.accumulate}")
        if self.dataset in ("dtu", "mvsnet"):
            need(bool(self.data_root), f"dataset {self.dataset!r} needs data_root=")

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict (:func:`config_to_dict`)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming ``where``
        (:func:`config_from_dict`)."""
        return config_from_dict(cls, d, where, "training config")

    def save(self, path: str | Path) -> None:
        """Write the config as indented JSON, atomically."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    def replace(self, **changes) -> TrainConfig:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def model_config(self):
        """The :class:`~cvptools.models.CVPConfig` of the network this config trains."""
        from cvptools.models.config import CVPConfig

        return CVPConfig(
            levels=self.levels,
            coarse_planes=self.coarse_planes,
            residual_hypotheses=self.residual_hypotheses,
            precision="bf16" if self.precision == "bf16" else "fp32",
            norm_stats=self.val_norm_stats,
        )


def load_config(path: str | Path) -> TrainConfig:
    """Read a JSON training config (as written by :meth:`TrainConfig.save`).

    Partial files are fine: missing fields keep their defaults.

    Raises:
        FileNotFoundError: missing file.
        ValueError: malformed JSON (naming file and line) or bad fields.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: training config not found")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
    return TrainConfig.from_dict(d, where=str(path))


# ---------------------------------------------------------------------- command line
_HELP = {
    "dataset": "dataset kind: dtu (DTU training layout), mvsnet (MVSNet-layout scene folders), "
               "synthetic (generated scenes), planes (analytic textured planes, smoke tests)",
    "data_root": "dataset folder (dtu, mvsnet); for mvsnet a comma-separated list is allowed",
    "val_root": "mvsnet: validation scene folder(s), comma-separated (default: none)",
    "dtu_light": "DTU lighting: random (seeded), all (7x items) or 0..6",
    "dtu_train_scans": "DTU training scan numbers, comma-separated (default: MVSNet split)",
    "dtu_val_scans": "DTU validation scan numbers, comma-separated (default: MVSNet split)",
    "train_scenes": "synthetic/planes: number of training scenes",
    "val_scenes": "synthetic/planes: number of validation scenes (0 = no validation)",
    "scene_views": "synthetic: views rendered per scene",
    "cache_dir": "synthetic: folder caching generated scenes (default OUT/cache)",
    "height": "training image height, px (default 128)",
    "width": "training image width, px (default 160)",
    "levels": "pyramid levels incl. the input (default 2)",
    "coarse_planes": "coarse plane count M, even (default 48)",
    "residual_hypotheses": "residual hypotheses per finer level, even (default 8)",
    "num_views": "views per sample incl. the reference (default 3)",
    "batch_size": "GLOBAL samples per optimiser step, over all DDP ranks and accumulated "
                  "micro-batches (default 16)",
    "accumulate": "micro-batches accumulated per optimiser step on each rank (default 1)",
    "epochs": "epochs to train (default 27)",
    "lr": "Adam learning rate (default 1e-3)",
    "milestones": "comma-separated epochs after which lr *= gamma (default 10,12,14,20)",
    "gamma": "lr factor at each milestone (default 0.5)",
    "weight_decay": "Adam weight decay (default 0)",
    "grad_clip": "max global gradient L2 norm, 0 = off (default 0)",
    "augment": "photometric augmentation per view (brightness/contrast/gamma, seeded)",
    "seed": "seed of initialisation, data order and augmentation (default 0)",
    "num_workers": "DataLoader worker processes (default 0)",
    "precision": "fp32, bf16 (autocast convolutions), amp (CUDA fp16 + grad scaler) or fp64 "
                 "(float64 weights and data: slow, for exactness checks)",
    "device": "auto, cpu or cuda (default auto)",
    "sync_bn": "DDP on CUDA: use SyncBatchNorm instead of per-rank BatchNorm",
    "checkpoint_every": "also write last.pt every N optimiser steps (0 = epoch ends only)",
    "log_every": "write a train row to metrics.csv every N steps (default 1)",
    "max_steps_per_epoch": "cap on optimiser steps per epoch (0 = whole split)",
    "max_val_samples": "cap on validation samples per epoch (0 = whole split)",
    "thresholds": "comma-separated validation thresholds in scene units, e.g. mm "
                  "(default 1,2,4)",
    "init_weights": "fresh runs: start from these weights (a model.pt, a training checkpoint, "
                    "or 'bundled' for the package's synthetic-scene weights) instead of a "
                    "random initialisation",
    "val_norm_stats": "BatchNorm statistics of validation and of model.pt: running (running "
                      "averages, as released), volume (each cost volume's own) or level (the "
                      "fixed per-level ones; with --train-norm-stats level; default running)",
    "train_norm_stats": "BatchNorm statistics of the 3D regulariser in training steps: batch "
                        "(each batch's, default) or level (the per-level statistics of "
                        "--init-weights, fixed: fine-tunes weights for the fast path)",
}


#: The fields whose command-line flags accept only these values.
_CHOICES = {"dataset": DATASETS, "precision": TRAIN_PRECISIONS, "device": DEVICES,
            "val_norm_stats": VAL_NORM_STATS, "train_norm_stats": TRAIN_NORM_STATS}


def _csv(kind):
    def parse(text: str):
        try:
            return tuple(kind(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated numbers, got {text!r}") from None
    return parse


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--config``, ``--out``, ``--resume`` and one flag per :class:`TrainConfig` field.

    Field flags default to None so that only flags given on the command line override the
    config file (or the defaults). Booleans take an optional value: ``--augment`` or
    ``--augment false``.
    """
    parser.add_argument("--config", metavar="FILE",
                        help="JSON training config; flags override its fields")
    parser.add_argument("--out", metavar="DIR", required=True,
                        help="run folder: checkpoints, config.json, metrics.csv, tb/, model.pt")
    parser.add_argument(
        "--resume", nargs="?", const="last", default=None, metavar="CKPT",
        help="continue exactly from OUT/last.pt (or the given checkpoint file); the run's "
             "saved config is used and other config flags must not change it",
    )
    parser.add_argument("--no-progress", action="store_true",
                        help="no tqdm progress bar (logs still go to metrics.csv)")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        kw: dict = {"dest": f.name, "default": None, "help": _HELP[f.name]}
        if f.type in ("bool",) or isinstance(f.default, bool):
            kw.update(type=_bool, nargs="?", const=True, metavar="BOOL")
        elif f.name in ("milestones", "dtu_train_scans", "dtu_val_scans"):
            kw.update(type=_csv(int), metavar="N,N,...")
        elif f.name == "thresholds":
            kw.update(type=_csv(float), metavar="T,T,...")
        elif isinstance(f.default, int):
            kw.update(type=int, metavar="N")
        elif isinstance(f.default, float):
            kw.update(type=float, metavar="X")
        else:
            kw.update(type=str, metavar="TEXT")
        if f.name in _CHOICES:
            kw["choices"] = _CHOICES[f.name]
        parser.add_argument(flag, **kw)


def config_overrides(args: argparse.Namespace) -> dict:
    """The :class:`TrainConfig` fields given on the command line."""
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """``--config FILE`` (or the defaults) with the command-line flags applied."""
    base = load_config(args.config) if getattr(args, "config", None) else TrainConfig()
    over = config_overrides(args)
    return base.replace(**over) if over else base
