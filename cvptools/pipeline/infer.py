"""Depth inference over whole scenes: per reference view, depth and confidence PFMs.

Output layout of one scene ``OUT/{scene}/`` (an MVSNet-layout scene itself, so fusion and
evaluation read it like any other scene)::

    depth_est/{id:08d}.pfm         depth (camera-frame z, scene unit) at inference resolution
    confidence/{id:08d}.pfm        probability mass of the 4 hypotheses around the estimate
    previews/{id:08d}_depth.png    colour-mapped depth (viridis, 1st..99th percentile)
    previews/{id:08d}_confidence.png   colour-mapped confidence (magma, 0..1)
    images/{id:08d}.png            the reference image at inference resolution
    cams/{id:08d}_cam.txt          its camera, intrinsics rescaled and cropped like the image
    pair.txt                       the scene's pair.txt
    infer.json                     settings (size, crop, levels, model), timing and the
                                   range check's per-view verdicts

Every file is written atomically. A view is *finished* when both PFMs read back whole: a
``Pf`` header of the inference size and exactly its payload (:func:`view_finished` checks the
header and the file size, without decoding the pixels). The depth PFM is written first and
the confidence PFM last, after the previews, image and camera, so an interrupted run is
resumed by running it again: finished views are skipped unless ``overwrite`` (their image and
camera are rewritten when they do not read back whole), every other view is computed again.
A run first removes the temporary files a killed run left in the folders it writes
(:func:`cvptools._atomic.remove_stale_temps`).

Timing (``infer.json`` ``"timing"``: ``seconds`` of network passes, the ``views`` they
computed, ``seconds_per_view = seconds / views``, ``world_size``, ``device``; the figures are
rank 0's, whose views are computed one after the other) describes the runs that computed the
views, so a resumed run does not lose it:

* nothing computed (every view already finished): the previous ``infer.json``'s timing is kept
  unchanged; without one (e.g. written by an older version) there is no ``"timing"`` block;
* some views computed, and the previous timing was measured on the same ``device`` with the
  same ``world_size``: the two are merged (seconds and views added);
* otherwise (no previous timing, another device or world size, or ``overwrite``): this run's
  timing alone.

A previous timing is only ever reused when the previous settings equal this run's (which a run
without ``overwrite`` requires anyway). :attr:`InferenceResult.timing` and
:attr:`InferenceResult.timing_source` report what was written.

Input size: with ``size`` the images are resized (bilinear, antialiased; intrinsics with the
half-pixel rule of :func:`~cvptools.geometry.camera.scale_intrinsics`). The network needs
``H`` and ``W`` divisible by ``2^levels``; other sizes are cropped to the largest such size,
centred by default (``crop="center"``: ``top = (H - H') // 2``, ``left = (W - W') // 2``) or
at the top-left corner (``crop="top-left"``), with the principal point shifted accordingly
(:meth:`~cvptools.geometry.camera.Camera.crop`).

Settings: :class:`InferSettings` holds everything :func:`infer_scene` is told besides the
scene, the output root and the network (views, size, crop, device, resumption, progress), so
one value serves every scene of a dataset (:func:`infer_scenes`).

Range check (``InferSettings.range_check``, on by default): after each view's network pass
the depth is tested for sitting at a photometric minimum of its source views
(:func:`cvptools.pipeline.plausibility.range_plausibility`: a few warps at fixed depths, no
network pass), which a depth range that misses the scene fails while the network still
reports a high confidence. The verdicts go to ``infer.json`` ``"range_check"`` (``"views"``:
``{id: {ratio, textured_share, voting_pixels, verdict}}``, merged with the previous run's for
views not computed again; ``"scene"``: :func:`~cvptools.pipeline.plausibility.scene_verdict`
of them all), and when more than half of the views this run checked are implausible, one
``RuntimeWarning`` names the scene folder, its ``cam.txt`` depth range and what to check. It
changes no output file besides ``infer.json``.

Multi-process inference: under ``torchrun`` (environment variables ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``) rank ``r`` handles the views ``r::world_size`` of each scene; no process group
is needed. Only rank 0 prints, shows progress and writes ``pair.txt`` and ``infer.json``; its
range check covers its own views.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cvptools._atomic import atomic_write_text, remove_stale_temps
from cvptools._int_checks import check_int
from cvptools.data.io import (
    read_cam_txt,
    read_pfm_header,
    write_cam_txt,
    write_image,
    write_pair_txt,
    write_pfm,
)
from cvptools.data.scene import MVSScene
from cvptools.geometry.camera import Camera, crop_intrinsics, scale_intrinsics
from cvptools.geometry.sampling import plan_pyramid
from cvptools.models import PRECISIONS, CVPConfig, CVPMVSNet
from cvptools.models.released import load_any_checkpoint
from cvptools.pipeline.plausibility import (
    RATIO_THRESHOLD,
    VERDICTS,
    RangePlausibility,
    range_plausibility,
    scene_verdict,
)
from cvptools.runtime import ThreadGovernor

__all__ = [
    "MIN_SIZE",
    "CROP_MODES",
    "TIMING_SOURCES",
    "InferSettings",
    "InputPlan",
    "InferenceResult",
    "bundled_weights_path",
    "describe_execution",
    "discover_scenes",
    "distributed_env",
    "infer_scene",
    "infer_scenes",
    "load_model",
    "open_scenes",
    "plan_input",
    "read_infer_settings",
    "resolve_device",
    "scene_image_size",
    "view_paths",
    "view_finished",
    "output_folders",
]

#: Smallest inference image side (px): below it a depth map holds too few pixels for the
#: feature network's 3x3 windows and the fusion's neighbourhoods to mean anything.
MIN_SIZE = 16

#: Accepted values of the ``crop`` argument.
CROP_MODES = ("center", "top-left")

#: Name of the settings/timings file written into each scene's output folder.
INFER_JSON = "infer.json"

#: Values of :attr:`InferenceResult.timing_source` (see the module docstring).
TIMING_SOURCES = {
    "this run": "only views computed by this run",
    "this run and earlier runs (infer.json)": "this run merged with the previous infer.json",
    "earlier run (infer.json)": "nothing computed: the previous infer.json's timing, kept",
    "unknown": "nothing computed and the previous infer.json recorded no timing",
}


# ------------------------------------------------------------------------------ environment
def distributed_env() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from torchrun's environment (``0, 1, 0`` without).

    Raises:
        ValueError: when the variables are malformed or ``rank`` is not in ``[0, world)``.
    """
    try:
        rank = int(os.environ.get("RANK", "0"))
        world = int(os.environ.get("WORLD_SIZE", "1"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError:
        raise ValueError("RANK / WORLD_SIZE / LOCAL_RANK must be integers") from None
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"need 0 <= RANK < WORLD_SIZE, got RANK={rank} WORLD_SIZE={world}")
    return rank, world, local


def describe_execution(model: CVPMVSNet, device: torch.device | str) -> str:
    """One line saying how ``model`` runs on ``device``: the device (for a CPU its model,
    torch's CPU capability and whether bfloat16 is native), the threads, the precision and
    the engine ``model.config`` resolve to there (for the fast engine, with its
    single-threaded workers, :attr:`~cvptools.engine.FastEngine.workers`), e.g. ``"cpu (AMD
    EPYC 7B13, torch CPU capability AVX2, bf16 emulated), 2 threads, fp32, fast engine with
    2 workers, norm_stats=level"``."""
    from cvptools.engine import FastEngine, resolve_engine
    from cvptools.engine.precision import describe_cpu, resolve_precision
    from cvptools.engine.workers import resolve_workers, worker_support

    device = torch.device(device)
    where = f"cpu ({describe_cpu()}), {torch.get_num_threads()} threads" \
        if device.type == "cpu" else str(device)
    if device.type == "cuda" and torch.cuda.is_available():
        where += f" ({torch.cuda.get_device_name(device)})"
    precision = resolve_precision(model.config.precision, device, warn=False)  # the forward warns
    engine = resolve_engine(model.config.engine, device)
    how = f"{engine.name} engine"
    if isinstance(engine, FastEngine):
        n = resolve_workers(engine.workers)
        supported, why = worker_support()
        how += f" with {n} workers" if n else \
            " without workers" + ("" if supported else f" ({why})")
    return f"{where}, {precision}, {how}, norm_stats={model.config.norm_stats}"


def resolve_device(name: str | torch.device | None = "auto", local_rank: int = 0) -> torch.device:
    """The torch device for ``name``: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``.

    ``"cuda"`` without an index picks ``cuda:{local_rank % device_count}`` (one GPU per
    torchrun process).

    Raises:
        ValueError: for an unknown name or CUDA requested but not available (naming
            ``device``).
    """
    if isinstance(name, torch.device):
        return name
    name = "auto" if name is None else str(name).strip().lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r}: CUDA is not available on this machine "
                             "(use device='cpu')")
        if name == "cuda":
            return torch.device("cuda", local_rank % torch.cuda.device_count())
        try:
            return torch.device(name)
        except RuntimeError:
            raise ValueError(f"device={name!r} is not a valid device") from None
    raise ValueError(f"device must be auto, cpu or cuda[:N], got {name!r}")


