"""Scaramuzza's OCamCalib camera model behind the interface of :class:`omnidrl.camera.UnifiedCamera`.

:class:`OCamCamera` offers the same members as :class:`~omnidrl.camera.UnifiedCamera`
(see :class:`omnidrl.camera.CameraModel`) with the same frames, shapes and pixel
convention, so geometry, rendering, unwarping and the environments take either.

The model (Scaramuzza, Martinelli & Siegwart, 2006)
---------------------------------------------------
OCamCalib describes a central camera (catadioptric or fisheye) in its own camera frame
``(X, Y, Z)``, whose X axis runs along the image rows and Y axis along the columns. An
image point ``(r, c)`` (row, column) is first taken to the ideal sensor plane through the
distortion centre ``(xc, yc)`` and the affine (stretch) matrix ``A = [[c, d], [e, 1]]``::

    [x', y'] = A⁻¹ ([r, c] − [xc, yc]),        ρ = √(x'² + y'²)

and its ray (``cam2world``) is the direction of ``(x', y', f(ρ))``, with the direct
polynomial ``f(ρ) = a0 + a1 ρ + a2 ρ² + …`` (``pol``; OCamCalib's ``ss``, ``a0 < 0``).
Projection (``world2cam``) takes the elevation ``θ = atan(Z / √(X² + Y²))`` of a point,
the radius ``ρ = p0 + p1 θ + p2 θ² + …`` from the inverse polynomial (``invpol``), then
``[x', y'] = ρ (X, Y) / √(X² + Y²)`` and ``[r, c] = A [x', y'] + [xc, yc]``.

``invpol`` is a fit of the inverse of ``f``; :meth:`OCamCamera.project` starts from it and
refines ``ρ`` with Newton steps on ``f(ρ) cos θ − ρ sin θ = 0`` (the ray of radius ρ has
elevation θ), so :meth:`~OCamCamera.project` and :meth:`~OCamCamera.unproject` invert
each other to rounding; ``project(points, exact=False)`` is OCamCalib's ``world2cam`` as
is. A file without ``invpol`` gets one fitted by :func:`fit_invpol`.

Frames
------
OCamCalib's frame ``(X, Y, Z)`` is right-handed with ``X`` = image rows (down), ``Y`` =
image columns (right) and ``Z`` pointing *away* from the scene seen at the distortion
centre (that ray is ``(0, 0, a0)``, ``a0 < 0``). The camera frame of
:mod:`omnidrl.camera` (x along u, y along v, z along the ray of the image centre, the
mirror axis) is::

    x = Y,   y = X,   z = −Z          (a proper rotation, :data:`CAMERA_FROM_OCAM`)

so, as for :class:`~omnidrl.camera.UnifiedCamera`, ``project((0, 0, 1))`` is the
distortion centre and :func:`omnidrl.camera.look_down_pose` (the default pose, 1 m) makes
that centre look straight down at the floor.

Pixels
------
``calib_results.txt`` gives the centre "starting from 0 (C convention)": row ``xc`` and
column ``yc`` index the pixel grid with pixel ``(row i, column j)`` centred at ``(i, j)``,
which is :mod:`omnidrl.camera`'s convention with ``(u, v) = (column, row)``: the
distortion centre is ``(u, v) = (yc, xc)`` (:attr:`OCamCamera.distortion_center`).

Field of view
-------------
The polynomials describe radii up to :attr:`OCamCamera.max_radius`: the distance (in the
``x', y'`` plane) from the centre to the farthest image corner, shortened to where the
ray's elevation stops growing with ρ (the first positive root of ``ρ f'(ρ) − f(ρ)``).
:meth:`~OCamCamera.visible` is ``θ ≤ max_theta`` (the elevation at that radius): the
directions the model images, inside the image or not; :meth:`~OCamCamera.unproject` gives
NaN for pixels beyond ``max_radius``. OCamCalib knows nothing of a mirror's rim or the
camera body: pixels outside the mirror still get rays.

File format (``calib_results.txt``)
-----------------------------------
The text file OCamCalib's MATLAB toolbox exports (and its C/C++ ``get_ocam_model``
reads): ``#`` comment lines, blank lines and, in this order, one line per section::

    #polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). ...
    5 -2.665880e+02 0.000000e+00 1.220001e-03 -5.781730e-07 2.003631e-09     n, a0 … a(n-1)
    #polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). ...
    12 443.183827 308.133563 28.505708 ...                                   m, p0 … p(m-1)
    #center: "row" and "column", starting from 0 (C convention)
    545.872616 674.318875                                                    xc yc
    #affine parameters "c", "d", "e"
    0.999998 0.000003 0.000026                                               c d e
    #image size: "height" and "width"
    1080 1300                                                                height width

The inverse polynomial may be absent (no such section, or ``0``): it is then fitted.
Further sections (some tools add an ROI) are ignored, except one headed
``#camera_from_world`` holding 16 numbers, the 4×4 pose row by row, which
:func:`save_ocam_calibration` appends (readers of the original format stop after the
image size, so the file stays an OCamCalib file). Without it the pose is
:func:`~omnidrl.camera.look_down_pose` at 1 m.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from .camera import CalibrationError, PosedCamera, UnifiedCamera, _check_points, _check_pose, load_calibration, look_down_pose
from .io import atomic_write

__all__ = [
    "CAMERA_FROM_OCAM",
    "CalibrationFileNotFoundError",
    "OCamCamera",
    "fit_invpol",
    "load_camera",
    "load_ocam_calibration",
    "save_ocam_calibration",
]

#: Rotation taking OCamCalib's frame (X rows, Y columns, Z away from the scene) to the
#: camera frame of :mod:`omnidrl.camera`: ``x_cam = CAMERA_FROM_OCAM @ x_ocam``.
CAMERA_FROM_OCAM = ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))

_NEWTON_STEPS = 4  # from invpol's start (OCamCalib fits it to ~0.01 px) to rounding error
_UNPROJECT_SLACK = 1e-6  # relative slack on max_radius, so the field's limit itself unprojects
_POSE_HEADER = "camera_from_world"
# sanity bounds of from_ocamcalib (real calibrations lie far inside them)
_MIN_FOCAL, _MAX_FOCAL = 0.01, 100.0  # |pol[0]|, in units of the larger image side
_MIN_STRETCH, _MAX_STRETCH = 0.1, 10.0  # the affine c
_MAX_SHEAR = 1.0  # |d|, |e|


class CalibrationFileNotFoundError(CalibrationError, FileNotFoundError):
    """A calibration file does not exist (both a :class:`CalibrationError` and a :class:`FileNotFoundError`)."""


# ---------------------------------------------------------------------- polynomials
def _polyval(coef: Tensor, x: Tensor) -> Tensor:
    """``coef[0] + coef[1] x + …`` by Horner's rule (coefficients in increasing powers)."""
    out = torch.full_like(x, 0.0) + coef[-1]
    for k in range(coef.shape[0] - 2, -1, -1):
        out = out * x + coef[k]
    return out


