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
    "read_colmap_array": "colmap_dense", "write_colmap_array": "colmap_dense",
    "build_sample": "scene",
    # calibrated photo sets (Strecha, Middlebury)
    "read_strecha_camera": "strecha", "read_strecha_views": "strecha",
    "strecha_to_mvsnet": "strecha", "StrechaCamera": "strecha",
    "read_middlebury_par": "middlebury", "read_middlebury_bbox": "middlebury",
    "read_middlebury_views": "middlebury", "middlebury_to_mvsnet": "middlebury",
    "MiddleburyCamera": "middlebury", "CalibratedView": "calibrated",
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
