"""Input checks shared by the public functions: each raises ``ValueError`` naming the argument."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = [
    "check_tensor",
    "check_shape",
    "check_finite",
    "check_positive",
    "check_same_device",
    "check_batch",
    "check_camera_matrices",
    "check_image_range",
    "ROTATION_ATOL",
    "ROTATION_ATOL_16BIT",
    "LAST_ROW_ATOL",
    "IMAGE_RANGE_ATOL",
]


def check_tensor(x: object, name: str) -> torch.Tensor:
    """Raise ``ValueError`` unless ``x`` is a floating-point tensor."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    return x


def check_shape(x: torch.Tensor, name: str, shape: Sequence[int | str | None]) -> None:
    """Check ``x`` against a pattern such as ``("B", 3, 3)``; ``"..."`` matches leading dims.

    Integers must match exactly; strings and ``None`` match any size (strings are only
    used in the error message). ``"..."`` as the first entry matches zero or more dims.
    """
    check_tensor(x, name)
    pattern = list(shape)
    leading = bool(pattern) and pattern[0] == "..."
    if leading:
        pattern = pattern[1:]
    ok = x.dim() >= len(pattern) if leading else x.dim() == len(pattern)
    if ok:
        tail = x.shape[x.dim() - len(pattern):]
        ok = all(not isinstance(p, int) or p == s for p, s in zip(pattern, tail))
    if not ok:
        want = "(" + ", ".join(str(p) for p in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity."""
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must be finite (found NaN or inf)")


def check_positive(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` unless every entry of ``x`` is finite and > 0."""
    check_finite(x, name)
    if not bool((x > 0).all()):
        raise ValueError(f"{name} must be > 0 everywhere (min {float(x.min()):g})")


def check_same_device(*named: tuple[str, torch.Tensor]) -> None:
    """Raise ``ValueError`` unless all tensors live on one device."""
    devices = {str(t.device) for _, t in named}
    if len(devices) > 1:
        desc = ", ".join(f"{n} on {t.device}" for n, t in named)
        raise ValueError(f"tensors must be on the same device: {desc}")


def check_batch(expected: int, got: int, name: str) -> None:
    """Raise ``ValueError`` if a batch size ``got`` of ``name`` differs from ``expected``."""
    if expected != got:
        raise ValueError(f"{name} has batch size {got}, expected {expected}")


#: Largest ``max |R R^T - I|`` accepted for a rotation block (float32 and float64 inputs; the
#: 6-digit matrices of DTU's cam.txt files are orthonormal to ~1e-6).
ROTATION_ATOL = 1e-3
#: The same bound for 16-bit inputs (bf16 keeps ~3 significant digits).
ROTATION_ATOL_16BIT = 3e-2
#: Deviation accepted in the constant last rows ``(0, 0, 0, 1)`` of ``E`` and ``(0, 0, 1)`` of K.
LAST_ROW_ATOL = 1e-6
#: Images may leave ``[0, 1]`` by this much (float rounding of a resize) and no more.
IMAGE_RANGE_ATOL = 1e-2


def _where(index: tuple[int, ...], index_names: Sequence[str]) -> str:
    """`` (batch 0, view 2)`` for a named index, ``[1, 2, 3]`` otherwise, ``""`` for none."""
    if not index:
        return ""
    if len(index) == len(index_names):
        return " (" + ", ".join(f"{n} {i}" for n, i in zip(index_names, index)) + ")"
    return "[" + ", ".join(str(i) for i in index) + "]"


def check_camera_matrices(
    intrinsics: object,
    extrinsics: object,
    name_prefix: str = "",
    index_names: Sequence[str] = ("batch", "view"),
    rotation_atol: float | None = None,
    names: tuple[str, str] = ("intrinsics", "extrinsics"),
) -> None:
    """Raise ``ValueError`` unless every camera is a valid pinhole camera (docs/design.md sec. 3).

    A camera is ``K`` ``(3, 3)`` in pixels and a world-to-camera ``E`` ``(4, 4)``. Checked,
    in this order: all entries finite; the last row of ``E`` is ``(0, 0, 0, 1)`` and that of
    ``K`` is ``(0, 0, 1)``; the focal lengths ``fx = K[0, 0]`` and ``fy = K[1, 1]`` are > 0
    and ``K`` is invertible; the rotation block ``R = E[:3, :3]`` is orthonormal
    (``max |R R^T - I| <= rotation_atol``) with ``det R = +1`` (a rotation, not a reflection).
    A zeroed or scaled rotation or a negative focal length gives a warp that looks plausible
    to the network and a confidently wrong depth, so it is refused where it enters.

    Args:
        intrinsics: ``(..., 3, 3)`` torch tensor or numpy array (or nested sequence).
        extrinsics: ``(..., 4, 4)`` with the same leading dims.
        name_prefix: put before every message, e.g. ``"path/cam.txt: "``.
        index_names: names of the leading dims used in messages when their count matches
            (``"extrinsics (batch 0, view 2): ..."``); otherwise the index is printed as
            ``extrinsics[0, 2]``.
        rotation_atol: orthonormality tolerance; defaults to :data:`ROTATION_ATOL`
            (:data:`ROTATION_ATOL_16BIT` for float16 / bfloat16 tensors).
        names: what the messages call the two arguments (a file reader passes e.g.
            ``("8: intrinsics", "2: extrinsics")`` with ``name_prefix="cam.txt:"`` to give the
            line).

    Raises:
        ValueError: ``"{name_prefix}intrinsics (batch b, view v): what is wrong"`` (or
            ``extrinsics``) for the first failing check, on wrong shapes too.
    """
    try:
        K, E = (torch.as_tensor(_as_tensor_input(x)) for x in (intrinsics, extrinsics))
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{name_prefix}camera matrices must be numeric arrays: {exc}") from None
    for name, t, tail in (("intrinsics", K, (3, 3)), ("extrinsics", E, (4, 4))):
        if t.dim() < 2 or tuple(t.shape[-2:]) != tail:
            raise ValueError(
                f"{name_prefix}{name} must have shape (..., {tail[0]}, {tail[1]}), "
                f"got {tuple(t.shape)}"
            )
        if t.is_complex() or t.dtype == torch.bool:
            raise ValueError(f"{name_prefix}{name} must be real numbers, got dtype {t.dtype}")
    if K.shape[:-2] != E.shape[:-2]:
        raise ValueError(
            f"{name_prefix}intrinsics {tuple(K.shape)} and extrinsics {tuple(E.shape)} must "
            "have the same leading dimensions"
        )
    if rotation_atol is None:
        low = any(t.dtype in (torch.float16, torch.bfloat16) for t in (K, E))
        rotation_atol = ROTATION_ATOL_16BIT if low else ROTATION_ATOL
    if K.numel() == 0:
        return
    # A few dozen numbers: checked on the CPU in float64, with one transfer per matrix.
    K, E = (t.to(device="cpu", dtype=torch.float64) for t in (K, E))
    finite_k = torch.isfinite(K).all(-1).all(-1)
    finite_e = torch.isfinite(E).all(-1).all(-1)
    # Non-finite cameras are reported first; zero them so the later checks stay finite.
    Kf = torch.where(finite_k[..., None, None], K, torch.zeros_like(K))
    Ef = torch.where(finite_e[..., None, None], E, torch.zeros_like(E))
    e_row = Ef.new_tensor([0.0, 0.0, 0.0, 1.0])
    k_row = Kf.new_tensor([0.0, 0.0, 1.0])
    e_row_err = (Ef[..., 3, :] - e_row).abs().amax(-1)
    k_row_err = (Kf[..., 2, :] - k_row).abs().amax(-1)
    fx, fy = Kf[..., 0, 0], Kf[..., 1, 1]
    det_k = torch.linalg.det(Kf)
    R = Ef[..., :3, :3]
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    ortho_err = (R @ R.transpose(-1, -2) - eye).abs().amax((-1, -2))
    det_r = torch.linalg.det(R)
    checks = [
        (~finite_k, "intrinsics", lambda i: "non-finite entries (NaN or inf)"),
        (~finite_e, "extrinsics", lambda i: "non-finite entries (NaN or inf)"),
        (e_row_err > LAST_ROW_ATOL, "extrinsics",
         lambda i: f"last row must be (0, 0, 0, 1), got {_fmt_row(Ef[i][3])}"),
        (k_row_err > LAST_ROW_ATOL, "intrinsics",
         lambda i: f"last row must be (0, 0, 1), got {_fmt_row(Kf[i][2])}"),
        (~(fx > 0), "intrinsics",
         lambda i: f"focal length fx = K[0, 0] = {float(fx[i]):g} must be > 0"),
        (~(fy > 0), "intrinsics",
         lambda i: f"focal length fy = K[1, 1] = {float(fy[i]):g} must be > 0"),
        (~(det_k.abs() > 1e-12 * fx.abs() * fy.abs()), "intrinsics",
         lambda i: "singular matrix (det K = 0)"),
        (~(ortho_err <= rotation_atol), "extrinsics",
         lambda i: "rotation block E[:3, :3] is not orthonormal: max |R R^T - I| = "
                   f"{float(ortho_err[i]):.3g} > {rotation_atol:g} (a zeroed, scaled or "
                   "sheared rotation)"),
        (~(det_r > 0), "extrinsics",
         lambda i: f"rotation block E[:3, :3] has det {float(det_r[i]):.3g}, expected +1 "
                   "(a reflection, not a rotation)"),
    ]
    flags = torch.stack([bad.reshape(-1).any() for bad, _, _ in checks]).tolist()
    for flag, (bad, name, what) in zip(flags, checks):
        if flag:
            first = int(bad.reshape(-1).nonzero()[0, 0])
            index = tuple(int(i) for i in _unravel(first, tuple(bad.shape)))
            label = names[0] if name == "intrinsics" else names[1]
            raise ValueError(f"{name_prefix}{label}{_where(index, index_names)}: {what(index)}")


def _as_tensor_input(x: object) -> object:
    """numpy arrays and sequences as they are, torch tensors detached (any device)."""
    return x.detach() if isinstance(x, torch.Tensor) else x


def _unravel(flat: int, shape: tuple[int, ...]) -> list[int]:
    out = []
    for size in reversed(shape):
        out.append(flat % size)
        flat //= size
    return out[::-1]


def _fmt_row(row: torch.Tensor) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in row) + ")"


