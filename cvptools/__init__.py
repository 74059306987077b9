"""cvptools: differentiable multi-view geometry and CVP-MVSNet on PyTorch and Kornia.

Subpackages:
    geometry: cameras, plane-sweep and per-pixel warping, epipolar search ranges, sampling plans.
    layers: cost-volume-pyramid building blocks (feature pyramid, variance cost, 3D CNN, ...).
    models: the full CVP-MVSNet network and its configuration.
    data: MVSNet/DTU/Tanks-and-Temples/COLMAP formats and synthetic scenes with exact GT.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
