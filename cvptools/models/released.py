"""Checkpoints of the released CVP-MVSNet implementation: loading, conversion, detection.

The released training writes ``{"epoch": int, "model": state_dict, "optimizer": ...}``
(``optimizer`` may be absent); the name table is
:data:`~cvptools.models.checkpoint.RELEASED_KEY_MAP` (80 entries, re-exported here). A state
dict saved from ``nn.DataParallel`` (every key prefixed ``module.``) is accepted. Anything else
is refused: an unknown or missing key or a tensor of the wrong shape raises ``ValueError``
naming the key, never a silent partial load.

Example:
    >>> net = CVPMVSNet.from_released_checkpoint("model_000027.ckpt", levels=5)
    >>> convert_released_checkpoint("model_000027.ckpt", "cvp_released.pt")
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from cvptools.models.checkpoint import (
    RELEASED_KEY_MAP,
    is_released_checkpoint,
    read_checkpoint,
    read_released_checkpoint,
    rename_released_state,
)
from cvptools.models.cvp import CVPMVSNet
from cvptools.models.legacy import LegacyOptions

__all__ = [
    "RELEASED_KEY_MAP",
    "released_to_cvptools",
    "read_released_checkpoint",
    "is_released_checkpoint",
    "from_released_checkpoint",
    "convert_released_checkpoint",
    "load_any_checkpoint",
]


def released_to_cvptools(
    state_dict: Mapping[str, torch.Tensor], reference: Mapping[str, torch.Tensor] | None = None
) -> dict[str, torch.Tensor]:
    """Rename a released state dict to :class:`CVPMVSNet` keys, checking it completely.

    Args:
        state_dict: the released ``model`` entry (keys of :data:`RELEASED_KEY_MAP`,
            optionally all prefixed ``module.``).
        reference: the target network's ``state_dict()`` for the shape check (a default
            :class:`CVPMVSNet`'s when omitted).

    Returns:
        A new dict with cvptools keys and the same tensors.

    Raises:
        ValueError: an entry that is not a tensor, an unknown or missing key, or a tensor whose
            shape differs from the network's; the message names the released key.
    """
    if reference is None:
        with torch.device("meta"):  # shapes only
            reference = CVPMVSNet().state_dict()
    return rename_released_state(state_dict, reference)


def from_released_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu", **config_overrides
) -> CVPMVSNet:
    """:meth:`CVPMVSNet.from_released_checkpoint` as a function (same arguments, errors)."""
    return CVPMVSNet.from_released_checkpoint(path, map_location, **config_overrides)


def convert_released_checkpoint(
    src: str | Path, dst: str | Path, legacy: bool = True, **config_overrides
) -> CVPMVSNet:
    """Write a released checkpoint in the cvptools format, atomically.

    ``dst`` gets ``{"config": CVPConfig.to_dict(), "state_dict": ..., "source": ...,
    "epoch": ...}``, loadable by :meth:`CVPMVSNet.load`.

    Args:
        src: released checkpoint.
        dst: output path (``.pt``).
        legacy: keep the released numerics (every :class:`LegacyOptions` switch) in the
            stored config; ``False`` stores paper numerics.
        config_overrides: other :class:`CVPConfig` fields (``levels``, ``coarse_planes``...).

    Returns:
        The converted network (eval mode).
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"output {dst} would overwrite the input checkpoint")
    config_overrides.setdefault("legacy", LegacyOptions.all() if legacy else None)
    _, epoch = read_released_checkpoint(src)
    net = CVPMVSNet.from_released_checkpoint(src, "cpu", **config_overrides)
    net.save(dst, source=f"released CVP-MVSNet checkpoint {src.name}", epoch=epoch)
    return net


def load_any_checkpoint(
    path: str | Path,
    legacy: bool | None = None,
    map_location: str | torch.device = "cpu",
    **config_overrides,
) -> CVPMVSNet:
    """Load a cvptools or a released checkpoint, telling them apart by their layout.

    Args:
        path: a file written by :meth:`CVPMVSNet.save` (``{"config", "state_dict"}``) or by
            the released training (``{"epoch", "model", ...}``).
        legacy: ``None``: the checkpoint's own numerics (released -> every legacy switch on;
            cvptools -> its stored config). ``True``: every legacy switch on. ``False``:
            paper numerics.
        map_location: as for ``torch.load``.
        config_overrides: other :class:`CVPConfig` fields (e.g. ``levels``, ``precision``).

    Returns:
        The network in eval mode.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unreadable, neither layout, or weights that do not fit.
    """
    payload = read_checkpoint(path, map_location)
    if legacy is not None:
        config_overrides["legacy"] = LegacyOptions.all() if legacy else None
    if is_released_checkpoint(payload):
        return CVPMVSNet.from_released_checkpoint(path, map_location, **config_overrides)
    if isinstance(payload, Mapping) and "state_dict" in payload:
        net = CVPMVSNet.load(path, map_location=map_location)
        return (net.with_config(**config_overrides) if config_overrides else net).eval()
    what = sorted(payload) if isinstance(payload, Mapping) else type(payload).__name__
    raise ValueError(
        f"{path}: neither a cvptools checkpoint ('config', 'state_dict') nor a released "
        f"CVP-MVSNet checkpoint ('epoch', 'model'); got {what}"
    )
