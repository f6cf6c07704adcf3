"""The unified sphere camera model (Mei & Rives) with OpenCV omnidir's distortion.

Conventions (stated once here; every other module refers to this docstring)
----------------------------------------------------------------------------
World frame
    Right-handed, metres, Z up. The origin lies on the floor directly below the single
    effective viewpoint (the centre of the unit sphere). Cylindrical coordinates
    (ρ, β, z) are taken around the world Z axis (the mirror axis for the default pose):
    ``x = ρ cos β``, ``y = ρ sin β``.
Camera (mirror) frame
    Origin at the single effective viewpoint. Its z axis is the mirror axis. A camera
    frame point ``x`` goes to the unit sphere ``x_s = x / |x|``, then to the normalised
    plane through the projection centre ``(0, 0, -ξ)``:
    ``m = (x_s1 / (x_s3 + ξ), x_s2 / (x_s3 + ξ))``   (the paper's H and F),
    then through OpenCV omnidir's radial-tangential distortion (k1, k2, p1, p2) and the
    generalised camera matrix ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``. The paper
    writes K as ``[[f1 η, f1 η α], [0, f2 η]]``: ``fx = f1 η``, ``fy = f2 η``,
    ``s = f1 η α``; a calibration from ``cv::omnidir::calibrate`` loads unchanged.
Pixels
    ``(u, v)``: u grows to the right (columns), v grows downwards (rows), the centre of
    pixel ``(row i, column j)`` is at ``(u, v) = (j, i)`` (OpenCV's convention).
Pose
    ``camera_from_world`` is a 4×4 rigid transform, ``x_cam = R x_world + t``.
    :func:`look_down_pose` puts the viewpoint at ``(0, 0, height)`` with the camera z axis
    pointing straight down, camera x along world X and camera y along world −Y. A floor
    point below the camera images at the principal point, and β grows counter-clockwise in
    the image as displayed (rows downwards).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from .io import atomic_write

__all__ = [
    "CalibrationError",
    "CameraModel",
    "PosedCamera",
    "UnifiedCamera",
    "look_down_pose",
    "load_calibration",
    "save_calibration",
]


class CalibrationError(ValueError):
    """A calibration file or parameter set is missing a field or holds an invalid value."""


@runtime_checkable
class CameraModel(Protocol):
    """What the rest of the package needs of a camera: :class:`UnifiedCamera`, :class:`omnidrl.ocam.OCamCamera`.

    Every model uses this module's frames and pixel convention, and these members with
    :class:`UnifiedCamera`'s shapes and meanings. ``isinstance(x, CameraModel)`` checks
    that the members exist (not their signatures).
    """

    image_size: tuple[int, int]
    camera_from_world: Tensor

    @property
    def dtype(self) -> torch.dtype: ...

    @property
    def device(self) -> torch.device: ...

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...

    @property
    def center(self) -> Tensor: ...

    def to(self, device=None, dtype: torch.dtype | None = None) -> "CameraModel": ...

    def world_to_camera(self, points: Tensor) -> Tensor: ...

    def camera_to_world(self, points: Tensor) -> Tensor: ...

    def rays_to_world(self, rays: Tensor) -> Tensor: ...

    def project(self, points: Tensor) -> Tensor: ...

    def project_world(self, points: Tensor) -> Tensor: ...

    def visible(self, points: Tensor) -> Tensor: ...

    def visible_world(self, points: Tensor) -> Tensor: ...

    def unproject(self, pixels: Tensor) -> Tensor: ...

    def pixel_rays(self) -> tuple[Tensor, Tensor]: ...


def _check_points(points: Tensor, last: int, name: str) -> None:
    if not isinstance(points, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if points.ndim < 1 or points.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a floating point tensor, got {points.dtype}")


def look_down_pose(height: float, dtype: torch.dtype = torch.float64) -> Tensor:
    """The default pose: viewpoint at ``(0, 0, height)`` looking straight down.

    Returns ``camera_from_world`` (4, 4): camera x = world X, camera y = world −Y,
    camera z = world −Z.

    >>> pose = look_down_pose(2.0)
    >>> (pose @ torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)).tolist()
    [0.0, 0.0, 2.0, 1.0]
    """
    if not math.isfinite(height) or height <= 0:
        raise ValueError(f"height must be a positive finite number of metres, got {height}")
    pose = torch.eye(4, dtype=dtype)
    pose[1, 1] = -1.0
    pose[2, 2] = -1.0
    pose[2, 3] = height
    return pose


_MIN_FOCAL, _MAX_FOCAL = 0.01, 100.0  # focal lengths, in units of the larger image side
_MAX_SKEW = 10.0  # |skew| in units of fx
_MAX_XI = 100.0
_MAX_DISTORTION = 100.0  # |k1|, |k2|, |p1|, |p2|
_MAX_TRANSLATION = 1000.0  # metres: the longest pose translation a calibration may hold


def _check_pose(pose: Tensor) -> None:
    """Raise :class:`CalibrationError` unless ``pose`` (4, 4) is a rigid transform ``[[R, t], [0, 0, 0, 1]]``
    with ``R`` a rotation and ``|t|`` at most ``_MAX_TRANSLATION`` metres."""
    R = pose[:3, :3]
    eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
    bottom = torch.tensor([0, 0, 0, 1], dtype=pose.dtype, device=pose.device)
    if not torch.allclose(R @ R.T, eye, atol=1e-5) or torch.linalg.det(R) < 0 or not torch.allclose(pose[3], bottom):
        raise CalibrationError("camera_from_world must be a rigid transform [[R, t], [0, 0, 0, 1]] with R a rotation")
    length = torch.linalg.vector_norm(pose[:3, 3]).item()
    if length > _MAX_TRANSLATION:
        raise CalibrationError(f"camera_from_world's translation t must be at most {_MAX_TRANSLATION:g} m long, got |t| = {length:g} m")


def _as_param(value, name: str, dtype, device, shape=()) -> Tensor:
    t = torch.as_tensor(np.asarray(value) if not isinstance(value, Tensor) else value, dtype=dtype, device=device)
    if t.numel() != math.prod(shape):
        raise CalibrationError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")
    t = t.reshape(shape)
    if not torch.isfinite(t).all():
        raise CalibrationError(f"{name} must be finite, got {t.tolist()}")
    return t


class PosedCamera:
    """What every camera model shares: an ``image_size`` ``(width, height)`` and a rigid pose
    ``camera_from_world`` (4, 4), with the frame conversions and the per-pixel rays they give.
    Subclasses define ``project``, ``visible`` and ``unproject`` on camera frame points and
    ``dtype``/``device``; the world versions follow."""

    image_size: tuple[int, int]
    camera_from_world: Tensor

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def center(self) -> Tensor:
        """(3,) the single effective viewpoint in world coordinates."""
        R, t = self.camera_from_world[:3, :3], self.camera_from_world[:3, 3]
        return -R.T @ t

    # ------------------------------------------------------------------ frames
    def world_to_camera(self, points: Tensor) -> Tensor:
        """World points ``(..., 3)`` to the camera frame ``(..., 3)``."""
        _check_points(points, 3, "points")
        pose = self.camera_from_world.to(points)
        return points @ pose[:3, :3].T + pose[:3, 3]

    def camera_to_world(self, points: Tensor) -> Tensor:
        """Camera frame points or directions ``(..., 3)`` to the world frame (rotation + translation)."""
        _check_points(points, 3, "points")
        pose = self.camera_from_world.to(points)
        return (points - pose[:3, 3]) @ pose[:3, :3]

    def rays_to_world(self, rays: Tensor) -> Tensor:
        """Camera frame directions ``(..., 3)`` rotated into the world frame (no translation)."""
        _check_points(rays, 3, "rays")
        return rays @ self.camera_from_world[:3, :3].to(rays)

    def project_world(self, points: Tensor) -> Tensor:
        """World points ``(..., 3)`` to pixels ``(..., 2)`` through ``camera_from_world``."""
        return self.project(self.world_to_camera(points))

    def visible_world(self, points: Tensor) -> Tensor:
        """Bool ``(...)``: :meth:`visible` for world points."""
        return self.visible(self.world_to_camera(points))

    def pixel_rays(self) -> tuple[Tensor, Tensor]:
        """World frame unit rays for every pixel centre, and a validity mask.

        Returns ``rays`` (height, width, 3) and ``valid`` (height, width) bool; cached per
        camera, dtype and device, since environments and renderers query it constantly.
        """
        key = (self.dtype, self.device)
        cache = self.__dict__.setdefault("_ray_cache", {})
        if key not in cache:
            v, u = torch.meshgrid(
                torch.arange(self.height, dtype=self.dtype, device=self.device),
                torch.arange(self.width, dtype=self.dtype, device=self.device),
                indexing="ij",
            )
            rays_cam = self.unproject(torch.stack((u, v), dim=-1))
            valid = torch.isfinite(rays_cam).all(-1) & self.visible(torch.nan_to_num(rays_cam, nan=0.0))
            rays = self.rays_to_world(torch.nan_to_num(rays_cam, nan=0.0))
            cache[key] = (rays, valid)
        return cache[key]


@dataclass
class UnifiedCamera(PosedCamera):
    """A central omnidirectional camera: unified sphere model + radial-tangential distortion.

    Args:
        K: (3, 3) generalised camera matrix, skew in ``K[0, 1]``.
        D: (4,) distortion ``(k1, k2, p1, p2)`` as in OpenCV's omnidir module.
        xi: mirror parameter ξ ≥ 0 (0 is a pinhole, 1 a parabolic mirror).
        image_size: ``(width, height)`` in pixels.
        camera_from_world: (4, 4) rigid pose; :func:`look_down_pose` (1 m) if omitted.

    Parameters are held as tensors of one dtype and device; use :meth:`to` to move them.
    All methods broadcast over any leading shape of their point arguments.

    >>> cam = UnifiedCamera.from_opencv([[300, 0, 320], [0, 300, 320], [0, 0, 1]],
    ...                                 [0, 0, 0, 0], 1.0, (640, 640))
    >>> cam.project(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).tolist()
    [320.0, 320.0]
    """

    K: Tensor
    D: Tensor
    xi: Tensor
    image_size: tuple[int, int]
    camera_from_world: Tensor

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_opencv(
        cls,
        K,
        D,
        xi,
        image_size: Sequence[int],
        camera_from_world=None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> "UnifiedCamera":
        """Build a camera from OpenCV omnidir parameters (as ``cv::omnidir::calibrate`` gives).

        Besides shapes and finiteness, the parameters must lie within sanity bounds that
        every real calibration meets (:class:`CalibrationError` naming the field otherwise):
        focal lengths ``fx``, ``fy`` from 0.01 (or 1 pixel, when that is less: the identity
        K of the normalised plane) to 100 times the larger image side; ``|skew| <= 10 fx``;
        the principal point within ``[-width, 2 width] x [-height, 2 height]``;
        ``0 <= xi <= 100``; ``|k1|, |k2|, |p1|, |p2| <= 100``; the pose's translation at most
        1000 m long.
        """
        if len(image_size) != 2 or any(int(s) <= 0 or int(s) != s for s in image_size):
            raise CalibrationError(f"image_size must be (width, height) positive integers, got {image_size}")
        width, height = int(image_size[0]), int(image_size[1])
        K = _as_param(K, "K", dtype, device, (3, 3))
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise CalibrationError(f"K must be upper triangular with K[2,2] = 1, got {K.tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"K's focal lengths must be positive, got fx={K[0,0].item()}, fy={K[1,1].item()}")
        side = max(width, height)
        low, high = min(_MIN_FOCAL * side, 1.0), _MAX_FOCAL * side
        for field, value in (("fx (K[0,0])", K[0, 0].item()), ("fy (K[1,1])", K[1, 1].item())):
            if not low <= value <= high:
                raise CalibrationError(
                    f"K's focal length {field} must lie in [{low:g}, {high:g}] pixels ({_MIN_FOCAL:g} to {_MAX_FOCAL:g} "
                    f"times the larger image side {side}), got {value:g}"
                )
        if abs(K[0, 1].item()) > _MAX_SKEW * K[0, 0].item():
            raise CalibrationError(f"K's skew s (K[0,1]) must satisfy |s| <= {_MAX_SKEW:g} fx = {_MAX_SKEW * K[0, 0].item():g}, got {K[0, 1].item():g}")
        for field, value, size in (("cx (K[0,2])", K[0, 2].item(), width), ("cy (K[1,2])", K[1, 2].item(), height)):
            if not -size <= value <= 2 * size:
                raise CalibrationError(f"K's principal point {field} must lie in [{-size}, {2 * size}] (-1 to 2 image sides), got {value:g}")
        D = _as_param(D, "D", dtype, device, (4,))
        for field, value in zip(("k1", "k2", "p1", "p2"), D.tolist()):
            if abs(value) > _MAX_DISTORTION:
                raise CalibrationError(f"distortion coefficient {field} must satisfy |{field}| <= {_MAX_DISTORTION:g}, got {value:g}")
        xi = _as_param(xi, "xi", dtype, device, ())
        if xi < 0:
            raise CalibrationError(f"xi must be >= 0, got {xi.item()}")
        if xi > _MAX_XI:
            raise CalibrationError(f"xi must be <= {_MAX_XI:g}, got {xi.item():g}")
        if camera_from_world is None:
            camera_from_world = look_down_pose(1.0, dtype)
        pose = _as_param(camera_from_world, "camera_from_world", dtype, device, (4, 4))
        _check_pose(pose)
        return cls(K, D, xi, (width, height), pose)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "UnifiedCamera":
        """A copy with parameters on ``device`` and of ``dtype``."""
        conv = lambda t: t.to(device=device, dtype=dtype or t.dtype)  # noqa: E731
        return UnifiedCamera(conv(self.K), conv(self.D), conv(self.xi), self.image_size, conv(self.camera_from_world))

    def scaled(self, factor: float) -> "UnifiedCamera":
        """The same camera for images resized by ``factor`` (sizes rounded; pixel centres kept).

        Pixel ``(u, v)`` goes to ``(sx (u + 0.5) − 0.5, sy (v + 0.5) − 0.5)`` with the actual
        per-axis factors ``sx = new width / width``, ``sy = new height / height``: K's rows
        scale by them (``fx, s, cx`` by sx; ``fy, cy`` by sy) and the principal point moves by
        ``(sx − 1) / 2``, ``(sy − 1) / 2``.
        """
        if not isinstance(factor, (int, float)) or isinstance(factor, bool) or not math.isfinite(factor) or factor <= 0:
            raise ValueError(f"factor must be a positive number, got {factor!r}")
        width, height = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = width / self.width, height / self.height
        K = self.K.clone()
        K[0] *= sx
        K[1] *= sy
        K[0, 2] += (sx - 1) / 2
        K[1, 2] += (sy - 1) / 2
        K[2, 2] = 1.0
        return UnifiedCamera(K, self.D.clone(), self.xi.clone(), (width, height), self.camera_from_world.clone())

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    @property
    def device(self) -> torch.device:
        return self.K.device

    # ------------------------------------------------------------------ projection
    def _distort(self, m: Tensor) -> Tensor:
        k1, k2, p1, p2 = self.D.to(m).unbind()
        x, y = m[..., 0], m[..., 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return torch.stack((xd, yd), dim=-1)

    def _distortion_jacobian(self, m: Tensor) -> Tensor:
        k1, k2, p1, p2 = self.D.to(m).unbind()
        x, y = m[..., 0], m[..., 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dradial = 2 * k1 + 4 * k2 * r2  # d(radial)/d(r2) * 2
        j00 = radial + x * dradial * x + 2 * p1 * y + 6 * p2 * x
        j01 = x * dradial * y + 2 * p1 * x + 2 * p2 * y
        j10 = y * dradial * x + 2 * p1 * x + 2 * p2 * y
        j11 = radial + y * dradial * y + 6 * p1 * y + 2 * p2 * x
        return torch.stack((torch.stack((j00, j01), -1), torch.stack((j10, j11), -1)), -2)

    def _apply_K(self, md: Tensor) -> Tensor:
        K = self.K.to(md)
        u = K[0, 0] * md[..., 0] + K[0, 1] * md[..., 1] + K[0, 2]
        v = K[1, 1] * md[..., 1] + K[1, 2]
        return torch.stack((u, v), dim=-1)

    def normalized(self, points: Tensor) -> Tensor:
        """Camera frame points ``(..., 3)`` to the normalised plane ``(..., 2)`` (the paper's F)."""
        _check_points(points, 3, "points")
        xs = points / torch.linalg.vector_norm(points, dim=-1, keepdim=True)
        denom = xs[..., 2:3] + self.xi.to(points)
        return xs[..., :2] / denom

    def project(self, points: Tensor) -> Tensor:
        """Camera frame points ``(..., 3)`` to pixels ``(..., 2)`` (see module conventions).

        Points that cannot be imaged (see :meth:`visible`) give meaningless pixels.
        """
        return self._apply_K(self._distort(self.normalized(points)))

    def visible(self, points: Tensor) -> Tensor:
        """Bool ``(...)``: whether camera frame points ``(..., 3)`` are imaged by the model.

        A point is imaged when its sphere point lies strictly in front of the projection
        centre's limit: ``z / |x| > -min(ξ, 1/ξ)`` (for ξ = 0, a pinhole, ``z > 0``).
        """
        _check_points(points, 3, "points")
        r = torch.linalg.vector_norm(points, dim=-1)
        xi = self.xi.to(points)
        limit = torch.minimum(xi, 1.0 / xi) if xi > 0 else xi
        return (points[..., 2] > -limit * r) & (r > 0) & torch.isfinite(points).all(-1)

    def unproject(self, pixels: Tensor, iterations: int = 8) -> Tensor:
        """Pixels ``(..., 2)`` to unit rays ``(..., 3)`` on the sphere, in the camera frame.

        The distortion is inverted by Newton's method (``iterations`` steps from the
        distorted point). Pixels without a ray (outside the image disc when ξ > 1) give NaN.
        """
        _check_points(pixels, 2, "pixels")
        K = self.K.to(pixels)
        yd = (pixels[..., 1] - K[1, 2]) / K[1, 1]
        xd = (pixels[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        target = torch.stack((xd, yd), dim=-1)
        m = target
        if bool((self.D != 0).any()):
            for _ in range(iterations):
                residual = self._distort(m) - target
                J = self._distortion_jacobian(m)
                det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
                dx = (J[..., 1, 1] * residual[..., 0] - J[..., 0, 1] * residual[..., 1]) / det
                dy = (-J[..., 1, 0] * residual[..., 0] + J[..., 0, 0] * residual[..., 1]) / det
                m = m - torch.stack((dx, dy), dim=-1)
        xi = self.xi.to(pixels)
        r2 = (m * m).sum(-1)
        disc = 1 + (1 - xi * xi) * r2
        factor = (xi + torch.sqrt(disc)) / (r2 + 1)  # NaN where disc < 0
        rays = torch.stack((factor * m[..., 0], factor * m[..., 1], factor - xi), dim=-1)
        return rays

    # ------------------------------------------------------------------ OpenCV interop
    def to_opencv(self) -> dict:
        """``{"K", "D", "xi", "image_size", "camera_from_world"}`` as numpy float64 arrays."""
        return {
            "K": self.K.detach().cpu().double().numpy(),
            "D": self.D.detach().cpu().double().numpy(),
            "xi": float(self.xi),
            "image_size": self.image_size,
            "camera_from_world": self.camera_from_world.detach().cpu().double().numpy(),
        }


# ---------------------------------------------------------------------- calibration files
_REQUIRED = ("camera_matrix", "distortion_coefficients", "xi", "image_width", "image_height")


def save_calibration(path: str | os.PathLike, camera: UnifiedCamera) -> None:
    """Write an OpenCV FileStorage YAML calibration, atomically.

    Fields: ``camera_matrix`` (3×3), ``distortion_coefficients`` (1×4: k1, k2, p1, p2) and
    ``xi`` (1×1), named as ``cv::omnidir::calibrate`` users save them, plus
    ``image_width``, ``image_height`` and ``camera_from_world`` (4×4).
    """
    import cv2

    params = camera.to_opencv()

    def write(tmp: str) -> None:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        fs.write("camera_model", "unified")
        fs.write("image_width", int(params["image_size"][0]))
        fs.write("image_height", int(params["image_size"][1]))
        fs.write("camera_matrix", params["K"])
        fs.write("distortion_coefficients", params["D"].reshape(1, 4))
        fs.write("xi", np.array([[params["xi"]]], dtype=np.float64))
        fs.write("camera_from_world", params["camera_from_world"])
        fs.release()

    atomic_write(path, write, suffix=".yaml")  # FileStorage picks YAML from the extension


def load_calibration(
    path: str | os.PathLike, *, dtype: torch.dtype = torch.float64, device=None
) -> UnifiedCamera:
    """Read a calibration written by :func:`save_calibration` or by an omnidir user.

    ``xi`` may be a 1×1 matrix or a plain number; ``camera_from_world`` is optional
    (default :func:`look_down_pose` at 1 m). Raises :class:`CalibrationError` naming the
    file and field when something is missing or malformed.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        # the binding reports a malformed file as a SystemError whose cause is the cv2.error
        cause = exc if isinstance(exc, cv2.error) else exc.__cause__
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file ({getattr(cause, 'err', cause)})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file")
    try:
        values = {}
        for name in _REQUIRED + ("camera_from_world",):
            node = fs.getNode(name)
            if node.empty() or node.isNone():
                if name == "camera_from_world":
                    values[name] = None
                    continue
                raise CalibrationError(f"{path}: missing field '{name}'")
            # FileNode.real() of a string or sequence is DBL_MAX, not an error: test the type first
            if node.isMap():
                values[name] = node.mat()
            elif node.isReal() or node.isInt():
                values[name] = node.real()
            else:
                values[name] = None
            if values[name] is None:
                raise CalibrationError(f"{path}: field '{name}' is not a number or matrix")
    finally:
        fs.release()
    try:
        xi = np.asarray(values["xi"], dtype=np.float64).reshape(-1)
        if xi.size != 1:
            raise CalibrationError(f"{path}: field 'xi' must hold one number, got {xi.size}")
        D = np.asarray(values["distortion_coefficients"], dtype=np.float64).reshape(-1)
        if D.size != 4:
            raise CalibrationError(f"{path}: field 'distortion_coefficients' must hold 4 numbers (k1, k2, p1, p2), got {D.size}")
        return UnifiedCamera.from_opencv(
            np.asarray(values["camera_matrix"], dtype=np.float64),
            D,
            float(xi[0]),
            (values["image_width"], values["image_height"]),  # from_opencv rejects non-integers
            values["camera_from_world"],
            dtype=dtype,
            device=device,
        )
    except CalibrationError as exc:
        msg = str(exc)
        raise CalibrationError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
