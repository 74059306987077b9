"""Inference engines: how a model runs its feature network and 3D regulariser.

The layers (:mod:`cvptools.layers`) each define their network once, with one plain forward.
An engine decides how to execute it:

- ``"plain"`` (:class:`PlainEngine`): the modules' own forwards, on any device;
- ``"fast"`` (:class:`FastEngine`): fast CPU inference computing the same function up to
  float rounding: fused oneDNN conv + activation (:mod:`~cvptools.engine.fastconv`),
  BatchNorm folded into the convs, the banded one-output head, the regulariser streamed in
  chunks of rows (:mod:`~cvptools.engine.rowstream`, :mod:`~cvptools.engine.regularizer`),
  the feature network in spatial tiles (:mod:`~cvptools.engine.tiling`,
  :mod:`~cvptools.engine.features`), the tiles and the model's independent blocks shared
  out to single-threaded workers (:mod:`~cvptools.engine.workers`,
  :attr:`FastEngine.workers`). It runs the plain module
  whenever autograd is recording, the module is in training mode or is not of the expected
  structure;
- ``"auto"``: ``"fast"`` on CPU when the oneDNN probe passes, ``"plain"`` elsewhere.

:mod:`~cvptools.engine.precision` chooses the arithmetic per device (``precision="auto"``:
bfloat16 where the hardware computes it natively) and describes the CPU for reports.

Example:
    >>> import torch
    >>> from cvptools.engine import resolve_engine
    >>> from cvptools.layers import CostRegularization3D
    >>> engine = resolve_engine("auto", torch.device("cpu"))
    >>> net = CostRegularization3D().eval()
    >>> with torch.no_grad():
    ...     logits = engine.regularize(net, torch.rand(1, 16, 4, 8, 8))
    >>> tuple(logits.shape)
    (1, 4, 8, 8)
"""

from cvptools.engine.engines import ENGINES, Engine, FastEngine, PlainEngine, resolve_engine
from cvptools.engine.fastconv import OneDNNProbe, probe_onednn
from cvptools.engine.precision import describe_cpu, native_bfloat16, resolve_precision
from cvptools.engine.workers import SingleThreadWorkers, resolve_workers, worker_support

__all__ = [
    "ENGINES",
    "Engine",
    "FastEngine",
    "OneDNNProbe",
    "PlainEngine",
    "SingleThreadWorkers",
    "describe_cpu",
    "native_bfloat16",
    "probe_onednn",
    "resolve_engine",
    "resolve_precision",
    "resolve_workers",
    "worker_support",
]
