"""Batched pinhole cameras with the package's half-pixel resizing rule.

Conventions (docs/design.md section 3): pixel centres are integers, extrinsics are 4x4
world-to-camera matrices with OpenCV axes (x right, y down, z forward), depth is z along the
optical axis in the scene's unit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from kornia.geometry import create_meshgrid
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.conversions import convert_points_to_homogeneous
from kornia.geometry.linalg import inverse_transformation, transform_points

from cvptools._validation import check_finite, check_shape, check_tensor
from cvptools.geometry.tracing import is_tracing

__all__ = [
    "Camera",
    "CameraLike",
    "as_camera",
    "scale_intrinsics",
    "crop_intrinsics",
    "look_at",
    "DEPTH_EPS",
]

#: Points with camera-frame depth at or below this value count as behind the camera.
DEPTH_EPS = 1e-6


def look_at(center: torch.Tensor, target: torch.Tensor, down: torch.Tensor) -> torch.Tensor:
    """World-to-camera extrinsics of a camera at ``center`` looking at ``target``.

    OpenCV axes: +z along the viewing direction, +y down in the image, ``down`` the world
    direction that should appear downwards (not parallel to the viewing direction).

    Args:
        center: ``(3,)`` camera centre in world coordinates (scene unit).
        target: ``(3,)`` point the optical axis passes through.
        down: ``(3,)`` world direction shown as image +y.

    Returns:
        ``(4, 4)`` world-to-camera matrix in the dtype of ``center``.

    Example:
        >>> E = look_at(torch.tensor([0., 0., -5.]), torch.zeros(3), torch.tensor([0., 1., 0.]))
        >>> E[:3, 3]
        tensor([0., 0., 5.])
    """
    z = target - center
    z = z / z.norm()
    x = torch.linalg.cross(down, z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])  # rows = camera axes in world coordinates
    E = torch.eye(4, dtype=center.dtype, device=center.device)
    E[:3, :3] = R
    E[:3, 3] = -R @ center
    return E


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a x b`` of ``(..., 3)`` vectors, written out as elementwise products."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _factors(factor: float | Sequence[float]) -> tuple[float, float]:
    """``(sx, sy)`` from one factor or a pair; ValueError naming ``factor`` unless finite > 0."""
    if isinstance(factor, (int, float)):
        sx = sy = float(factor)
    else:
        if len(factor) != 2:
            raise ValueError(f"factor must be a number or (sx, sy), got {factor!r}")
        sx, sy = (float(f) for f in factor)
    if not (math.isfinite(sx) and math.isfinite(sy) and sx > 0 and sy > 0):
        raise ValueError(f"factor must be finite and > 0, got {factor!r}")
    return sx, sy


def scale_intrinsics(intrinsics: torch.Tensor, factor: float | Sequence[float]) -> torch.Tensor:
    """Rescale intrinsics for an image resized by ``factor`` (the package's one rescaling rule).

    A resize by ``s`` maps pixel coordinate ``c`` to ``s (c + 0.5) - 0.5`` (pixel centres at
    integers, pixel ``u`` covering ``[u - 0.5, u + 0.5]``), so ``fx' = s fx`` and
    ``cx' = s (cx + 0.5) - 0.5``; likewise for y. This is what bilinear resizing with
    ``align_corners=False`` and 2x2 average pooling do. kornia's ``scale_intrinsics`` and
    ``PinholeCamera.scale`` use ``cx' = s cx`` (kornia issue 4263): off by ``(s - 1) / 2`` px.

    Args:
        intrinsics: camera matrices ``(..., 3, 3)``.
        factor: one scale for both axes, or ``(sx, sy)``; each > 0.

    Returns:
        The rescaled intrinsics ``(..., 3, 3)``, same dtype and device.

    Example:
        >>> K = torch.tensor([[100.0, 0, 79.5], [0, 100.0, 63.5], [0, 0, 1]])
        >>> scale_intrinsics(K, 0.5)[:2]
        tensor([[50.0000,  0.0000, 39.5000],
                [ 0.0000, 50.0000, 31.5000]])
    """
    check_shape(intrinsics, "intrinsics", ("...", 3, 3))
    sx, sy = _factors(factor)
    out = intrinsics.clone()
    out[..., 0, :] = intrinsics[..., 0, :] * sx
    out[..., 1, :] = intrinsics[..., 1, :] * sy
    # The half-pixel term, applied to the homogeneous row so it holds for any K[2] = (0, 0, 1).
    out[..., 0, 2] = out[..., 0, 2] + 0.5 * (sx - 1.0) * intrinsics[..., 2, 2]
    out[..., 1, 2] = out[..., 1, 2] + 0.5 * (sy - 1.0) * intrinsics[..., 2, 2]
    return out


def crop_intrinsics(intrinsics: torch.Tensor, top: float, left: float) -> torch.Tensor:
    """Shift the principal point for a crop whose first kept pixel is ``(left, top)``.

    Args:
        intrinsics: ``(..., 3, 3)``.
        top: first kept row (px).
        left: first kept column (px).

    Returns:
        ``(..., 3, 3)`` with ``cx' = cx - left``, ``cy' = cy - top``.
    """
    check_shape(intrinsics, "intrinsics", ("...", 3, 3))
    out = intrinsics.clone()
    out[..., 0, 2] = intrinsics[..., 0, 2] - left * intrinsics[..., 2, 2]
    out[..., 1, 2] = intrinsics[..., 1, 2] - top * intrinsics[..., 2, 2]
    return out


class Camera:
    """Pinhole cameras batched over any leading dimensions, e.g. ``(B,)`` or ``(B, V)``.

    Args:
        intrinsics: ``(..., 3, 3)`` camera matrices ``K`` (pixels), last row ``(0, 0, 1)``.
        extrinsics: ``(..., 4, 4)`` world-to-camera matrices ``[R | t]`` (OpenCV axes).
        height: image height ``H`` in pixels the intrinsics refer to.
        width: image width ``W`` in pixels.

    Raises:
        ValueError: on wrong shapes, mismatched batch shapes or devices, non-finite values or
            a singular ``K``.

    Example:
        >>> K = torch.tensor([[100.0, 0, 79.5], [0, 100.0, 63.5], [0, 0, 1]])
        >>> cam = Camera(K[None], torch.eye(4)[None], 128, 160)
        >>> pix, z = cam.project(torch.tensor([[[0.0, 0.0, 500.0]]]))
        >>> pix
        tensor([[[79.5000, 63.5000]]])
    """

    def __init__(
        self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, height: int, width: int
    ) -> None:
        check_shape(intrinsics, "intrinsics", ("...", 3, 3))
        check_shape(extrinsics, "extrinsics", ("...", 4, 4))
        if intrinsics.shape[:-2] != extrinsics.shape[:-2]:
            raise ValueError(
                f"intrinsics batch shape {tuple(intrinsics.shape[:-2])} differs from "
                f"extrinsics batch shape {tuple(extrinsics.shape[:-2])}"
            )
        if intrinsics.device != extrinsics.device:
            raise ValueError(
                f"intrinsics on {intrinsics.device} but extrinsics on {extrinsics.device}"
            )
        if intrinsics.dtype != extrinsics.dtype:
            raise ValueError(
                f"intrinsics dtype {intrinsics.dtype} differs from extrinsics {extrinsics.dtype}"
            )
        if int(height) < 1 or int(width) < 1:
            raise ValueError(f"image size must be positive, got height={height}, width={width}")
        if not is_tracing():  # value checks: skipped while a graph exporter records
            check_finite(intrinsics, "intrinsics")
            check_finite(extrinsics, "extrinsics")
            focal = intrinsics[..., 0, 0] * intrinsics[..., 1, 1]
            if bool((focal.abs() < 1e-12).any()) or bool(
                (torch.linalg.det(intrinsics.double()).abs() < 1e-12).any()
            ):
                raise ValueError(
                    "intrinsics must be invertible (found a singular K or zero focal)"
                )
        self.intrinsics = intrinsics
        self.extrinsics = extrinsics
        self.height = int(height)
        self.width = int(width)

    # ------------------------------------------------------------------ properties
    @property
    def batch_shape(self) -> torch.Size:
        """Leading batch dimensions, e.g. ``(B,)`` or ``(B, V)``."""
        return self.intrinsics.shape[:-2]

    @property
    def device(self) -> torch.device:
        """Device of the camera tensors."""
        return self.intrinsics.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the camera tensors."""
        return self.intrinsics.dtype

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return self.height, self.width

    @property
    def rotation(self) -> torch.Tensor:
        """World-to-camera rotation ``R``: ``(..., 3, 3)``."""
        return self.extrinsics[..., :3, :3]

    @property
    def translation(self) -> torch.Tensor:
        """World-to-camera translation ``t``: ``(..., 3)``."""
        return self.extrinsics[..., :3, 3]

    @property
    def centers(self) -> torch.Tensor:
        """Camera centres in world coordinates ``C = -R^T t``: ``(..., 3)``."""
        return -(self.rotation.transpose(-1, -2) @ self.translation.unsqueeze(-1)).squeeze(-1)

    @property
    def camera_to_world(self) -> torch.Tensor:
        """Inverse extrinsics ``(..., 4, 4)`` (rigid inverse, kornia)."""
        E = self.extrinsics
        # kornia's rigid inverse accepts (N, 4, 4) only: flatten the batch dims around it.
        return inverse_transformation(E.reshape(-1, 4, 4)).view(E.shape)

    @property
    def intrinsics_inverse(self) -> torch.Tensor:
        """``K^-1`` ``(..., 3, 3)`` in closed form: the adjugate over the determinant.

        With rows ``k_0, k_1, k_2`` of ``K``, the columns of ``K^-1`` are ``k_1 x k_2``,
        ``k_2 x k_0`` and ``k_0 x k_1`` divided by ``det K = k_0 . (k_1 x k_2)``: elementwise
        arithmetic, so it runs inside exported graphs (``torch.linalg.inv`` has no ONNX
        operator), agrees with ``torch.linalg.inv`` to float rounding and is differentiable.
        Valid for any invertible ``K`` (skew included; the constructor refuses singular ones).
        """
        k0, k1, k2 = self.intrinsics.unbind(-2)
        cols = [_cross(k1, k2), _cross(k2, k0), _cross(k0, k1)]
        det = (k0 * cols[0]).sum(-1)
        return torch.stack(cols, -1) / det[..., None, None]

    @property
    def principal_axis(self) -> torch.Tensor:
        """Unit viewing direction in world coordinates (third row of ``R``): ``(..., 3)``."""
        return self.rotation[..., 2, :]

    # ------------------------------------------------------------------ conversions
    @classmethod
    def from_kornia(cls, camera: PinholeCamera) -> Camera:
        """Cameras of a ``kornia.geometry.camera.PinholeCamera`` (exact, differentiable).

        kornia and cvptools share the conventions that matter here: integer pixel centres,
        world-to-camera extrinsics with OpenCV axes, depth = camera-frame z. The top-left
        ``3 x 3`` block of kornia's ``(B, 4, 4)`` intrinsics becomes ``K`` (the block kornia's
        own projection reads), the extrinsics are taken as they are, and the tensors keep their
        autograd graph.

        kornia's ``PinholeCamera.scale`` moves the principal point as ``cx' = s cx`` (kornia
        issue 4263), :meth:`scale` as ``cx' = s (cx + 0.5) - 0.5``: convert first and rescale
        here, or the two differ by ``(s - 1) / 2`` px.

        Args:
            camera: kornia cameras with ``(B, 4, 4)`` intrinsics and extrinsics and ``(B,)``
                ``height`` / ``width`` tensors, all ``B`` entries of one integer image size.

        Returns:
            Cameras of batch shape ``(B,)``.

        Raises:
            ValueError: when ``camera`` is not a ``PinholeCamera``, its image sizes differ
                across the batch or are not positive integers, or its matrices are invalid
                (see :class:`Camera`).

        Example:
            >>> cam = Camera.from_kornia(kornia_cam)   # kornia_cam: PinholeCamera, B = 2
            >>> cam.batch_shape
            torch.Size([2])
        """
        if not isinstance(camera, PinholeCamera):
            raise ValueError(
                f"camera must be a kornia PinholeCamera, got {type(camera).__name__}"
            )
        size = []
        for name in ("height", "width"):
            v = camera.height if name == "height" else camera.width
            v = torch.as_tensor(v).detach().reshape(-1).double()
            if v.numel() == 0 or not bool(torch.isfinite(v).all()):
                raise ValueError(f"camera.{name} must be finite, got {v.tolist()}")
            if bool((v != v[0]).any()):
                raise ValueError(
                    f"camera.{name} differs across the batch ({v.tolist()}): a Camera has one "
                    "image size"
                )
            n = float(v[0])
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                raise ValueError(f"camera.{name} must be a positive integer, got {n}")
            size.append(round(n))
        return cls(camera.intrinsics[..., :3, :3], camera.extrinsics, size[0], size[1])

    def to_kornia(self) -> PinholeCamera:
        """These cameras as a ``kornia.geometry.camera.PinholeCamera`` (exact, differentiable).

        ``K`` is embedded in ``(N, 4, 4)`` homogeneous form (``[[K, 0], [0, 1]]``), the
        extrinsics are passed on, ``height`` and ``width`` become ``(N,)`` tensors in the
        cameras' dtype (as kornia's ``PinholeCamera.from_parameters`` stores them). kornia
        keeps one batch dimension: batch shape ``(B,)`` gives ``N = B``, other batch shapes are
        flattened (``()`` -> ``(1,)``, ``(B, V)`` -> ``(B V,)``). :meth:`from_kornia` inverts
        it exactly for ``(B,)`` cameras.

        kornia's projection ignores the skew ``K[0, 1]`` and does not flag points behind the
        camera (kornia issues 4555, 4267); its ``scale`` uses ``cx' = s cx`` (kornia issue
        4263). Use :meth:`scale` before converting to keep the half-pixel rule.

        Returns:
            The kornia cameras.
        """
        K = self.intrinsics.reshape(-1, 3, 3)
        E = self.extrinsics.reshape(-1, 4, 4)
        K4 = torch.zeros(K.shape[0], 4, 4, dtype=K.dtype, device=K.device)
        K4[:, :3, :3] = K
        K4[:, 3, 3] = 1.0
        n = K.shape[0]
        height = torch.full((n,), float(self.height), dtype=self.dtype, device=self.device)
        width = torch.full((n,), float(self.width), dtype=self.dtype, device=self.device)
        return PinholeCamera(K4, E, height, width)

    def to(self, *args, **kwargs) -> Camera:
        """Move/cast like ``Tensor.to`` (device and/or dtype); returns a new camera."""
        return Camera(
            self.intrinsics.to(*args, **kwargs),
            self.extrinsics.to(*args, **kwargs),
            self.height,
            self.width,
        )

    def view(self, index: int) -> Camera:
        """Select view ``index`` along the last batch dimension.

        ``(B, V)`` cameras give ``(B,)`` cameras; ``(V,)`` cameras give unbatched ones.
        """
        if len(self.batch_shape) == 0:
            raise ValueError("view() needs at least one batch dimension")
        n = self.batch_shape[-1]
        if not -n <= index < n:
            raise ValueError(f"view index {index} out of range for {n} views")
        return Camera(
            self.intrinsics[..., index, :, :],
            self.extrinsics[..., index, :, :],
            self.height,
            self.width,
        )

    def __getitem__(self, index) -> Camera:
        """Index the batch dimensions like a tensor (the matrix dims are kept)."""
        if not isinstance(index, tuple):
            index = (index,)
        return Camera(
            self.intrinsics[index], self.extrinsics[index], self.height, self.width
        )

    @staticmethod
    def stack(cameras: Sequence[Camera], dim: int = 0) -> Camera:
        """Stack cameras of equal image size along a new batch dimension ``dim``."""
        if not cameras:
            raise ValueError("cameras must not be empty")
        sizes = {c.image_size for c in cameras}
        if len(sizes) != 1:
            raise ValueError(f"cameras have different image sizes: {sorted(sizes)}")
        nb = len(cameras[0].batch_shape)
        d = dim if dim >= 0 else dim + nb + 1
        K = torch.stack([c.intrinsics for c in cameras], d)
        E = torch.stack([c.extrinsics for c in cameras], d)
        return Camera(K, E, cameras[0].height, cameras[0].width)

    def scale(self, factor: float | Sequence[float]) -> Camera:
        """Cameras of the image resized by ``factor`` (half-pixel rule, :func:`scale_intrinsics`).

        The new image size is ``round(H * sy), round(W * sx)``. kornia's
        ``PinholeCamera.scale(s)`` gives ``cx' = s cx`` instead of ``s (cx + 0.5) - 0.5``
        (kornia issue 4263): ``Camera.from_kornia(k).scale(s)`` and
        ``Camera.from_kornia(k.scale(s))`` differ by ``(s - 1) / 2`` px in the principal point.
        """
        sx, sy = _factors(factor)
        K = scale_intrinsics(self.intrinsics, (sx, sy))
        return Camera(
            K, self.extrinsics, max(1, round(self.height * sy)), max(1, round(self.width * sx))
        )

    def resize(self, height: int, width: int) -> Camera:
        """Cameras of the image resized to ``(height, width)`` (per-axis half-pixel rule)."""
        return Camera(
            scale_intrinsics(self.intrinsics, (width / self.width, height / self.height)),
            self.extrinsics,
            height,
            width,
        )

    def crop(self, top: int, left: int, height: int, width: int) -> Camera:
        """Cameras of the crop ``[top:top+height, left:left+width]`` of the image."""
        if top < 0 or left < 0 or top + height > self.height or left + width > self.width:
            raise ValueError(
                f"crop (top={top}, left={left}, height={height}, width={width}) "
                f"exceeds the image {self.height}x{self.width}"
            )
        return Camera(crop_intrinsics(self.intrinsics, top, left), self.extrinsics, height, width)

    # ------------------------------------------------------------------ geometry
    def world_to_camera(self, points_world: torch.Tensor) -> torch.Tensor:
        """Transform world points ``(..., N, 3)`` into each camera's frame ``(..., N, 3)``."""
        check_shape(points_world, "points_world", ("...", "N", 3))
        return transform_points(self.extrinsics, points_world)

    def project(self, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points to pixels.

        Args:
            points_world: ``(*batch, N, 3)`` in world coordinates (scene unit).

        Returns:
            ``pixels`` ``(*batch, N, 2)`` as ``(u, v)`` and ``depth`` ``(*batch, N)``
            (camera-frame z). Points with ``depth <= DEPTH_EPS`` are behind the camera: their
            pixels are NaN, because kornia's projection would silently mirror them
            (kornia issues 4555, 4267). The full ``K`` is applied, skew ``K[0, 1]`` included
            (kornia's ``project_points`` ignores it).
        """
        check_tensor(points_world, "points_world")
        pc = self.world_to_camera(points_world)
        z = pc[..., 2]
        front = z > DEPTH_EPS
        # Project a safe copy (we divide by z), then blank out points behind the camera.
        safe = torch.where(front.unsqueeze(-1), pc, torch.ones_like(pc))
        ph = safe @ self.intrinsics.transpose(-1, -2)  # (*batch, N, 3) homogeneous pixels
        pix = ph[..., :2] / ph[..., 2:3]
        pix = torch.where(front.unsqueeze(-1), pix, torch.full_like(pix, float("nan")))
        return pix, z

    def pixel_grid(self) -> torch.Tensor:
        """Integer pixel centres ``(H, W, 2)`` as ``(u, v)``."""
        return self._meshgrid(self.height, self.width)

    def pixel_axes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The coordinates of :meth:`pixel_grid` along each axis: ``u`` ``(W,)`` (the grid's
        columns) and ``v`` ``(H,)`` (its rows), without the ``(H, W, 2)`` grid."""
        return self._meshgrid(1, self.width)[0, :, 0], self._meshgrid(self.height, 1)[:, 0, 1]

    def _meshgrid(self, height: int, width: int) -> torch.Tensor:
        return create_meshgrid(
            height, width, normalized_coordinates=False, device=self.device, dtype=self.dtype
        )[0]

    def unproject(self, depth: torch.Tensor) -> torch.Tensor:
        """Back-project a depth map of every pixel to world points.

        Args:
            depth: ``(*batch, H, W)`` camera-frame z (scene unit), ``H, W`` the camera's size.

        Returns:
            World points ``(*batch, H, W, 3)``: ``d K^-1 (u, v, 1)`` in the camera frame (full
            ``K``, skew included), moved to the world frame.
        """
        check_shape(depth, "depth", ("...", self.height, self.width))
        if depth.shape[:-2] != self.batch_shape:
            raise ValueError(
                f"depth batch shape {tuple(depth.shape[:-2])} differs from the cameras' "
                f"{tuple(self.batch_shape)}"
            )
        grid = convert_points_to_homogeneous(self.pixel_grid())  # (H, W, 3)
        # Rays with camera-frame z = 1 (kornia's unproject_points ignores the skew K[0, 1]).
        rays = torch.einsum("...ij,hwj->...hwi", self.intrinsics_inverse, grid)
        rays = rays / rays[..., 2:3]
        pc = rays * depth.unsqueeze(-1)  # camera frame, z = depth
        return transform_points(self.camera_to_world, pc.flatten(-3, -2)).view(pc.shape)

    def __repr__(self) -> str:
        return (
            f"Camera(batch_shape={tuple(self.batch_shape)}, size={self.height}x{self.width}, "
            f"dtype={self.dtype}, device={self.device})"
        )


#: What the geometry functions accept as a camera argument.
CameraLike = Camera | PinholeCamera


def as_camera(camera: CameraLike, name: str = "camera") -> Camera:
    """A :class:`Camera` from a ``Camera`` (returned as it is) or a kornia ``PinholeCamera``.

    The one conversion at the boundary of every geometry function that takes cameras: a
    ``Camera`` costs an ``isinstance`` check, a ``PinholeCamera`` goes through
    :meth:`Camera.from_kornia`.

    Args:
        camera: the camera argument.
        name: the argument's name for the error message.

    Returns:
        The cameras as a :class:`Camera`.

    Raises:
        ValueError: naming ``name`` for anything else, or when the kornia camera cannot be
            converted (see :meth:`Camera.from_kornia`).
    """
    if isinstance(camera, Camera):
        return camera
    if isinstance(camera, PinholeCamera):
        try:
            return Camera.from_kornia(camera)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
    raise ValueError(
        f"{name} must be a cvptools.geometry.Camera or a kornia PinholeCamera, "
        f"got {type(camera).__name__}"
    )

