"""Export CVP-MVSNet to ONNX and run the exported graph with onnxruntime.

The graph is :meth:`CVPMVSNet.forward <cvptools.models.CVPMVSNet.forward>` itself, recorded
by the dynamo exporter (``torch.onnx.export(..., dynamo=True)``: ``torch.export`` then the
ONNX translation) with ``engine="plain"`` at one image size and view count, its pyramid
levels resolved for that size. The pieces of the forward that an exporter cannot record are
written so one code serves both: ``K^-1`` in closed form
(:attr:`Camera.intrinsics_inverse <cvptools.geometry.Camera.intrinsics_inverse>`), the
``select`` upsampling scoring every pixel while tracing, and the checks that read values
skipped while tracing (:func:`cvptools.geometry.tracing.is_tracing`).

The graph (docs/onnx.md):

=============  ==================  =========  ==============================================
input          shape               dtype      meaning
=============  ==================  =========  ==============================================
images         ``(1, V, 3, H, W)``  float32   RGB in [0, 1], view 0 the reference
intrinsics     ``(1, V, 3, 3)``    float32    ``K`` of each view at ``H x W`` (pixels)
extrinsics     ``(1, V, 4, 4)``    float32    world-to-camera ``[R | t]`` (scene unit)
depth_min      ``(1,)``            float32    near bound of the reference depth (scene unit)
depth_max      ``(1,)``            float32    far bound
=============  ==================  =========  ==============================================

Outputs ``depth`` ``(1, H, W)`` (scene unit) and ``confidence`` ``(1, H, W)`` (probability
mass around the estimate, 0..1). The graph does not check its inputs' values:
:func:`onnx_inputs` runs the network's own checks before a run.

Example:
    >>> net = CVPMVSNet.pretrained()
    >>> export_onnx(net, "cvp.onnx", 256, 320, 5)
    >>> depth, conf = run_onnx("cvp.onnx", onnx_inputs(**scene.sample(0, 4, size=(256, 320))))
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cvptools._atomic import atomic_path
from cvptools._int_checks import check_int
from cvptools.geometry.camera import look_at
from cvptools.models import CVPMVSNet

__all__ = [
    "DEFAULT_OPSET",
    "MIN_OPSET",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "export_onnx",
    "onnx_inputs",
    "onnx_session",
    "run_onnx",
]

#: Opset of :func:`export_onnx` (the dynamo exporter's native one).
DEFAULT_OPSET = 18
#: Lowest opset accepted: ONNX ``GridSample`` (the warping) exists from opset 16.
MIN_OPSET = 16
#: The graph's inputs, in the order of :meth:`CVPMVSNet.forward`.
INPUT_NAMES = ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")
#: The graph's outputs.
OUTPUT_NAMES = ("depth", "confidence")


class _DepthGraph(nn.Module):
    """The network's forward with its final depth and confidence as the outputs."""

    def __init__(self, net: CVPMVSNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        out = self.net(images, intrinsics, extrinsics, depth_min, depth_max)
        return out.depth, out.confidence


def _example_inputs(height: int, width: int, views: int) -> tuple[torch.Tensor, ...]:
    """A valid batch of the graph's shapes (a ring of cameras looking at the origin); the
    graph does not depend on its values."""
    f = float(max(height, width))
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    down = torch.tensor([0.0, 1.0, 0.0])
    Es = []
    for i in range(views):
        a = 2 * math.pi * i / views
        r = 0.0 if i == 0 else 0.5
        c = torch.tensor([r * math.cos(a), r * math.sin(a), -5.0])
        Es.append(look_at(c, torch.zeros(3), down))
    images = torch.full((1, views, 3, height, width), 0.5)
    return (images, K.expand(1, views, 3, 3).contiguous(), torch.stack(Es)[None],
            torch.tensor([2.0]), torch.tensor([8.0]))


@contextlib.contextmanager
def _quiet_exporter():
    """The exporter's progress lines and deprecation warnings off, restored afterwards."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _batch_norm_decomposition(x, weight, bias, running_mean, running_var, training, momentum,
                              eps, cudnn_enabled):
    """``aten.batch_norm`` in elementary ops. The ONNX translation of torch 2.13 turns a
    training-mode batch norm (the per-sample statistics of ``norm_stats="volume"``) into an
    inference ``BatchNormalization`` reading the running statistics; spelled out, the graph
    normalises with the batch's own mean and biased variance as PyTorch does."""
    if not training:
        return torch.ops.aten._native_batch_norm_legit_no_training.default(
            x, weight, bias, running_mean, running_var, momentum, eps)[0]
    dims = [0, *range(2, x.dim())]
    shape = [1, -1] + [1] * (x.dim() - 2)
    mean = x.mean(dims, keepdim=True)
    centred = x - mean
    y = centred * torch.rsqrt(centred.square().mean(dims, keepdim=True) + eps)
    if weight is not None:
        y = y * weight.view(shape)
    if bias is not None:
        y = y + bias.view(shape)
    return y


def _drop_zero_conv_biases(model) -> None:
    """Remove the bias input of convolutions without a bias: the unoptimised translation
    (onnxscript 0.7) feeds them a zero tensor ``Expand``-ed to the wrong shape
    ``(C_out, 2)``, which onnxruntime refuses. A real bias is an initializer, never an
    ``Expand``."""
    producer = {out: node for node in model.graph.node for out in node.output}
    for node in model.graph.node:
        if (node.op_type in ("Conv", "ConvTranspose") and len(node.input) == 3
                and getattr(producer.get(node.input[2]), "op_type", None) == "Expand"):
            del node.input[2]


def export_onnx(
    net: CVPMVSNet,
    path: str | os.PathLike,
    height: int,
    width: int,
    views: int,
    opset: int = DEFAULT_OPSET,
) -> Path:
    """Write ``net``'s forward as an ONNX graph for one input size and view count.

    The network is copied with ``engine="plain"`` (the fast CPU engine's oneDNN paths are not
    traceable) and its levels fixed to those :meth:`CVPMVSNet.check_size` resolves for
    ``height x width``, then recorded on CPU in float32 by ``torch.onnx.export(...,
    dynamo=True)``. The file is self-contained (weights inside) and written atomically; its
    metadata holds the size, views, levels and the network config (``cvptools.*`` keys).

    Args:
        net: the network (any device; ``precision`` ``"fp32"`` or ``"auto"``: the graph
            computes in float32).
        path: output ``.onnx`` file.
        height: input height ``H`` (px), divisible by ``2^levels``.
        width: input width ``W`` (px).
        views: views per depth map ``V`` (reference included), >= 2.
        opset: ONNX opset, >= :data:`MIN_OPSET` (``GridSample``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: a bad size, view count, opset or network (the message names it).
        ImportError: ``onnx`` or ``onnxscript`` (needed by the exporter) is not installed.
    """
    if not isinstance(net, CVPMVSNet):
        raise ValueError(f"net must be a CVPMVSNet, got {type(net).__name__}")
    height = check_int(height, "height")
    width = check_int(width, "width")
    views = check_int(views, "views", 2)
    opset = check_int(opset, "opset", MIN_OPSET)
    if net.config.precision == "bf16":
        raise ValueError(
            "precision='bf16' cannot be exported (bfloat16 autocast has no ONNX form); use "
            "precision='fp32' or 'auto'"
        )
    levels = net.check_size(height, width)
    for module in ("onnx", "onnxscript"):
        try:
            __import__(module)
        except ImportError:
            raise ImportError(
                f"export_onnx needs the '{module}' package: pip install 'cvptools[onnx]'"
            ) from None
    graph_net = net.with_config(levels=levels, engine="plain", precision="fp32")
    graph_net = graph_net.to("cpu", torch.float32).eval()
    example = _example_inputs(height, width, views)
    path = Path(path)
    with _quiet_exporter():
        with torch.no_grad():
            program = torch.export.export(_DepthGraph(graph_net), example, strict=False)
        program = program.run_decompositions(
            {torch.ops.aten.batch_norm.default: _batch_norm_decomposition}
        )
        # onnxscript's optimizer needs minutes for this graph; onnxruntime optimizes the
        # graph itself when it loads it.
        model = torch.onnx.export(
            program, dynamo=True, opset_version=opset, input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES), optimize=False, verbose=False,
        ).model_proto
    _drop_zero_conv_biases(model)
    meta = {
        "cvptools.height": str(height), "cvptools.width": str(width),
        "cvptools.views": str(views), "cvptools.levels": str(levels),
        "cvptools.config": json.dumps(graph_net.config.to_dict()),
        "cvptools.inputs": ", ".join(INPUT_NAMES), "cvptools.outputs": ", ".join(OUTPUT_NAMES),
    }
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    import onnx

    with atomic_path(path) as tmp:
        onnx.save(model, str(tmp))
    return path


