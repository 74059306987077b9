"""Depth, confidence and error maps: masked data, colour limits and unit labels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cvptools.viz import plot_confidence, plot_depth, plot_depth_summary, plot_error


def _depth():
    v, u = np.mgrid[0:12, 0:16]
    d = 500.0 + 10.0 * u + v
    d[0, 0] = 0.0
    d[1, 1] = np.nan
    return d


def test_plot_depth_masks_invalid_and_labels_units():
    d = _depth()
    ax = plot_depth(torch.from_numpy(d)[None], unit="mm")
    im = ax.images[0]
    data = im.get_array()
    mask = np.ma.getmaskarray(data)
    assert mask[0, 0] and mask[1, 1] and mask.sum() == 2
    np.testing.assert_array_equal(np.ma.getdata(data)[~mask], d[~mask])
    assert im.get_clim() == (d[~mask].min(), d[~mask].max())
    assert im.colorbar.ax.get_ylabel() == "depth [mm]"


def test_plot_depth_mask_and_limits():
    d = _depth()
    m = np.ones_like(d, dtype=bool)
    m[5:, :] = False
    ax = plot_depth(d, mask=m, unit="m", vmin=400.0, vmax=700.0, title="x")
    im = ax.images[0]
    assert np.ma.getmaskarray(im.get_array())[5:].all()
    assert im.get_clim() == (400.0, 700.0)
    assert im.colorbar.ax.get_ylabel() == "depth [m]"
    assert ax.get_title() == "x"


def test_plot_confidence_range_is_zero_to_one():
    c = np.linspace(0.2, 0.6, 12 * 16).reshape(12, 16)
    ax = plot_confidence(c)
    im = ax.images[0]
    assert im.get_clim() == (0.0, 1.0)
    np.testing.assert_array_equal(np.ma.getdata(im.get_array()), c)
    assert "confidence" in im.colorbar.ax.get_ylabel()


@pytest.mark.parametrize("signed", [False, True])
def test_plot_error_values_and_title(signed):
    gt = _depth()
    est = np.nan_to_num(gt) + np.linspace(-3, 3, gt.size).reshape(gt.shape)
    ax = plot_error(est, gt, unit="mm", signed=signed)
    im = ax.images[0]
    data = im.get_array()
    ok = np.isfinite(gt) & (gt > 0)
    assert (np.ma.getmaskarray(data) == ~ok).all()
    want = (est - gt) if signed else np.abs(est - gt)
    np.testing.assert_allclose(np.ma.getdata(data)[ok], want[ok])
    top = np.percentile(np.abs(est - gt)[ok], 95)
    assert im.get_clim() == pytest.approx((-top, top) if signed else (0.0, top))
    label = im.colorbar.ax.get_ylabel()
    assert label.endswith("[mm]") and ("est - gt" in label) == signed
    assert f"{np.abs(est - gt)[ok].mean():.3g} mm" in ax.get_title()


def test_plot_error_shape_mismatch():
    with pytest.raises(ValueError, match="gt_depth"):
        plot_error(np.ones((4, 4)), np.ones((4, 5)))


def test_summary_shares_the_depth_range(tmp_path):
    gt = _depth()
    est = np.nan_to_num(gt) * 1.01
    fig = plot_depth_summary(est, gt, confidence=np.full(gt.shape, 0.5),
                             image=np.zeros((3, 12, 16)))
    assert len([a for a in fig.axes if a.images]) == 5
    depth_ims = [a.images[0] for a in fig.axes if a.get_title() in
                 ("estimated depth", "ground-truth depth")]
    assert len(depth_ims) == 2 and depth_ims[0].get_clim() == depth_ims[1].get_clim()
    fig.savefig(tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 1000


def test_agg_without_display_and_no_pyplot_figures():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")}
    code = ("import cvptools.viz as v, matplotlib, numpy as np, sys;"
            "ax = v.plot_depth(np.ones((4, 5)));"
            "print(matplotlib.get_backend().lower(), 'matplotlib.pyplot' in sys.modules,"
            " type(ax.figure._repr_png_()).__name__)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    assert out == ["agg", "False", "bytes"]
