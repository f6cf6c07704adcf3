"""Two non-learned baselines, scored with the paper's metrics: HOG people detection and exhaustive search.

Frames, pixels and boxes ``(ρ, β, z, w, h)`` are those of :mod:`omnidrl.camera` and
:mod:`omnidrl.geometry`; panorama coordinates those of :mod:`omnidrl.data.unwarp`. Both
baselines return one world box per image (the paper's protocol: the detection is one box),
scored exactly like the agent's boxes (:func:`match_people`, :func:`baseline_metrics`).

From a pixel rectangle to a world box
-------------------------------------
A detector gives rectangles in some image; to score them like the agent's boxes each one is
turned into a box standing on the floor. The rule is one for every image kind: **the box
is the floor-standing box whose image has the same azimuth range and the same elevation
range as the rectangle.** Seen from the viewpoint, a box covers azimuths
``β ± atan(w / 2ρ)`` and ``ζ = tan(elevation)`` from ``ζ_bottom`` (its feet) to ``ζ_top`` (its
head), so with ``H`` the viewpoint's height above the floor (:func:`box_from_extents`):

- ``β`` is the middle of the azimuth range and its span ``Δβ`` gives ``w = 2 ρ tan(Δβ / 2)``;
- the lowest direction is the feet, on the floor: ``ρ = H / (−ζ_bottom)`` (the bottom edge's
  nearest point, its centre, is the lowest point of a box's image);
- the highest direction is the head: ``h = H + ζ_top ρ`` when it looks upwards (the top
  edge's centre is highest), ``h = H + ζ_top ρ / cos(Δβ / 2)`` when it looks downwards (the
  top corners are highest).

This exactly inverts :meth:`omnidrl.data.unwarp.Unwarper.box_to_panorama`: the panorama
rectangle of a box maps back to that box (:func:`panorama_rect_to_box`). A rectangle whose
lowest direction is at or above the horizon cannot stand on the floor, and one spanning
``max_span`` or more of azimuth (e.g. around the image centre) fits no box: both give no
box (``valid`` False).

*Panorama* (:func:`panorama_rect_to_box`): the rectangle's columns are azimuths and its rows
ζ values, so the extents are read off its edges: the left and right columns give
``β`` and ``Δβ``, the bottom row the feet (ρ), the top row the head (h).

*Distorted image* (:func:`box_from_pixels`, :func:`image_rect_to_box`): in a look-down
catadioptric image a person lies along a radius, feet towards the image centre and head
outwards; an axis-aligned rectangle fits that badly except where the radius is vertical.
The rectangle's boundary is sampled densely, every sample is unprojected to its ray, and
the extents are taken over those rays: the sample nearest the image centre (the lowest
ray) gives the feet, the farthest the head, the extreme azimuths the width. This is the
box whose panorama rectangle encloses the rectangle's image in the panorama. (For a
look-down camera elevation grows with the distance from the image centre, so on a convex
region the extremes lie on the boundary; a rectangle holding the image centre spans the
whole circle and is refused.)

HOG baseline
------------
:class:`HOGBaseline` runs OpenCV's Dalal–Triggs people detector
(``cv2.HOGDescriptor_getDefaultPeopleDetector``, ``detectMultiScale``) in one of three
modes: ``"distorted"`` (the omnidirectional image as it is), ``"rotated"`` (the image turned
about the principal point in ``rotations`` steps, so that each sector's radius points up and
its people stand upright, the upper middle of each turned image searched) and
``"panorama"`` (the image unwarped to a cylindrical panorama with square pixels,
:func:`square_panorama`, tiled past the seam). The detector's 64 × 128 window holds a person
with about 16 pixels of margin on each side (Dalal & Triggs' training windows), so a
window is shrunk by :attr:`HOGSettings.margin` before it is mapped to a box. The image's
detection is the highest-scoring window (SVM score) that maps to a box within
:class:`BoxLimits` (the environment's ranges of ρ, w and h).

Exhaustive search
-----------------
:class:`ExhaustiveSearch` scores every box of a dense grid (:class:`GridSpec`,
:func:`exhaustive_grid`) with the multi-task network's classification branch on the box's
crop (the environment's own crop, so exactly what the agent's classifier sees) and returns
the best box. Boxes are scored by the logit margin ``logit(pedestrian) − logit(none)``,
which orders boxes as P(pedestrian) does without float32 saturation ties at P = 1.

Scoring
-------
:func:`match_people` gives each detection the paper's IoU (the environment's
:func:`~omnidrl.geometry.box_overlap`) with the person it overlaps most (the nearest one on
the floor when it overlaps nobody, for the position errors). :func:`baseline_metrics` reads
each image as one run of the test protocol that triggers on its detection (an image without
a detection is a miss), so ``correct_pct`` (IoU ≥ τ = 0.6, as for the agent), ``avg_iou``,
``rmse_rho``, ``rmse_beta`` mean what they mean for the agent; ``overlap_pct`` adds the
looser rule "the detection overlaps the person" (IoU > 0); ``avg_steps`` is NaN (not a
sequential search) and ``net_evals_per_image`` counts HOG windows or classifier crops.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from .camera import CameraModel
from .data.unwarp import Unwarper
from .evaluation import RunRecords, detection_metrics
from .geometry import box_overlap

__all__ = [
    "box_from_extents",
    "panorama_rect_to_box",
    "box_from_pixels",
    "rect_boundary",
    "image_rect_to_box",
    "square_panorama",
    "HOGSettings",
    "hog_level_sizes",
    "hog_window_count",
    "hog_detect",
    "BoxLimits",
    "HOGBaseline",
    "Detection",
    "GridSpec",
    "exhaustive_grid",
    "exhaustive_search",
    "ExhaustiveSearch",
    "match_people",
    "baseline_metrics",
]

DEFAULT_MAX_SPAN = math.radians(150.0)  # the environment's widest box (OmniDetectionEnv.max_angular_width)


# ---------------------------------------------------------------------- rectangle -> world box
def _eye_height(camera: CameraModel, floor_z: float) -> float:
    """The viewpoint's height above the floor; the viewpoint must lie on the world Z axis."""
    c = camera.center.double()
    if float(torch.hypot(c[0], c[1])) > 1e-6:
        raise ValueError(f"the camera's viewpoint {c.tolist()} is not on the world Z axis: boxes are cylindrical around it")
    height = float(c[2]) - float(floor_z)
    if height <= 0:
        raise ValueError(f"the viewpoint (z = {float(c[2])}) must be above the floor (floor_z = {floor_z})")
    return height


