"""Shared fixtures of the pipeline tests: small synthetic scenes and a random checkpoint.

Scenes come from :func:`cvptools.data.synthetic.make_scene` (exact depths, GT points on the
surfaces) with a seed of the test split, at 160x128, and are generated once per session.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from cvptools.data.io import read_pfm, write_pfm

#: Seed of the test scenes (in :data:`cvptools.data.synthetic.TEST_SEEDS`).
TEST_SEED = 20000

#: The pipeline's plausibility warning, which a random network's depths rightly trigger.
IMPLAUSIBLE = "ignore:.*the depth range may not bracket the scene:RuntimeWarning"


def pytest_collection_modifyitems(items) -> None:
    """Silence :data:`IMPLAUSIBLE` in the tests that run :func:`random_checkpoint` (the
    plausibility tests record warnings themselves, with their own filters)."""
    for item in items:
        if "random_checkpoint" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.filterwarnings(IMPLAUSIBLE))


@pytest.fixture(scope="session")
def scene8(tmp_path_factory) -> Path:
    """An 8-view 160x128 synthetic scene (GT points every 0.5 mm)."""
    from cvptools.data.synthetic import make_scene, write_scene

    root = tmp_path_factory.mktemp("scenes") / "scene8"
    write_scene(root, make_scene(TEST_SEED, 160, 128, 8, supersample=1, point_spacing=0.5))
    return root


@pytest.fixture(scope="session")
def scene3(tmp_path_factory) -> Path:
    """A 3-view 160x128 synthetic scene (GT points every 1 mm): cheap end-to-end runs."""
    from cvptools.data.synthetic import make_scene, write_scene

    root = tmp_path_factory.mktemp("small") / "scene3"
    write_scene(root, make_scene(TEST_SEED + 1, 160, 128, 3, supersample=1, point_spacing=1.0))
    return root


@pytest.fixture(scope="session")
def random_checkpoint(tmp_path_factory) -> Path:
    """A randomly initialised network (8 coarse planes) saved as a cvptools checkpoint."""
    from cvptools.models import CVPConfig, CVPMVSNet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    CVPMVSNet(CVPConfig(coarse_planes=8)).save(path)
    return path


@pytest.fixture
def gt_fusion_input():
    """The function :func:`_gt_fusion_input` (a fixture, so tests need no conftest import)."""
    return _gt_fusion_input


def _gt_fusion_input(scene: Path, out: Path, corrupt=None, confidence=None) -> Path:
    """A fusion input folder holding the scene's GT depths as estimates (confidence 1).

    ``corrupt`` maps a view id to a function ``depth -> depth`` applied to that view;
    ``confidence`` is a function ``depth -> confidence map`` (default: ones).
    """
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("images", "cams"):
        shutil.copytree(scene / sub, out / sub, dirs_exist_ok=True)
    shutil.copy(scene / "pair.txt", out / "pair.txt")
    for p in sorted((scene / "depths").glob("*.pfm")):
        d = read_pfm(p)
        vid = int(p.stem)
        if corrupt and vid in corrupt:
            d = corrupt[vid](d)
        write_pfm(out / "depth_est" / p.name, d)
        write_pfm(out / "confidence" / p.name,
                  np.ones_like(d) if confidence is None else confidence(d))
    return out
