"""Unwarping omnidirectional images into cylindrical panoramas through the camera model.

Frames are those of :mod:`omnidrl.camera`. The panorama is the image of a virtual
cylinder of radius 1 m whose axis is the world Z axis moved to pass through the single
effective viewpoint (for :func:`omnidrl.camera.look_down_pose` it *is* the world Z axis).

Panorama coordinates ``(u, v)`` follow the camera module's pixel convention (u grows to
the right, v downwards, the centre of panorama pixel ``(row i, column j)`` is ``(j, i)``),
on a panorama of ``width × height`` pixels:

Columns (azimuth β, full circle)
    ``u = (π − β) · width / (2π) − 0.5``, i.e. ``β = π − 2π (u + 0.5) / width``.
    β = 0 (world +X) sits at the centre, ``u = width / 2 − 0.5``; β *decreases* to the
    right, so the panorama reads like the scene seen from the viewpoint looking outwards
    (not mirrored), with world +Y (β = π/2) left of centre. The seam β = ±π is the left
    edge of column 0 (``u = −0.5``), which is also the right edge of column ``width − 1``.
    :meth:`Unwarper.world_to_panorama` and :meth:`Unwarper.pixel_to_panorama` return
    ``u`` in ``[−0.5, width − 0.5)``.
Rows (height on the cylinder)
    A direction ``d`` from the viewpoint meets the cylinder at height ``ζ = d_z / |d_xy|``
    = tan(elevation). Rows are linear in ζ, from ``tan(elevation_max)`` at the top edge
    (``v = −0.5``) to ``tan(elevation_min)`` at the bottom edge (``v = height − 0.5``)::

        v = (tan e_max − ζ) · height / (tan e_max − tan e_min) − 0.5

    so any vertical world line is one panorama column, and a point's row depends only on
    its height above the viewpoint divided by its horizontal distance.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from ..camera import CameraModel, UnifiedCamera, _check_points
from ..geometry import box_corners, check_boxes

__all__ = ["Unwarper"]

_OUTSIDE = -4.0  # source coordinate for panorama pixels without a ray: far outside any image


class Unwarper:
    """Maps between an omnidirectional camera's image and its cylindrical panorama.

    Args:
        camera: the :class:`~omnidrl.camera.UnifiedCamera` that formed the images.
        width: panorama width in pixels (the full circle of azimuth).
        height: panorama height in pixels.
        elevation: ``(min, max)`` elevation angles in radians of the bottom and top edges,
            ``−π/2 < min < max < π/2`` (default −60° to +30°).

    The sampling maps are computed once, in the camera's dtype, and kept as OpenCV
    fixed-point maps (:meth:`unwarp`) and as ``grid_sample`` grids cached per device and
    dtype (:meth:`unwarp_batch`). ``source`` (height, width, 2) holds, for each panorama
    pixel, the omnidirectional pixel it samples (NaN where the camera forms no image of
    that direction); ``valid`` (height, width) marks the panorama pixels whose source lies
    inside the image.

    >>> from omnidrl.camera import UnifiedCamera, look_down_pose
    >>> cam = UnifiedCamera.from_opencv([[150, 0, 320], [0, 150, 320], [0, 0, 1]], [0, 0, 0, 0], 0.9,
    ...                                 (640, 640), look_down_pose(1.3))
    >>> uw = Unwarper(cam, width=360, height=90, elevation=(-math.pi / 4, math.pi / 4))
    >>> point = torch.tensor([2.0, 0.0, 1.3 + 1.0], dtype=torch.float64)  # β = 0, 1 m up at 2 m: ζ = 0.5
    >>> [round(x, 9) for x in uw.world_to_panorama(point).tolist()]
    [179.5, 22.0]
    """

    def __init__(
        self,
        camera: UnifiedCamera,
        width: int = 1024,
        height: int = 256,
        elevation: tuple[float, float] = (math.radians(-60.0), math.radians(30.0)),
    ) -> None:
        if not isinstance(camera, CameraModel):
            raise TypeError(f"camera must be a UnifiedCamera, got {type(camera).__name__}")
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 2:
                raise ValueError(f"{name} must be an integer >= 2, got {value!r}")
        if len(elevation) != 2:
            raise ValueError(f"elevation must be (min, max) in radians, got {elevation!r}")
        lo, hi = (float(e) for e in elevation)
        if not (-math.pi / 2 < lo < hi < math.pi / 2):
            raise ValueError(f"elevation must satisfy -pi/2 < min < max < pi/2 (radians), got {elevation!r}")
        self.camera = camera
        self.width = int(width)
        self.height = int(height)
        self.elevation = (lo, hi)
        self._zeta_top = math.tan(hi)
        self._zeta_bottom = math.tan(lo)

        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=camera.dtype, device=camera.device),
            torch.arange(self.width, dtype=camera.dtype, device=camera.device),
            indexing="ij",
        )
        self.source = self.panorama_to_pixel(torch.stack((u, v), dim=-1))
        src = self.source
        self.valid = (
            torch.isfinite(src).all(-1)
            & (src[..., 0] >= -0.5) & (src[..., 0] <= camera.width - 0.5)
            & (src[..., 1] >= -0.5) & (src[..., 1] <= camera.height - 0.5)
        )
        filled = torch.nan_to_num(src, nan=_OUTSIDE).cpu().numpy().astype(np.float32)
        import cv2

        self._cv_maps = cv2.convertMaps(filled[..., 0], filled[..., 1], cv2.CV_16SC2)
        self._grids: dict[tuple[torch.device, torch.dtype], Tensor] = {}

    # ------------------------------------------------------------------ coordinates
    def _zeta_to_v(self, zeta: Tensor) -> Tensor:
        return (self._zeta_top - zeta) * (self.height / (self._zeta_top - self._zeta_bottom)) - 0.5

    def _beta_to_u(self, beta: Tensor) -> Tensor:
        return (math.pi - beta) * (self.width / (2 * math.pi)) - 0.5

    def _directions_to_panorama(self, d: Tensor) -> Tensor:
        """World frame directions ``(..., 3)`` from the viewpoint to panorama ``(..., 2)``."""
        beta = torch.atan2(d[..., 1], d[..., 0])  # (-π, π] so u lies in [-0.5, width - 0.5)
        zeta = d[..., 2] / torch.hypot(d[..., 0], d[..., 1])
        return torch.stack((self._beta_to_u(beta), self._zeta_to_v(zeta)), dim=-1)

    def world_to_panorama(self, points: Tensor) -> Tensor:
        """World points ``(..., 3)`` to panorama coordinates ``(..., 2)``.

        Points on the vertical through the viewpoint have no azimuth and give ±inf rows.
        """
        _check_points(points, 3, "points")
        return self._directions_to_panorama(points - self.camera.center.to(points))

    def pixel_to_panorama(self, pixels: Tensor) -> Tensor:
        """Omnidirectional image pixels ``(..., 2)`` to panorama coordinates ``(..., 2)``.

        Each pixel's ray (:meth:`UnifiedCamera.unproject`) is rotated into the world frame;
        pixels without a ray give NaN.
        """
        _check_points(pixels, 2, "pixels")
        return self._directions_to_panorama(self.camera.rays_to_world(self.camera.unproject(pixels)))

    def panorama_to_pixel(self, panorama: Tensor) -> Tensor:
        """Panorama coordinates ``(..., 2)`` to omnidirectional image pixels ``(..., 2)``.

        ``u`` may lie outside ``[−0.5, width − 0.5)`` (it is periodic, period ``width``)
        and ``v`` outside the panorama (the cylinder continues). Directions the camera
        cannot image (:meth:`UnifiedCamera.visible`) give NaN.
        """
        _check_points(panorama, 2, "panorama")
        beta = math.pi - (panorama[..., 0] + 0.5) * (2 * math.pi / self.width)
        zeta = self._zeta_top - (panorama[..., 1] + 0.5) * ((self._zeta_top - self._zeta_bottom) / self.height)
        d_world = torch.stack((torch.cos(beta), torch.sin(beta), zeta), dim=-1)
        d_cam = d_world @ self.camera.camera_from_world[:3, :3].to(panorama).T
        pixels = self.camera.project(d_cam)
        return torch.where(self.camera.visible(d_cam)[..., None], pixels, torch.full_like(pixels, math.nan))

    # ------------------------------------------------------------------ boxes
    def box_to_panorama(self, box: Tensor) -> Tensor:
        """The panorama rectangle ``(..., 4)`` = ``(u0, v0, u1, v1)`` enclosing the image of boxes ``(..., 5)``.

        The bounds are exact (no sampling): a box's vertical sides are panorama columns, so
        ``u0``/``u1`` are the columns of its β⁺/β⁻ sides (β decreases to the right); the top
        and bottom edges are horizontal segments, whose rows are extreme at their end points
        and at their point closest to the viewpoint's vertical. Coordinates are continuous
        (a box covering columns 3..5 entirely gives ``u0 = 2.5, u1 = 5.5``) and not clipped
        to the panorama's rows.

        Seam: ``u0`` lies in ``[−0.5, width − 0.5)`` and ``u1 = u0 + angular width ·
        width / (2π)``, so a box straddling β = ±π has ``u1 > width − 0.5``; its columns are
        ``u0 .. u1`` taken modulo ``width`` (e.g. index a panorama tiled twice side by side).
        """
        check_boxes(box)
        corners = box_corners(box) - self.camera.center.to(box)  # (..., 4, 3) from the viewpoint
        a, b = corners[..., 0, :2], corners[..., 1, :2]  # bottom corners x1 (β⁻), x2 (β⁺), horizontal
        beta_a = torch.atan2(a[..., 1], a[..., 0])
        span = torch.remainder(torch.atan2(b[..., 1], b[..., 0]) - beta_a + math.pi, 2 * math.pi) - math.pi
        beta_left = beta_a + span.clamp_min(0)  # the side with the larger azimuth is on the left
        u0 = torch.remainder(self._beta_to_u(beta_left) + 0.5, self.width) - 0.5
        u1 = u0 + span.abs() * (self.width / (2 * math.pi))
        ab = b - a
        s = (-(a * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0, 1)
        r_min = torch.linalg.vector_norm(a + s[..., None] * ab, dim=-1)
        r_max = torch.maximum(torch.linalg.vector_norm(a, dim=-1), torch.linalg.vector_norm(b, dim=-1))
        dz_bottom, dz_top = corners[..., 0, 2], corners[..., 2, 2]
        zeta_top = torch.maximum(dz_top / r_min, dz_top / r_max)
        zeta_bottom = torch.minimum(dz_bottom / r_min, dz_bottom / r_max)
        return torch.stack((u0, self._zeta_to_v(zeta_top), u1, self._zeta_to_v(zeta_bottom)), dim=-1)

    def panorama_rect_to_pixels(self, rect: Tensor, samples: int = 16) -> Tensor:
        """The outline ``(..., 4 * (samples - 1), 2)`` in the omnidirectional image of panorama rectangles ``(..., 4)``.

        ``rect`` is ``(u0, v0, u1, v1)`` with ``u0 <= u1`` and ``v0 <= v1`` (``u1`` may pass the
        seam, see :meth:`box_to_panorama`). The closed loop walks bottom-right → bottom-left
        → top-left → top-right, each side sampled ``samples`` times in the panorama, which
        for ``box_to_panorama(box)`` is the order of :func:`omnidrl.geometry.box_outline`
        (x1 → x2 → x4 → x3). Directions the camera cannot image give NaN.
        """
        _check_points(rect, 4, "rect")
        if samples < 2:
            raise ValueError(f"samples must be >= 2, got {samples}")
        if not torch.isfinite(rect).all():
            raise ValueError("rect holds non-finite values")
        u0, v0, u1, v1 = rect.unbind(-1)
        if (u1 < u0).any() or (v1 < v0).any():
            raise ValueError("rect must satisfy u0 <= u1 and v0 <= v1 (fields u0, v0, u1, v1)")
        corners = torch.stack(
            (torch.stack((u1, v1), -1), torch.stack((u0, v1), -1), torch.stack((u0, v0), -1), torch.stack((u1, v0), -1)),
            dim=-2,
        )  # (..., 4, 2)
        t = torch.linspace(0, 1, samples, dtype=rect.dtype, device=rect.device)[:-1, None]
        start, end = corners, corners.roll(-1, dims=-2)
        loop = start[..., :, None, :] * (1 - t) + end[..., :, None, :] * t  # (..., 4, samples-1, 2)
        return self.panorama_to_pixel(loop.flatten(-3, -2))

    # ------------------------------------------------------------------ images
    def unwarp(self, image: np.ndarray) -> np.ndarray:
        """Unwarp one image ``(H, W)`` or ``(H, W, C)`` (C ≤ 4, any OpenCV dtype) with ``cv2.remap``.

        Returns the panorama ``(height, width[, C])`` of the same dtype; bilinear
        interpolation on OpenCV's fixed-point maps (1/32 pixel steps), black where the
        panorama sees nothing of the image.
        """
        import cv2

        if not isinstance(image, np.ndarray):
            raise TypeError(f"image must be a numpy array (H, W[, C]), got {type(image).__name__}")
        expected = (self.camera.height, self.camera.width)
        if image.ndim not in (2, 3) or image.shape[:2] != expected:
            raise ValueError(f"image must have shape {expected} or {expected + ('C',)}, got {image.shape}")
        return cv2.remap(image, *self._cv_maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def _grid(self, device: torch.device, dtype: torch.dtype) -> Tensor:
        key = (device, dtype)
        if key not in self._grids:
            scale = torch.tensor([2.0 / (self.camera.width - 1), 2.0 / (self.camera.height - 1)], dtype=torch.float64)
            grid = torch.nan_to_num(self.source.detach().cpu().double(), nan=_OUTSIDE) * scale - 1.0
            self._grids[key] = grid.to(device=device, dtype=dtype)[None]
        return self._grids[key]

    def unwarp_batch(self, images: Tensor) -> Tensor:
        """Unwarp a batch ``(N, C, H, W)`` with ``torch.nn.functional.grid_sample`` on the images' device.

        uint8 images are interpolated in float32 and rounded back to uint8; floating point
        images keep their dtype. Returns ``(N, C, height, width)``; bilinear, zeros outside.
        """
        if not isinstance(images, Tensor):
            raise TypeError(f"images must be a torch.Tensor (N, C, H, W), got {type(images).__name__}")
        expected = (self.camera.height, self.camera.width)
        if images.ndim != 4 or tuple(images.shape[-2:]) != expected:
            raise ValueError(f"images must have shape (N, C, {expected[0]}, {expected[1]}), got {tuple(images.shape)}")
        if images.dtype == torch.uint8:
            work = images.to(torch.float32)
        elif images.is_floating_point():
            work = images
        else:
            raise TypeError(f"images must be uint8 or floating point, got {images.dtype}")
        grid = self._grid(images.device, work.dtype).expand(images.shape[0], -1, -1, -1)
        out = torch.nn.functional.grid_sample(work, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        if images.dtype == torch.uint8:
            out = out.round_().clamp_(0, 255).to(torch.uint8)
        return out
