"""Property-based fuzzing of the checkpoint readers.

``cvptools.models.checkpoint.read_checkpoint``, ``CVPMVSNet.load`` and
``cvptools.training.checkpoint.load_checkpoint`` on damaged files (bytes flipped, cut,
inserted) and on well-formed files holding the wrong things: they return or raise
``ValueError`` / ``OSError`` naming the file, within a deadline and without allocating much
more than the file holds.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from fuzzing import apply_edits  # noqa: E402
from fuzzing import check_read as _check_read  # noqa: E402
from fuzzing import edits as byte_edits  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cvptools.models.checkpoint import read_checkpoint  # noqa: E402
from cvptools.models.config import CVPConfig  # noqa: E402
from cvptools.models.cvp import CVPMVSNet  # noqa: E402
from cvptools.training.checkpoint import load_checkpoint  # noqa: E402

FUZZ = settings(max_examples=60, deadline=5000, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
READERS = {"read_checkpoint": read_checkpoint, "CVPMVSNet.load": CVPMVSNet.load,
           "load_checkpoint": load_checkpoint}


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_ckpt")


_VALID: dict[str, bytes] = {}


def valid(work: Path) -> bytes:
    """A weights file written by :meth:`CVPMVSNet.save` (made once; not a test argument, so
    hypothesis does not print its 2 MB)."""
    if "weights" not in _VALID:
        net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8, residual_hypotheses=4))
        net.save(work / "valid.pt")
        _VALID["weights"] = (work / "valid.pt").read_bytes()
    return _VALID["weights"]


def check_read(reader, path: Path, size: int) -> None:
    _check_read(reader, path, size, per_byte=50)


@FUZZ
@given(reader=st.sampled_from(sorted(READERS)), edits=byte_edits(3))
def test_damaged_files(work, reader, edits):
    data = apply_edits(valid(work), edits)
    path = work / "damaged.pt"
    path.write_bytes(data)
    check_read(READERS[reader], path, len(data))


LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-3, 10**20), st.floats(),
                   st.text(max_size=8), st.just(torch.zeros(2)), st.just(torch.zeros(0)))
PAYLOAD_KEYS = ["format", "version", "config", "state_dict", "train_config", "optimizer",
                "scheduler", "rng", "epoch", "step", "global_step"]


@st.composite
def payloads(draw):
    """Well-formed torch files holding dicts with checkpoint keys and wrong values."""
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.one_of(LEAVES, st.lists(LEAVES, max_size=3)))
    out = {}
    for key in draw(st.lists(st.sampled_from(PAYLOAD_KEYS), max_size=len(PAYLOAD_KEYS))):
        out[key] = draw(st.one_of(LEAVES, st.dictionaries(st.text(max_size=6), LEAVES,
                                                          max_size=3)))
    if kind >= 2:
        out["format"] = "cvptools-train"
        out["config"] = draw(st.one_of(LEAVES, st.dictionaries(
            st.sampled_from(["levels", "coarse_planes", "residual_hypotheses", "precision",
                             "engine", "bogus"]), LEAVES, max_size=3)))
        out["state_dict"] = draw(st.one_of(LEAVES, st.dictionaries(
            st.sampled_from(["feature.conv0.weight", "x"]), LEAVES, min_size=1, max_size=2)))
    return out


@pytest.mark.parametrize("reader", [
    "read_checkpoint", "load_checkpoint",
    "CVPMVSNet.load",
])
@FUZZ
@given(payload=payloads())
def test_wrong_contents(work, reader, payload):
    path = work / "wrong.pt"
    torch.save(payload, path)
    check_read(READERS[reader], path, path.stat().st_size)


@pytest.mark.parametrize("reader", sorted(READERS))
def test_folder_and_missing_file(work, reader):
    with pytest.raises(OSError):
        READERS[reader](work / "missing.pt")
    with pytest.raises((OSError, ValueError)) as info:
        READERS[reader](work)
    assert str(work) in str(info.value)
