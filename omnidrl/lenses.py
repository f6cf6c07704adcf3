"""Fisheye lens laws and OCamCalib cameras built from an image circle.

Frames and pixel conventions are those of :mod:`omnidrl.camera`; the camera model is
:class:`omnidrl.ocam.OCamCamera`.

Lens laws
---------
A fisheye images the ray at angle θ from its optical axis at the radius ``r`` (pixels)
from the image centre, with the focal length ``f`` (pixels):

==============  =====================  =========================
``lens``        r(θ)                   θ(r)
==============  =====================  =========================
equidistant     f θ                    r / f
equisolid       2 f sin(θ / 2)         2 asin(r / (2 f))
stereographic   2 f tan(θ / 2)         2 atan(r / (2 f))
==============  =====================  =========================

An *image circle* is the disc a fisheye fills: centre ``(u, v)``, radius ``R`` pixels and
the full angle ``fov_deg`` it spans, so that ``r(fov / 2) = R`` fixes ``f``.

From a lens law to OCamCalib
----------------------------
OCamCalib's ray of a pixel at radius ρ is ``(x', y', f(ρ))`` (see :mod:`omnidrl.ocam`); its
angle from the optical axis (the camera z axis, ``z = −Z``) is ``θ = atan2(ρ, −f(ρ))``, so
the lens law needs ``f(ρ) = −ρ / tan θ(ρ)``, an even function of ρ (``θ(ρ)`` is odd) with
``f(0) = −f_lens``. :func:`image_circle_camera` fits ``f`` with even powers of ρ, by least
squares in normalised units ``x = ρ / R`` (``f(ρ) / R = Σ c_k x^(2k)``, so
``a_(2k) = c_k R^(1 − 2k)``): in pixel units the Vandermonde matrix spans dozens of orders
of magnitude and the fit fails. The degree grows until the ray angle is within
``tolerance`` radians of the lens law over the circle and a margin beyond it.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch

from .camera import look_down_pose
from .ocam import OCamCamera, fit_invpol

__all__ = ["LENS_LAWS", "lens_radius", "lens_angle", "circle_focal", "image_circle_camera"]

LENS_LAWS = ("equidistant", "equisolid", "stereographic")
_FIT_MARGIN_DEG = 10.0  # the fit covers the circle and rays this much beyond it
_MAX_HALF_ANGLE_DEG = 125.0


def _check_lens(lens: str) -> None:
    if lens not in LENS_LAWS:
        raise ValueError(f"lens must be one of {LENS_LAWS}, got {lens!r}")


def lens_radius(lens: str, theta, focal: float):
    """Image radius (pixels) of rays at ``theta`` radians from the optical axis (numbers or arrays)."""
    _check_lens(lens)
    theta = np.asarray(theta, dtype=np.float64)
    if lens == "equidistant":
        return focal * theta
    if lens == "equisolid":
        return 2 * focal * np.sin(theta / 2)
    return 2 * focal * np.tan(theta / 2)


def lens_angle(lens: str, radius, focal: float):
    """Angle from the optical axis (radians) of the rays imaged at ``radius`` pixels (the inverse of :func:`lens_radius`)."""
    _check_lens(lens)
    radius = np.asarray(radius, dtype=np.float64)
    if lens == "equidistant":
        return radius / focal
    if lens == "equisolid":
        return 2 * np.arcsin(np.clip(radius / (2 * focal), -1.0, 1.0))
    return 2 * np.arctan(radius / (2 * focal))


def circle_focal(lens: str, radius: float, fov_deg: float) -> float:
    """The focal length (pixels) that images the rays ``fov_deg / 2`` off-axis at ``radius`` pixels."""
    _check_lens(lens)
    return float(radius / lens_radius(lens, math.radians(fov_deg) / 2, 1.0))


def _positive(value, name: str) -> float:
    if not isinstance(value, numbers.Real) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def image_circle_camera(
    center: tuple[float, float],
    radius: float,
    fov_deg: float,
    lens: str = "equidistant",
    image_size: int | tuple[int, int] = 640,
    height: float = 2.8,
    *,
    tolerance: float = 1e-5,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> OCamCamera:
    """An OCamCalib camera from a fisheye's image circle, looking straight down from ``height`` metres.

    Args:
        center: the circle's centre ``(u, v)`` in pixels (:mod:`omnidrl.camera` convention).
        radius: the circle's radius in pixels.
        fov_deg: the full angle the circle spans, degrees (e.g. 180 or 190; below 250).
        lens: one of :data:`LENS_LAWS`.
        image_size: image side in pixels, or ``(width, height)``.
        height: the viewpoint's height above the floor (:func:`~omnidrl.camera.look_down_pose`).
        tolerance: largest ray angle error of the fitted polynomial, radians.

    The direct polynomial is fitted to the lens law as the module docstring says (up to
    ``fov_deg / 2 + 10°``, less where equisolid lenses end), its inverse by
    :func:`omnidrl.ocam.fit_invpol` over the same radii. The ray at angle θ from the axis images at
    ``center + r(θ) (cos φ, sin φ)``; a floor point at horizontal distance d from the
    point below the camera images at radius ``r(atan(d / height))``.

    >>> cam = image_circle_camera((319.5, 319.5), 320.0, 180.0, "equidistant", 640, 2.5)
    >>> [round(x, 6) for x in cam.project_world(torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)).tolist()]
    [319.5, 319.5]
    """
    _check_lens(lens)
    if not isinstance(center, (tuple, list)) or len(center) != 2 or not all(
        isinstance(c, numbers.Real) and not isinstance(c, bool) and math.isfinite(c) for c in center
    ):
        raise ValueError(f"center must be a (u, v) pair of pixels, got {center!r}")
    radius = _positive(radius, "radius")
    fov = _positive(fov_deg, "fov_deg")
    if not fov < 2 * _MAX_HALF_ANGLE_DEG:
        raise ValueError(f"fov_deg must be below {2 * _MAX_HALF_ANGLE_DEG}, got {fov_deg!r}")
    size = (image_size, image_size) if isinstance(image_size, numbers.Integral) else tuple(image_size)
    if len(size) != 2 or not all(isinstance(s, numbers.Integral) and not isinstance(s, bool) and s >= 16 for s in size):
        raise ValueError(f"image_size must be an integer >= 16 or a (width, height) pair of them, got {image_size!r}")
    height = _positive(height, "height")
    tolerance = _positive(tolerance, "tolerance")

    focal = circle_focal(lens, radius, fov)
    top = math.radians(min(fov / 2 + _FIT_MARGIN_DEG, _MAX_HALF_ANGLE_DEG))
    if lens == "equisolid":
        top = min(top, math.radians(170.0))
    x = np.linspace(0.0, float(lens_radius(lens, top, focal)) / radius, 2001)  # ρ / R
    theta = lens_angle(lens, x * radius, focal)
    # f(ρ) / R = -(ρ / R) / tan θ, continued to -f_lens / R at the centre
    target = np.empty_like(x)
    target[0] = -focal / radius
    target[1:] = -x[1:] / np.tan(theta[1:])
    best, best_err = None, math.inf
    for terms in range(2, 12):  # even powers x^0 … x^(2 terms - 2)
        basis = x[:, None] ** (2 * np.arange(terms))[None]
        coef = np.linalg.lstsq(basis, target, rcond=None)[0]
        err = float(np.abs(np.arctan2(x, -(basis @ coef)) - theta).max())
        if err < best_err:
            best, best_err = coef, err
        if err <= tolerance:
            break
    pol = np.zeros(2 * len(best) - 1)
    pol[0::2] = best * radius ** (1.0 - 2 * np.arange(len(best)))
    u0, v0 = float(center[0]), float(center[1])
    # the inverse polynomial over the lens law's range (beyond it, far outside the circle, the
    # direct polynomial is extrapolated; projection refines invpol's radius on it anyway)
    invpol = fit_invpol(pol, float(x[-1]) * radius)
    return OCamCamera.from_ocamcalib(
        pol, invpol, xc=v0, yc=u0, width=int(size[0]), height=int(size[1]),
        camera_from_world=look_down_pose(height, dtype), dtype=dtype, device=device,
    )
