"""Shared helpers of the adaptation tests: a textured-plane scene written in MVSNet layout."""

from __future__ import annotations

from pathlib import Path

import torch

from cvptools.data.io import write_cam_txt, write_image, write_pair_txt
from cvptools.training.datasets import PlaneSceneDataset

__all__ = ["write_plane_scene", "view0_metrics", "PLANE_ITEM"]

#: A PlaneSceneDataset item (64x80, 3 views) whose bundled-weights depth is biased by ~5 mm
#: (2-level adaptation pyramid, 48 planes).
PLANE_ITEM = 2


def write_plane_scene(root: Path, item: int = PLANE_ITEM, height: int = 64, width: int = 80
                      ) -> dict:
    """Write item ``item`` of :class:`PlaneSceneDataset` as an MVSNet-layout scene (no GT files).

    Returns:
        The sample dict (its ``depth`` / ``mask`` are view 0's ground truth).
    """
    s = PlaneSceneDataset(item + 1, height, width, 3)[item]
    V = s["images"].shape[0]
    for v in range(V):
        write_image(root / "images" / f"{v:08d}.png", s["images"][v].permute(1, 2, 0).numpy())
        write_cam_txt(root / "cams" / f"{v:08d}_cam.txt", s["intrinsics"][v].double().numpy(),
                      s["extrinsics"][v].double().numpy(), float(s["depth_min"]),
                      float(s["depth_max"] - s["depth_min"]) / 192, 192,
                      float(s["depth_max"]))
    write_pair_txt(root / "pair.txt",
                   {r: [(o, 1.0) for o in range(V) if o != r] for r in range(V)})
    return s


def view0_metrics(weights, root: Path, sample: dict) -> tuple[float, float]:
    """``(photometric loss, MAE mm)`` of view 0 with the adaptation pyramid (2 levels, 48
    planes, bicubic), eval mode."""
    from cvptools.data.scene import MVSScene
    from cvptools.geometry.camera import Camera
    from cvptools.models.cvp import CVPMVSNet
    from cvptools.training.selfsup import photometric_loss

    net = CVPMVSNet.load(weights).with_config(levels=2, coarse_planes=48,
                                               upsampling="bicubic").eval()
    x = MVSScene(root).sample(0, 2)
    with torch.no_grad():
        out = net(x["images"][None], x["intrinsics"][None], x["extrinsics"][None],
                  x["depth_min"][None], x["depth_max"][None])
        H, W = x["images"].shape[-2:]
        cams = Camera(x["intrinsics"][None], x["extrinsics"][None], H, W)
        photo = float(photometric_loss(out.depth, x["images"][None], cams))
    m = sample["mask"]
    return photo, float((out.depth[0] - sample["depth"])[m].abs().mean())
