"""Checkpoints of the released CVP-MVSNet implementation: name mapping, loading, conversion.

The released training writes ``{"epoch": int, "model": state_dict, "optimizer": ...}``
(``optimizer`` may be absent). Its module names map one to one onto :class:`CVPMVSNet`'s; the
tensors are the same (no transposition or reshaping)::

    released key                                      cvptools key
    featurePyramid.conv0aa.0.{weight,bias}            feature_net.layers.0.{weight,bias}
    featurePyramid.conv0b{a..h}.0.{weight,bias}       feature_net.layers.{2,4,..,16}.{...}
        (a, b, c, d, e, f, g, h -> 2, 4, 6, 8, 10, 12, 14, 16: conv i is layers[2 i],
        each conv being followed by its LeakyReLU)
    cost_reg_refine.{c}.conv.weight                   regularizer.{c}.0.weight
    cost_reg_refine.{c}.bn.{bn}                       regularizer.{c}.1.{bn}
        for c in conv0, conv0a, conv1, conv2, conv2a, conv3, conv4, conv4a
    cost_reg_refine.{conv5,conv6}.0.weight            regularizer.{conv5,conv6}.0.weight
        (ConvTranspose3d weights, (C_in, C_out, 3, 3, 3) in both)
    cost_reg_refine.{conv5,conv6}.1.{bn}              regularizer.{conv5,conv6}.1.{bn}
    cost_reg_refine.prob0.{weight,bias}               regularizer.prob0.{weight,bias}

    {bn} = weight, bias, running_mean, running_var, num_batches_tracked

80 entries in all (:data:`RELEASED_KEY_MAP`). A state dict saved from ``nn.DataParallel``
(every key prefixed ``module.``) is accepted. Anything else is refused: an unknown or missing
key or a tensor of the wrong shape raises ``ValueError`` naming the key, never a silent
partial load.

Example:
    >>> net = CVPMVSNet.from_released_checkpoint("model_000027.ckpt", levels=5)
    >>> convert_released_checkpoint("model_000027.ckpt", "cvp_released.pt")
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from cvptools.models.legacy import LegacyOptions

if TYPE_CHECKING:
    from cvptools.models.cvp import CVPMVSNet

__all__ = [
    "RELEASED_KEY_MAP",
    "released_to_cvptools",
    "read_released_checkpoint",
    "is_released_checkpoint",
    "from_released_checkpoint",
    "convert_released_checkpoint",
    "load_any_checkpoint",
]

_FEATURE_CONVS = ("conv0aa", "conv0ba", "conv0bb", "conv0bc", "conv0bd", "conv0be", "conv0bf",
                  "conv0bg", "conv0bh")
_REG_BLOCKS = ("conv0", "conv0a", "conv1", "conv2", "conv2a", "conv3", "conv4", "conv4a")
_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _build_key_map() -> dict[str, str]:
    table: dict[str, str] = {}
    for i, name in enumerate(_FEATURE_CONVS):
        for p in ("weight", "bias"):
            # Our FeatureNet interleaves conv and LeakyReLU: conv i is layers[2 i].
            table[f"featurePyramid.{name}.0.{p}"] = f"feature_net.layers.{2 * i}.{p}"
    for name in _REG_BLOCKS:
        table[f"cost_reg_refine.{name}.conv.weight"] = f"regularizer.{name}.0.weight"
        for p in _BN:
            table[f"cost_reg_refine.{name}.bn.{p}"] = f"regularizer.{name}.1.{p}"
    for name in ("conv5", "conv6"):
        table[f"cost_reg_refine.{name}.0.weight"] = f"regularizer.{name}.0.weight"
        for p in _BN:
            table[f"cost_reg_refine.{name}.1.{p}"] = f"regularizer.{name}.1.{p}"
    for p in ("weight", "bias"):
        table[f"cost_reg_refine.prob0.{p}"] = f"regularizer.prob0.{p}"
    return table


#: Released state-dict key -> :class:`CVPMVSNet` state-dict key (80 entries).
RELEASED_KEY_MAP: dict[str, str] = _build_key_map()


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
    if not isinstance(state_dict, Mapping):
        raise ValueError(f"state_dict must be a mapping, got {type(state_dict).__name__}")
    keys = list(state_dict)
    strip = bool(keys) and all(isinstance(k, str) and k.startswith("module.") for k in keys)
    if reference is None:
        from cvptools.models.cvp import CVPMVSNet

        reference = CVPMVSNet().state_dict()
    out: dict[str, torch.Tensor] = {}
    for key in keys:
        name = key[len("module."):] if strip else key
        if name not in RELEASED_KEY_MAP:
            raise ValueError(
                f"unknown key {key!r} in the released checkpoint (expected the "
                f"{len(RELEASED_KEY_MAP)} keys of cvptools.models.released.RELEASED_KEY_MAP)"
            )
        value = state_dict[key]
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"entry {key!r} is a {type(value).__name__}, not a tensor")
        ours = RELEASED_KEY_MAP[name]
        want = reference[ours]
        if tuple(value.shape) != tuple(want.shape):
            raise ValueError(
                f"tensor {key!r} has shape {tuple(value.shape)}, the network expects "
                f"{tuple(want.shape)} (for {ours!r})"
            )
        out[ours] = value
    missing = [k for k, v in RELEASED_KEY_MAP.items() if v not in out]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise ValueError(f"missing key {missing[0]!r}{more} in the released checkpoint")
    return out


def is_released_checkpoint(payload: object) -> bool:
    """Whether a loaded checkpoint has the released layout (a dict with a ``model`` dict)."""
    return isinstance(payload, Mapping) and isinstance(payload.get("model"), Mapping)


def _torch_load(path: Path, map_location) -> object:
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt or unsafe files
        kind = exc.__class__.__name__
        raise ValueError(f"{path}: not a readable checkpoint ({kind})") from None


def read_released_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[dict[str, torch.Tensor], int | None]:
    """Read a released checkpoint (``torch.load(weights_only=True)``).

    Returns:
        The ``model`` state dict (released keys) and the ``epoch`` (``None`` if absent).

    Raises:
        FileNotFoundError: no such file.
        ValueError: unreadable, or not ``{"epoch", "model"[, "optimizer"]}`` (message names
            the file).
    """
    path = Path(path)
    payload = _torch_load(path, map_location)
    if not is_released_checkpoint(payload):
        what = sorted(payload) if isinstance(payload, Mapping) else type(payload).__name__
        raise ValueError(
            f"{path}: not a released CVP-MVSNet checkpoint (expected a dict with 'model', "
            f"got {what})"
        )
    epoch = payload.get("epoch")
    return dict(payload["model"]), int(epoch) if isinstance(epoch, int) else None


def _released_config(overrides: Mapping):
    from cvptools.models.legacy import legacy_config

    return legacy_config(**dict(overrides))


def from_released_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu", **config_overrides
) -> CVPMVSNet:
    """Build a :class:`CVPMVSNet` from a released checkpoint, in eval mode.

    The config defaults to the released inference settings (:func:`legacy_config`: 48
    coarse planes, 8 residual hypotheses, every :class:`LegacyOptions` switch on, levels
    ``"auto"``); ``config_overrides`` replace :class:`CVPConfig` fields, e.g. ``levels=5``,
    ``legacy=False`` (paper numerics), ``legacy=LegacyOptions.all(fixed_interval=6.8085)``.

    Raises:
        FileNotFoundError, ValueError: see :func:`read_released_checkpoint` and
            :func:`released_to_cvptools`.
    """
    return _from_released(path, map_location, config_overrides)[0]


def _from_released(path, map_location, overrides: Mapping) -> tuple[CVPMVSNet, int | None]:
    from cvptools.models.cvp import CVPMVSNet

    state, epoch = read_released_checkpoint(path, map_location)
    net = CVPMVSNet(_released_config(overrides))
    try:
        mapped = released_to_cvptools(state, net.state_dict())
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    net.load_state_dict(mapped, strict=True)
    return net.eval(), epoch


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
    net, epoch = _from_released(src, "cpu", config_overrides)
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
    import dataclasses

    from cvptools.models.cvp import CVPMVSNet

    path = Path(path)
    payload = _torch_load(path, map_location)
    if legacy is not None:
        config_overrides["legacy"] = LegacyOptions.all() if legacy else None
    if is_released_checkpoint(payload):
        return from_released_checkpoint(path, map_location, **config_overrides)
    if isinstance(payload, Mapping) and "state_dict" in payload:
        net = CVPMVSNet.load(path, map_location=map_location)
        if config_overrides:
            tuned = CVPMVSNet(dataclasses.replace(net.config, **config_overrides))
            tuned.load_state_dict(net.state_dict(), strict=True)
            net = tuned
        return net.eval()
    what = sorted(payload) if isinstance(payload, Mapping) else type(payload).__name__
    raise ValueError(
        f"{path}: neither a cvptools checkpoint ('config', 'state_dict') nor a released "
        f"CVP-MVSNet checkpoint ('epoch', 'model'); got {what}"
    )