def box_from_extents(
    beta_left: Tensor,
    span: Tensor,
    zeta_top: Tensor,
    zeta_bottom: Tensor,
    eye_height: float,
    floor_z: float = 0.0,
    max_span: float = DEFAULT_MAX_SPAN,
) -> tuple[Tensor, Tensor]:
    """The floor-standing boxes whose images cover these direction ranges (module docstring).

    Args:
        beta_left: ``(...)`` the larger azimuth of the range (the β⁺ side), radians.
        span: ``(...)`` the azimuth span ``Δβ`` (≥ 0), radians.
        zeta_top, zeta_bottom: ``(...)`` ``tan(elevation)`` of the highest and lowest direction.
        eye_height: the viewpoint's height ``H`` above the floor, metres.
        floor_z: the floor's z (the boxes' z).
        max_span: spans at or above this fit no box.

    Returns:
        ``boxes (..., 5)`` and ``valid (...)``; invalid entries hold a harmless placeholder
        box ``(1, β, z, 0.5, 1)``.
    """
    span = torch.as_tensor(span)
    valid = (zeta_bottom < 0) & (span > 0) & (span < max_span) & torch.isfinite(zeta_top) & torch.isfinite(zeta_bottom)
    valid = valid & torch.isfinite(beta_left) & torch.isfinite(span)
    safe_bottom = torch.where(valid, zeta_bottom, torch.full_like(zeta_bottom, -1.0))
    safe_span = torch.where(valid, span, torch.full_like(span, 0.5))
    rho = eye_height / (-safe_bottom)
    half = safe_span / 2
    w = 2 * rho * torch.tan(half)
    reach = torch.where(zeta_top >= 0, rho, rho / torch.cos(half))
    h = eye_height + zeta_top * reach
    valid = valid & (h > 0)
    beta = beta_left - half
    beta = torch.atan2(torch.sin(beta), torch.cos(beta))
    one = torch.ones_like(rho)
    box = torch.stack((rho, beta, torch.full_like(rho, float(floor_z)), w, h), dim=-1)
    placeholder = torch.stack((one, torch.nan_to_num(beta), torch.full_like(rho, float(floor_z)), 0.5 * one, one), dim=-1)
    return torch.where(valid[..., None], box, placeholder), valid


def panorama_rect_to_box(unwarper: Unwarper, rect: Tensor, floor_z: float = 0.0, max_span: float = DEFAULT_MAX_SPAN) -> tuple[Tensor, Tensor]:
    """World boxes ``(..., 5)`` and validity ``(...)`` of panorama rectangles ``(..., 4)`` = ``(u0, v0, u1, v1)``.

    Continuous coordinates as :meth:`Unwarper.box_to_panorama` gives them (a rectangle over
    columns 3..5 is ``u0 = 2.5, u1 = 5.5``; ``u`` may pass the seam). Columns give β and Δβ,
    the bottom row the feet on the floor (ρ), the top row the head (h); see the module
    docstring. The exact inverse of :meth:`Unwarper.box_to_panorama` for boxes on the floor.
    """
    if not isinstance(unwarper, Unwarper):
        raise TypeError(f"unwarper must be an Unwarper, got {type(unwarper).__name__}")
    if not isinstance(rect, Tensor) or rect.shape[-1:] != (4,) or not rect.is_floating_point():
        raise ValueError(f"rect must be a float tensor (..., 4) = (u0, v0, u1, v1), got {getattr(rect, 'shape', type(rect))}")
    u0, v0, u1, v1 = rect.unbind(-1)
    lo, hi = unwarper.elevation
    top, bottom = math.tan(hi), math.tan(lo)
    to_zeta = lambda v: top - (v + 0.5) * ((top - bottom) / unwarper.height)  # noqa: E731
    beta_left = math.pi - (u0 + 0.5) * (2 * math.pi / unwarper.width)
    span = (u1 - u0) * (2 * math.pi / unwarper.width)
    return box_from_extents(beta_left, span, to_zeta(v0), to_zeta(v1), _eye_height(unwarper.camera, floor_z), floor_z, max_span)


