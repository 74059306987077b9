"""Point-cloud and depth metrics on constructed cases with answers computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.io import savemat
from scipy.spatial.distance import cdist, pdist

from cvptools.data.ply import read_ply, write_ply
from cvptools.pipeline.evaluate import (
    BoxMask,
    CloudMetricSettings,
    ObservationMask,
    depth_metrics,
    evaluate_point_cloud,
    load_plane,
    point_cloud_metrics,
    reduce_min_spacing,
)


def plane_grid(size: float = 20.0, step: float = 0.25, z: float = 0.0) -> np.ndarray:
    """A dense square grid on the plane ``z`` (spacing ``step`` > 0.2 mm: nothing reduced)."""
    g = np.arange(0.0, size + 1e-9, step)
    X, Y = np.meshgrid(g, g, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)


def test_identical_clouds_give_zero():
    pts = plane_grid()
    m = point_cloud_metrics(pts, pts, threshold=0.5)
    assert m.accuracy == 0 and m.completeness == 0 and m.overall == 0
    assert m.precision == 1 and m.recall == 1 and m.fscore == 1
    assert m.num_reduced == len(pts)  # grid spacing 0.25 > 0.2: the reduction keeps all


def test_shift_by_one_mm_gives_one_mm():
    gt = plane_grid()
    rec = gt + np.array([0.0, 0.0, 1.0])  # 1 mm along the plane normal
    m = point_cloud_metrics(rec, gt, threshold=0.5)
    assert m.accuracy == pytest.approx(1.0, abs=1e-9)
    assert m.completeness == pytest.approx(1.0, abs=1e-9)
    assert m.overall == pytest.approx(1.0, abs=1e-9)
    assert m.precision == 0 and m.recall == 0 and m.fscore == 0
    m2 = point_cloud_metrics(rec, gt, threshold=1.5)
    assert m2.fscore == 1


def test_fscore_hand_computed():
    gt = np.array([[x, 0.0, 0.0] for x in range(5)])
    rec = np.array([[0, 0.1, 0], [1, 0.3, 0], [2, 0.7, 0], [10, 0, 0]])
    m = point_cloud_metrics(rec, gt, threshold=0.5, spacing=0.2)
    # recon -> GT: 0.1, 0.3, 0.7, 6   GT -> recon: 0.1, 0.3, 0.7, sqrt(1.49), sqrt(4.49)
    assert m.accuracy == pytest.approx((0.1 + 0.3 + 0.7 + 6) / 4)
    comp = (0.1 + 0.3 + 0.7 + math.sqrt(1.49) + math.sqrt(4.49)) / 5
    assert m.completeness == pytest.approx(comp)
    assert m.precision == pytest.approx(2 / 4)
    assert m.recall == pytest.approx(2 / 5)
    assert m.fscore == pytest.approx(2 * 0.5 * 0.4 / (0.5 + 0.4))


def test_outlier_cut_at_20mm():
    gt = np.array([[0.0, 0.0, 0.0]])
    rec = np.array([[0.0, 0.0, 1.0], [19.9, 0.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, -25.0]])
    m = point_cloud_metrics(rec, gt, threshold=0.5)
    assert m.num_acc_used == 2
    assert m.accuracy == pytest.approx((1.0 + 19.9) / 2)
    assert m.completeness == pytest.approx(1.0)
    assert m.precision == 0  # outliers count as misses in the precision
    # GT far from every reconstructed point: completeness undefined, recall 0.
    far = point_cloud_metrics(np.array([[0.0, 0, 30]]), gt, threshold=0.5)
    assert math.isnan(far.completeness) and far.recall == 0 and math.isnan(far.accuracy)


def test_observation_mask_and_plane_from_mat(tmp_path):
    # 10x10x10 voxels of 1 mm from (0, 0, 0); only voxels with x index < 5 observed.
    grid = np.zeros((10, 10, 10), dtype=np.uint8)
    grid[:5] = 1
    savemat(tmp_path / "ObsMask1_10.mat", {"ObsMask": grid,
                                           "BB": np.array([[0.0, 0, 0], [9.0, 9, 9]]),
                                           "Res": np.array([[1.0]])})
    savemat(tmp_path / "Plane1.mat", {"P": np.array([[0.0], [0.0], [1.0], [-2.0]])})
    mask = ObservationMask.from_mat(tmp_path / "ObsMask1_10.mat")
    # Index = round((p - BB_min) / Res): 4.4 -> 4 (observed), 4.6 -> 5 (not), outside -> no.
    inside = mask.contains(np.array([[4.4, 1, 1], [4.6, 1, 1], [-0.6, 1, 1], [1, 1, 9.6]]))
    assert inside.tolist() == [True, False, False, False]
    plane = load_plane(tmp_path / "Plane1.mat")
    assert plane.tolist() == [0, 0, 1, -2]

    gt = np.array([[1.0, 1, 3], [8.0, 1, 3], [1.0, 1, 0]])  # last one is below z = 2
    rec = np.array([[1.0, 1, 3.5],    # in mask, 0.5 from GT
                    [8.0, 1, 6.0]])   # outside the mask, 3 from GT: no accuracy
    m = point_cloud_metrics(rec, gt, mask, plane, threshold=1.0)
    assert m.num_in_mask == 1 and m.accuracy == pytest.approx(0.5)
    assert m.num_above_plane == 2
    assert m.completeness == pytest.approx((0.5 + 3.0) / 2)  # GT at z=0 (below) excluded
    assert m.precision == 1.0 and m.recall == 0.5


def test_reduction_spacing_and_determinism():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 3, size=(3000, 3))
    keep = reduce_min_spacing(pts, 0.2, seed=7)
    kept = pts[keep]
    assert pdist(kept).min() > 0.2
    # Maximal: every dropped point has a kept point within 0.2 mm.
    dropped = np.setdiff1d(np.arange(len(pts)), keep)
    assert (cdist(pts[dropped], kept).min(1) <= 0.2).all()
    assert np.array_equal(keep, reduce_min_spacing(pts, 0.2, seed=7))
    assert not np.array_equal(keep, reduce_min_spacing(pts, 0.2, seed=8))
    assert 0 < len(keep) < len(pts)


def test_box_mask_and_ply_round_trip(tmp_path):
    gt = plane_grid(4.0, 0.5)
    rec = np.concatenate([gt + [0, 0, 0.1], [[100.0, 0, 0]]])  # one point outside the box
    write_ply(tmp_path / "gt.ply", gt)
    write_ply(tmp_path / "rec.ply", rec, rgb=np.zeros((len(rec), 3), np.uint8))
    m = evaluate_point_cloud(tmp_path / "rec.ply", tmp_path / "gt.ply",
                             bounds=[[-1, -1, -1], [5, 5, 1]],
                             settings=CloudMetricSettings(threshold=0.5),
                             error_ply_prefix=tmp_path / "err")
    assert m.num_in_mask == len(gt) and m.accuracy == pytest.approx(0.1, abs=1e-6)
    assert BoxMask(np.array([[0, 0, 0], [1, 1, 1]])).contains([[1, 1, 1], [1.01, 0, 0]]).tolist() \
        == [True, False]
    acc = read_ply(tmp_path / "err_accuracy.ply")
    comp = read_ply(tmp_path / "err_completeness.ply")
    assert len(acc["xyz"]) == m.num_reduced and len(comp["xyz"]) == len(gt)
    # The excluded point is grey, the others coloured by distance.
    grey = (acc["rgb"] == 153).all(1)
    assert grey.sum() == 1 and np.allclose(acc["xyz"][grey], [[100, 0, 0]])


def test_depth_metrics_hand_example():
    gt = np.array([[500.0, 500.0], [0.0, 600.0]])       # one invalid GT pixel
    est = np.array([[500.5, 503.0], [700.0, np.nan]])   # one missing estimate
    m = depth_metrics(est, gt)
    assert m["valid_pixels"] == 3 and m["coverage"] == pytest.approx(2 / 3)
    assert m["mae"] == pytest.approx((0.5 + 3.0) / 2)
    assert m["within_1"] == pytest.approx(1 / 3)
    assert m["within_2"] == pytest.approx(1 / 3)
    assert m["within_4"] == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="must be equal"):
        depth_metrics(est, gt[:1])


def test_depth_edge_mask_marks_the_band_around_steps_and_holes():
    from cvptools.pipeline.evaluate import depth_edge_mask

    gt = np.full((20, 30), 500.0)
    gt[:, 15:] = 520.0  # a 20 mm step between columns 14 and 15
    edges = depth_edge_mask(gt, band=3, jump=10.0)
    cols = np.flatnonzero(edges.any(0))
    assert cols.tolist() == list(range(12, 18))  # 3 px either side of the step
    assert edges[:, 12:18].all()
    # A smooth ramp of 1 mm/px spans 6 mm in a 7 px window: no edge; 12 mm with band 6.
    ramp = 500.0 + np.arange(30.0)[None].repeat(20, 0)
    assert not depth_edge_mask(ramp, band=3, jump=10.0).any()
    assert depth_edge_mask(ramp, band=6, jump=10.0)[:, 10].all()
    # An invalid hole marks its valid neighbours; the image border is not a hole.
    flat = np.full((20, 30), 500.0)
    flat[10, 10] = 0.0
    m = depth_edge_mask(flat, band=2, jump=10.0)
    assert m.sum() == 5 * 5 - 1 and not m[10, 10] and m[8, 8] and not m[7, 10]
    with pytest.raises(ValueError, match="band"):
        depth_edge_mask(flat, band=-1)
    with pytest.raises(ValueError, match="jump"):
        depth_edge_mask(flat, jump=0.0)


@pytest.mark.parametrize("kwargs, argument", [
    (dict(threshold=0), "threshold must be > 0"),
    (dict(threshold=float("nan")), "threshold must be > 0"),
    (dict(spacing=-0.2), "spacing must be > 0"),
    (dict(max_dist="20"), "max_dist must be a number"),
    (dict(seed=-1), "seed must be an int >= 0"),
    (dict(seed=1.5), "seed must be an int >= 0"),
])
def test_cloud_metric_settings_name_the_field(kwargs, argument):
    with pytest.raises(ValueError) as info:
        CloudMetricSettings(**kwargs)
    msg = str(info.value)
    assert msg.startswith(argument) and "--" not in msg, msg
    s = CloudMetricSettings(threshold=1, spacing=None, seed=np.int64(3))
    assert (s.threshold, s.spacing, s.seed) == (1.0, None, 3) and type(s.seed) is int


def test_evaluate_point_cloud_refuses_a_threshold_in_the_settings_place(tmp_path):
    with pytest.raises(TypeError, match="settings must be a CloudMetricSettings"):
        evaluate_point_cloud(tmp_path / "a.ply", tmp_path / "b.ply", None, None, None, 0.5)
