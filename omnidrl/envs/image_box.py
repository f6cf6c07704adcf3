"""Caicedo & Lazebnik's image-domain baseline: axis-aligned pixel boxes.

The state is a rectangle ``(x, y, w, h)`` in pixels: centre ``(x, y)``, width ``w`` and
height ``h``. The nine actions, in this order, with α = ``step_fraction`` (0.2):

====  ========  ==========================================
 0    right     x ← x + α·w
 1    left      x ← x − α·w
 2    up        y ← y − α·h
 3    down      y ← y + α·h
 4    bigger    w ← w·(1 + α), h ← h·(1 + α)
 5    smaller   w ← w·(1 − α), h ← h·(1 − α)
 6    fatter    h ← h·(1 − α)   (relatively wider)
 7    taller    w ← w·(1 − α)   (relatively taller)
 8    trigger
====  ========  ==========================================

Boxes are kept at least ``min_size`` pixels wide and tall and inside the image.
Episodes, rewards and observations are those of :mod:`omnidrl.envs.base`, so the same
agent code trains on this environment and on :class:`~omnidrl.envs.OmniDetectionEnv`.

Two frames (see :meth:`ImageBoxEnv.distorted` and :meth:`ImageBoxEnv.panorama`):

- on the distorted image (the paper's "SotA"), a person's ground truth is its box's
  projected region (:func:`omnidrl.geometry.box_mask`), so the IoU compares a rectangle
  with a curved region;
- on the unwarped panorama ("SotAU"), a person's ground truth is its box's enclosing
  rectangle in the panorama.

Either way the ground truth is held as a coverage map at ``1 / mask_scale`` resolution
and its integral image, so the IoU of any rectangle costs four look-ups.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from ..camera import UnifiedCamera
from ..geometry import box_mask, check_boxes
from .base import BoxSearchEnv, crop_rectangles

__all__ = ["ImageBoxEnv", "IMAGE_ACTION_NAMES"]

IMAGE_ACTION_NAMES = ("right", "left", "up", "down", "bigger", "smaller", "fatter", "taller", "trigger")


class ImageBoxEnv(BoxSearchEnv):
    """Batched TorchRL environment over pixel rectangles (x, y, w, h); see the module docstring.

    Args:
        images: (M, 3, H, W) uint8 images (distorted images or panoramas).
        coverage: (M, P, H // mask_scale, W // mask_scale) float in [0, 1]: the fraction
            of each cell covered by each person's ground-truth region.
        gt_rects: (M, P, 4) the rectangles (x, y, w, h) enclosing those regions (reported
            as ``target_box``); gt_valid: (M, P) bool.
        mask_scale: the coverage maps' downscaling factor.
        starts: (K, 4) the evaluation start rectangles as fractions of the image
            (x, y, w, h in [0, 1]); default: the image cut into 3 × 2 tiles.
        min_size: the smallest box side in pixels.
        **kwargs: the options of :class:`~omnidrl.envs.base.BoxSearchEnv`.
    """

    box_dim = 4
    action_names = IMAGE_ACTION_NAMES
    inverse_actions = (1, 0, 3, 2, 5, 4, -1, -1, -1)  # right <-> left, up <-> down, bigger <-> smaller

    def __init__(
        self,
        images: Tensor,
        coverage: Tensor,
        gt_rects: Tensor,
        gt_valid: Tensor,
        *,
        mask_scale: int = 4,
        starts: Tensor | None = None,
        min_size: float = 8.0,
        **kwargs,
    ) -> None:
        m, _, h, w = images.shape
        if coverage.ndim != 4 or coverage.shape[:2] != gt_rects.shape[:2]:
            raise ValueError(f"coverage must have shape (M, P, h, w) matching gt_rects {tuple(gt_rects.shape[:2])}, got {tuple(coverage.shape)}")
        if coverage.shape[0] != m:
            raise ValueError(f"coverage has {coverage.shape[0]} images, images has {m}")
        if starts is None:
            xs, ys = torch.meshgrid(torch.tensor([1 / 6, 3 / 6, 5 / 6]), torch.tensor([0.25, 0.75]), indexing="xy")
            starts = torch.stack((xs.reshape(-1), ys.reshape(-1), torch.full((6,), 1 / 3), torch.full((6,), 0.5)), -1)
        starts = torch.as_tensor(starts, dtype=torch.float32)
        if starts.ndim != 2 or starts.shape[1] != 4 or (starts < 0).any() or (starts > 1).any():
            raise ValueError(f"starts must be (K, 4) fractions of the image in [0, 1], got {tuple(starts.shape)}")
        self.image_width, self.image_height = w, h
        self.mask_scale = mask_scale
        self.min_size = float(min_size)
        scale = torch.tensor([w, h, w, h], dtype=torch.float32)
        self._starts = starts * scale
        gt_rects = gt_rects.to(torch.float32).clone()
        gt_rects[~gt_valid] = torch.tensor([w / 2, h / 2, min_size, min_size])
        device = kwargs.get("device", "cpu")
        cov = coverage.to(device=device, dtype=torch.float32)
        self.gt_area = cov.sum((-1, -2)) * mask_scale * mask_scale  # (M, P) in pixels
        # integral images with a zero first row and column: I[i, j] = sum of cov[:i, :j]
        self.integral = F.pad(cov.cumsum(-1).cumsum(-2), (1, 0, 1, 0))
        super().__init__(images, gt_rects, gt_valid, **kwargs)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def distorted(cls, camera: UnifiedCamera, images: Tensor, gt_boxes: Tensor, gt_valid: Tensor, mask_scale: int = 4, **kwargs) -> "ImageBoxEnv":
        """The "SotA" setting: rectangles on the distorted images against the world boxes' regions."""
        cam = camera.to(dtype=torch.float32)
        check_boxes(gt_boxes[gt_valid], "gt_boxes")
        m, p = gt_valid.shape
        h, w = camera.height, camera.width
        coverage = torch.zeros(m, p, h // mask_scale, w // mask_scale)
        rects = torch.zeros(m, p, 4)
        for i in range(m):
            for j in torch.nonzero(gt_valid[i]).flatten().tolist():
                mask = box_mask(cam, gt_boxes[i, j].to(torch.float32)).to(torch.float32)
                coverage[i, j] = F.avg_pool2d(mask[None, None, : h // mask_scale * mask_scale, : w // mask_scale * mask_scale], mask_scale)[0, 0]
                rows, cols = torch.nonzero(mask, as_tuple=True)
                if rows.numel():
                    u0, u1, v0, v1 = cols.min(), cols.max() + 1, rows.min(), rows.max() + 1
                    rects[i, j] = torch.stack(((u0 + u1) / 2, (v0 + v1) / 2, u1 - u0, v1 - v0)).to(torch.float32)
        return cls(images, coverage, rects, gt_valid, mask_scale=mask_scale, **kwargs)

    @classmethod
    def panorama(cls, unwarper, images: Tensor, gt_boxes: Tensor, gt_valid: Tensor, mask_scale: int = 4, **kwargs) -> "ImageBoxEnv":
        """The "SotAU" setting: images unwarped by ``unwarper`` (an :class:`omnidrl.data.Unwarper`),
        rectangles against each box's enclosing panorama rectangle; six vertical strips start."""
        pano = torch.cat([unwarper.unwarp_batch(images[i : i + 16]) for i in range(0, images.shape[0], 16)])
        pano = pano.round().clamp(0, 255).to(torch.uint8) if pano.is_floating_point() else pano
        m, p = gt_valid.shape
        ph, pw = pano.shape[-2:]
        boxes = gt_boxes.to(torch.float64).clone()
        boxes[~gt_valid] = torch.tensor([1.0, 0.0, 0.0, 0.5, 1.0], dtype=torch.float64)  # padding, masked below
        rect = unwarper.box_to_panorama(boxes).to(torch.float32)  # (M, P, 4) u0, v0, u1, v1; u1 may pass W (seam)
        hc, wc = ph // mask_scale, pw // mask_scale
        us = (torch.arange(wc, dtype=torch.float32) + 0.5) * mask_scale
        vs = (torch.arange(hc, dtype=torch.float32) + 0.5) * mask_scale
        in_u = lambda u: (u >= rect[..., 0:1]) & (u <= rect[..., 2:3])  # noqa: E731
        inside_u = in_u(us) | in_u(us + pw)  # a box across the seam covers both ends
        inside_v = (vs >= rect[..., 1:2]) & (vs <= rect[..., 3:4])
        coverage = (inside_v[..., :, None] & inside_u[..., None, :]).to(torch.float32) * gt_valid[..., None, None]
        rect[..., 2] = torch.minimum(rect[..., 2], torch.tensor(pw - 0.5))  # the reported rectangle stops at the seam
        rects = torch.stack(((rect[..., 0] + rect[..., 2]) / 2, (rect[..., 1] + rect[..., 3]) / 2, rect[..., 2] - rect[..., 0], rect[..., 3] - rect[..., 1]), -1)
        strips = torch.stack((torch.arange(6) / 6 + 1 / 12, torch.full((6,), 0.5), torch.full((6,), 1 / 6), torch.ones(6)), -1)
        kwargs.setdefault("starts", strips)
        return cls(pano, coverage, rects, gt_valid, mask_scale=mask_scale, **kwargs)

    # ------------------------------------------------------------------ hooks
    def test_starts(self) -> Tensor:
        return self._starts

    def random_boxes(self, n: int) -> Tensor:
        u = torch.rand(n, 4, generator=self.rng)
        w = self.image_width * (0.1 + 0.4 * u[:, 2])
        h = self.image_height * (0.1 + 0.4 * u[:, 3])
        x = w / 2 + u[:, 0] * (self.image_width - w)
        y = h / 2 + u[:, 1] * (self.image_height - h)
        return torch.stack((x, y, w, h), -1)

    def jitter(self, box: Tensor) -> Tensor:
        u = torch.rand(box.shape[0], 4, generator=self.rng).to(box.device)
        out = box.clone()
        out[:, 0] += (u[:, 0] - 0.5) * 0.5 * box[:, 2]
        out[:, 1] += (u[:, 1] - 0.5) * 0.5 * box[:, 3]
        out[:, 2:] *= 0.8 + 0.4 * u[:, 2:]
        return self._clamp(out)

    def _clamp(self, box: Tensor) -> Tensor:
        W, H = self.image_width, self.image_height
        w = box[..., 2].clamp(self.min_size, W)
        h = box[..., 3].clamp(self.min_size, H)
        x = torch.minimum(torch.maximum(box[..., 0], w / 2), W - w / 2)
        y = torch.minimum(torch.maximum(box[..., 1], h / 2), H - h / 2)
        return torch.stack((x, y, w, h), -1)

    def apply_action(self, box: Tensor, action: Tensor, slots: Tensor | None = None) -> Tensor:
        a = self.step_fraction
        x, y, w, h = box.unbind(-1)
        one = torch.ones_like(x)
        dx = torch.where(action == 0, a * w, torch.where(action == 1, -a * w, 0 * w))
        dy = torch.where(action == 2, -a * h, torch.where(action == 3, a * h, 0 * h))
        sw = torch.where(action == 4, one * (1 + a), torch.where((action == 5) | (action == 7), one * (1 - a), one))
        sh = torch.where(action == 4, one * (1 + a), torch.where((action == 5) | (action == 6), one * (1 - a), one))
        return self._clamp(torch.stack((x + dx, y + dy, w * sw, h * sh), -1))

    def _integral_at(self, image_idx: Tensor, u: Tensor, v: Tensor) -> Tensor:
        """Bilinear look-up of the integral images at pixel positions; image_idx (n,), u, v (n, ..., P)."""
        s = self.mask_scale
        integral = self.integral[image_idx]  # (n, P, hc+1, wc+1)
        hc, wc = integral.shape[-2] - 1, integral.shape[-1] - 1
        gu = (u / s).clamp(0, wc)
        gv = (v / s).clamp(0, hc)
        n, p = integral.shape[:2]
        flat_u = gu.movedim(-1, 1).reshape(n, p, -1)
        flat_v = gv.movedim(-1, 1).reshape(n, p, -1)
        grid = torch.stack((2 * flat_u / wc - 1, 2 * flat_v / hc - 1), -1)  # (n, P, Q, 2)
        vals = F.grid_sample(integral.reshape(n * p, 1, hc + 1, wc + 1), grid.reshape(n * p, 1, -1, 2), align_corners=True)
        return vals.reshape(n, p, -1).reshape(n, p, *u.shape[1:-1]).movedim(1, -1) * s * s

    def image_overlap(self, box: Tensor, image_idx: Tensor) -> tuple[Tensor, Tensor]:
        p = self.integral.shape[1]
        x, y, w, h = (t[..., None].expand(*t.shape, p) for t in box.unbind(-1))
        u0, u1, v0, v1 = x - w / 2, x + w / 2, y - h / 2, y + h / 2
        inter = (
            self._integral_at(image_idx, u1, v1)
            - self._integral_at(image_idx, u0, v1)
            - self._integral_at(image_idx, u1, v0)
            + self._integral_at(image_idx, u0, v0)
        ).clamp_min(0)
        gt_area = self.gt_area[image_idx].reshape(image_idx.shape[0], *([1] * (box.ndim - 2)), p)
        union = w * h + gt_area - inter
        return inter / union.clamp_min(1e-6), (inter / gt_area.clamp_min(1e-6)).clamp_max(1.0)

    def crop(self, box: Tensor, images: Tensor, slots: Tensor | None = None, image_idx: Tensor | None = None) -> tuple[Tensor, Tensor]:
        x, y, w, h = box.unbind(-1)
        u0, v0 = (x - w / 2).clamp_min(0), (y - h / 2).clamp_min(0)
        u1, v1 = (x + w / 2).clamp_max(self.image_width - 1), (y + h / 2).clamp_max(self.image_height - 1)
        rects = torch.stack((u0, v0, u1, v1), -1)
        return crop_rectangles(images, rects, self.crop_size, slots, self.crop_backend), rects

    def normalise_box(self, box: Tensor) -> Tensor:
        W, H = self.image_width, self.image_height
        return torch.stack((2 * box[..., 0] / W - 1, 2 * box[..., 1] / H - 1, 2 * box[..., 2] / W - 1, 2 * box[..., 3] / H - 1), -1)

    def inhibit(self, slots: Tensor, box: Tensor) -> None:
        images = self.images  # brought up to date before blacking out
        for slot, (x, y, w, h) in zip(slots.tolist(), box.tolist()):
            u0, u1 = max(int(x - w / 2), 0), int(math.ceil(x + w / 2))
            v0, v1 = max(int(y - h / 2), 0), int(math.ceil(y + h / 2))
            images[slot, :, v0:v1, u0:u1] = 0
            self.images_float[slot, :, v0:v1, u0:u1] = 0.0