def box_from_pixels(
    camera: CameraModel,
    pixels: Tensor,
    floor_z: float = 0.0,
    max_span: float = DEFAULT_MAX_SPAN,
) -> tuple[Tensor, Tensor]:
    """The floor-standing box ``(..., 5)`` whose azimuth and elevation ranges are those of pixel sets ``(..., N, 2)``.

    Each pixel is unprojected to its world ray; pixels without a ray (outside the mirror's
    image) are ignored. The extents are taken over the remaining rays, azimuths relative to
    their circular mean (so a set across β = ±π is handled), and turned into a box by
    :func:`box_from_extents`. Returns the boxes and their validity ``(...)``; a set with
    fewer than two imaged pixels is invalid.
    """
    if not isinstance(pixels, Tensor) or pixels.ndim < 2 or pixels.shape[-1] != 2 or not pixels.is_floating_point():
        raise ValueError(f"pixels must be a float tensor (..., N, 2), got {getattr(pixels, 'shape', type(pixels))}")
    cam = camera.to(dtype=pixels.dtype, device=pixels.device)
    rays = cam.unproject(pixels)
    ok = torch.isfinite(rays).all(-1)
    rays = torch.nan_to_num(rays, nan=0.0)
    ok = ok & cam.visible(rays)
    d = cam.rays_to_world(rays)
    horiz = torch.hypot(d[..., 0], d[..., 1])
    ok = ok & (horiz > 1e-9)
    beta = torch.atan2(d[..., 1], d[..., 0])
    zeta = d[..., 2] / horiz.clamp_min(1e-12)
    okf = ok.to(pixels.dtype)
    mean = torch.atan2((torch.sin(beta) * okf).sum(-1), (torch.cos(beta) * okf).sum(-1))
    off = torch.remainder(beta - mean[..., None] + math.pi, 2 * math.pi) - math.pi
    big = torch.full_like(off, math.inf)
    off_max = torch.where(ok, off, -big).amax(-1)
    off_min = torch.where(ok, off, big).amin(-1)
    zeta_top = torch.where(ok, zeta, -big).amax(-1)
    zeta_bottom = torch.where(ok, zeta, big).amin(-1)
    enough = ok.sum(-1) >= 2
    span = torch.where(enough, off_max - off_min, torch.zeros_like(off_max))
    beta_left = torch.where(enough, mean + off_max, torch.zeros_like(mean))
    zeta_top = torch.where(enough, zeta_top, torch.zeros_like(zeta_top))
    zeta_bottom = torch.where(enough, zeta_bottom, torch.zeros_like(zeta_bottom))
    box, valid = box_from_extents(beta_left, span, zeta_top, zeta_bottom, _eye_height(cam, floor_z), floor_z, max_span)
    return box, valid & enough


def rect_boundary(rect: Tensor, samples: int = 17) -> Tensor:
    """Points ``(..., 4 * (samples - 1), 2)`` along the boundary of rectangles ``(..., 4)`` = ``(u0, v0, u1, v1)``."""
    if samples < 2:
        raise ValueError(f"samples must be >= 2, got {samples}")
    u0, v0, u1, v1 = rect.unbind(-1)
    corners = torch.stack(
        (torch.stack((u0, v0), -1), torch.stack((u1, v0), -1), torch.stack((u1, v1), -1), torch.stack((u0, v1), -1)), dim=-2
    )
    t = torch.linspace(0, 1, samples, dtype=rect.dtype, device=rect.device)[:-1, None]
    start, end = corners, corners.roll(-1, dims=-2)
    return (start[..., :, None, :] * (1 - t) + end[..., :, None, :] * t).flatten(-3, -2)


def image_rect_to_box(
    camera: CameraModel, rect: Tensor, samples: int = 17, floor_z: float = 0.0, max_span: float = DEFAULT_MAX_SPAN
) -> tuple[Tensor, Tensor]:
    """World boxes ``(..., 5)`` and validity of rectangles ``(..., 4)`` = ``(u0, v0, u1, v1)`` on the distorted image.

    The rectangle's boundary, ``samples`` points per side, goes through :func:`box_from_pixels`
    (module docstring: the lowest ray is the feet, the highest the head).
    """
    if not isinstance(rect, Tensor) or rect.shape[-1:] != (4,) or not rect.is_floating_point():
        raise ValueError(f"rect must be a float tensor (..., 4) = (u0, v0, u1, v1), got {getattr(rect, 'shape', type(rect))}")
    return box_from_pixels(camera, rect_boundary(rect, samples), floor_z, max_span)


def square_panorama(
    camera: CameraModel, width: int = 2048, elevation: tuple[float, float] = (math.radians(-65.0), math.radians(30.0))
) -> Unwarper:
    """An :class:`Unwarper` whose pixels are square on the cylinder (people keep their aspect ratio).

    A column is ``2π / width`` radians of azimuth, i.e. ``2π / width`` metres on the unit
    cylinder, and rows are linear in ``ζ`` (metres on that cylinder), so the height is
    ``width · (tan e_max − tan e_min) / 2π``. The default elevations hold people from
    0.6 m (feet) to the mirror's upper limit (30° in the synthetic datasets).
    """
    lo, hi = elevation
    height = max(2, round(width * (math.tan(hi) - math.tan(lo)) / (2 * math.pi)))
    return Unwarper(camera, width=width, height=height, elevation=elevation)


