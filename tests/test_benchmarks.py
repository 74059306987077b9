"""The benchmark scripts' helpers that other numbers rest on."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def test_ab_forward_imports_a_baseline_tree_under_its_own_name(tmp_path):
    """benchmarks/ab_forward.py loads another tree as ``cvpbase``: a separate copy of the
    package (its modules are not cvptools'), computing what this tree computes."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import ab_forward
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    from cvptools.models import CVPConfig, CVPMVSNet

    base = ab_forward.import_baseline(ROOT, tmp_path)
    assert base.__name__ == "cvpbase.models" and base.CVPMVSNet is not CVPMVSNet
    assert Path(base.__file__).is_relative_to(tmp_path)
    kw = dict(levels=2, coarse_planes=8, residual_hypotheses=4, feature_channels=(4, 4))
    torch.manual_seed(0)
    new = CVPMVSNet(CVPConfig(**kw)).eval()
    old = base.CVPMVSNet(base.CVPConfig(**kw)).eval()
    old.load_state_dict(new.state_dict())
    inputs = ab_forward.scene(32, 24, 2)
    with torch.inference_mode():
        torch.testing.assert_close(old(*inputs).depth, new(*inputs).depth, rtol=0, atol=0)
