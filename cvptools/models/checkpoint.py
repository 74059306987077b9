"""Reading checkpoint files, and the released implementation's state-dict names.

One reader (:func:`read_checkpoint`) serves both layouts: this package's
``{"config", "state_dict", ...}`` (:meth:`CVPMVSNet.save <cvptools.models.CVPMVSNet.save>`)
and the released training's ``{"epoch", "model"[, "optimizer"]}``. The released module names
map one to one onto :class:`~cvptools.models.CVPMVSNet`'s; the tensors are the same (no
transposition or reshaping)::

    released key                                      cvptools key
    featurePyramid.conv0aa.0.{weight,bias}            feature_net.layers.0.{weight,bias}
    featurePyramid.conv0b{a..h}.0.{weight,bias}       feature_net.layers.{2,4,..,16}.{...}
        (conv i is layers[2 i], each conv being followed by its LeakyReLU)
    cost_reg_refine.{c}.conv.weight                   regularizer.{c}.0.weight
    cost_reg_refine.{c}.bn.{bn}                       regularizer.{c}.1.{bn}
        for the conv blocks c = conv0, conv0a, conv1, conv2, conv2a, conv3, conv4, conv4a
    cost_reg_refine.{conv5,conv6}.0.weight            regularizer.{conv5,conv6}.0.weight
        (ConvTranspose3d weights, (C_in, C_out, 3, 3, 3) in both)
    cost_reg_refine.{conv5,conv6}.1.{bn}              regularizer.{conv5,conv6}.1.{bn}
    cost_reg_refine.prob0.{weight,bias}               regularizer.prob0.{weight,bias}

    {bn} = weight, bias, running_mean, running_var, num_batches_tracked

80 entries in all (:data:`RELEASED_KEY_MAP`), read off the layer definitions
(:class:`~cvptools.layers.FeatureNet`, :attr:`CostRegularization3D.BLOCK_NAMES
<cvptools.layers.CostRegularization3D>`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from cvptools.layers.pyramid import FeatureNet
from cvptools.layers.regularization import CostRegularization3D

__all__ = [
    "RELEASED_KEY_MAP",
    "read_checkpoint",
    "read_released_checkpoint",
    "is_released_checkpoint",
    "rename_released_state",
]

_FEATURE_CONVS = ("conv0aa", "conv0ba", "conv0bb", "conv0bc", "conv0bd", "conv0be", "conv0bf",
                  "conv0bg", "conv0bh")
_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _build_key_map() -> dict[str, str]:
    with torch.device("meta"):  # the structure only: no memory, no random numbers drawn
        features, reg = FeatureNet(), CostRegularization3D()
    convs = [i for i, m in enumerate(features.layers) if isinstance(m, nn.Conv2d)]
    table: dict[str, str] = {}
    for name, i in zip(_FEATURE_CONVS, convs, strict=True):
        for p in ("weight", "bias"):
            table[f"featurePyramid.{name}.0.{p}"] = f"feature_net.layers.{i}.{p}"
    for name in CostRegularization3D.BLOCK_NAMES:
        # The released code names a conv block's parts conv / bn, a deconv block's 0 / 1.
        deconv = isinstance(getattr(reg, name)[0], nn.ConvTranspose3d)
        conv_part, bn_part = ("0", "1") if deconv else ("conv", "bn")
        table[f"cost_reg_refine.{name}.{conv_part}.weight"] = f"regularizer.{name}.0.weight"
        for p in _BN:
            table[f"cost_reg_refine.{name}.{bn_part}.{p}"] = f"regularizer.{name}.1.{p}"
    for p in ("weight", "bias"):
        table[f"cost_reg_refine.prob0.{p}"] = f"regularizer.prob0.{p}"
    return table


#: Released state-dict key -> :class:`~cvptools.models.CVPMVSNet` state-dict key (80 entries).
RELEASED_KEY_MAP: dict[str, str] = _build_key_map()


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> object:
    """``torch.load(path, weights_only=True)`` with errors that name the file.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a file torch can read safely (the message names the file).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file (a checkpoint is a .pt file)")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt or unsafe files
        kind = exc.__class__.__name__
        raise ValueError(f"{path}: not a readable checkpoint ({kind})") from None


def is_released_checkpoint(payload: object) -> bool:
    """Whether a loaded checkpoint has the released layout (a dict with a ``model`` dict)."""
    return isinstance(payload, Mapping) and isinstance(payload.get("model"), Mapping)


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
    payload = read_checkpoint(path, map_location)
    if not is_released_checkpoint(payload):
        what = sorted(payload) if isinstance(payload, Mapping) else type(payload).__name__
        raise ValueError(
            f"{path}: not a released CVP-MVSNet checkpoint (expected a dict with 'model', "
            f"got {what})"
        )
    epoch = payload.get("epoch")
    return dict(payload["model"]), int(epoch) if isinstance(epoch, int) else None


def rename_released_state(
    state_dict: Mapping[str, torch.Tensor], reference: Mapping[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Rename a released state dict to cvptools keys, checking it completely.

    Args:
        state_dict: the released ``model`` entry (keys of :data:`RELEASED_KEY_MAP`,
            optionally all prefixed ``module.`` as ``nn.DataParallel`` saves them).
        reference: the target network's ``state_dict()`` for the shape check.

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