# ---------------------------------------------------------------------- HOG
@dataclass(frozen=True)
class HOGSettings:
    """Options of OpenCV's ``HOGDescriptor.detectMultiScale`` and of the window-to-person step.

    Attributes:
        win_stride: window step (x, y) in pixels at each pyramid level.
        padding: pixels (x, y) added around each level (windows may overhang the image).
        scale: the pyramid's scale step (> 1).
        hit_threshold: the SVM score a window needs.
        group_threshold: OpenCV's ``finalThreshold`` (grouping: windows needed per detection; 0: no grouping).
        margin: fractions (x, y) of the window trimmed on each side to get the person
            (Dalal & Triggs: 16 px of a 64 × 128 window: 0.25, 0.125).
        upscale: the image is enlarged by this factor before detection (the detector finds
            people of at least about 96 pixels); the distorted and rotated modes only.
    """

    win_stride: tuple[int, int] = (8, 8)
    padding: tuple[int, int] = (16, 16)
    scale: float = 1.05
    hit_threshold: float = 0.0
    group_threshold: float = 2.0
    margin: tuple[float, float] = (0.25, 0.125)
    upscale: float = 1.0

    def __post_init__(self) -> None:
        if len(self.win_stride) != 2 or min(self.win_stride) < 1:
            raise ValueError(f"win_stride must be two positive integers, got {self.win_stride}")
        if len(self.padding) != 2 or min(self.padding) < 0:
            raise ValueError(f"padding must be two non-negative integers, got {self.padding}")
        if not self.scale > 1:
            raise ValueError(f"scale must be > 1, got {self.scale}")
        if len(self.margin) != 2 or not all(0 <= m < 0.5 for m in self.margin):
            raise ValueError(f"margin must be two fractions in [0, 0.5), got {self.margin}")
        if not self.upscale > 0:
            raise ValueError(f"upscale must be > 0, got {self.upscale}")


_WIN = (64, 128)  # the default people detector's window (width, height)
_BLOCK_STRIDE = (8, 8)
_NLEVELS = 64


def hog_level_sizes(image_size: tuple[int, int], settings: HOGSettings) -> list[tuple[float, tuple[int, int]]]:
    """The pyramid of ``detectMultiScale``: ``(scale, (width, height))`` per level, as OpenCV builds it.

    Levels ``scale = s^k`` while the image shrunk to ``round(size / scale)`` still holds a
    window, at most 64 (``HOGDescriptor.nlevels``); at least one level.
    """
    w, h = image_size
    levels: list[float] = []
    scale = 1.0
    for _ in range(_NLEVELS):
        levels.append(scale)
        if _cv_round(w / scale) < _WIN[0] or _cv_round(h / scale) < _WIN[1]:
            break
        scale *= settings.scale
    else:
        levels.append(scale)  # the loop ran out: all nlevels levels are kept
    levels = levels[: max(len(levels) - 1, 1)]
    return [(s, (_cv_round(w / s), _cv_round(h / s))) for s in levels]


def _cv_round(x: float) -> int:
    return int(np.rint(x))  # cvRound: round half to even, like lrint


def _align(x: int, n: int) -> int:
    return (x + n - 1) // n * n


def hog_window_count(image_size: tuple[int, int], settings: HOGSettings) -> int:
    """The number of windows ``detectMultiScale`` scores on an image of ``(width, height)`` pixels.

    Per level (:func:`hog_level_sizes`): padding aligned to the cache stride
    ``gcd(win_stride, block_stride)``, then ``((W + 2p − 64) // sx + 1) × ((H + 2p − 128) // sy + 1)``
    windows (none when the padded level is smaller than a window), as in OpenCV's
    ``HOGDescriptor::detect``.
    """
    sx, sy = settings.win_stride
    px = _align(settings.padding[0], math.gcd(sx, _BLOCK_STRIDE[0]))
    py = _align(settings.padding[1], math.gcd(sy, _BLOCK_STRIDE[1]))
    total = 0
    for _, (w, h) in hog_level_sizes(image_size, settings):
        nx = (w + 2 * px - _WIN[0]) // sx + 1 if w + 2 * px >= _WIN[0] else 0
        ny = (h + 2 * py - _WIN[1]) // sy + 1 if h + 2 * py >= _WIN[1] else 0
        total += nx * ny
    return total


_HOG_CACHE: dict[str, object] = {}


def _people_detector():
    import cv2

    if "hog" not in _HOG_CACHE:
        hog = cv2.HOGDescriptor()
        hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
        _HOG_CACHE["hog"] = hog
    return _HOG_CACHE["hog"]


