"""The exporter-friendly geometry: K^-1 in closed form, value checks skipped only while tracing."""

from __future__ import annotations

import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.geometry.tracing import is_tracing
from cvptools.geometry.warping import check_hypotheses


def _intrinsics(n: int, dtype=torch.float64, skew: bool = True) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    K = torch.zeros(n, 3, 3, dtype=dtype)
    K[:, 0, 0] = 200 + 800 * torch.rand(n, generator=g, dtype=dtype)
    K[:, 1, 1] = 200 + 800 * torch.rand(n, generator=g, dtype=dtype)
    K[:, 0, 2] = 640 * torch.rand(n, generator=g, dtype=dtype)
    K[:, 1, 2] = 480 * torch.rand(n, generator=g, dtype=dtype)
    if skew:
        K[:, 0, 1] = 5 * torch.rand(n, generator=g, dtype=dtype) - 2.5
    K[:, 2, 2] = 1.0
    return K


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-14), (torch.float32, 1e-6)])
def test_intrinsics_inverse_is_the_inverse(dtype, tol):
    K = _intrinsics(32, dtype)
    cam = Camera(K, torch.eye(4, dtype=dtype).expand(32, 4, 4), 480, 640)
    inv = cam.intrinsics_inverse
    eye = torch.eye(3, dtype=dtype).expand(32, 3, 3)
    assert torch.allclose(K @ inv, eye, atol=tol * 1e3)
    ref = torch.linalg.inv(K.double()).to(dtype)
    assert torch.allclose(inv, ref, rtol=tol * 10, atol=0)


def test_intrinsics_inverse_of_a_general_matrix_and_its_gradient():
    """The adjugate formula holds for any invertible 3x3 (not only upper triangular K)."""
    g = torch.Generator().manual_seed(1)
    K = torch.rand(4, 3, 3, generator=g, dtype=torch.float64) + 2 * torch.eye(3,
                                                                              dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64).expand(4, 4, 4)
    inv = Camera(K, E, 8, 8).intrinsics_inverse
    assert torch.allclose(inv, torch.linalg.inv(K), rtol=1e-12, atol=1e-14)
    K.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda k: Camera(k, E, 8, 8).intrinsics_inverse, (K,))


def test_value_checks_run_outside_an_exporter():
    assert not is_tracing()
    K = _intrinsics(1)
    K[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        Camera(K, torch.eye(4, dtype=torch.float64)[None], 8, 8)
    with pytest.raises(ValueError, match="> 0"):
        check_hypotheses(torch.tensor([[1.0, -1.0]]), 1, 2, 2)


def test_value_checks_are_skipped_while_tracing_and_shape_checks_are_not():
    """Under the TorchScript tracer (an exporter) a NaN camera or a negative depth is
    recorded, not refused; a wrong shape still is."""
    K = _intrinsics(1, torch.float32)
    E = torch.eye(4)[None]
    seen = []

    def f(k, d):
        seen.append(is_tracing())
        cam = Camera(k, E, 8, 8)
        return cam.intrinsics_inverse.sum() + check_hypotheses(d, 1, 2, 2).sum()

    bad_k = K.clone()
    bad_k[0, 0, 0] = float("nan")
    with pytest.warns(torch.jit.TracerWarning):
        torch.jit.trace(f, (bad_k, torch.tensor([[1.0, -1.0]])), check_trace=False)
    assert seen == [True]

    def g(k):
        return Camera(k, E, 8, 8).intrinsics_inverse

    with pytest.raises(ValueError, match="intrinsics must have shape"):
        torch.jit.trace(g, (torch.ones(1, 3, 4),), check_trace=False)
