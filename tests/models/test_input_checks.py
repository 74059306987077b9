"""CVPMVSNet refuses inputs that would give a confident wrong depth, and warns on a depth range
that misses the scene."""

from __future__ import annotations

import warnings

import pytest
import torch
from cvp_scenes import plane_sample
from torch import nn

from cvptools.models import CVPConfig, CVPMVSNet

TINY = dict(levels=2, coarse_planes=8, feature_channels=(4, 4))
KEYS = ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")


def _args(s):
    return [s[k] for k in KEYS]


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return CVPMVSNet(CVPConfig(**TINY)).eval()


@pytest.fixture(scope="module")
def sample():
    return plane_sample(views=3, height=16, width=20, batch=2)


def _with(sample, key, edit):
    s = {k: v.clone() for k, v in sample.items()}
    edit(s[key])
    return _args(s)


# ------------------------------------------------------------------------------ cameras
CAMERA_CASES = {
    "zero_rotation": ("extrinsics", lambda e: e[1, 2, :3, :3].zero_(),
                      r"extrinsics \(batch 1, view 2\): rotation block .*not orthonormal"),
    "scaled_rotation": ("extrinsics", lambda e: e[0, 1, :3, :3].mul_(2),
                        r"extrinsics \(batch 0, view 1\): rotation block .*= 3 > 0.001"),
    "reflection": ("extrinsics", lambda e: e[0, 0, :3, 0].neg_(),
                   r"extrinsics \(batch 0, view 0\): .*det -1.*reflection"),
    "last_row": ("extrinsics", lambda e: e[1, 1, 3, 2].fill_(0.5),
                 r"extrinsics \(batch 1, view 1\): last row must be \(0, 0, 0, 1\)"),
    "nan_translation": ("extrinsics", lambda e: e[0, 2, 0, 3].fill_(float("nan")),
                        r"extrinsics \(batch 0, view 2\): non-finite"),
    "negative_fx": ("intrinsics", lambda k: k[1, 2, 0, 0].neg_(),
                    r"intrinsics \(batch 1, view 2\): focal length fx = K\[0, 0\] = -20 must"),
    "zero_fy": ("intrinsics", lambda k: k[0, 1, 1, 1].zero_(),
                r"intrinsics \(batch 0, view 1\): focal length fy"),
    "k_last_row": ("intrinsics", lambda k: k[0, 0, 2, 2].fill_(2.0),
                   r"intrinsics \(batch 0, view 0\): last row must be \(0, 0, 1\)"),
    "inf_k": ("intrinsics", lambda k: k[1, 0, 0, 2].fill_(float("inf")),
              r"intrinsics \(batch 1, view 0\): non-finite"),
}


@pytest.mark.parametrize("case", sorted(CAMERA_CASES))
def test_broken_camera_is_refused_naming_batch_and_view(net, sample, case):
    key, edit, pattern = CAMERA_CASES[case]
    with pytest.raises(ValueError, match=pattern):
        net(*_with(sample, key, edit))


def test_float32_and_bf16_rotations_pass(net, sample):
    # The rig's float64 look-at rotations rounded to float32 pass; so do bf16-rounded ones.
    CVPMVSNet.validate_inputs(*_args(sample))
    s = dict(sample)
    s["extrinsics"] = sample["extrinsics"].bfloat16().float()
    s["extrinsics"][..., 3, :] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="orthonormal"):  # float32 tolerance for float32
        CVPMVSNet.validate_inputs(*_args(s))
    from cvptools._validation import check_camera_matrices

    check_camera_matrices(sample["intrinsics"].bfloat16(), sample["extrinsics"].bfloat16())


# ------------------------------------------------------------------------------ images
@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda x: x.mul_(255), r"images must be RGB in \[0, 1\], got values in \[\d.*\]: "
                                r"8-bit values\? divide by 255"),
        (lambda x: x.mul_(2).sub_(1), r"images must be RGB in \[0, 1\], got values in "
                                      r"\[-0\.\d+, 0\.\d+\]: .*\(x \+ 1\) / 2"),
        (lambda x: x.add_(300), r"got values in \[300.*divide by 255"),
        (lambda x: x[1, 2, 0, 3, 4].fill_(float("nan")), r"images must be finite"),
        (lambda x: x[0, 0, 1, 0, 0].fill_(float("inf")), r"images must be finite"),
        (lambda x: x[0, 0, 1, 0, 0].fill_(1.5), r"got values in \[.*, 1\.5\]"),
    ],
)
def test_images_outside_unit_range_are_refused(net, sample, edit, pattern):
    with pytest.raises(ValueError, match=pattern):
        net(*_with(sample, "images", edit))