# ------------------------------------------------------------------------------ model
def bundled_weights_path() -> Path:
    """Path of the bundled weights ``cvptools/weights/cvp_synthetic.pt`` (may not exist)."""
    return Path(__file__).resolve().parent.parent / "weights" / "cvp_synthetic.pt"


def load_model(
    weights: str | os.PathLike | None = None,
    *,
    legacy: bool = False,
    levels: int | str = "auto",
    planes: int | None = None,
    precision: str = "auto",
    device: torch.device | str = "cpu",
    upsampling: str | None = None,
) -> CVPMVSNet:
    """The network for inference, in eval mode on ``device``.

    Args:
        weights: a checkpoint file; None = the bundled weights (:meth:`CVPMVSNet.pretrained`).
            Read with :func:`cvptools.models.released.load_any_checkpoint`, so both cvptools
            checkpoints and the released CVP-MVSNet format work (a released checkpoint runs
            with the released numerics).
        legacy: force the released implementation's numerics (docs/design.md section 4).
        levels: pyramid levels including the input, or ``"auto"`` (coarsest near 80x64).
        planes: coarse fronto-parallel planes ``M`` (even). None: 96 (the paper's evaluation
            setting), except in legacy numerics, where the checkpoint's own count is kept (48
            for released checkpoints).
        precision: ``"auto"`` (bf16 where the device computes it natively, else fp32),
            ``"fp32"`` or ``"bf16"`` (:attr:`CVPConfig.precision`).
        device: where the network runs.
        upsampling: :attr:`CVPConfig.upsampling` (``"bicubic"``, the paper's, or
            ``"select"``); None keeps the checkpoint's (``"select"`` for the bundled weights).

    Raises:
        FileNotFoundError: the checkpoint (or the bundled weights) is missing.
        ValueError: an unreadable or incompatible checkpoint, or a bad argument (named in
            the message).
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if levels != "auto":
        try:
            levels = int(levels)
        except (TypeError, ValueError):
            raise ValueError(f"levels must be 'auto' or an integer, got {levels!r}") from None
    overrides: dict = {"levels": levels, "precision": precision}
    if planes is not None:
        overrides["coarse_planes"] = int(planes)
    if upsampling is not None:
        overrides["upsampling"] = upsampling
    CVPConfig(**overrides)  # validate the overrides before touching any file
    if weights is None:
        if legacy:
            raise ValueError("legacy=True needs weights= (a released-format checkpoint)")
        path = bundled_weights_path()
        if not path.is_file():
            raise FileNotFoundError(
                f"bundled weights {path} are not installed yet; pass weights= (a checkpoint "
                "file)"
            )
        net = CVPMVSNet.pretrained()
    else:
        path = Path(weights)
        if not path.exists():
            raise FileNotFoundError(f"checkpoint not found: {path}")
        net = load_any_checkpoint(path, True if legacy else None)
    if planes is None and getattr(net.config, "legacy", None) is None:
        overrides["coarse_planes"] = 96
    changed = {k: v for k, v in overrides.items() if getattr(net.config, k) != v}
    if changed:
        net = net.with_config(**changed)
    return net.to(device).eval()


# ------------------------------------------------------------------------------ scenes
def discover_scenes(path: str | os.PathLike) -> list[Path]:
    """Scene folders (holding ``pair.txt``) under ``path``.

    Accepted: one MVSNet-layout scene (``images/``, ``cams/``, ``pair.txt``; also imported
    COLMAP scenes), a folder of scenes (DTU test layout ``scan{n}/``, Tanks and Temples
    ``{scene}/``), or a folder of such folders (Tanks and Temples ``intermediate/``,
    ``advanced/``). Scenes are sorted by path.

    Raises:
        FileNotFoundError: ``path`` is missing or holds no scene.
        ValueError: ``path`` is a file, or two scenes share a name.
    """
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such folder")
    if not root.is_dir():
        raise ValueError(f"{root}: is a file, expected a scene folder or a folder of scenes")
    if (root / "pair.txt").is_file():
        return [root]
    if (root / "images").is_dir() or (root / "cams").is_dir():
        raise FileNotFoundError(f"{root / 'pair.txt'}: pair.txt missing (MVSNet layout needs "
                                "images/, cams/ and pair.txt)")
    found = sorted(p for p in root.iterdir() if p.is_dir() and (p / "pair.txt").is_file())
    if not found:
        found = sorted(
            q for p in root.iterdir() if p.is_dir() for q in p.iterdir()
            if q.is_dir() and (q / "pair.txt").is_file()
        )
    if not found:
        raise FileNotFoundError(
            f"{root}: neither a scene (images/, cams/, pair.txt) nor a folder of scenes"
        )
    names = [p.name for p in found]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{root}: several scenes are named {dup[0]!r}; outputs would collide")
    return found


def scene_image_size(scene: MVSScene) -> tuple[int, int]:
    """``(H, W)`` shared by all views of ``scene`` (read from the image headers).

    Raises:
        ValueError: naming two views of different sizes.
    """
    try:
        return scene.image_size()
    except ValueError as exc:
        raise ValueError(f"{exc}; all views of a scene must share one image size") from None


@dataclass(frozen=True)
class InputPlan:
    """How a scene's images become network inputs.

    Attributes:
        source_size: ``(H, W)`` of the scene's images (px).
        resized: ``(H, W)`` after resizing (equal to ``source_size`` without ``size``).
        crop: ``(top, left, height, width)`` in resized pixels.
        levels: pyramid levels including the input.
    """

    source_size: tuple[int, int]
    resized: tuple[int, int]
    crop: tuple[int, int, int, int]
    levels: int

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` of the network input (the crop's size)."""
        return self.crop[2], self.crop[3]

    def to_dict(self) -> dict:
        """JSON form."""
        return {"source_size": list(self.source_size), "resized": list(self.resized),
                "crop": list(self.crop), "levels": self.levels}

    @classmethod
    def from_dict(cls, d: dict) -> InputPlan:
        """Inverse of :meth:`to_dict`."""
        return cls(tuple(d["source_size"]), tuple(d["resized"]), tuple(d["crop"]),
                   int(d["levels"]))

    def transform_intrinsics(self, intrinsics: torch.Tensor) -> torch.Tensor:
        """``(..., 3, 3)`` intrinsics of the source image -> those of the network input."""
        (h, w), (th, tw) = self.source_size, self.resized
        K = intrinsics
        if (th, tw) != (h, w):
            K = scale_intrinsics(K, (tw / w, th / h))
        return crop_intrinsics(K, self.crop[0], self.crop[1])