def onnx_inputs(
    images: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    depth_min: torch.Tensor | float,
    depth_max: torch.Tensor | float,
) -> dict[str, np.ndarray]:
    """The graph's inputs from one sample (the fields of a scene sample,
    :meth:`MVSScene.sample <cvptools.data.scene.MVSScene.sample>`) or a batch of one.

    Runs :meth:`CVPMVSNet.validate_inputs` (shapes, images in [0, 1], valid cameras, the
    depth range), the checks the graph itself cannot make.

    Args:
        images: ``(V, 3, H, W)`` or ``(1, V, 3, H, W)`` RGB in [0, 1], view 0 the reference.
        intrinsics: ``(V, 3, 3)`` or ``(1, V, 3, 3)`` at ``H x W`` (px).
        extrinsics: ``(V, 4, 4)`` or ``(1, V, 4, 4)`` world-to-camera.
        depth_min: near bound (scene unit): a number, ``()`` or ``(1,)``.
        depth_max: far bound.

    Returns:
        ``{name: float32 array}`` for :data:`INPUT_NAMES`, batched ``B = 1``.

    Raises:
        ValueError: naming the argument.
    """
    batched = {}
    for name, value, dims in (("images", images, 5), ("intrinsics", intrinsics, 4),
                              ("extrinsics", extrinsics, 4)):
        t = torch.as_tensor(value)
        if t.dim() == dims - 1:
            t = t[None]
        batched[name] = t.detach().to("cpu", torch.float32)
    for name, value in (("depth_min", depth_min), ("depth_max", depth_max)):
        batched[name] = torch.as_tensor(value, dtype=torch.float32).detach().cpu().reshape(-1)
    CVPMVSNet.validate_inputs(*(batched[n] for n in INPUT_NAMES))
    if batched["images"].shape[0] != 1:
        raise ValueError(f"images must hold one sample, got a batch of "
                         f"{batched['images'].shape[0]}")
    return {n: batched[n].contiguous().numpy() for n in INPUT_NAMES}