def test_images_within_tolerance_pass(net, sample):
    s = {k: v.clone() for k, v in sample.items()}
    s["images"][0, 0, 0, 0, 0] = 1.005
    s["images"][0, 0, 0, 0, 1] = -0.005
    CVPMVSNet.validate_inputs(*_args(s))


def test_nan_pixel_is_named_as_an_image_problem(net, sample):
    # Without the image check a NaN pixel surfaced as "depth_hypotheses must be finite".
    with pytest.raises(ValueError, match="images must be finite") as info:
        net(*_with(sample, "images", lambda x: x[0, 0, 0, 5, 5].fill_(float("nan"))))
    assert "depth_hypotheses" not in str(info.value)


# ------------------------------------------------------------------------------ batch
def test_empty_batch_is_a_value_error(net, sample):
    empty = {k: v[:0] for k, v in sample.items()}
    with pytest.raises(ValueError, match=r"B >= 1.*B=0"):
        net(*_args(empty))


# ------------------------------------------------------------------------------ range warning
class FixedLogits(nn.Module):
    """A regulariser stand-in: logits peaking at one hypothesis index for every pixel."""

    def __init__(self, index: int) -> None:
        super().__init__()
        self.index = index

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        B, _, M, H, W = cost.shape
        logits = torch.zeros(B, M, H, W, dtype=cost.dtype)
        logits[:, self.index] = 10.0
        return logits


def _forward_warnings(net, args):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with torch.no_grad():
            net(*args)
    return [w for w in caught if issubclass(w.category, RuntimeWarning)]


@pytest.mark.parametrize("index, word", [(0, "nearer than depth_min"),
                                         (-1, "farther than depth_max")])
def test_mass_on_an_end_plane_warns_once_naming_the_range(sample, index, word):
    net = CVPMVSNet(CVPConfig(**TINY, engine="plain"), regularizer=FixedLogits(index)).eval()
    caught = _forward_warnings(net, _args(sample))
    assert len(caught) == 1
    msg = str(caught[0].message)
    assert "depth_min = 7" in msg and "depth_max = 13" in msg and word in msg
    assert "2 of 2 affected" in msg


def test_mass_inside_the_range_does_not_warn(sample):
    net = CVPMVSNet(CVPConfig(**TINY, engine="plain"), regularizer=FixedLogits(3)).eval()
    assert _forward_warnings(net, _args(sample)) == []
    net.train()  # training brings its own ranges: no check
    edge = CVPMVSNet(CVPConfig(**TINY, engine="plain"), regularizer=FixedLogits(0)).train()
    assert _forward_warnings(edge, _args(sample)) == []


def test_trained_network_in_a_bracketing_range_does_not_warn():
    net = CVPMVSNet.pretrained(levels=2, coarse_planes=16)
    s = plane_sample(views=3, height=32, width=40)  # plane depths 8.3 .. 12.5 in 7 .. 13
    assert _forward_warnings(net, _args(s)) == []


# ------------------------------------------------------------------------------ end to end
def test_infer_cli_refuses_a_scene_with_a_broken_camera(tmp_path, capsys):
    """The issue's reproduction: a zeroed rotation in one source cam.txt."""
    from cvptools.cli import main
    from cvptools.data.synthetic import make_scene, write_scene

    root = tmp_path / "scene"
    write_scene(root, make_scene(20001, 64, 48, 3, supersample=1, point_spacing=None))
    cam = root / "cams" / "00000002_cam.txt"
    lines = cam.read_text().splitlines()
    for r in range(1, 4):  # rows 1..3 of the extrinsic block: zero the rotation
        fields = lines[r].split()
        lines[r] = " ".join(["0.0"] * 3 + fields[3:])
    cam.write_text("\n".join(lines) + "\n")
    code = main(["infer", str(root), "--out", str(tmp_path / "o"), "--views", "3",
                 "--levels", "2", "--planes", "8", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert "00000002_cam.txt:2: extrinsic matrix: rotation block" in err