def plan_input(
    height: int,
    width: int,
    size: tuple[int, int] | None = None,
    levels: int | str = "auto",
    crop: str = "center",
) -> InputPlan:
    """Resize and crop so the input fits a ``levels``-level pyramid.

    Args:
        height: source image height ``H`` (px).
        width: source image width ``W`` (px).
        size: optional target ``(height, width)`` of the resize (px).
        levels: pyramid levels including the input, or ``"auto"``
            (:func:`~cvptools.geometry.plan_pyramid`, re-checked on the cropped size).
        crop: ``"center"`` or ``"top-left"`` placement of the crop to a multiple of
            ``2^levels``.

    Raises:
        ValueError: a bad ``crop`` or ``levels``, or an image too small for the pyramid.
    """
    if crop not in CROP_MODES:
        raise ValueError(f"crop must be one of {CROP_MODES}, got {crop!r}")
    th, tw = (int(height), int(width)) if size is None else (int(size[0]), int(size[1]))
    if th < MIN_SIZE or tw < MIN_SIZE:
        raise ValueError(f"size must be at least {MIN_SIZE} px a side (height, width), "
                         f"got {(th, tw)}")

    def resolve(h: int, w: int) -> int:
        return plan_pyramid(h, w) if levels == "auto" else int(levels)

    n = resolve(th, tw)
    if n < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    for _ in range(4):  # auto levels of the cropped size may differ: iterate to a fixed point
        f = 2**n
        ch, cw = th - th % f, tw - tw % f
        if ch < f or cw < f:
            raise ValueError(
                f"image size {tw}x{th} is too small for {n} pyramid levels (needs at least "
                f"{f}x{f}); use fewer pyramid levels or a larger input size"
            )
        m = resolve(ch, cw)
        if m == n:
            break
        n = m
    f = 2**n
    ch, cw = th - th % f, tw - tw % f
    top, left = ((th - ch) // 2, (tw - cw) // 2) if crop == "center" else (0, 0)
    return InputPlan((int(height), int(width)), (th, tw), (top, left, ch, cw), n)


def view_paths(out_dir: str | os.PathLike, view_id: int) -> dict[str, Path]:
    """The files :func:`infer_scene` writes for one view (keys ``depth``, ``confidence``,
    ``depth_preview``, ``confidence_preview``, ``image``, ``cam``)."""
    d = Path(out_dir)
    name = f"{int(view_id):08d}"
    return {
        "depth": d / "depth_est" / f"{name}.pfm",
        "confidence": d / "confidence" / f"{name}.pfm",
        "depth_preview": d / "previews" / f"{name}_depth.png",
        "confidence_preview": d / "previews" / f"{name}_confidence.png",
        "image": d / "images" / f"{name}.png",
        "cam": d / "cams" / f"{name}_cam.txt",
    }


def output_folders(out_dir: str | os.PathLike) -> list[Path]:
    """The folders :func:`infer_scene` writes into for one scene output ``out_dir``."""
    d = Path(out_dir)
    return [d] + [d / n for n in ("depth_est", "confidence", "previews", "images", "cams")]


def _pfm_whole(path: Path, size: tuple[int, int]) -> bool:
    """Whether ``path`` is a grey PFM of ``size`` ``(H, W)`` holding exactly its payload.

    Only the header is read (:func:`~cvptools.data.io.read_pfm_header`); the payload is
    checked by the file size.
    """
    try:
        head = read_pfm_header(path)
        total = path.stat().st_size
    except (OSError, ValueError):
        return False
    if head.channels != 1 or (head.height, head.width) != tuple(size):
        return False
    return total - head.offset in (head.height * head.width * 4, head.height * head.width * 4 + 1)


def _png_whole(path: Path) -> bool:
    """Whether ``path`` starts with the PNG signature and ends with the ``IEND`` chunk."""
    try:
        with open(path, "rb") as f:
            if f.read(8) != b"\x89PNG\r\n\x1a\n":
                return False
            f.seek(-12, os.SEEK_END)
            return f.read(12) == b"\0\0\0\0IEND\xaeB`\x82"
    except OSError:
        return False


def _inputs_whole(paths: dict[str, Path]) -> bool:
    if not _png_whole(paths["image"]):
        return False
    try:
        read_cam_txt(paths["cam"])
    except (OSError, ValueError):
        return False
    return True


def view_finished(out_dir: str | os.PathLike, view_id: int, size: tuple[int, int]) -> bool:
    """Whether a view of an :func:`infer_scene` output is finished: its depth and confidence
    PFMs read back whole at ``size`` ``(H, W)`` (header and file size checked, pixels not
    decoded).

    Args:
        out_dir: one scene's output folder.
        view_id: the view.
        size: the inference size ``(H, W)`` (:attr:`InputPlan.size`).
    """
    paths = view_paths(out_dir, view_id)
    return _pfm_whole(paths["depth"], size) and _pfm_whole(paths["confidence"], size)


def _colourise(values: np.ndarray, lo: float, hi: float, cmap: str) -> np.ndarray:
    """``(H, W)`` -> ``(H, W, 3)`` float RGB; non-finite values are grey."""
    import matplotlib

    ok = np.isfinite(values)
    t = np.clip((np.where(ok, values, lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgb = matplotlib.colormaps[cmap](t)[..., :3]
    rgb[~ok] = 0.5
    return rgb


def _depth_limits(depth: np.ndarray, fallback: tuple[float, float]) -> tuple[float, float]:
    ok = np.isfinite(depth) & (depth > 0)
    if not ok.any():
        return fallback
    lo, hi = np.percentile(depth[ok], [1.0, 99.0])
    return (float(lo), float(hi)) if hi > lo else fallback


@dataclass(frozen=True)
class InferSettings:
    """How :func:`infer_scene` runs, besides the scene, the output root and the network.

    The network's own settings (pyramid levels, coarse planes, precision, upsampling) are
    those of its :class:`~cvptools.models.CVPConfig` (see :func:`load_model`).

    Attributes:
        num_views: views per reference view, reference included (an int >= 2; source views
            repeat when ``pair.txt`` lists fewer).
        size: resize target ``(height, width)`` in px before the crop, or None to keep the
            images' size.
        crop: where the crop to a multiple of ``2^levels`` sits, one of :data:`CROP_MODES`
            (see :func:`plan_input`).
        device: where the inputs go (a :class:`torch.device` or a name such as ``"cpu"``,
            ``"cuda:0"``); None = the network's device.
        overwrite: recompute finished views and accept results of other settings in the
            output folder (the previous timing is then discarded); False resumes.
        progress: a tqdm bar over the views (rank 0 only).
        weights_name: what the weights are called in ``infer.json`` (part of the settings
            compared on resume); None = ``"bundled"``.
        range_check: test every computed view's depth for a depth range that misses the
            scene and warn once per scene (module docstring); it changes no depth map.

    Raises:
        ValueError: naming the field, for a value out of range or of the wrong type.
    """

    num_views: int = 5
    size: tuple[int, int] | None = None
    crop: str = "center"
    device: torch.device | str | None = None
    overwrite: bool = False
    progress: bool = True
    weights_name: str | None = None
    range_check: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.num_views, bool) or not isinstance(self.num_views, (int, np.integer)):
            raise ValueError(f"num_views must be an int >= 2, got {self.num_views!r}")
        if self.num_views < 2:
            raise ValueError(f"num_views must be >= 2 (the reference and a source view), "
                             f"got {self.num_views}")
        object.__setattr__(self, "num_views", int(self.num_views))
        if self.size is not None:
            try:
                h, w = (int(x) for x in self.size)
            except (TypeError, ValueError):
                raise ValueError(f"size must be None or (height, width) in px, "
                                 f"got {self.size!r}") from None
            if h < MIN_SIZE or w < MIN_SIZE:
                raise ValueError(f"size must be at least {MIN_SIZE} px a side (height, width), "
                                 f"got {(h, w)}")
            object.__setattr__(self, "size", (h, w))
        if self.crop not in CROP_MODES:
            raise ValueError(f"crop must be one of {CROP_MODES}, got {self.crop!r}")
        if self.device is not None and not isinstance(self.device, torch.device):
            try:
                torch.device(self.device)
            except (RuntimeError, TypeError):
                raise ValueError(f"device must be None, a torch.device or a device name such "
                                 f"as 'cpu' or 'cuda:0', got {self.device!r}") from None
        for name in ("overwrite", "progress", "range_check"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.weights_name is not None:
            if not isinstance(self.weights_name, (str, os.PathLike)):
                raise ValueError(f"weights_name must be None or a str, "
                                 f"got {self.weights_name!r}")
            object.__setattr__(self, "weights_name", str(self.weights_name))


@dataclass
class InferenceResult:
    """What :func:`infer_scene` did.

    Attributes:
        scene: the scene's name.
        out_dir: ``OUT/{scene}``.
        plan: the :class:`InputPlan`.
        computed: view ids run through the network by this process.
        skipped: view ids already finished (resumed run).
        seconds: wall time of the network passes of this run (s).
        timing: the ``"timing"`` block of ``infer.json`` after this run (keys ``seconds``,
            ``views``, ``seconds_per_view``, ``world_size``, ``device``): this run's, merged
            with or kept from the previous run's (module docstring); None when unknown.
        timing_source: where ``timing`` comes from, a key of :data:`TIMING_SOURCES`.
        range_checks: the range check of each view this process computed
            (:class:`~cvptools.pipeline.plausibility.RangePlausibility`; empty with
            ``settings.range_check`` False).
        range_check_seconds: wall time of those checks (s; not part of ``seconds``).
    """

    scene: str
    out_dir: Path
    plan: InputPlan
    computed: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    seconds: float = 0.0
    timing: dict | None = None
    timing_source: str = "unknown"
    range_checks: dict[int, RangePlausibility] = field(default_factory=dict)
    range_check_seconds: float = 0.0

    @property
    def seconds_per_view(self) -> float:
        """Mean wall time per view computed by this run (s), NaN when none was computed
        (:attr:`timing` then still holds the previous run's figure, when known)."""
        return self.seconds / len(self.computed) if self.computed else float("nan")


def _previous_timing(meta: dict | None) -> dict | None:
    """The ``"timing"`` block of a previous ``infer.json`` when it is well formed, else None."""
    t = meta.get("timing") if isinstance(meta, dict) else None
    if not isinstance(t, dict):
        return None
    try:
        seconds, views = float(t["seconds"]), int(t["views"])
    except (KeyError, TypeError, ValueError):
        return None
    if not (np.isfinite(seconds) and seconds >= 0 and views > 0):
        return None
    return {**t, "seconds": seconds, "views": views, "seconds_per_view": seconds / views}


def _merge_timing(previous: dict | None, seconds: float, views: int, world_size: int,
                  device: str) -> tuple[dict | None, str]:
    """``(timing, timing_source)`` after a run that computed ``views`` views in ``seconds``
    (the rule of the module docstring)."""
    if views == 0:
        return (previous, "earlier run (infer.json)") if previous else (None, "unknown")
    if (previous and previous.get("device") == device
            and previous.get("world_size") == world_size):
        seconds, views = previous["seconds"] + seconds, previous["views"] + views
        source = "this run and earlier runs (infer.json)"
    else:
        source = "this run"
    return {"seconds": seconds, "views": views, "seconds_per_view": seconds / views,
            "world_size": world_size, "device": device}, source


def _settings(plan: InputPlan, model: CVPMVSNet, num_views: int, weights: str | None) -> dict:
    return {
        "plan": plan.to_dict(),
        "num_views": int(num_views),
        "model": model.config.to_dict(),
        "weights": str(Path(weights).resolve()) if weights else "bundled",
    }


def _previous_range_check(meta: dict | None) -> dict[str, dict]:
    """The per-view verdicts of a previous ``infer.json`` (``{view id: row}``), {} without."""
    block = meta.get("range_check") if isinstance(meta, dict) else None
    views = block.get("views") if isinstance(block, dict) else None
    if not isinstance(views, dict):
        return {}
    rows = {}
    for k, v in views.items():
        if str(k).lstrip("-").isdigit() and isinstance(v, dict) and v.get("verdict") in VERDICTS:
            rows[str(int(k))] = v
    return rows


def _range_check_block(views: dict[str, dict]) -> dict:
    """The ``"range_check"`` block of ``infer.json`` for per-view rows ``views``."""
    ordered = dict(sorted(views.items(), key=lambda kv: int(kv[0])))
    return {"scene": scene_verdict([r["verdict"] for r in ordered.values()]), "views": ordered}


def _check_view_range(sample: dict, depth: torch.Tensor, device: torch.device
                      ) -> RangePlausibility:
    """The range check of one computed view from its network sample and estimated depth."""
    images = sample["images"].to(device)  # (V, 3, H, W)
    K, E = sample["intrinsics"].to(device), sample["extrinsics"].to(device)
    h, w = images.shape[-2:]
    cams = [Camera(K[i:i + 1].float(), E[i:i + 1].float(), h, w) for i in range(len(K))]
    imgs = [images[i:i + 1].float() for i in range(len(K))]
    return range_plausibility(imgs[0], cams[0], depth[None].float(), imgs[1:], cams[1:])


def _warn_range(scene: MVSScene, checks: dict[int, RangePlausibility]) -> None:
    """One ``RuntimeWarning`` when most views checked in this run are implausible."""
    if scene_verdict([c.verdict for c in checks.values()]) != "implausible":
        return
    bad = [v for v, c in checks.items() if c.verdict == "implausible"]
    ranges = [scene.depth_range(v) for v in checks]
    lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
    ratio = float(np.median([checks[v].ratio for v in bad]))
    warnings.warn(
        f"{scene.root}: the depth range may not bracket the scene: in {len(bad)} of "
        f"{len(checks)} checked views the estimated depth does not sit at a photometric "
        f"minimum of the source views (median ratio {ratio:.2f}, plausible below "
        f"{RATIO_THRESHOLD:g}); the cams give depths {lo:g} to {hi:g}. Check the depth line of "
        "cams/*_cam.txt (depth_min interval num_depth depth_max, scene unit) against the "
        "scene's distance from the cameras, or re-import the scene with a wider range "
        "(colmap2mvs --relax; convert --depth-range, --depth-ratio or --margin). If the "
        "range is right, the depth maps themselves are unreliable here (large textureless or "
        "dark regions, images unlike the training scenes); their confidence does not show it",
        RuntimeWarning,
        stacklevel=3,
    )


def _check_call(model: object, settings: object, rank: int, world_size: int) -> None:
    """TypeError / ValueError for arguments of :func:`infer_scene` of the wrong kind."""
    if not isinstance(model, torch.nn.Module):
        raise TypeError(f"model must be a CVPMVSNet, got {type(model).__name__} (the arguments "
                        "are scene, out_root, model, settings)")
    if not isinstance(settings, InferSettings):
        raise TypeError(f"settings must be an InferSettings, got {type(settings).__name__}")
    check_int(world_size, "world_size")
    if isinstance(rank, bool) or not isinstance(rank, int) or not 0 <= rank < world_size:
        raise ValueError(f"rank must be an int in [0, world_size={world_size}), got {rank!r}")


def infer_scene(
    scene: MVSScene | str | os.PathLike,
    out_root: str | os.PathLike,
    model: CVPMVSNet,
    settings: InferSettings = InferSettings(),
    *,
    view_ids: Sequence[int] | None = None,
    rank: int = 0,
    world_size: int = 1,
    threads: ThreadGovernor | None = None,
) -> InferenceResult:
    """Depth and confidence of every view of one scene (see the module docstring).

    Args:
        scene: an :class:`~cvptools.data.scene.MVSScene` or its folder.
        out_root: output root; the scene goes to ``out_root/{scene.name}``.
        model: the network (eval mode); its ``config.levels`` may be ``"auto"``.
        settings: views, size, crop, device, resumption and progress
            (:class:`InferSettings`).
        view_ids: restrict to these views (default: all views of ``pair.txt``).
        rank: this process's rank; it handles views ``rank::world_size``.
        world_size: number of processes.
        threads: a :class:`~cvptools.runtime.ThreadGovernor` that sets torch's CPU thread
            count (process-wide) before each computed view from the contention of the
            previous ones; None leaves the thread count alone.

    Returns:
        An :class:`InferenceResult`; its ``timing`` is what rank 0 writes to ``infer.json``
        (kept from the previous run when every view was already finished, merged when some
        were computed; module docstring).

    Raises:
        TypeError: ``model`` is not a network or ``settings`` not an :class:`InferSettings`.
        FileNotFoundError / ValueError: a malformed scene (missing cameras, bad depth ranges,
            images of different sizes), a bad ``rank`` / ``world_size``, or an output folder
            holding results of other settings without ``settings.overwrite``.
    """
    from tqdm.auto import tqdm

    _check_call(model, settings, rank, world_size)
    if not isinstance(scene, MVSScene):
        scene = MVSScene(scene)
    num_views, overwrite, progress = settings.num_views, settings.overwrite, settings.progress
    height, width = scene_image_size(scene)
    levels = model.config.levels
    plan = plan_input(height, width, settings.size, levels, settings.crop)
    device = settings.device
    if device is None:
        device = next(model.parameters()).device
    device = torch.device(device)
    out_dir = Path(out_root) / scene.name
    recorded = json.loads(json.dumps(_settings(plan, model, num_views, settings.weights_name)))
    meta_path = out_dir / INFER_JSON
    old = None
    if meta_path.is_file() and not overwrite:
        try:
            old = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            old = None
        if isinstance(old, dict):
            diff = [k for k in recorded if old.get(k) != recorded[k]]
            if diff:
                raise ValueError(
                    f"{out_dir}: holds results inferred with other settings ({', '.join(diff)} "
                    "differ); pass overwrite=True to recompute, or choose another output root"
                )
    # Settings equal (checked above) or no overwrite: the previous timing may be reused.
    previous_timing = _previous_timing(old)
    range_rows = {} if overwrite else _previous_range_check(old)
    ids = scene.view_ids if view_ids is None else [scene.view(v).id for v in view_ids]
    mine = ids[rank::world_size]
    remove_stale_temps(output_folders(out_dir))
    if rank == 0:
        write_pair_txt(out_dir / "pair.txt",
                       {v.id: list(zip(v.source_ids, v.scores)) for v in scene.views})
        meta = {**recorded, "source": str(scene.root.resolve())}
        if previous_timing:  # kept while this run works, so an interruption loses nothing
            meta["timing"] = previous_timing
        if range_rows:
            meta["range_check"] = _range_check_block(range_rows)
        atomic_write_text(meta_path, json.dumps(meta, indent=2) + "\n")
    result = InferenceResult(scene.name, out_dir, plan)
    bar = tqdm(mine, desc=scene.name, unit="view", disable=not (progress and rank == 0))
    (th, tw), crop_box = plan.resized, plan.crop
    if threads is not None:
        threads.start()
    for vid in bar:
        paths = view_paths(out_dir, vid)
        if not overwrite and view_finished(out_dir, vid, plan.size):
            if not _inputs_whole(paths):
                sample = scene.sample(vid, 1, size=(th, tw), crop=crop_box)
                _write_view_inputs(scene, vid, plan, sample, paths)
            result.skipped.append(vid)
            continue
        sample = scene.sample(vid, num_views - 1, size=(th, tw), crop=crop_box)
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = model(
                sample["images"][None].to(device),
                sample["intrinsics"][None].to(device),
                sample["extrinsics"][None].to(device),
                sample["depth_min"][None].to(device),
                sample["depth_max"][None].to(device),
            )
        depth = out.depth[0].float().cpu().numpy()
        conf = out.confidence[0].float().cpu().numpy()
        seconds = time.perf_counter() - t0
        result.seconds += seconds
        if threads is not None:  # per megapixel: scenes of other sizes compare
            threads.finished(seconds, plan.size[0] * plan.size[1] / 1e6)
        if settings.range_check:
            t0 = time.perf_counter()
            with torch.inference_mode():
                check = _check_view_range(sample, out.depth[0], device)
            result.range_check_seconds += time.perf_counter() - t0
            result.range_checks[vid] = check
            range_rows[str(vid)] = check.to_dict()
        else:  # a verdict of an earlier depth map would no longer describe this one
            range_rows.pop(str(vid), None)
        _write_view_inputs(scene, vid, plan, sample, paths)
        dmin, dmax = scene.depth_range(vid)
        write_pfm(paths["depth"], depth)
        write_image(paths["depth_preview"],
                    _colourise(depth, *_depth_limits(depth, (dmin, dmax)), "viridis"))
        write_image(paths["confidence_preview"], _colourise(conf, 0.0, 1.0, "magma"))
        write_pfm(paths["confidence"], conf)  # last: marks the view finished
        result.computed.append(vid)
    bar.close()
    result.timing, result.timing_source = _merge_timing(
        previous_timing, result.seconds, len(result.computed), world_size, str(device))
    if rank == 0 and result.computed:  # otherwise the file written above is already final
        meta = {**recorded, "source": str(scene.root.resolve()), "timing": result.timing}
        if range_rows:
            meta["range_check"] = _range_check_block(range_rows)
        atomic_write_text(meta_path, json.dumps(meta, indent=2) + "\n")
    if rank == 0 and result.range_checks:
        _warn_range(scene, result.range_checks)
    return result


def _write_view_inputs(scene: MVSScene, vid: int, plan: InputPlan, sample: dict,
                       paths: dict[str, Path]) -> None:
    """The reference image and camera at inference resolution (float64 intrinsics)."""
    cam = scene.cam_file(vid)
    K = plan.transform_intrinsics(torch.from_numpy(cam.intrinsics)).numpy()
    write_image(paths["image"], sample["images"][0].permute(1, 2, 0).numpy())
    write_cam_txt(paths["cam"], K, cam.extrinsics, cam.depth_min, cam.depth_interval,
                  cam.num_depth, cam.depth_max)


def infer_scenes(
    path: str | os.PathLike,
    out_root: str | os.PathLike,
    model: CVPMVSNet,
    settings: InferSettings = InferSettings(),
    *,
    rank: int = 0,
    world_size: int = 1,
    threads: ThreadGovernor | None = None,
) -> list[InferenceResult]:
    """:func:`infer_scene` over every scene :func:`discover_scenes` finds under ``path``.

    All scenes are opened (and so validated) before any inference starts.

    Args:
        path: one scene, a folder of scenes or a folder of such folders.
        out_root: output root; scene ``S`` goes to ``out_root/S``.
        model: the network.
        settings: the :class:`InferSettings` of every scene.
        rank: this process's rank (see :func:`infer_scene`).
        world_size: number of processes.
        threads: a :class:`~cvptools.runtime.ThreadGovernor` (see :func:`infer_scene`).
    """
    _check_call(model, settings, rank, world_size)
    scenes = open_scenes(path)
    return [infer_scene(s, out_root, model, settings, rank=rank, world_size=world_size,
                        threads=threads)
            for s in scenes]


def open_scenes(path: str | os.PathLike) -> list[MVSScene]:
    """Open and validate (cameras, pairs, equal image sizes) every scene under ``path``."""
    scenes = [MVSScene(p) for p in discover_scenes(path)]
    for s in scenes:
        scene_image_size(s)
    return scenes


def read_infer_settings(out_dir: str | os.PathLike) -> dict | None:
    """The ``infer.json`` of a scene's output folder, or None when there is none."""
    p = Path(out_dir) / INFER_JSON
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except ValueError:
        raise ValueError(f"{p}: not valid JSON") from None
