"""Helpers of the training tests: tiny configs and bit-exact state comparisons."""

from __future__ import annotations

import socket

import torch

from cvptools.training.config import TrainConfig

#: Tiny network and data: 32x40 images, 2 levels, 8 coarse planes, 4 residual hypotheses.
TINY = dict(dataset="planes", height=32, width=40, levels=2, coarse_planes=8,
            residual_hypotheses=4, num_views=2, batch_size=2, train_scenes=8, val_scenes=2,
            epochs=1, device="cpu", log_every=1)


def tiny_cfg(**changes) -> TrainConfig:
    """The tiny setting with some fields changed."""
    return TrainConfig(**{**TINY, **changes})


def tiny_flags(**changes) -> list[str]:
    """Command-line flags of ``tiny_cfg(**changes)``."""
    out = []
    for k, v in {**TINY, **changes}.items():
        if isinstance(v, (tuple, list)):
            v = ",".join(str(x) for x in v)
        out += ["--" + k.replace("_", "-"), str(v)]
    return out


def differing(a: dict, b: dict) -> list[str]:
    """Keys of two state dicts whose tensors are not bit-for-bit equal."""
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


def optimizer_equal(a: dict, b: dict) -> bool:
    """Whether two Adam state dicts hold bit-identical per-parameter states and groups."""
    sa, sb = a["state"], b["state"]
    if sa.keys() != sb.keys() or a["param_groups"] != b["param_groups"]:
        return False
    return all(torch.equal(sa[i][k], sb[i][k]) for i in sa for k in sa[i])


def free_port() -> int:
    """A TCP port free on localhost right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