def _polyval_and_derivative(coef: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    value = torch.full_like(x, 0.0) + coef[-1]
    slope = torch.zeros_like(x)
    for k in range(coef.shape[0] - 2, -1, -1):
        slope = slope * x + value
        value = value * x + coef[k]
    return value, slope


def _field_of_view(pol: np.ndarray, corner_radius: float) -> tuple[float, float]:
    """``(max_radius, max_theta)``: the corner radius cut where θ(ρ) = atan2(f(ρ), ρ) stops increasing."""
    # d/dρ atan2(f, ρ) has the sign of h(ρ) = ρ f'(ρ) − f(ρ) = −a0 + Σ_{i≥2} (i − 1) a_i ρ^i
    h = np.array([-pol[0]] + [(i - 1) * a for i, a in enumerate(pol) if i >= 1])
    limit = corner_radius
    if len(h) > 1 and np.any(h[1:] != 0):
        roots = np.polynomial.polynomial.polyroots(h)
        real = roots[(np.abs(roots.imag) <= 1e-9 * np.abs(roots)) & (roots.real > 0)].real
        if real.size:
            limit = min(limit, float(real.min()))
    theta = math.atan2(float(np.polynomial.polynomial.polyval(limit, pol)), limit)
    return limit, theta


def fit_invpol(pol: Sequence[float], max_radius: float, tolerance: float = 0.01, max_degree: int = 24) -> np.ndarray:
    """Fit OCamCalib's inverse polynomial ``ρ(θ)`` (coefficients in increasing powers of θ).

    ``pol`` is the direct polynomial (increasing powers of ρ, ``pol[0] < 0``); the fit
    covers ``0 ≤ ρ ≤ max_radius``, θ from −π/2 to the elevation at ``max_radius``. Like
    OCamCalib's ``findinvpoly`` it returns the lowest degree whose largest error is at most
    ``tolerance`` pixels (else the most accurate fit up to ``max_degree``).
    """
    pol = np.asarray(pol, dtype=np.float64)
    if not math.isfinite(max_radius) or max_radius <= 0:
        raise ValueError(f"max_radius must be a positive number of pixels, got {max_radius}")
    rho = np.linspace(0.0, max_radius, 4001)
    theta = np.arctan2(np.polynomial.polynomial.polyval(rho, pol), rho)
    if np.any(np.diff(theta) < 0):
        raise CalibrationError(f"pol does not give a ray elevation that grows with the radius up to {max_radius:g} px")
    best, best_err = None, math.inf
    for degree in range(2, max_degree + 1):
        coef = np.polynomial.Polynomial.fit(theta, rho, degree).convert().coef
        err = float(np.abs(np.polynomial.polynomial.polyval(theta, coef) - rho).max())
        if err < best_err:
            best, best_err = coef, err
        if err <= tolerance:
            break
    return np.asarray(best, dtype=np.float64)


# ---------------------------------------------------------------------- parameter checks
def _as_vector(value, name: str, min_length: int = 1) -> np.ndarray:
    try:
        arr = np.asarray(value.detach().cpu() if isinstance(value, Tensor) else value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CalibrationError(f"{name} must be a sequence of numbers, got {value!r}") from None
    if arr.size < min_length:
        raise CalibrationError(f"{name} must hold at least {min_length} number(s), got {arr.size}")
    if not np.isfinite(arr).all():
        raise CalibrationError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _as_number(value, name: str) -> float:
    arr = _as_vector(value, name)
    if arr.size != 1:
        raise CalibrationError(f"{name} must be one number, got {arr.tolist()}")
    return float(arr[0])


def _as_size(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or value != int(value) or value <= 0:
        raise CalibrationError(f"{name} must be a positive integer number of pixels, got {value!r}")
    return int(value)


def _as_pose(value, dtype: torch.dtype, device) -> Tensor:
    if value is None:
        return look_down_pose(1.0, dtype).to(device=device)
    pose = torch.as_tensor(_as_vector(value, "camera_from_world", 16), dtype=dtype, device=device)
    if pose.numel() != 16:
        raise CalibrationError(f"camera_from_world must be 4x4, got {pose.numel()} numbers")
    pose = pose.reshape(4, 4)
    _check_pose(pose)
    return pose


# ---------------------------------------------------------------------- the camera
@dataclass
class OCamCamera(PosedCamera):
    """A central omnidirectional camera with Scaramuzza's OCamCalib model (see the module docstring).

    Build one with :meth:`from_ocamcalib` or :meth:`load`; the fields are:

    Attributes:
        pol: (n,) direct polynomial ``f(ρ)``, increasing powers (OCamCalib's ``ss``).
        invpol: (m,) inverse polynomial ``ρ(θ)``, increasing powers.
        distortion_center: (2,) the centre ``(u, v)`` = OCamCalib's ``(yc, xc)``.
        affine: (3,) OCamCalib's ``(c, d, e)``.
        image_size: ``(width, height)`` in pixels.
        camera_from_world: (4, 4) rigid pose (:mod:`omnidrl.camera` frames).
        max_radius: the largest radius ρ (pixels, ``x', y'`` plane) the model is used for.
        max_theta: the OCamCalib elevation θ at ``max_radius`` (radians).

    Tensors share one dtype and device (:meth:`to` moves them); methods broadcast over any
    leading shape of their point arguments, like :class:`~omnidrl.camera.UnifiedCamera`.

    >>> cam = OCamCamera.from_ocamcalib([-100.0, 0.0, 0.002], None, xc=99.5, yc=149.5, width=300, height=200)
    >>> cam.project(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).tolist()
    [149.5, 99.5]
    """

    pol: Tensor
    invpol: Tensor
    distortion_center: Tensor
    affine: Tensor
    image_size: tuple[int, int]
    camera_from_world: Tensor
    max_radius: float
    max_theta: float

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_ocamcalib(
        cls,
        pol: Sequence[float],
        invpol: Sequence[float] | None,
        *,
        xc: float,
        yc: float,
        width: int,
        height: int,
        c: float = 1.0,
        d: float = 0.0,
        e: float = 0.0,
        camera_from_world=None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> "OCamCamera":
        """Build a camera from OCamCalib's parameters, named and ordered as in ``calib_results.txt``.

        Args:
            pol: direct polynomial ``a0, a1, …`` (``a0 < 0``).
            invpol: inverse polynomial ``p0, p1, …``, or None / empty to fit one (:func:`fit_invpol`).
            xc, yc: distortion centre, row and column, from 0 (C convention).
            width, height: image size in pixels.
            c, d, e: affine parameters (``c − d e > 0``).
            camera_from_world: (4, 4) rigid pose; :func:`~omnidrl.camera.look_down_pose` (1 m) if omitted.

        Sanity bounds (:class:`~omnidrl.camera.CalibrationError` naming the field otherwise):
        finite coefficients; ``|pol[0]|`` (the focal length at the centre) from 0.01 to 100
        times the larger image side; the centre within ``[-height, 2 height]`` (row) and
        ``[-width, 2 width]`` (column); ``0.1 <= c <= 10``, ``|d|, |e| <= 1``; the pose's
        translation at most 1000 m long.
        """
        pol_np = _as_vector(pol, "pol")
        if pol_np[0] >= 0:
            raise CalibrationError(
                f"pol[0] must be negative (OCamCalib's centre ray is (0, 0, pol[0]), along -Z), got {pol_np[0]}"
            )
        xc, yc = _as_number(xc, "xc"), _as_number(yc, "yc")
        c, d, e = _as_number(c, "c"), _as_number(d, "d"), _as_number(e, "e")
        if c - d * e <= 0:
            raise CalibrationError(f"the affine matrix [[c, d], [e, 1]] must have a positive determinant c - d*e, got {c - d * e}")
        width, height = _as_size(width, "width"), _as_size(height, "height")
        side = max(width, height)
        low, high = _MIN_FOCAL * side, _MAX_FOCAL * side
        if not low <= -pol_np[0] <= high:
            raise CalibrationError(
                f"pol[0] (minus the focal length at the centre) must satisfy {low:g} <= |pol[0]| <= {high:g} pixels "
                f"({_MIN_FOCAL:g} to {_MAX_FOCAL:g} times the larger image side {side}), got {pol_np[0]:g}"
            )
        for field, value, size, axis in (("xc", xc, height, "row"), ("yc", yc, width, "column")):
            if not -size <= value <= 2 * size:
                raise CalibrationError(f"the centre's {axis} {field} must lie in [{-size}, {2 * size}] (-1 to 2 image sides), got {value:g}")
        if not _MIN_STRETCH <= c <= _MAX_STRETCH or abs(d) > _MAX_SHEAR or abs(e) > _MAX_SHEAR:
            raise CalibrationError(
                f"the affine parameters must satisfy {_MIN_STRETCH:g} <= c <= {_MAX_STRETCH:g}, |d| <= {_MAX_SHEAR:g}, "
                f"|e| <= {_MAX_SHEAR:g}, got c={c:g}, d={d:g}, e={e:g}"
            )
        # farthest image corner (pixel edges) from the centre, in the x', y' plane
        inv = np.linalg.inv(np.array([[c, d], [e, 1.0]]))
        corners = np.array([[r, col] for r in (-0.5, height - 0.5) for col in (-0.5, width - 0.5)]) - [xc, yc]
        corner_radius = float(np.linalg.norm(corners @ inv.T, axis=1).max())
        max_radius, max_theta = _field_of_view(pol_np, corner_radius)
        if not max_radius > 0:
            raise CalibrationError(f"pol gives no usable field of view (max radius {max_radius})")
        inv_np = None if invpol is None else _as_vector(invpol, "invpol", 0)
        if inv_np is None or inv_np.size == 0:
            inv_np = fit_invpol(pol_np, max_radius)
        pose = _as_pose(camera_from_world, dtype, device)
        as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=pose.device)  # noqa: E731
        return cls(
            as_t(pol_np), as_t(inv_np), as_t([yc, xc]), as_t([c, d, e]), (width, height), pose, max_radius, max_theta
        )

    @classmethod
    def load(cls, path: str | os.PathLike, *, dtype: torch.dtype = torch.float64, device=None) -> "OCamCamera":
        """Read ``calib_results.txt`` (see :func:`load_ocam_calibration`)."""
        return load_ocam_calibration(path, dtype=dtype, device=device)

    def save(self, path: str | os.PathLike) -> None:
        """Write ``calib_results.txt`` atomically (see :func:`save_ocam_calibration`)."""
        save_ocam_calibration(path, self)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "OCamCamera":
        """A copy with parameters on ``device`` and of ``dtype``."""
        conv = lambda t: t.to(device=device, dtype=dtype or t.dtype)  # noqa: E731
        return OCamCamera(
            conv(self.pol), conv(self.invpol), conv(self.distortion_center), conv(self.affine),
            self.image_size, conv(self.camera_from_world), self.max_radius, self.max_theta,
        )

    def with_pose(self, camera_from_world) -> "OCamCamera":
        """A copy with another (4, 4) rigid pose, e.g. :func:`~omnidrl.camera.look_down_pose` at the rig's height."""
        camera = self.to()
        camera.camera_from_world = _as_pose(camera_from_world, self.dtype, self.device)
        return camera

    def scaled(self, factor: float) -> "OCamCamera":
        """The same camera for images resized by ``factor`` (sizes rounded; pixel centres kept).

        Pixel ``(u, v)`` goes to ``(sx (u + 0.5) − 0.5, sy (v + 0.5) − 0.5)`` with the
        actual per-axis factors ``sx = new width / width``, ``sy = new height / height``.
        """
        if not isinstance(factor, (int, float)) or isinstance(factor, bool) or not math.isfinite(factor) or factor <= 0:
            raise ValueError(f"factor must be a positive number, got {factor!r}")
        p = self.to_ocamcalib()
        width, height = max(1, round(p["width"] * factor)), max(1, round(p["height"] * factor))
        sx, sy = width / p["width"], height / p["height"]
        # ρ scales by sx; rows additionally by sy / sx through the affine matrix
        pol = p["pol"] * sx ** (1.0 - np.arange(len(p["pol"])))
        return OCamCamera.from_ocamcalib(
            pol, p["invpol"] * sx, xc=sy * (p["xc"] + 0.5) - 0.5, yc=sx * (p["yc"] + 0.5) - 0.5,
            c=p["c"] * sy / sx, d=p["d"] * sy / sx, e=p["e"], width=width, height=height,
            camera_from_world=self.camera_from_world, dtype=self.dtype, device=self.device,
        )

    def to_ocamcalib(self) -> dict:
        """OCamCalib's parameters: ``pol``, ``invpol`` (numpy float64), ``xc``, ``yc``, ``c``, ``d``, ``e``,
        ``width``, ``height``, and ``camera_from_world`` (4×4 numpy float64)."""
        u0, v0 = self.distortion_center.detach().cpu().double().tolist()
        c, d, e = self.affine.detach().cpu().double().tolist()
        return {
            "pol": self.pol.detach().cpu().double().numpy(),
            "invpol": self.invpol.detach().cpu().double().numpy(),
            "xc": v0, "yc": u0, "c": c, "d": d, "e": e,
            "width": self.image_size[0], "height": self.image_size[1],
            "camera_from_world": self.camera_from_world.detach().cpu().double().numpy(),
        }

    @property
    def dtype(self) -> torch.dtype:
        return self.pol.dtype

    @property
    def device(self) -> torch.device:
        return self.pol.device

    # ------------------------------------------------------------------ projection
    def elevation(self, points: Tensor) -> Tensor:
        """OCamCalib's θ = atan(Z / √(X² + Y²)) ``(...)`` of camera frame points ``(..., 3)``, in [−π/2, π/2].

        In the camera frame (z = −Z) that is ``atan2(−z, √(x² + y²))``: −π/2 along the
        mirror axis, 0 perpendicular to it.
        """
        _check_points(points, 3, "points")
        return torch.atan2(-points[..., 2], torch.hypot(points[..., 0], points[..., 1]))

    def project(self, points: Tensor, exact: bool = True) -> Tensor:
        """Camera frame points ``(..., 3)`` to pixels ``(..., 2)`` (see :mod:`omnidrl.camera`).

        ``exact`` refines invpol's radius on ``pol`` (Newton), making this the inverse of
        :meth:`unproject`; ``exact=False`` is OCamCalib's ``world2cam``. Points that cannot
        be imaged (see :meth:`visible`) give meaningless (finite) pixels: their elevation
        is clamped to the field's limit.
        """
        _check_points(points, 3, "points")
        X, Y = points[..., 1], points[..., 0]  # OCamCalib's row and column axes
        norm = torch.hypot(X, Y)
        theta = torch.atan2(-points[..., 2], norm).clamp(max=self.max_theta)
        rho = _polyval(self.invpol.to(points), theta)
        if exact:
            cos, sin = torch.cos(theta), torch.sin(theta)
            pol = self.pol.to(points)
            for _ in range(_NEWTON_STEPS):
                f, df = _polyval_and_derivative(pol, rho)
                rho = (rho - (f * cos - rho * sin) / (df * cos - sin)).clamp(0.0, self.max_radius)
        scale = rho / torch.where(norm > 0, norm, torch.ones_like(norm))
        x, y = X * scale, Y * scale
        c, d, e = self.affine.to(points).unbind()
        u0, v0 = self.distortion_center.to(points).unbind()
        return torch.stack((e * x + y + u0, c * x + d * y + v0), dim=-1)

    def visible(self, points: Tensor) -> Tensor:
        """Bool ``(...)``: whether camera frame points ``(..., 3)`` are imaged by the model.

        A point is imaged when its elevation (:meth:`elevation`) is at most
        :attr:`max_theta`, the limit of the polynomials' validity (whether it falls inside
        the image is not tested, as for :class:`~omnidrl.camera.UnifiedCamera`).
        """
        _check_points(points, 3, "points")
        r = torch.linalg.vector_norm(points, dim=-1)
        return (self.elevation(points) <= self.max_theta) & (r > 0) & torch.isfinite(points).all(-1)

    def unproject(self, pixels: Tensor) -> Tensor:
        """Pixels ``(..., 2)`` to unit rays ``(..., 3)`` in the camera frame (OCamCalib's ``cam2world``).

        Closed form; pixels farther from the centre than :attr:`max_radius` give NaN.
        """
        _check_points(pixels, 2, "pixels")
        c, d, e = self.affine.to(pixels).unbind()
        u0, v0 = self.distortion_center.to(pixels).unbind()
        dr, dc = pixels[..., 1] - v0, pixels[..., 0] - u0
        inv_det = 1.0 / (c - d * e)
        xp = inv_det * (dr - d * dc)
        yp = inv_det * (c * dc - e * dr)
        rho = torch.hypot(xp, yp)
        zp = _polyval(self.pol.to(pixels), rho)
        rays = torch.stack((yp, xp, -zp), dim=-1)
        rays = rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True)
        inside = rho <= self.max_radius * (1 + _UNPROJECT_SLACK)
        return torch.where(inside[..., None], rays, torch.full_like(rays, math.nan))

# ---------------------------------------------------------------------- calib_results.txt
_SECTIONS = ("pol", "invpol", "center", "affine", "image size")


def _header_kind(header: str) -> str | None:
    """The section a comment line announces, from OCamCalib's header texts."""
    text = header.lower()
    if _POSE_HEADER in text:
        return "pose"
    if "inverse" in text or "invpol" in text or "world2cam" in text:
        return "invpol"
    if "direct" in text or "cam2world" in text:
        return "pol"
    if "center" in text or "centre" in text:
        return "center"
    if "affine" in text:
        return "affine"
    if "size" in text:
        return "image size"
    return None


def _numbers(path: Path, lineno: int, tokens: list[str], field: str) -> list[float]:
    values = []
    for tok in tokens:
        try:
            value = float(tok)
        except ValueError:
            raise CalibrationError(f"{path}: line {lineno}: {field} holds {tok!r}, not a number") from None
        if not math.isfinite(value):
            raise CalibrationError(f"{path}: line {lineno}: {field} must be finite, got {tok!r}")
        values.append(value)
    return values


def _counted(path: Path, lineno: int, tokens: list[str], field: str, allow_empty: bool) -> list[float]:
    """A length-prefixed list ``n a0 … a(n-1)``."""
    values = _numbers(path, lineno, tokens, field)
    n = values[0]
    if n != int(n) or n < (0 if allow_empty else 1):
        raise CalibrationError(
            f"{path}: line {lineno}: {field} must start with its number of coefficients "
            f"(an integer >= {0 if allow_empty else 1}), got {tokens[0]!r}"
        )
    if len(values) - 1 != int(n):
        raise CalibrationError(f"{path}: line {lineno}: {field} declares {int(n)} coefficients but holds {len(values) - 1}")
    return values[1:]


def _looks_counted(tokens: list[str]) -> bool:
    try:
        n = float(tokens[0])
    except ValueError:
        return False
    return n == int(n) and n >= 0 and len(tokens) == int(n) + 1


def load_ocam_calibration(path: str | os.PathLike, *, dtype: torch.dtype = torch.float64, device=None) -> OCamCamera:
    """Read an OCamCalib ``calib_results.txt`` (format in the module docstring).

    Raises :class:`CalibrationFileNotFoundError` for a missing file and
    :class:`~omnidrl.camera.CalibrationError` naming the file, line and field when a
    section is missing or holds too few, too many or invalid numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationFileNotFoundError(f"calibration file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{path}: not an OCamCalib text file ({exc})") from None
    entries: list[tuple[int, list[str], str | None]] = []  # (line number, tokens, section its header announces)
    header: str | None = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            header = _header_kind(stripped)
            continue
        entries.append((lineno, stripped.split(), header))
        header = None

    values: dict[str, tuple[int, list[str]]] = {}
    pose = None
    k = 0
    for name in _SECTIONS:
        if name == "invpol" and k < len(entries):
            announced = entries[k][2]
            if announced not in (None, "invpol") or (announced is None and not _looks_counted(entries[k][1])):
                continue  # no inverse polynomial in this file: it is fitted
        if k >= len(entries):
            last = entries[-1][0] if entries else 0
            raise CalibrationError(f"{path}: missing the {name} section (the file ends at line {last})")
        values[name] = entries[k][:2]
        k += 1
    for lineno, tokens, announced in entries[k:]:
        if announced == "pose":
            numbers = _numbers(path, lineno, tokens, "camera_from_world")
            if len(numbers) != 16:
                raise CalibrationError(f"{path}: line {lineno}: camera_from_world must hold 16 numbers (4x4, row by row), got {len(numbers)}")
            pose = np.array(numbers).reshape(4, 4)

    def fixed(name: str, count: int, fields: str) -> list[float]:
        lineno, tokens = values[name]
        numbers = _numbers(path, lineno, tokens, name)
        if len(numbers) != count:
            raise CalibrationError(f"{path}: line {lineno}: the {name} section must hold {count} numbers ({fields}), got {len(numbers)}")
        return numbers

    pol = _counted(path, *values["pol"], "pol", allow_empty=False)
    invpol = _counted(path, *values["invpol"], "invpol", allow_empty=True) if "invpol" in values else None
    xc, yc = fixed("center", 2, "row xc, column yc")
    c, d, e = fixed("affine", 3, "c d e")
    height, width = fixed("image size", 2, "height width")
    if height != int(height) or width != int(width) or height <= 0 or width <= 0:
        raise CalibrationError(
            f"{path}: line {values['image size'][0]}: the image size must be positive integers 'height width', "
            f"got {' '.join(values['image size'][1])}"
        )
    try:
        return OCamCamera.from_ocamcalib(
            pol, invpol, xc=xc, yc=yc, c=c, d=d, e=e, width=int(width), height=int(height),
            camera_from_world=pose, dtype=dtype, device=device,
        )
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from None


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def save_ocam_calibration(path: str | os.PathLike, camera: OCamCamera) -> None:
    """Write ``camera`` as an OCamCalib ``calib_results.txt``, atomically.

    The sections and headers are OCamCalib's, numbers in full precision (``repr``), and a
    ``#camera_from_world`` section follows (see the module docstring), so
    :func:`load_ocam_calibration` gives back the same camera.
    """
    if not isinstance(camera, OCamCamera):
        raise TypeError(f"camera must be an OCamCamera, got {type(camera).__name__}")
    p = camera.to_ocamcalib()
    text = (
        "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). These are used by cam2world\n\n"
        f"{len(p['pol'])} {_fmt(p['pol'])}\n\n"
        "#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). These are used by world2cam\n\n"
        f"{len(p['invpol'])} {_fmt(p['invpol'])}\n\n"
        '#center: "row" and "column", starting from 0 (C convention)\n\n'
        f"{_fmt((p['xc'], p['yc']))}\n\n"
        '#affine parameters "c", "d", "e"\n\n'
        f"{_fmt((p['c'], p['d'], p['e']))}\n\n"
        '#image size: "height" and "width"\n\n'
        f"{p['height']} {p['width']}\n\n"
        f"#{_POSE_HEADER}: 4x4 rigid transform x_cam = R x_world + t, row by row "
        "(omnidrl camera frame; not read by OCamCalib)\n\n"
        f"{_fmt(p['camera_from_world'].reshape(-1))}\n"
    )
    atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"), suffix=".txt")


def load_camera(path: str | os.PathLike, *, dtype: torch.dtype = torch.float64, device=None) -> "UnifiedCamera | OCamCamera":
    """A camera from a calibration file, by extension.

    ``.txt``: OCamCalib's ``calib_results.txt`` (:func:`load_ocam_calibration`, an
    :class:`OCamCamera`); ``.yaml`` / ``.yml``: OpenCV omnidir FileStorage
    (:func:`omnidrl.camera.load_calibration`, a :class:`~omnidrl.camera.UnifiedCamera`).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".txt":
        return load_ocam_calibration(path, dtype=dtype, device=device)
    if suffix in (".yaml", ".yml"):
        return load_calibration(path, dtype=dtype, device=device)
    raise CalibrationError(f"{path}: unknown calibration format {suffix!r} (expected .txt for OCamCalib, .yaml or .yml for OpenCV omnidir)")
