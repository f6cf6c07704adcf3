"""The OmniDRL environment: a world-frame box searched through the distorted image.

The state is the paper's box (ρ, β, z, w, h) of :mod:`omnidrl.geometry` with z fixed on
the floor (z = 0). The nine actions, in this order (the paper's table):

====  ======  ================================================================
 0    ρ+      ρ ← ρ + α·w           (outwards by a fraction of the box's width)
 1    ρ−      ρ ← ρ − α·w
 2    β+      β ← β + α·Δβ          (Δβ = 2·atan(w / 2ρ), the box's angular width)
 3    β−      β ← β − α·Δβ
 4    w+      w ← w·(1 + α)
 5    w−      w ← w·(1 − α)
 6    h+      h ← h·(1 + α)
 7    h−      h ← h·(1 − α)
 8    trigger the box stays; the episode ends (see :mod:`omnidrl.envs.base`)
====  ======  ================================================================

α = ``step_fraction`` (0.2, Caicedo & Lazebnik's value). After a move, ρ, w and h are
clamped to ``rho_bounds``, ``w_bounds`` and ``h_bounds`` and β is wrapped to (−π, π]; a
move that would leave a corner unimaged by the camera, or make the box wider than
``max_angular_width`` around the axis, is refused (the box stays, the reward is 0).

Observation ``pixels``: with ``crop_mode="enclosing"`` (the paper's I(·)) the axis-aligned
rectangle enclosing the box's distorted outline, resized to S×S bilinearly
(:func:`~omnidrl.envs.base.crop_rectangles`, equal to kornia's ``crop_and_resize`` of that
rectangle, resampled by kornia's ``remap``); with ``crop_mode="rectified"`` the box's 3D rectangle sampled on an
S×S lattice through the camera model (kornia's ``remap``), upright as seen from the axis.
``crop_context`` c widens either crop by c of its extent on every side (the rectangle's
width and height in pixels, or the 3D rectangle's w and h), as R-CNN and Caicedo &
Lazebnik pad their crops, so the agent sees whether its box cuts the person; the box's
own region then spans the middle 1/(1 + 2c) of the crop. Context outside the image (or
the camera's field of view) is black.

Starts: evaluation uses the paper's test start, ``start_rho`` near the camera centre with
large fixed ``start_size`` = (w, h) and ``num_starts`` β values evenly covering the circle;
several ``start_rho`` distances give one such ring each (each ring turned by half a sector
from the one before), for scenes whose people stand far apart from the axis (a ceiling
camera). Training draws those starts jittered (β ± half a sector, ρ, w, h × U(0.8, 1.2)),
uniform random boxes, or a mix (``train_start``).
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import torch
from torch import Tensor

from ..camera import CameraModel
from ..geometry import box_corners, box_image_bounds, box_mask, box_outline_area, box_overlap
from .base import BoxSearchEnv, as_pixels, crop_rectangles, evenly_spaced_angles, parse_bounds, sample_grid

__all__ = ["OmniDetectionEnv", "OMNI_ACTION_NAMES"]

OMNI_ACTION_NAMES = ("rho+", "rho-", "beta+", "beta-", "w+", "w-", "h+", "h-", "trigger")


def check_crop_grid(crop_grid) -> int:
    """``crop_grid`` as an int: 0 (every pixel projected) or a lattice of at least 2 points a side."""
    if int(crop_grid) != crop_grid or crop_grid < 0 or crop_grid == 1:
        raise ValueError(f"crop_grid must be 0 (every pixel) or an integer >= 2, got {crop_grid!r}")
    return int(crop_grid)


@functools.lru_cache(maxsize=8)
def linear_interpolation_matrix(g: int, s: int) -> Tensor:
    """(s, g) weights of linear interpolation from ``g`` evenly spaced samples to ``s`` (both ends shared,
    as ``align_corners=True``): row i holds the two weights of output i's neighbours."""
    x = torch.linspace(0, g - 1, s, dtype=torch.float64)
    lo = x.floor().clamp(max=g - 2).long()
    frac = x - lo
    w = torch.zeros(s, g, dtype=torch.float64)
    w[torch.arange(s), lo] = 1 - frac
    w[torch.arange(s), lo + 1] += frac
    return w


