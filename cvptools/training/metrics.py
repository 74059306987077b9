"""Validation depth metrics and the run log (``metrics.csv`` and TensorBoard)."""

from __future__ import annotations

import csv
import io
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from cvptools._atomic import atomic_write_text

__all__ = ["DepthMetricSums", "depth_error_sums", "MetricsLogger", "csv_columns",
           "threshold_key"]


def threshold_key(t: float) -> str:
    """Column name of a threshold: ``within_1``, ``within_2.5``."""
    return f"within_{t:g}"


def depth_error_sums(est: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                     thresholds: Sequence[float]) -> torch.Tensor:
    """Sums behind the validation metrics of one batch.

    Args:
        est: ``(B, H, W)`` estimated depth.
        gt: ``(B, H, W)`` ground truth (scene unit).
        valid: ``(B, H, W)`` bool, GT-valid pixels.
        thresholds: error thresholds (scene unit).

    Returns:
        float64 ``(2 + T,)``: ``[valid pixel count, sum |est - gt|, count |err| <= t_k ...]``.
        Non-finite estimates count as errors above every threshold and add nothing to the
        error sum's finite part (they are counted as infinitely wrong via the thresholds only).
    """
    err = (est.double() - gt.double()).abs()
    ok = valid.bool()
    finite = torch.isfinite(err)
    e = torch.where(ok & finite, err, torch.zeros_like(err))
    out = [ok.sum().double(), e.sum()]
    out += [(ok & finite & (err <= t)).sum().double() for t in thresholds]
    return torch.stack(out)


class DepthMetricSums:
    """Accumulates :func:`depth_error_sums` over batches (and DDP ranks).

    Attributes:
        sums: float64 ``(2 + T,)`` running sums.
    """

    def __init__(self, thresholds: Sequence[float]) -> None:
        self.thresholds = tuple(float(t) for t in thresholds)
        self.sums = torch.zeros(2 + len(self.thresholds), dtype=torch.float64)
        self.loss_sum, self.batches = 0.0, 0

    def update(self, est: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
               loss: float | None = None) -> None:
        self.sums += depth_error_sums(est, gt, valid, self.thresholds).cpu()
        if loss is not None:
            self.loss_sum += float(loss)
            self.batches += 1

    def result(self) -> dict:
        """``{"mae", "within_<t>" ..., "val_loss", "pixels"}`` (NaN when nothing was valid)."""
        n = float(self.sums[0])
        res = {"mae": float(self.sums[1]) / n if n else math.nan}
        for t, c in zip(self.thresholds, self.sums[2:].tolist()):
            res[threshold_key(t)] = c / n if n else math.nan
        res["val_loss"] = self.loss_sum / self.batches if self.batches else math.nan
        res["pixels"] = int(n)
        return res


def csv_columns(thresholds: Sequence[float]) -> list[str]:
    """Columns of ``metrics.csv``."""
    return (["time", "kind", "epoch", "step", "global_step", "lr", "loss", "samples_per_s",
             "val_loss", "mae"] + [threshold_key(t) for t in thresholds] + ["pixels"])


class MetricsLogger:
    """Appends rows to ``OUT/metrics.csv`` and mirrors scalars to TensorBoard.

    Each row is appended with one ``write`` on a file opened in append mode and flushed to
    disk, so a crash leaves at most an incomplete last line, which :meth:`truncate` (called on
    resume) removes together with every row past the checkpoint's global step.

    Args:
        out_dir: run folder.
        thresholds: validation thresholds (columns ``within_<t>``).
        tensorboard: write ``OUT/tb`` event files when ``torch.utils.tensorboard`` imports.
        enabled: False on non-zero DDP ranks (nothing is written).
        quiet: no note when TensorBoard is not importable.
        fresh: start the file anew (a fresh run: rows an earlier run left are dropped);
            False continues an existing file (a resumed run, after :meth:`truncate`).
    """

    def __init__(self, out_dir: str | os.PathLike, thresholds: Sequence[float],
                 tensorboard: bool = True, enabled: bool = True, quiet: bool = False,
                 fresh: bool = False) -> None:
        self.path = Path(out_dir) / "metrics.csv"
        self.columns = csv_columns(thresholds)
        self.enabled = enabled
        self.writer = None
        if not enabled:
            return
        if fresh or not self.path.is_file():
            atomic_write_text(self.path, ",".join(self.columns) + "\n")
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except Exception:  # tensorboard not installed (or broken): CSV only
                if not quiet:
                    print("tensorboard not importable: logging to metrics.csv only",
                          file=sys.stderr)
            else:
                self.writer = SummaryWriter(str(Path(out_dir) / "tb"))

    def truncate(self, global_step: int, val_done: bool) -> None:
        """Drop rows past a checkpoint (and a partial last line): resuming rewrites them.

        Args:
            global_step: the checkpoint's optimiser step count.
            val_done: whether the checkpoint was written after that epoch's validation (so
                its ``val`` row at ``global_step`` stays).
        """
        if not self.enabled or not self.path.is_file():
            return
        text = self.path.read_text(encoding="utf-8")
        lines = text.split("\n")
        if not text.endswith("\n"):
            lines = lines[:-1]  # incomplete last row of a crash
        keep = [lines[0]] if lines and lines[0] else [",".join(self.columns)]
        for row in csv.DictReader(io.StringIO("\n".join(lines) + "\n")):
            try:
                gs = int(row.get("global_step") or 0)
            except ValueError:
                continue
            kind = row.get("kind")
            if gs < global_step or (gs == global_step and (kind == "train" or val_done)):
                keep.append(",".join(row.get(c, "") or "" for c in self.columns))
        atomic_write_text(self.path, "\n".join(keep) + "\n")

    def log(self, kind: str, values: dict, tb_prefix: str | None = None) -> None:
        """Append one row (``kind`` is ``train`` or ``val``) and its scalars to TensorBoard."""
        if not self.enabled:
            return
        row = {"time": f"{time.time():.3f}", "kind": kind}
        for c in self.columns[2:]:
            v = values.get(c, "")
            row[c] = f"{v:.9g}" if isinstance(v, float) else str(v)
        line = ",".join(row[c] for c in self.columns) + "\n"
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode("utf-8"))
            os.fsync(fd)
        finally:
            os.close(fd)
        if self.writer is not None:
            step = int(values.get("global_step", 0))
            prefix = tb_prefix or kind
            for k, v in values.items():
                if k in ("epoch", "step", "global_step") or not isinstance(v, (int, float)):
                    continue
                if isinstance(v, float) and not math.isfinite(v):
                    continue
                self.writer.add_scalar(f"{prefix}/{k}", v, step)
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