def hog_detect(image: np.ndarray, settings: HOGSettings = HOGSettings()) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's default people detector on one image ``(H, W)`` or ``(H, W, 3)`` uint8.

    Returns the detections as person rectangles ``(K, 4)`` float64 = ``(u0, v0, u1, v1)``
    in continuous pixel coordinates (the window shrunk by ``settings.margin``; a window over
    columns ``x .. x + w − 1`` spans ``x − 0.5 .. x + w − 0.5``) and their SVM scores ``(K,)``.
    Images smaller than one window give no detection.
    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"image must be a uint8 numpy array (H, W[, 3]), got {getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}")
    h, w = image.shape[:2]
    px, py = settings.padding
    if w + 2 * px < _WIN[0] or h + 2 * py < _WIN[1]:
        return np.zeros((0, 4)), np.zeros(0)
    hog = _people_detector()
    rects, weights = hog.detectMultiScale(
        np.ascontiguousarray(image), hitThreshold=settings.hit_threshold, winStride=tuple(settings.win_stride),
        padding=tuple(settings.padding), scale=settings.scale, groupThreshold=settings.group_threshold,
    )
    if len(rects) == 0:
        return np.zeros((0, 4)), np.zeros(0)
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    mx, my = settings.margin
    u0 = r[:, 0] - 0.5 + mx * r[:, 2]
    u1 = r[:, 0] + r[:, 2] - 0.5 - mx * r[:, 2]
    v0 = r[:, 1] - 0.5 + my * r[:, 3]
    v1 = r[:, 1] + r[:, 3] - 0.5 - my * r[:, 3]
    return np.stack((u0, v0, u1, v1), -1), np.asarray(weights, dtype=np.float64).reshape(-1)


@dataclass
class Detection:
    """One image's result: the detected box (5,) (None when nothing was found), its score,
    every candidate box (K, 5) with scores (K,), the windows scored, and the seconds spent
    unwarping (0 outside the panorama mode)."""

    box: Tensor | None
    score: float
    boxes: Tensor
    scores: Tensor
    windows: int
    unwarp_s: float = 0.0


@dataclass(frozen=True)
class BoxLimits:
    """The ranges (min, max) of ρ, w and h a detected box must respect (metres).

    The defaults are :class:`~omnidrl.envs.OmniDetectionEnv`'s ``rho_bounds``, ``w_bounds`` and
    ``h_bounds``: a detection outside them is a box the agent could never hold (typically a
    window on the upper body only, whose "feet" lie near the horizon, i.e. very far away).
    """

    rho: tuple[float, float] = (0.3, 8.0)
    w: tuple[float, float] = (0.15, 3.0)
    h: tuple[float, float] = (0.3, 3.0)

    def contains(self, box: Tensor) -> Tensor:
        """Bool ``(...)``: boxes ``(..., 5)`` within the limits."""
        inside = lambda x, b: (x >= b[0]) & (x <= b[1])  # noqa: E731
        return inside(box[..., 0], self.rho) & inside(box[..., 3], self.w) & inside(box[..., 4], self.h)


def _best(boxes: Tensor, valid: Tensor, scores: Tensor, windows: int, unwarp_s: float = 0.0, limits: BoxLimits | None = None) -> Detection:
    if limits is not None:
        valid = valid & limits.contains(boxes)
    boxes, scores = boxes[valid], scores[valid]
    if boxes.shape[0] == 0:
        return Detection(None, math.nan, boxes, scores, windows, unwarp_s)
    k = int(torch.argmax(scores))
    return Detection(boxes[k].clone(), float(scores[k]), boxes, scores, windows, unwarp_s)


