"""ONNX export: onnxruntime's depth against the PyTorch forward, the graph's interface, the CLI.

The truth is the PyTorch forward of the same network (``engine="plain"``, float32) on a
synthetic scene; the exported graph must give the same depth within 1e-3 relative.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

for _name in ("onnx", "onnxruntime", "onnxscript"):
    pytest.importorskip(_name, reason=f"{_name} is not installed (pip install 'cvptools[onnx]')")

import onnx  # noqa: E402

from cvptools.cli import main  # noqa: E402
from cvptools.data.scene import MVSScene  # noqa: E402
from cvptools.models import CVPMVSNet  # noqa: E402
from cvptools.pipeline.export_onnx import (  # noqa: E402
    INPUT_NAMES,
    OUTPUT_NAMES,
    export_onnx,
    onnx_inputs,
    onnx_session,
    run_onnx,
)

H, W, V = 128, 160, 3


def _sample_inputs(scene3, size: tuple[int, int] = (H, W)) -> dict[str, np.ndarray]:
    s = MVSScene(scene3).sample(0, V - 1, size=size)
    return onnx_inputs(s["images"], s["intrinsics"], s["extrinsics"], s["depth_min"],
                       s["depth_max"])


def _torch_depth(net: CVPMVSNet, inputs: dict[str, np.ndarray]) -> np.ndarray:
    plain = net.with_config(engine="plain", precision="fp32").eval()
    with torch.no_grad():
        out = plain(*(torch.from_numpy(inputs[n]) for n in INPUT_NAMES))
    return out.depth.numpy()


@pytest.fixture(scope="module")
def bundled_onnx(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "bundled.onnx"
    net = CVPMVSNet.pretrained()
    export_onnx(net, path, H, W, V)
    return net, path


@pytest.mark.slow
def test_bundled_weights_match_pytorch(bundled_onnx, scene3):
    net, path = bundled_onnx
    inputs = _sample_inputs(scene3)
    depth, conf = run_onnx(path, inputs, threads=1)
    ref = _torch_depth(net, inputs)
    rel = np.abs(depth - ref) / ref
    assert depth.shape == (1, H, W) and conf.shape == (1, H, W)
    # `select` upsampling takes an argmin per boundary pixel: float rounding may flip a near
    # tie at a handful of pixels; everywhere else the depth agrees to float rounding.
    assert np.median(rel) < 1e-5
    assert (rel <= 1e-3).mean() >= 0.995
    assert np.all((conf >= -1e-6) & (conf <= 1 + 1e-6))


@pytest.mark.slow
def test_random_weights_match_pytorch_everywhere(random_checkpoint, scene3, tmp_path):
    # bicubic upsampling, 8 planes, running statistics; two levels at 80x64 (cheap)
    net = CVPMVSNet.load(random_checkpoint).with_config(levels=2)
    path = export_onnx(net, tmp_path / "random.onnx", 64, 80, V)
    inputs = _sample_inputs(scene3, (64, 80))
    depth, _ = run_onnx(path, inputs, threads=1)
    ref = _torch_depth(net, inputs)
    assert np.abs(depth - ref).max() <= 1e-3 * np.abs(ref).min()


@pytest.mark.slow
def test_graph_interface_is_as_documented(bundled_onnx):
    _, path = bundled_onnx
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    f32 = onnx.TensorProto.FLOAT

    def dims(v):
        return [d.dim_value for d in v.type.tensor_type.shape.dim]

    ins = {v.name: (v.type.tensor_type.elem_type, dims(v)) for v in model.graph.input}
    assert ins == {"images": (f32, [1, V, 3, H, W]), "intrinsics": (f32, [1, V, 3, 3]),
                   "extrinsics": (f32, [1, V, 4, 4]), "depth_min": (f32, [1]),
                   "depth_max": (f32, [1])}
    assert [o.name for o in model.graph.output] == list(OUTPUT_NAMES)
    meta = {p.key: p.value for p in model.metadata_props}
    assert (meta["cvptools.height"], meta["cvptools.width"], meta["cvptools.views"],
            meta["cvptools.levels"]) == (str(H), str(W), str(V), "2")
    assert all(op.domain in ("", "ai.onnx") and op.version >= 16 for op in model.opset_import)


def test_inputs_are_checked_before_a_run(scene3):
    s = MVSScene(scene3).sample(0, V - 1)
    good = (s["images"], s["intrinsics"], s["extrinsics"], s["depth_min"], s["depth_max"])
    inputs = onnx_inputs(*good)
    assert {k: v.shape for k, v in inputs.items()} == {
        "images": (1, V, 3, H, W), "intrinsics": (1, V, 3, 3), "extrinsics": (1, V, 4, 4),
        "depth_min": (1,), "depth_max": (1,)}
    assert all(v.dtype == np.float32 for v in inputs.values())
    with pytest.raises(ValueError, match="images must be RGB in"):
        onnx_inputs(good[0] * 255, *good[1:])
    with pytest.raises(ValueError, match="depth_max must be greater"):
        onnx_inputs(*good[:3], good[4], good[3])
    E = good[2].clone()
    E[1, :3, :3] *= 2
    with pytest.raises(ValueError, match="not orthonormal"):
        onnx_inputs(good[0], good[1], E, *good[3:])


def test_export_arguments_are_checked(random_checkpoint, tmp_path):
    net = CVPMVSNet.load(random_checkpoint)
    with pytest.raises(ValueError, match="views must be an int >= 2"):
        export_onnx(net, tmp_path / "x.onnx", 64, 80, 1)
    with pytest.raises(ValueError, match="opset must be an int >= 16"):
        export_onnx(net, tmp_path / "x.onnx", 64, 80, 2, opset=13)
    with pytest.raises(ValueError, match="divisible by 2"):
        export_onnx(net, tmp_path / "x.onnx", 64, 81, 2)
    with pytest.raises(ValueError, match="bf16"):
        export_onnx(net.with_config(precision="bf16"), tmp_path / "x.onnx", 64, 80, 2)
    assert not list(tmp_path.iterdir())


def test_cli_writes_the_graph_atomically(random_checkpoint, tmp_path, capsys):
    out = tmp_path / "net.onnx"
    argv = ["export", "--onnx", str(out), "--size", "80x64", "--views", "2",
            "--weights", str(random_checkpoint)]
    assert main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    assert os.listdir(tmp_path) == ["net.onnx"]  # no temporary file left
    session = onnx_session(out, threads=1)
    assert [i.name for i in session.get_inputs()] == list(INPUT_NAMES)
    assert [i.shape for i in session.get_inputs()][0] == [1, 2, 3, 64, 80]
    assert main(argv) == 2  # exists, no --force
    assert "--force" in capsys.readouterr().err
    assert main(argv + ["--force"]) == 0


@pytest.mark.parametrize("flags, message", [
    (["--size", "80by64", "--views", "2"], "--size must look like"),
    (["--size", "0x64", "--views", "2"], "--size must be positive"),
    (["--size", "80x64", "--views", "1"], "--views must be >= 2"),
    (["--size", "81x64", "--views", "2"], "divisible by 2^levels"),
    (["--size", "80x64", "--views", "2", "--opset", "11"], "--opset must be an int >= 16"),
])
def test_cli_bad_flags_give_one_line_and_status_2(flags, message, random_checkpoint, tmp_path,
                                                   capsys):
    out = tmp_path / "net.onnx"
    code = main(["export", "--onnx", str(out), "--weights", str(random_checkpoint), *flags])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