def check_image_range(
    images: torch.Tensor, name: str = "images", atol: float = IMAGE_RANGE_ATOL
) -> None:
    """Raise ``ValueError`` unless ``images`` is finite and inside ``[0, 1]`` (up to ``atol``).

    One ``aminmax`` reduction: NaN propagates into it and infinity shows as a bound, so it
    also finds non-finite pixels.

    Raises:
        ValueError: naming ``name``, the range seen and the likely fix (8-bit values divided
            by 255, ``[-1, 1]`` values mapped by ``(x + 1) / 2``).
    """
    if images.numel() == 0:
        raise ValueError(f"{name} must not be empty, got shape {tuple(images.shape)}")
    lo, hi = torch.stack(torch.aminmax(images.detach())).tolist()  # one transfer
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} must be finite (found NaN or inf pixels)")
    if lo >= -atol and hi <= 1 + atol:
        return
    if lo >= -atol and hi <= 255 + atol:
        hint = "8-bit values? divide by 255"
    elif lo >= -1 - atol and hi <= 1 + atol:
        hint = "values in [-1, 1]? map them with (x + 1) / 2"
    else:
        hint = "rescale them to [0, 1] (8-bit values: divide by 255)"
    raise ValueError(
        f"{name} must be RGB in [0, 1], got values in [{lo:.4g}, {hi:.4g}]: {hint}"
    )