class HOGBaseline:
    """OpenCV's HOG people detector on an omnidirectional camera's images; boxes in the world.

    Args:
        camera: the images' calibration.
        mode: ``"distorted"``, ``"rotated"`` or ``"panorama"`` (module docstring).
        settings: the detector's options.
        panorama_width: the panorama's width in pixels (``"panorama"``; square pixels, see
            :func:`square_panorama`; a wider panorama shows small people larger).
        rotations: the number of turns of the image (``"rotated"``).
        limits: the boxes a detection may give (:class:`BoxLimits`; None: any valid box).
        seam_overlap: radians of azimuth repeated past the panorama's seam (``"panorama"``), so
            that a person across β = ±π narrower than this is seen whole.
        floor_z: the floor's z.

    :meth:`detect` takes an RGB image ``(H, W, 3)`` uint8 and returns a :class:`Detection`.
    """

    MODES = ("distorted", "rotated", "panorama")

    def __init__(
        self,
        camera: CameraModel,
        mode: str = "panorama",
        settings: HOGSettings = HOGSettings(),
        *,
        panorama_width: int = 2048,
        rotations: int = 8,
        limits: BoxLimits | None = BoxLimits(),
        seam_overlap: float = math.pi / 4,
        floor_z: float = 0.0,
    ) -> None:
        if not isinstance(camera, CameraModel):
            raise TypeError(f"camera must be a camera model (omnidrl.camera.CameraModel), got {type(camera).__name__}")
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {self.MODES}, got {mode!r}")
        if rotations < 1:
            raise ValueError(f"rotations must be >= 1, got {rotations}")
        self.camera = camera.to(dtype=torch.float64)
        self.mode = mode
        self.settings = settings
        self.floor_z = float(floor_z)
        self.limits = limits
        _eye_height(self.camera, floor_z)
        self.unwarper = square_panorama(self.camera, panorama_width) if mode == "panorama" else None
        if self.unwarper is not None:
            # columns repeated past the seam, so a person across β = ±π shows whole
            self.wrap = min(self.unwarper.width, math.ceil(self.unwarper.width * seam_overlap / (2 * math.pi)))
        self.rotations = rotations
        if mode == "rotated":
            self._rotation_setup()

    # ------------------------------------------------------------------ rotated mode
    def _rotation_setup(self) -> None:
        import cv2

        cam = self.camera
        below = cam.center - torch.tensor([0.0, 0.0, 1.0], dtype=cam.dtype, device=cam.device)
        cx, cy = (float(x) for x in cam.project_world(below))  # the image of the mirror axis: the centre of turning
        _, valid = cam.pixel_rays()
        vs, us = torch.nonzero(valid, as_tuple=True)
        radius = float(torch.hypot(us.double() - cx, vs.double() - cy).max()) if us.numel() else max(cx, cy)
        f = self.settings.upscale
        half = radius * math.sin(math.pi / self.rotations) + 0.5 * _WIN[0]  # the sector plus half a window
        self._crop = (
            max(0, int(math.floor((cx - half) * f))), max(0, int(math.floor((cy - radius) * f))),
            int(math.ceil((cx + half) * f)) + 1, int(math.ceil((cy + 0.125 * _WIN[1]) * f)) + 1,
        )  # x0, y0, x1, y1 in the enlarged, turned image
        self._turns = []
        for k in range(self.rotations):
            psi = 2 * math.pi * k / self.rotations  # the sector's direction in the displayed image (counter-clockwise from +u)
            angle = 90.0 - math.degrees(psi)  # turning the image by this brings the sector to the top
            m = cv2.getRotationMatrix2D(((cx + 0.5) * f - 0.5, (cy + 0.5) * f - 0.5), angle, 1.0)
            self._turns.append((m, cv2.invertAffineTransform(m)))

    def _detect_rotated(self, image: np.ndarray) -> Detection:
        import cv2

        f = self.settings.upscale
        src = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_LINEAR) if f != 1 else image
        x0, y0, x1, y1 = self._crop
        x1, y1 = min(x1, src.shape[1]), min(y1, src.shape[0])
        rects, scores, windows = [], [], 0
        for m, inv in self._turns:
            turned = cv2.warpAffine(src, m, (src.shape[1], src.shape[0]), flags=cv2.INTER_LINEAR, borderValue=0)
            crop = turned[y0:y1, x0:x1]
            r, s = hog_detect(crop, self.settings)
            windows += hog_window_count((crop.shape[1], crop.shape[0]), self.settings)
            if len(s):
                pts = rect_boundary(torch.from_numpy(r)).numpy() + np.array([x0, y0])  # (K, P, 2) in the turned image
                back = pts @ inv[:, :2].T + inv[:, 2]  # in the enlarged original image
                rects.append((back + 0.5) / f - 0.5)
                scores.append(s)
        if not scores:
            return Detection(None, math.nan, torch.zeros(0, 5, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), windows)
        pix = torch.from_numpy(np.concatenate(rects))
        box, valid = box_from_pixels(self.camera, pix, self.floor_z)
        return _best(box, valid, torch.from_numpy(np.concatenate(scores)), windows, limits=self.limits)

    # ------------------------------------------------------------------ the other modes
    def _detect_distorted(self, image: np.ndarray) -> Detection:
        import cv2

        f = self.settings.upscale
        src = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_LINEAR) if f != 1 else image
        r, s = hog_detect(src, self.settings)
        windows = hog_window_count((src.shape[1], src.shape[0]), self.settings)
        rect = torch.from_numpy((r + 0.5) / f - 0.5)  # continuous coordinates scale about the pixel edges
        box, valid = image_rect_to_box(self.camera, rect, floor_z=self.floor_z)
        return _best(box, valid, torch.from_numpy(s), windows, limits=self.limits)

    def _detect_panorama(self, image: np.ndarray) -> Detection:
        start = time.perf_counter()
        pano = self.unwarper.unwarp(image)
        tiled = np.concatenate((pano, pano[:, : self.wrap]), axis=1)
        unwarp_s = time.perf_counter() - start
        r, s = hog_detect(tiled, self.settings)
        windows = hog_window_count((tiled.shape[1], tiled.shape[0]), self.settings)
        box, valid = panorama_rect_to_box(self.unwarper, torch.from_numpy(r), self.floor_z)
        return _best(box, valid, torch.from_numpy(s), windows, unwarp_s, self.limits)

    def detect(self, image: np.ndarray) -> Detection:
        """The highest-scoring detection of an RGB image ``(H, W, 3)`` uint8 of the camera's size."""
        expected = (self.camera.height, self.camera.width)
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.shape[:2] != expected:
            raise ValueError(f"image must be a uint8 array of shape {expected + (3,)}, got {getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}")
        if self.mode == "panorama":
            return self._detect_panorama(image)
        if self.mode == "rotated":
            return self._detect_rotated(image)
        return self._detect_distorted(image)


