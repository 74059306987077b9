"""Data formats (MVSNet, DTU, Tanks and Temples, COLMAP) and synthetic scenes with exact GT.

Names are imported lazily so that ``import cvptools.data`` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    # io
    "read_pfm": "io", "write_pfm": "io", "read_cam_txt": "io", "write_cam_txt": "io",
    "read_pair_txt": "io", "write_pair_txt": "io", "CamFile": "io", "read_image": "io",
    "write_image": "io", "MAX_NUM_DEPTH": "io", "MAX_IMAGE_PIXELS": "io",
    # scene and datasets
    "MVSScene": "scene", "SceneView": "scene",
    "SceneDataset": "datasets", "DTUDataset": "datasets", "TanksAndTemplesDataset": "datasets",
    # colmap
    "read_colmap_model": "colmap", "colmap_to_mvsnet": "colmap",
    "write_colmap_model": "colmap", "ColmapModel": "colmap", "ColmapCamera": "colmap",
    "ColmapImage": "colmap", "ColmapPoint3D": "colmap",
    "build_sample": "scene",
    # synthetic
    "make_scene": "synthetic", "write_scene": "synthetic", "make_dataset": "synthetic",
    "SyntheticScene": "synthetic", "DEMO_SEED": "synthetic", "TRAIN_SEEDS": "synthetic",
    "VAL_SEEDS": "synthetic", "TEST_SEEDS": "synthetic",
    # ply
    "write_ply_points": "ply", "read_ply_points": "ply", "read_ply": "ply", "write_ply": "ply",
    "PlyWriter": "ply",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        module = importlib.import_module(f"cvptools.data.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'cvptools.data' has no attribute {name!r}")