def onnx_session(path: str | os.PathLike, threads: int | None = None):
    """An ``onnxruntime.InferenceSession`` of an exported graph on the CPU.

    Args:
        path: the ``.onnx`` file.
        threads: intra-op threads (None: onnxruntime's default, all cores).

    Raises:
        FileNotFoundError: no such file.
        ImportError: ``onnxruntime`` is not installed.
    """
    try:
        import onnxruntime as ort
    except ImportError:
        raise ImportError("running an ONNX graph needs 'onnxruntime': "
                          "pip install 'cvptools[onnx]'") from None
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX file not found: {path}")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only (not the constant-folding notes)
    if threads is not None:
        options.intra_op_num_threads = check_int(threads, "threads")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def run_onnx(
    model, inputs: Mapping[str, np.ndarray], threads: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Depth and confidence of an exported graph for inputs of :func:`onnx_inputs`.

    Args:
        model: the ``.onnx`` path or an ``onnxruntime.InferenceSession``
            (:func:`onnx_session`; reuse one for many runs).
        inputs: ``{name: array}`` for :data:`INPUT_NAMES`, shapes as exported.
        threads: intra-op threads when ``model`` is a path.

    Returns:
        ``depth`` ``(1, H, W)`` (scene unit) and ``confidence`` ``(1, H, W)``, float32.

    Raises:
        ValueError: a missing input or one whose shape differs from the graph's.
    """
    session = onnx_session(model, threads) if isinstance(model, (str, os.PathLike)) else model
    feed = {}
    for spec in session.get_inputs():
        if spec.name not in inputs:
            raise ValueError(f"inputs lacks {spec.name!r} (the graph takes {list(INPUT_NAMES)})")
        a = np.ascontiguousarray(inputs[spec.name], dtype=np.float32)
        if list(a.shape) != list(spec.shape):
            raise ValueError(
                f"inputs[{spec.name!r}] has shape {tuple(a.shape)}, the graph was exported for "
                f"{tuple(spec.shape)}"
            )
        feed[spec.name] = a
    depth, confidence = session.run(list(OUTPUT_NAMES), feed)
    return depth, confidence
