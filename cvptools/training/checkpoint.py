"""Training checkpoints: atomic, verified before they replace the previous file.

A training checkpoint is a dict saved with :func:`torch.save`::

    format        "cvptools-train"            marks a training checkpoint
    version       1
    config        CVPConfig.to_dict()        (so CVPMVSNet.load reads it as weights)
    state_dict    the network's state dict
    train_config  TrainConfig.to_dict()
    optimizer, scheduler, scaler              their state dicts (scaler None unless amp)
    rng           python / numpy / torch (CPU) / cuda generator states
    epoch, step   the position of the NEXT optimiser step: epoch (0-based), step within it
    global_step   optimiser steps done so far
    best          best validation mean abs error so far (inf if none)
    extra         free-form dict (epoch loss sums, world size, ...)

Writing goes to a temporary file beside the target, which is read back and checked before it
is renamed over the target (:func:`cvptools._atomic.atomic_path`); a crash or a failed check
leaves the previous file untouched. Reading a damaged file raises ``ValueError`` naming it.
"""

from __future__ import annotations

import errno
import os
import random
from pathlib import Path

import numpy as np
import torch

from cvptools._atomic import atomic_path

__all__ = [
    "CHECKPOINT_FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "capture_rng",
    "restore_rng",
    "REQUIRED_KEYS",
    "write_failure",
]

CHECKPOINT_FORMAT = "cvptools-train"
#: Keys every training checkpoint holds.
REQUIRED_KEYS = ("format", "version", "config", "state_dict", "train_config", "optimizer",
                 "scheduler", "rng", "epoch", "step", "global_step")


def capture_rng() -> dict:
    """The global RNG states (python, numpy, torch CPU, every CUDA device) as plain data."""
    py = random.getstate()
    np_state = np.random.get_state(legacy=False)  # noqa: NPY002 (saving the global state)
    return {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np.asarray(np_state["state"]["key"], dtype=np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def restore_rng(state: dict) -> None:
    """Inverse of :func:`capture_rng` (CUDA states restored when the device count matches)."""
    py = state["python"]
    random.setstate((int(py[0]), tuple(int(x) for x in py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state({  # noqa: NPY002
        "bit_generator": n["bit_generator"],
        "state": {"key": n["key"].numpy().astype(np.uint32), "pos": int(n["pos"])},
        "has_gauss": int(n["has_gauss"]),
        "gauss": float(n["gauss"]),
    })
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def write_failure(exc: RuntimeError, path: str | os.PathLike) -> OSError | None:
    """The ``OSError`` meant by a failed write of ``torch.save`` to a path, or None.

    ``torch.save`` given a file name writes through its C++ zip writer, which reports a
    refused write (a full disk) as ``RuntimeError: [enforce fail at inline_container.cc]
    ... unexpected pos`` or ``PytorchStreamWriter failed writing file``.
    """
    text = str(exc)
    if not any(k in text for k in ("inline_container", "PytorchStreamWriter",
                                   "unexpected pos", "file write failed")):
        return None
    reason = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    return OSError(errno.EIO, f"{path}: writing the file failed ({reason[:120]}); is the disk "
                              "full?", str(path))


def _check_payload(payload, path: Path) -> dict:
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: not a cvptools training checkpoint (not a dict)")
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path}: not a cvptools training checkpoint (format {payload.get('format')!r}); "
            "weights-only files from CVPMVSNet.save cannot be resumed"
        )
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise ValueError(f"{path}: training checkpoint lacks {missing} (truncated or damaged?)")
    if not isinstance(payload["state_dict"], dict) or not payload["state_dict"]:
        raise ValueError(f"{path}: training checkpoint holds no weights")
    return payload


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read and check a training checkpoint.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is truncated, corrupted or not a training checkpoint (the
            message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many exception types for damaged files
        raise ValueError(
            f"{path}: corrupted or truncated checkpoint ({type(exc).__name__}); the previous "
            "epoch_XXX.pt in the same folder can be resumed with resume=FILE"
        ) from None
    return _check_payload(payload, path)


def save_checkpoint(payload: dict, path: str | os.PathLike) -> None:
    """Write ``payload`` to ``path`` atomically, verifying the written file first.

    The file is written to a temporary name beside ``path``, read back with
    :func:`load_checkpoint` and compared tensor by tensor with the model weights; only then is
    it renamed over ``path``. On any failure ``path`` keeps its previous content.
    """
    path = Path(path)
    payload = {"format": CHECKPOINT_FORMAT, "version": 1, **payload}
    _check_payload(payload, path)
    with atomic_path(path) as tmp:
        # Through a Python file, so a failed write (a full disk) is the OSError of write()
        # rather than the zip writer's RuntimeError; atomic_path flushes it to disk.
        with open(tmp, "wb") as fh:
            torch.save(payload, fh)
        back = load_checkpoint(tmp)
        sd, sd_back = payload["state_dict"], back["state_dict"]
        if sd.keys() != sd_back.keys() or not all(
            torch.equal(sd[k].detach().cpu(), sd_back[k]) for k in sd
        ):
            raise OSError(f"{tmp}: checkpoint read back differs from what was written")
