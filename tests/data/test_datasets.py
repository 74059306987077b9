"""SceneDataset, DTUDataset (both layouts) and TanksAndTemplesDataset on tiny hand-built data."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, default_collate

from cvptools.data.datasets import (
    DTU_TEST_SCANS,
    DTU_TRAIN_SCANS,
    DTU_VAL_SCANS,
    TNT_ADVANCED_SCENES,
    TNT_INTERMEDIATE_SCENES,
    DTUDataset,
    SceneDataset,
    TanksAndTemplesDataset,
)
from cvptools.data.io import write_cam_txt, write_image, write_pair_txt, write_pfm
from cvptools.data.scene import MVSScene

# ---------------------------------------------------------------------------------- helpers


def look_at(center):
    c = np.asarray(center, dtype=np.float64)
    z = -c / np.linalg.norm(c)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, np.cross(z, x), z])
    E[:3, 3] = -E[:3, :3] @ c
    return E


def project(K, E, X):
    pc = X @ E[:3, :3].T + E[:3, 3]
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:]


def upscale_K(K, s):
    """Intrinsics of the same camera for an image ``s`` times larger (half-pixel rule)."""
    K = K.copy()
    K[:2] *= s
    K[0, 2] += 0.5 * (s - 1)
    K[1, 2] += 0.5 * (s - 1)
    return K


def render(K, E, X, h, w, sigma, gain=1.0):
    uv = project(K, E, X)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    img = sum(np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma**2)) for u, v in uv)
    return np.repeat(np.clip(gain * img, 0, 1)[..., None], 3, axis=2)


def centroids(img, uv, radius=3.0, iterations=5):
    g = img.mean(0).numpy().astype(np.float64)
    vv, uu = np.mgrid[0:g.shape[0], 0:g.shape[1]]
    out = []
    for u, v in uv:
        cu, cv = float(np.round(u)), float(np.round(v))
        for _ in range(iterations):
            wgt = g * (((uu - cu) ** 2 + (vv - cv) ** 2) <= radius**2)
            cu, cv = (wgt * uu).sum() / wgt.sum(), (wgt * vv).sum() / wgt.sum()
        out.append([cu, cv])
    return np.array(out)


# Depth-resolution camera (MVSNet's DTU training cams refer to the 1/4 frame).
DH, DW = 32, 40
K_DEPTH = np.array([[75.0, 0.0, 19.7], [0.0, 76.0, 15.3], [0.0, 0.0, 1.0]])
K_IMAGE = upscale_K(K_DEPTH, 4.0)  # for the 128x160 images
X_PTS = np.array([[-1.3, -0.8, 0.2], [1.2, -0.6, -0.3], [0.1, 0.9, 0.4]])
NV = 3


def rig():
    return [look_at((10 * np.sin(a), 0.3 * k, -10 * np.cos(a)))
            for k, a in enumerate(np.radians([-8.0, 0.0, 8.0]))]


def pairs_for(n):
    return {v: [(u, float(10 - abs(u - v))) for u in sorted(range(n), key=lambda u: abs(u - v))
                if u != v] for v in range(n)}


def depth_map(v, h=DH, w=DW):
    vv, uu = np.mgrid[0:h, 0:w]
    return (9.0 + 0.01 * uu + 0.1 * vv + v).astype(np.float32)


def write_dtu_train(root, scans=(1, 4), cams_at="depth"):
    Es = rig()
    for v, E in enumerate(Es):
        K = K_DEPTH if cams_at == "depth" else K_IMAGE
        write_cam_txt(root / "Cameras" / "train" / f"{v:08d}_cam.txt", K, E, 425.0, 2.5)
    write_pair_txt(root / "Cameras" / "pair.txt", pairs_for(NV))
    for n in scans:
        for v, E in enumerate(Es):
            for light in range(7):
                img = render(K_IMAGE, E, X_PTS, 4 * DH, 4 * DW, sigma=4.0,
                             gain=0.3 + 0.1 * light)
                write_image(root / "Rectified" / f"scan{n}_train"
                            / f"rect_{v + 1:03d}_{light}_r5000.png", img)
            write_pfm(root / "Depths" / f"scan{n}_train" / f"depth_map_{v:04d}.pfm",
                      depth_map(v))


def write_mvs_scene(root, n=NV, depth=True):
    Es = rig()[:n] if n <= NV else rig()
    for v, E in enumerate(Es):
        write_image(root / "images" / f"{v:08d}.png", render(K_DEPTH, E, X_PTS, DH, DW, 1.0))
        write_cam_txt(root / "cams" / f"{v:08d}_cam.txt", K_DEPTH, E, 8.0, 0.05, 192, 20.0)
        if depth:
            write_pfm(root / "depths" / f"{v:08d}.pfm", depth_map(v))
    write_pair_txt(root / "pair.txt", pairs_for(len(Es)))


# ---------------------------------------------------------------------------------- lists
def test_standard_lists():
    assert len(DTU_TRAIN_SCANS) == 79 and len(DTU_VAL_SCANS) == 18 and len(DTU_TEST_SCANS) == 22
    all_scans = set(DTU_TRAIN_SCANS) | set(DTU_VAL_SCANS) | set(DTU_TEST_SCANS)
    assert len(all_scans) == 79 + 18 + 22  # disjoint
    assert DTU_TEST_SCANS == (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62,
                              75, 77, 110, 114, 118)
    assert len(TNT_INTERMEDIATE_SCENES) == 8 and len(TNT_ADVANCED_SCENES) == 6


# ---------------------------------------------------------------------------------- scenes
def test_scene_dataset_collate(tmp_path):
    write_mvs_scene(tmp_path / "a")
    write_mvs_scene(tmp_path / "b", depth=False)
    ds = SceneDataset(tmp_path, num_views=3)
    assert len(ds) == 6 and [s.name for s in ds.scenes] == ["a", "b"]
    item = ds[1]
    ref = MVSScene(tmp_path / "a").sample(1, 2)
    for k in ("images", "intrinsics", "extrinsics", "depth", "mask", "view_ids"):
        assert torch.equal(item[k], ref[k]), k
    loader = DataLoader(SceneDataset(tmp_path / "a", num_views=3, size=(16, 20)), batch_size=2)
    batch = next(iter(loader))
    assert batch["images"].shape == (2, 3, 3, 16, 20)
    assert batch["intrinsics"].shape == (2, 3, 3, 3) and batch["extrinsics"].shape == (2, 3, 4, 4)
    assert batch["depth_min"].shape == (2,) and batch["depth"].shape == (2, 16, 20)
    assert batch["mask"].dtype == torch.bool and batch["view_ids"].tolist() == [[0, 1, 2],
                                                                                 [1, 0, 2]]
    assert batch["scene"] == ["a", "a"]
    np.testing.assert_allclose(batch["depth_max"].numpy(), 20.0)
    # Mixed ground truth cannot be collated by default_collate: items differ in keys.
    assert "depth" not in SceneDataset(tmp_path / "b")[0]
    with pytest.raises(FileNotFoundError):
        SceneDataset(tmp_path / "none")


# ---------------------------------------------------------------------------------- DTU
@pytest.fixture(scope="module")
def dtu_train(tmp_path_factory):
    root = tmp_path_factory.mktemp("dtu")
    write_dtu_train(root)
    return root


def test_dtu_train_layout_default_depth_resolution(dtu_train):
    ds = DTUDataset(dtu_train, split="train", scans=[1, "scan4"], num_views=3, light=3)
    assert len(ds) == 2 * NV
    item = ds[4]  # scan4, view 1
    assert item["scene"] == "scan4" and item["view_ids"].tolist() == [1, 0, 2]
    assert item["images"].shape == (3, 3, DH, DW)  # images brought to the depth size
    np.testing.assert_array_equal(item["depth"].numpy(), depth_map(1))
    assert bool(item["mask"].all())
    np.testing.assert_allclose(item["intrinsics"][0].numpy(), K_DEPTH, atol=1e-5)
    assert float(item["depth_min"]) == 425.0 and float(item["depth_max"]) == 425 + 192 * 2.5
    Es = rig()
    for k, v in enumerate(item["view_ids"].tolist()):
        np.testing.assert_allclose(item["extrinsics"][k].numpy(), Es[v], atol=1e-5)
        uv = project(item["intrinsics"][k].double().numpy(), Es[v], X_PTS)
        assert np.abs(centroids(item["images"][k], uv) - uv).max() < 0.03
    # light 3 -> gain 0.6 (peak of a dot after 4x area averaging is a bit lower)
    assert 0.45 < float(item["images"][0].max()) < 0.61


def test_dtu_train_layout_intrinsics_frame_and_size(tmp_path, dtu_train):
    write_dtu_train(tmp_path, scans=(1,), cams_at="image")  # cams for the 160x128 images
    a = DTUDataset(dtu_train, scans=[1], light=0)[1]
    b = DTUDataset(tmp_path, scans=[1], light=0)[1]  # "auto" recognises the image frame
    np.testing.assert_allclose(b["intrinsics"].numpy(), a["intrinsics"].numpy(), atol=1e-4)
    # Forcing the wrong frame keeps K unscaled (fx 300 on a 40-px-wide image): the option is
    # obeyed, and "auto" above did rescale.
    c = DTUDataset(tmp_path, scans=[1], light=0, intrinsics_size="depth")[1]
    assert c["intrinsics"][0, 0, 0].item() == pytest.approx(300.0)
    e = DTUDataset(tmp_path, scans=[1], light=0, intrinsics_size=(128, 160))[1]
    np.testing.assert_allclose(e["intrinsics"].numpy(), a["intrinsics"].numpy(), atol=1e-4)
    d = DTUDataset(dtu_train, scans=[1], light=0, size=(64, 80))[1]
    np.testing.assert_allclose(d["intrinsics"][0].numpy(), upscale_K(K_DEPTH, 2.0), atol=1e-4)
    assert d["depth"].shape == (64, 80)
    np.testing.assert_array_equal(d["depth"].numpy(), np.repeat(np.repeat(depth_map(1), 2, 0),
                                                                2, 1))  # nearest x2


def test_dtu_lights(dtu_train):
    ds = DTUDataset(dtu_train, scans=[1], light="all")
    assert len(ds) == NV * 7
    peaks = [float(ds[i]["images"][0].max()) for i in range(7)]
    assert all(b > a for a, b in zip(peaks, peaks[1:]))  # lights 0..6 in order
    r1 = DTUDataset(dtu_train, scans=[1, 4], seed=5)
    r2 = DTUDataset(dtu_train, scans=[1, 4], seed=5)
    lights1 = [r1._light_of(i) for i in range(len(r1))]
    assert lights1 == [r2._light_of(i) for i in range(len(r2))]  # reproducible
    r1.set_epoch(1)
    many = [r1._light_of(i) for i in range(200)]
    assert set(many) == set(range(7))
    assert torch.equal(r2[0]["images"], DTUDataset(dtu_train, scans=[1, 4], seed=5)[0]["images"])
    with pytest.raises(ValueError, match="light"):
        DTUDataset(dtu_train, scans=[1], light=7)


def test_dtu_missing_scans_and_files(dtu_train):
    with pytest.raises(FileNotFoundError, match=r"scan\(s\) 2, 6.*pass scans"):
        DTUDataset(dtu_train, split="train")
    with pytest.raises(ValueError, match="split"):
        DTUDataset(dtu_train, split="training")


def test_dtu_test_layout(tmp_path):
    for n in (1, 4):
        write_mvs_scene(tmp_path / f"scan{n}", depth=False)
    ds = DTUDataset(tmp_path, split="test", scans=[1, 4], num_views=3)
    assert ds.layout == "test" and len(ds) == 2 * NV
    batch = default_collate([ds[0], ds[4]])
    assert batch["images"].shape == (2, 3, 3, DH, DW) and batch["scene"] == ["scan1", "scan4"]
    assert batch["view_ids"].tolist() == [[0, 1, 2], [1, 0, 2]]
    np.testing.assert_allclose(batch["intrinsics"][0, 0].numpy(), K_DEPTH, atol=1e-5)
    ds = DTUDataset(tmp_path, split="test", scans=[1], num_views=2, size=0.5)
    assert ds[0]["images"].shape == (2, 3, DH // 2, DW // 2)
    with pytest.raises(FileNotFoundError, match=r"scan\(s\) 9"):
        DTUDataset(tmp_path, split="test", scans=[1, 9])


# ---------------------------------------------------------------------------------- T&T
def test_tanks_and_temples(tmp_path):
    write_mvs_scene(tmp_path / "intermediate" / "Family")
    write_mvs_scene(tmp_path / "Horse", depth=False)  # {root}/{scene} accepted too
    ds = TanksAndTemplesDataset(tmp_path, scenes=["Family", "Horse"], num_views=5)
    assert len(ds) == 2 * NV and [s.name for s in ds.scenes] == ["Family", "Horse"]
    item = ds[NV]  # Horse view 0; only 2 sources exist: repeated best first
    assert item["view_ids"].tolist() == [0, 1, 2, 1, 2] and item["scene"] == "Horse"
    assert item["images"].shape == (5, 3, DH, DW)
    assert float(item["depth_max"]) == 20.0  # the 4-number cam line
    with pytest.raises(FileNotFoundError, match="Francis"):
        TanksAndTemplesDataset(tmp_path)
    with pytest.raises(ValueError, match="split"):
        TanksAndTemplesDataset(tmp_path, split="training")