# ---------------------------------------------------------------------- exhaustive search
@dataclass(frozen=True)
class GridSpec:
    """A dense grid of floor-standing boxes.

    Attributes:
        rho: (min, max) distance from the axis, metres; ``rho_ratio`` the geometric step
            (a box's image shrinks like 1/ρ, so equal ratios are equal steps in the image).
        sizes: the (w, h) pairs, metres.
        beta_step: the azimuth step as a fraction of the box's angular width ``2 atan(w / 2ρ)``;
            every (ρ, w) gets the smallest number of evenly spaced azimuths, starting at
            β = 0, whose spacing is at most that.
        floor_z: the boxes' z.
    """

    rho: tuple[float, float] = (0.6, 4.5)
    rho_ratio: float = 1.1
    sizes: tuple[tuple[float, float], ...] = ((0.35, 1.6), (0.35, 1.85), (0.55, 1.6), (0.55, 1.85), (0.8, 1.75))
    beta_step: float = 0.5
    floor_z: float = 0.0

    def __post_init__(self) -> None:
        if len(self.rho) != 2 or not 0 < self.rho[0] <= self.rho[1]:
            raise ValueError(f"rho must be (min, max) with 0 < min <= max, got {self.rho}")
        if not self.rho_ratio > 1:
            raise ValueError(f"rho_ratio must be > 1, got {self.rho_ratio}")
        if not self.sizes or any(len(s) != 2 or min(s) <= 0 for s in self.sizes):
            raise ValueError(f"sizes must be positive (w, h) pairs, got {self.sizes}")
        if not 0 < self.beta_step <= 2:
            raise ValueError(f"beta_step must be in (0, 2], got {self.beta_step}")


def exhaustive_grid(spec: GridSpec = GridSpec()) -> Tensor:
    """The boxes ``(G, 5)`` float64 of a :class:`GridSpec`, ordered by ρ, then size, then β.

    ``ρ`` takes ``n = ceil(log(ρ_max / ρ_min) / log(ratio)) + 1`` geometrically spaced values
    from ρ_min to ρ_max (one when they are equal); for each ρ and (w, h), β takes
    ``ceil(2π / (beta_step · 2 atan(w / 2ρ)))`` values ``2πj / n_β`` wrapped to (−π, π].
    """
    lo, hi = spec.rho
    n = 1 if hi == lo else math.ceil(math.log(hi / lo) / math.log(spec.rho_ratio) - 1e-9) + 1
    rhos = [lo] if n == 1 else [lo * (hi / lo) ** (k / (n - 1)) for k in range(n)]
    rows = []
    for rho in rhos:
        for w, h in spec.sizes:
            width = 2 * math.atan(w / (2 * rho))
            nb = max(1, math.ceil(2 * math.pi / (spec.beta_step * width) - 1e-9))
            beta = torch.arange(nb, dtype=torch.float64) * (2 * math.pi / nb)
            beta = torch.atan2(torch.sin(beta), torch.cos(beta))
            one = torch.ones(nb, dtype=torch.float64)
            rows.append(torch.stack((rho * one, beta, spec.floor_z * one, w * one, h * one), -1))
    return torch.cat(rows)