class OmniDetectionEnv(BoxSearchEnv):
    """Batched TorchRL environment over world boxes (ρ, β, z, w, h); see the module docstring.

    Args:
        camera: the dataset's calibration: one camera for all images, or a sequence of
            cameras with ``camera_index`` (M,) naming each image's (several calibrations in
            one environment: boxes, IoUs, crops and validity are then computed per camera).
        images, gt_boxes, gt_valid: see :class:`~omnidrl.envs.base.BoxSearchEnv`
            (``gt_boxes`` are world boxes (M, P, 5)).
        crop_mode: ``"enclosing"`` or ``"rectified"``.
        crop_context: context around the box in its crop, a fraction of the box's extent per side (0: none).
        crop_grid: rectified crops only: project a ``crop_grid`` × ``crop_grid`` lattice of the box
            through the camera and interpolate the sampling positions between them bilinearly (0:
            project every pixel). Within one box the mapping is smooth, so 22 points a side place
            every sample of an 84-pixel crop within a small fraction of a pixel of its exact
            position, at a sixteenth of the projections; :class:`~omnidrl.detect.Detector` uses it.
        rho_bounds, w_bounds, h_bounds: valid ranges (metres) of ρ, w and h.
        random_rho, random_w, random_h: ranges of random training starts.
        start_rho, start_size, num_starts, start_offset: the test starts (``start_rho``: one
            distance, or several for several rings of ``num_starts`` starts each).
        max_angular_width: the widest box allowed, radians around the axis.
        **kwargs: the options of :class:`~omnidrl.envs.base.BoxSearchEnv`.

    >>> from omnidrl.camera import UnifiedCamera, look_down_pose
    >>> cam = UnifiedCamera.from_opencv([[120, 0, 80], [0, 120, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160),
    ...                                 look_down_pose(1.3))
    >>> images = torch.zeros(2, 3, 160, 160, dtype=torch.uint8)
    >>> gt = torch.tensor([[[2.0, 0.5, 0.0, 0.5, 1.7]], [[3.0, -1.0, 0.0, 0.6, 1.8]]])
    >>> env = OmniDetectionEnv(cam, images, gt, torch.ones(2, 1, dtype=torch.bool), num_envs=4, crop_size=32)
    >>> env.reset()["pixels"].shape
    torch.Size([4, 3, 32, 32])
    """

    box_dim = 5
    action_names = OMNI_ACTION_NAMES
    inverse_actions = (1, 0, 3, 2, 5, 4, 7, 6, -1)  # rho+ <-> rho-, beta+ <-> beta-, w+ <-> w-, h+ <-> h-

    def __init__(
        self,
        camera: CameraModel | Sequence[CameraModel],
        images: Tensor,
        gt_boxes: Tensor,
        gt_valid: Tensor,
        *,
        camera_index: Tensor | None = None,
        crop_mode: str = "enclosing",
        crop_context: float = 0.0,
        crop_grid: int = 0,
        rho_bounds: Sequence[float] = (0.3, 8.0),
        w_bounds: Sequence[float] = (0.15, 3.0),
        h_bounds: Sequence[float] = (0.3, 3.0),
        random_rho: Sequence[float] = (0.8, 5.0),
        random_w: Sequence[float] = (0.4, 1.6),
        random_h: Sequence[float] = (1.2, 2.4),
        start_rho: float | Sequence[float] = 1.0,
        start_size: Sequence[float] = (1.6, 2.0),
        num_starts: int = 6,
        start_offset: float = 0.0,
        max_angular_width: float = math.radians(150),
        **kwargs,
    ) -> None:
        cameras = [camera] if isinstance(camera, CameraModel) else list(camera)
        if not cameras or not all(isinstance(c, CameraModel) for c in cameras):
            raise TypeError(f"camera must be a camera model (UnifiedCamera, OCamCamera) or a sequence of them, got {camera!r:.80}")
        if len(cameras) > 1 or camera_index is not None:
            camera_index = torch.as_tensor(camera_index if camera_index is not None else [], dtype=torch.long)
            if camera_index.shape != images.shape[:1] or (camera_index < 0).any() or (camera_index >= len(cameras)).any():
                raise ValueError(f"camera_index must be ({images.shape[0]},) indices into the {len(cameras)} cameras, "
                                 f"got shape {tuple(camera_index.shape)}")
        camera = cameras[0]
        for c in cameras[1:]:
            if tuple(c.image_size) != tuple(camera.image_size):
                raise ValueError(f"all cameras must have one image size, got {tuple(camera.image_size)} and {tuple(c.image_size)}")
        if crop_mode not in ("enclosing", "rectified"):
            raise ValueError(f"crop_mode must be 'enclosing' or 'rectified', got {crop_mode!r}")
        if not (math.isfinite(crop_context) and 0 <= crop_context <= 1):
            raise ValueError(f"crop_context must be in [0, 1], got {crop_context}")
        if tuple(images.shape[-2:]) != (camera.height, camera.width):
            raise ValueError(
                f"images are {images.shape[-1]}x{images.shape[-2]} but the camera's image_size is "
                f"{camera.width}x{camera.height}"
            )
        self.rho_bounds = parse_bounds("rho_bounds", rho_bounds)
        self.w_bounds = parse_bounds("w_bounds", w_bounds)
        self.h_bounds = parse_bounds("h_bounds", h_bounds)
        self.random_rho = parse_bounds("random_rho", random_rho)
        self.random_w = parse_bounds("random_w", random_w)
        self.random_h = parse_bounds("random_h", random_h)
        if num_starts < 1:
            raise ValueError(f"num_starts must be >= 1, got {num_starts}")
        rings = [float(start_rho)] if isinstance(start_rho, (int, float)) else [float(r) for r in start_rho]
        if not rings or len(start_size) != 2 or min(start_size) <= 0 or min(rings) <= 0 or not all(map(math.isfinite, rings)):
            raise ValueError(f"start_rho must be > 0 (one distance or several) and start_size a positive (w, h), "
                             f"got {start_rho}, {start_size}")
        self.crop_grid = check_crop_grid(crop_grid)
        self.crop_mode = crop_mode
        self.crop_context = float(crop_context)
        self._gt_areas: Tensor | None = None
        self._start_positions: Tensor | None = None  # the test starts' crop sampling positions (eval, one camera)
        self.max_angular_width = max_angular_width
        device = kwargs.get("device", "cpu")
        self.cameras = [c.to(device=device, dtype=torch.float32) for c in cameras]
        self.camera_index = None if len(cameras) == 1 else camera_index.to(device)
        # one ring of num_starts starts per distance, evenly spaced in azimuth; a ring's azimuths are turned by half
        # a sector from the previous ring's, so that outer starts lie between inner ones
        self._starts = torch.cat([
            torch.stack(
                [
                    torch.full((num_starts,), rho),
                    evenly_spaced_angles(num_starts, start_offset + (k % 2) * math.pi / num_starts),
                    torch.zeros(num_starts),
                    torch.full((num_starts,), float(start_size[0])),
                    torch.full((num_starts,), float(start_size[1])),
                ],
                dim=-1,
            )
            for k, rho in enumerate(rings)
        ])
        self.num_rings = len(rings)
        if gt_boxes.ndim != 3 or gt_boxes.shape[-1] != 5 or gt_valid.shape != gt_boxes.shape[:2]:
            raise ValueError(f"gt_boxes must be (M, P, 5) world boxes with gt_valid (M, P), got {tuple(gt_boxes.shape)} and {tuple(gt_valid.shape)}")
        gt_boxes = gt_boxes.to(torch.float32).clone()
        gt_boxes[~gt_valid] = torch.tensor([1.0, 0.0, 0.0, 0.5, 1.0])  # padding, masked out of IoUs
        super().__init__(images, gt_boxes, gt_valid, **kwargs)

    @classmethod
    def from_dataset(cls, dataset, **kwargs) -> "OmniDetectionEnv":
        """An environment over an :class:`~omnidrl.data.OmniDataset` (all its images, loaded to memory)."""
        boxes, valid = dataset.boxes()
        return cls(dataset.cameras, dataset.load_images(), boxes, valid, camera_index=dataset.camera_index, **kwargs)

    # ------------------------------------------------------------------ cameras
    @property
    def camera(self) -> CameraModel:
        """The environment's camera (float32, on its device); an error when it holds several."""
        if len(self.cameras) > 1:
            raise ValueError(f"this environment holds {len(self.cameras)} cameras: use camera_of(image_index)")
        return self.cameras[0]

    def camera_of(self, image_index: int) -> CameraModel:
        """The camera of dataset image ``image_index``."""
        return self.cameras[0] if self.camera_index is None else self.cameras[int(self.camera_index[image_index])]

    def _per_camera(self, image_idx: Tensor | None, fn) -> Tensor:
        """``fn(camera, rows)`` over the rows of each camera's images, assembled in row order.

        ``image_idx`` (n,) gives each row's dataset image; with one camera ``fn(camera, None)``
        (all rows) is returned as it is.
        """
        if self.camera_index is None:
            return fn(self.cameras[0], None)
        owner = self.camera_index[image_idx]
        out = None
        for k in owner.unique().tolist():
            rows = (owner == k).nonzero().flatten()
            part = fn(self.cameras[k], rows)
            if out is None:
                out = part.new_empty((owner.shape[0], *part.shape[1:]))
            out[rows] = part
        return out

    # ------------------------------------------------------------------ hooks
    def test_starts(self) -> Tensor:
        return self._starts

    def random_boxes(self, n: int) -> Tensor:
        u = torch.rand(n, 4, generator=self.rng)
        lerp = lambda b, t: b[0] + (b[1] - b[0]) * t  # noqa: E731
        return torch.stack(
            [
                lerp(self.random_rho, u[:, 0]),
                (u[:, 1] * 2 - 1) * math.pi,
                torch.zeros(n),
                lerp(self.random_w, u[:, 2]),
                lerp(self.random_h, u[:, 3]),
            ],
            dim=-1,
        )

    def jitter(self, box: Tensor) -> Tensor:
        n = box.shape[0]
        u = torch.rand(n, 4, generator=self.rng).to(box.device)
        out = box.clone()
        sector = 2 * math.pi * self.num_rings / self.num_starts  # the sector of one ring's start
        out[:, 1] = box[:, 1] + (u[:, 0] - 0.5) * sector
        out[:, 1] = torch.atan2(torch.sin(out[:, 1]), torch.cos(out[:, 1]))
        scale = 0.8 + 0.4 * u[:, 1:]
        out[:, 0] *= scale[:, 0]
        out[:, 3] *= scale[:, 1]
        out[:, 4] *= scale[:, 2]
        return self._clamp(out)

    def _clamp(self, box: Tensor) -> Tensor:
        rho = box[..., 0].clamp(*self.rho_bounds)
        beta = torch.atan2(torch.sin(box[..., 1]), torch.cos(box[..., 1]))
        w = box[..., 3].clamp(*self.w_bounds)
        h = box[..., 4].clamp(*self.h_bounds)
        return torch.stack((rho, beta, torch.zeros_like(rho), w, h), dim=-1)

    def valid_boxes(self, box: Tensor, slots: Tensor | None = None) -> Tensor:
        """Bool (...): boxes whose corners are all imaged and whose angular width is allowed.

        With several cameras, ``box`` (n, ..., 5) row i is judged by the camera of slot
        ``slots[i]`` (default: row i is slot i).
        """
        corners = box_corners(box)
        rows = self._slot_images(box, slots)
        corners_ok = self._per_camera(rows, lambda cam, r: cam.visible_world(corners if r is None else corners[r]).all(-1))
        angular = 2 * torch.atan(box[..., 3] / (2 * box[..., 0]))
        return corners_ok & (angular <= self.max_angular_width)

    def _slot_images(self, box: Tensor, slots: Tensor | None) -> Tensor | None:
        """The dataset image of each row of ``box`` (n, ..., D): that of slot ``slots[i]`` (or slot i)."""
        if self.camera_index is None:
            return None
        if slots is None:
            if box.shape[0] != self.num_envs:
                raise ValueError(f"with several cameras, boxes of {box.shape[0]} rows need the slots they belong to")
            slots = torch.arange(self.num_envs, device=box.device)
        return self.image_index[slots]

    def apply_action(self, box: Tensor, action: Tensor, slots: Tensor | None = None) -> Tensor:
        a = self.step_fraction
        rho, beta, z, w, h = box.unbind(-1)
        dbeta = 2 * torch.atan(w / (2 * rho))
        sign = torch.where(action % 2 == 0, 1.0, -1.0).to(box)
        kind = torch.div(action, 2, rounding_mode="floor")  # 0 rho, 1 beta, 2 w, 3 h, 4 trigger
        new = torch.stack(
            (
                torch.where(kind == 0, rho + sign * a * w, rho),
                torch.where(kind == 1, beta + sign * a * dbeta, beta),
                z,
                torch.where(kind == 2, w * (1 + sign * a), w),
                torch.where(kind == 3, h * (1 + sign * a), h),
            ),
            dim=-1,
        )
        new = self._clamp(new)
        ok = self.valid_boxes(new, slots) & (kind < 4)
        return torch.where(ok[..., None], new, box)

    @property
    def gt_areas(self) -> Tensor:
        """(M, P) the pixel area of every ground-truth box's region, computed once (0 for padding)."""
        if self._gt_areas is None:
            boxes = torch.where(self.data_valid[..., None], self.data_boxes, self._starts[0].to(self.data_boxes))
            images = torch.arange(boxes.shape[0], device=boxes.device)
            area = self._per_camera(images, lambda cam, r: box_outline_area(cam, boxes if r is None else boxes[r]))
            self._gt_areas = torch.where(self.data_valid, area, 0.0)
        return self._gt_areas

    def image_overlap(self, box: Tensor, image_idx: Tensor) -> tuple[Tensor, Tensor]:
        gt = self.data_boxes[image_idx]  # (n, P, 5)
        extra = box.ndim - 2
        gt = gt.reshape(gt.shape[0], *([1] * extra), *gt.shape[1:])
        area = self.gt_areas[image_idx].reshape(gt.shape[:-1])
        a = box.unsqueeze(-2)

        def overlap(cam, r):
            pick = (lambda t: t) if r is None else (lambda t: t[r])
            return torch.stack(box_overlap(cam, pick(a), pick(gt), area_b=pick(area)))

        inter, area_box, area_gt = self._per_camera(image_idx, lambda cam, r: overlap(cam, r).movedim(0, -1)).unbind(-1)
        iou = inter / (area_box + area_gt - inter).clamp_min(1e-12)
        return iou, inter / area_gt.clamp_min(1e-12)

    def crop(self, box: Tensor, images: Tensor, slots: Tensor | None = None, image_idx: Tensor | None = None, *,
             size: int | None = None, context: float | None = None, mode: str | None = None,
             grid: int | None = None) -> tuple[Tensor, Tensor]:
        """See :meth:`BoxSearchEnv.crop`; with several cameras, ``image_idx`` (n,) names each box's
        dataset image (whose camera projects it). ``size``, ``context``, ``mode`` and ``grid`` replace
        the environment's crop size, context, mode and ``crop_grid`` for this call (a second model's crops, such as
        :class:`omnidrl.refine.BoxRefiner`'s)."""
        s = self.crop_size if size is None else int(size)
        c = self.crop_context if context is None else float(context)
        mode = self.crop_mode if mode is None else mode
        if mode not in ("enclosing", "rectified"):
            raise ValueError(f"crop mode must be 'enclosing' or 'rectified', got {mode!r}")
        if self.camera_index is not None and image_idx is None:
            raise ValueError("with several cameras, crop needs the dataset image (image_idx) of each box")
        pick = lambda t, r: t if r is None else t[r]  # noqa: E731
        bounds = None  # the rectified crops do not need them: computed for the observation's crop_bounds only
        if mode == "enclosing" or self.observe_bounds:
            bounds = self._per_camera(image_idx, lambda cam, r: box_image_bounds(cam, pick(box, r)))
        if mode == "enclosing":
            u0, v0 = bounds[:, 0], bounds[:, 1]
            u1 = torch.maximum(bounds[:, 2], u0 + 1)
            v1 = torch.maximum(bounds[:, 3], v0 + 1)
            if c:
                du, dv = c * (u1 - u0), c * (v1 - v0)
                u0, u1, v0, v1 = u0 - du, u1 + du, v0 - dv, v1 + dv
            return crop_rectangles(images, torch.stack((u0, v0, u1, v1), -1), s, slots, self.crop_backend), bounds
        lattice = self.crop_grid if grid is None else check_crop_grid(grid)
        return sample_grid(images, self.rectified_positions(box, image_idx, s, c, lattice), slots, self.crop_backend), bounds

    def rectified_positions(self, box: Tensor, image_idx: Tensor | None, size: int, context: float, lattice: int) -> Tensor:
        """Where the rectified crops (``size`` × ``size``, ``context`` around each box) of boxes (n, 5)
        sample their images: (n, size, size, 2) in ``grid_sample``'s normalised coordinates, points of the
        box's plane projected through its image's camera (``image_idx``), on a ``lattice`` × ``lattice``
        grid interpolated to every pixel (0 or ≥ size: every pixel projected)."""
        pick = lambda t, r: t if r is None else t[r]  # noqa: E731
        c = context
        # rows from the top edge down, columns from the β+ side (viewer's left) to β−
        corners = box_corners(box)  # (N, 4, 3): x1, x2, x3, x4
        g = lattice if 0 < lattice < size else size  # points projected per side
        t = torch.linspace(-c, 1 + c, g, device=box.device)
        top_left, top_right = corners[:, 3], corners[:, 2]
        bottom_left, bottom_right = corners[:, 1], corners[:, 0]
        left = top_left[:, None] + t[None, :, None] * (bottom_left - top_left)[:, None]  # (N, s, 3)
        right = top_right[:, None] + t[None, :, None] * (bottom_right - top_right)[:, None]
        points = left[:, :, None] + t[None, None, :, None] * (right - left)[:, :, None]  # (N, s, s, 3)

        def grid(cam, r):
            pts = pick(points, r)
            pix = cam.project_world(pts)
            if c:  # context beyond the field of view samples black
                seen = cam.visible_world(pts) & torch.isfinite(pix).all(-1)
                pix = torch.where(seen[..., None], pix, torch.full_like(pix, -1e4))
            return torch.stack((2 * pix[..., 0] / (cam.width - 1) - 1, 2 * pix[..., 1] / (cam.height - 1) - 1), dim=-1)

        positions = self._per_camera(image_idx, grid)  # (N, g, g, 2)
        if g < size:  # the lattice's positions interpolated bilinearly to every pixel, as two matrix products
            w = linear_interpolation_matrix(g, size).to(positions)
            positions = (w @ positions.permute(0, 3, 1, 2) @ w.T).permute(0, 2, 3, 1)
        return positions

    def _crop_observation(self, box: Tensor, images: Tensor, slots: Tensor | None, rows: Tensor) -> tuple[Tensor, Tensor | None]:
        """Evaluation runs begin at the fixed test starts: with one camera their sampling positions are projected
        once and reused by every reset (a detector's first observations, half its crops)."""
        if self.mode != "eval" or self.crop_mode != "rectified" or self.camera_index is not None:
            return super()._crop_observation(box, images, slots, rows)
        at = self.step_count[rows, 0] == 0  # still at the start box
        if not bool(at.any()):
            return super()._crop_observation(box, images, slots, rows)
        s, c, lattice = self.crop_size, self.crop_context, self.crop_grid
        positions = self._starts_positions()[self.start_index[rows]]
        if not bool(at.all()):
            moved = (~at).nonzero().flatten()
            positions[moved] = self.rectified_positions(box[moved], None, s, c, lattice)
        bounds = box_image_bounds(self.cameras[0], box) if self.observe_bounds else None
        return sample_grid(images, positions, slots, self.crop_backend), bounds

    def start_pixels(self, images: Tensor) -> Tensor:
        if self.mode != "eval" or self.crop_mode != "rectified" or self.camera_index is not None:
            return super().start_pixels(images)
        positions = self._starts_positions()
        idx = images.to(self.device).repeat_interleave(positions.shape[0])
        return as_pixels(sample_grid(self.crop_images(), positions.repeat(images.numel(), 1, 1, 1), idx, self.crop_backend))

    def _starts_positions(self) -> Tensor:
        """The rectified crops' sampling positions of the test starts (K, S, S, 2), projected once."""
        if self._start_positions is None:
            self._start_positions = self.rectified_positions(self._starts.to(self.device), None, self.crop_size,
                                                             self.crop_context, self.crop_grid)
        return self._start_positions

    def normalise_box(self, box: Tensor) -> Tensor:
        norm = lambda x, b: 2 * (x - b[0]) / (b[1] - b[0]) - 1  # noqa: E731
        return torch.stack(
            (
                norm(box[..., 0], self.rho_bounds),
                torch.cos(box[..., 1]),
                torch.sin(box[..., 1]),
                norm(box[..., 3], self.w_bounds),
                norm(box[..., 4], self.h_bounds),
            ),
            dim=-1,
        )

    def inhibit(self, slots: Tensor, box: Tensor) -> None:
        images = self.images  # brought up to date before blacking out
        mask = self._per_camera(self.image_index[slots], lambda cam, r: box_mask(cam, box if r is None else box[r]))  # (n, H, W)
        for slot, m in zip(slots.tolist(), mask):
            images[slot][:, m] = 0
            self.images_float[slot][:, m] = 0.0