def exhaustive_search(score_boxes: Callable[[Tensor], Tensor], grid: Tensor, batch_size: int = 256) -> tuple[int, Tensor]:
    """Score every box of ``grid`` ``(G, 5)`` in batches and return the best index and all scores ``(G,)``.

    ``score_boxes`` maps boxes ``(n, 5)`` (n ≤ ``batch_size``) to scores ``(n,)``; ties go to
    the first box in grid order.
    """
    if grid.ndim != 2 or grid.shape[0] == 0:
        raise ValueError(f"grid must be a non-empty (G, D) tensor, got {tuple(grid.shape)}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    scores = torch.empty(grid.shape[0], dtype=torch.float64)
    for first in range(0, grid.shape[0], batch_size):
        chunk = grid[first : first + batch_size]
        s = torch.as_tensor(score_boxes(chunk)).reshape(-1)
        if s.shape[0] != chunk.shape[0]:
            raise ValueError(f"score_boxes returned {s.shape[0]} scores for {chunk.shape[0]} boxes")
        scores[first : first + chunk.shape[0]] = s.detach().to(torch.float64).cpu()
    return int(torch.argmax(scores)), scores


class ExhaustiveSearch:
    """The multi-task network's classifier over a dense grid of boxes; the best box is the detection.

    Args:
        env: an :class:`~omnidrl.envs.OmniDetectionEnv` over the images (its crop, camera
            and box validity are used; its state is not touched).
        net: the :class:`~omnidrl.modules.MultiTaskNet` (its ``classify``).
        grid: the boxes ``(G, 5)``; those the environment would refuse
            (:meth:`OmniDetectionEnv.valid_boxes`) are dropped once.
        batch_size: crops per network call.

    ``evaluations`` is the number of boxes (network evaluations) per image.
    """

    def __init__(self, env, net: torch.nn.Module, grid: Tensor, batch_size: int = 256) -> None:
        if not hasattr(net, "classify"):
            raise TypeError(f"net must have a classification branch (MultiTaskNet), got {type(net).__name__}")
        grid = grid.to(env.device, torch.float32)
        keep = env.valid_boxes(grid)
        if not bool(keep.any()):
            raise ValueError("no box of the grid is valid for this camera (every box has an unimaged corner or is too wide)")
        self.env = env
        self.net = net
        self.grid = grid[keep]
        self._grid64 = self.grid.to(torch.float64).cpu()  # shared by every Detection
        self.batch_size = batch_size

    @property
    def evaluations(self) -> int:
        return int(self.grid.shape[0])

    def box_scorer(self, image: Tensor) -> Callable[[Tensor], Tensor]:
        """The logit margin (pedestrian − none) of boxes' crops in ``image`` ``(3, H, W)`` uint8."""
        img = image.to(self.env.device, torch.float32)[None]

        def score(boxes: Tensor) -> Tensor:
            n = boxes.shape[0]
            crops, _ = self.env.crop(boxes, img.expand(n, -1, -1, -1))
            pixels = crops.round().clamp(0, 255).to(torch.uint8)  # what the environment observes
            logits = self.net.classify(pixels)
            return logits[..., 1] - logits[..., 0]

        return score

    @torch.no_grad()
    def detect(self, image: Tensor) -> Detection:
        """The grid box of ``image`` ``(3, H, W)`` uint8 that the classifier rates highest."""
        k, scores = exhaustive_search(self.box_scorer(image), self.grid, self.batch_size)
        return Detection(self._grid64[k].clone(), float(scores[k]), self._grid64, scores, self.evaluations)


# ---------------------------------------------------------------------- scoring
def match_people(camera: CameraModel, boxes: Tensor, gt_boxes: Tensor, gt_valid: Tensor) -> tuple[Tensor, Tensor]:
    """IoU ``(M,)`` of each image's detected box ``(M, 5)`` with its person, and that person's box ``(M, 5)``.

    The IoU is the paper's (:func:`omnidrl.geometry.box_overlap`, as the environment computes
    it, in float32); the person is the one the box overlaps most, or, when it overlaps
    nobody, the one whose bottom centre is nearest on the floor. Images without a person
    give IoU 0 and a copy of the box.
    """
    cam = camera.to(dtype=torch.float32)
    boxes = boxes.to(torch.float32)
    gt = gt_boxes.to(torch.float32).clone()
    gt[~gt_valid] = torch.tensor([1.0, 0.0, 0.0, 0.5, 1.0])  # padding, masked out below
    inter, area_box, area_gt = box_overlap(cam, boxes[:, None, :], gt)
    iou = inter / (area_box + area_gt - inter).clamp_min(1e-12)
    iou = torch.where(gt_valid, iou, torch.full_like(iou, -1.0))
    best, idx = iou.max(-1)
    foot = lambda b: torch.stack((b[..., 0] * torch.cos(b[..., 1]), b[..., 0] * torch.sin(b[..., 1])), -1)  # noqa: E731
    dist = torch.linalg.vector_norm(foot(gt) - foot(boxes)[:, None, :], dim=-1)
    dist = torch.where(gt_valid, dist, torch.full_like(dist, math.inf))
    nearest = dist.argmin(-1)
    idx = torch.where(best > 0, idx, nearest)
    rows = torch.arange(boxes.shape[0])
    target = torch.where(gt_valid.any(-1)[:, None], gt[rows, idx], boxes)
    return best.clamp_min(0.0), target


def baseline_metrics(
    found: Tensor,
    iou: Tensor,
    boxes: Tensor,
    targets: Tensor,
    scores: Tensor,
    iou_threshold: float = 0.6,
    *,
    elapsed: float | None = None,
    net_evals_per_image: float = math.nan,
) -> dict[str, float]:
    """The paper's metrics (:func:`omnidrl.evaluation.detection_metrics`) of one detection per image.

    Args:
        found: ``(M,)`` bool, whether the image has a detection (images without one are misses).
        iou, boxes, targets, scores: ``(M,)``, ``(M, 5)``, ``(M, 5)``, ``(M,)`` per image (ignored where not found).
        iou_threshold: τ.
        elapsed: seconds spent detecting on all M images (gives ``detections_per_s`` = M / elapsed).
        net_evals_per_image: classifier or window evaluations per image.

    Each image is one run that "triggers" when it has a detection, with zero steps; the
    method is not sequential, so ``avg_steps`` is NaN. Adds ``overlap_pct``, the percentage
    of images whose detection overlaps its person at all (IoU > 0).
    """
    m = int(found.shape[0])
    records = RunRecords(
        image_index=torch.arange(m),
        start_index=torch.zeros(m, dtype=torch.long),
        score=scores.to(torch.float32),
        triggered=found.to(torch.bool),
        steps=torch.zeros(m, dtype=torch.long),
        iou=torch.where(found, iou.to(torch.float32), torch.zeros(m)),
        box=boxes.to(torch.float32),
        target_box=targets.to(torch.float32),
        confidence=scores.to(torch.float32),
    )
    metrics = detection_metrics(records, torch.zeros(m, dtype=torch.long), m, iou_threshold, world_boxes=True)
    metrics["avg_steps"] = math.nan
    metrics["overlap_pct"] = 100.0 * float((found & (iou > 0)).sum()) / max(m, 1)
    metrics["net_evals_per_image"] = float(net_evals_per_image)
    if elapsed is not None:
        metrics["eval_seconds"] = float(elapsed)
        metrics["detections_per_s"] = m / elapsed if elapsed > 0 else math.inf
    return metrics
