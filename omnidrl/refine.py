"""Refinement of a detection's world box: a regression network that corrects (ρ, β, w, h).

The agent triggers once its box overlaps the person well in the image (IoU ≥ τ), but image
overlap pins the distance ρ only weakly for people far from the axis: a box 25 % too close
still overlaps a person at 4 m by IoU 0.6–0.8. The greedy IoU oracle, which climbs to IoU
0.8, has the same bias (RMSE ρ 0.68 m on synth-921 test, −1.1 m at 4–5 m): what the paper's
protocol calls the agent's position error is mostly this. R-CNN's answer for image boxes is a
box regression after the search (Girshick et al. 2014); :class:`BoxRefiner` is that for world
boxes. It sees a rectified crop of the triggered box with context around it (so feet below
the box's bottom edge are in view) and the normalised box, and predicts the offsets
(:func:`encode_offsets`) from the box to the person's:

    t_ρ = log(ρ*/ρ),  t_β = wrap(β* − β) / Δβ,  t_w = log(w*/w),  t_h = log(h*/h)

where Δβ = 2·atan(w / 2ρ) is the box's angular width. It is trained by supervised regression on
boxes drawn around the people of a dataset's training images (:func:`make_refine_samples`:
jittered ground-truth boxes that still overlap their person most), with photometric
augmentation and mirroring, and applied to the detections afterwards
(:meth:`Refiner.refine`), once or in a short cascade. It is a separate model with its own
checkpoint, so it refines any agent's detections; ``recipes/refine_boxes.py`` trains it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor, nn
from tqdm.auto import tqdm

from .checkpoint import CheckpointError, RecordsArgs, build_network, load_checkpoint, save_checkpoint
from .envs.base import as_pixels
from .geometry import box_corners

__all__ = ["BoxRefiner", "Refiner", "encode_offsets", "decode_offsets", "perturb_boxes", "make_refine_samples",
           "draw_samples", "fit_samples", "train_refiner", "RefineSettings"]

RHO_BOUNDS = (0.3, 8.0)
W_BOUNDS = (0.15, 3.0)
H_BOUNDS = (0.3, 3.0)


def _wrap(angle: Tensor) -> Tensor:
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def angular_width(box: Tensor) -> Tensor:
    """Δβ (...): the angle a world box (..., 5) spans around the axis."""
    return 2 * torch.atan(box[..., 3] / (2 * box[..., 0]))


def encode_offsets(box: Tensor, target: Tensor) -> Tensor:
    """Offsets (..., 4) from world boxes ``box`` to ``target`` (both (..., 5)); see the module docstring."""
    return torch.stack((torch.log(target[..., 0] / box[..., 0]), _wrap(target[..., 1] - box[..., 1]) / angular_width(box),
                        torch.log(target[..., 3] / box[..., 3]), torch.log(target[..., 4] / box[..., 4])), -1)


def decode_offsets(box: Tensor, offsets: Tensor) -> Tensor:
    """The boxes (..., 5) ``offsets`` (..., 4) lead to from ``box``: the inverse of :func:`encode_offsets`
    (ρ, w and h clamped to the environments' bounds, z kept)."""
    rho = (box[..., 0] * offsets[..., 0].exp()).clamp(*RHO_BOUNDS)
    beta = _wrap(box[..., 1] + offsets[..., 1] * angular_width(box))
    w = (box[..., 3] * offsets[..., 2].exp()).clamp(*W_BOUNDS)
    h = (box[..., 4] * offsets[..., 3].exp()).clamp(*H_BOUNDS)
    return torch.stack((rho, beta, box[..., 2], w, h), -1)


def box_features(box: Tensor) -> Tensor:
    """(..., 5) the box normalised: ρ, w, h to [−1, 1] over the environments' bounds, and cos β, sin β."""
    norm = lambda x, b: 2 * (x - b[0]) / (b[1] - b[0]) - 1  # noqa: E731
    return torch.stack((norm(box[..., 0], RHO_BOUNDS), torch.cos(box[..., 1]), torch.sin(box[..., 1]),
                        norm(box[..., 3], W_BOUNDS), norm(box[..., 4], H_BOUNDS)), -1).to(torch.float32)


@dataclass(frozen=True)
class RefineSettings:
    """How a refiner's training boxes are drawn around the people (each a uniform range).

    ``rho``, ``width``, ``height``: log-ratio ranges of the box's ρ, w and h to the person's;
    ``beta``: the azimuth offset, in the person's angular widths; ``min_iou``: boxes must
    overlap their person at least this much (and more than anyone else).
    """

    rho: tuple[float, float] = (-0.4, 0.3)
    beta: tuple[float, float] = (-0.4, 0.4)
    width: tuple[float, float] = (-0.35, 0.35)
    height: tuple[float, float] = (-0.3, 0.3)
    min_iou: float = 0.3


def perturb_boxes(gt: Tensor, settings: RefineSettings, generator: torch.Generator) -> Tensor:
    """Boxes (n, 5) drawn around the people ``gt`` (n, 5) by ``settings``' ranges."""
    u = torch.rand(gt.shape[0], 4, generator=generator).to(gt)
    lerp = lambda r, t: r[0] + (r[1] - r[0]) * t  # noqa: E731
    out = gt.clone()
    out[:, 0] = gt[:, 0] * lerp(settings.rho, u[:, 0]).exp()
    out[:, 1] = _wrap(gt[:, 1] + lerp(settings.beta, u[:, 1]) * angular_width(gt))
    out[:, 3] = gt[:, 3] * lerp(settings.width, u[:, 2]).exp()
    out[:, 4] = gt[:, 4] * lerp(settings.height, u[:, 3]).exp()
    out[:, 0] = out[:, 0].clamp(*RHO_BOUNDS)
    out[:, 3] = out[:, 3].clamp(*W_BOUNDS)
    out[:, 4] = out[:, 4].clamp(*H_BOUNDS)
    return out


class BoxRefiner(RecordsArgs, nn.Module):
    """Crop (n, 3, S, S) uint8 of a box with ``crop_context`` around it and its :func:`box_features`
    (n, 5) → offsets (n, 4) to the person's box.

    Layers: the shared convolutions of the agents' networks (32-8-4, 64-4-2, 64-3-1), FC
    ``hidden``, FC 4. ``crop_size`` and ``crop_context`` are stored with the weights, so the
    crops a checkpoint's refiner sees are those it was trained on.
    """

    def __init__(self, crop_size: int = 64, crop_context: float = 0.25, hidden: int = 256) -> None:
        super().__init__()
        if crop_size < 36:
            raise ValueError(f"crop_size must be >= 36 (the convolutions' reach), got {crop_size}")
        if not 0 <= crop_context <= 1:
            raise ValueError(f"crop_context must be in [0, 1], got {crop_context}")
        self.crop_size, self.crop_context = int(crop_size), float(crop_context)

        def conv(cin, cout, k, s):
            return [nn.Conv2d(cin, cout, k, s), nn.ReLU(inplace=True)]

        self.trunk = nn.Sequential(*conv(3, 32, 8, 4), *conv(32, 64, 4, 2), *conv(64, 64, 3, 1), nn.Flatten())
        with torch.no_grad():
            flat = self.trunk(torch.zeros(1, 3, crop_size, crop_size)).shape[-1]
        self.head = nn.Sequential(nn.Linear(flat + 5, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 4))
        nn.init.zeros_(self.head[-1].weight)  # starts as the identity refinement
        nn.init.zeros_(self.head[-1].bias)
        self.to(memory_format=torch.channels_last)  # the layout oneDNN's convolutions run fastest in

    def forward(self, pixels: Tensor, features: Tensor) -> Tensor:
        s = self.crop_size
        if pixels.ndim != 4 or pixels.shape[1:] != (3, s, s):
            raise ValueError(f"pixels must have shape (n, 3, {s}, {s}), got {tuple(pixels.shape)}")
        if features.shape != (pixels.shape[0], 5):
            raise ValueError(f"features must have shape ({pixels.shape[0]}, 5), got {tuple(features.shape)}")
        x = (pixels.to(torch.float32) / 255.0).contiguous(memory_format=torch.channels_last)
        return self.head(torch.cat((self.trunk(x), features.to(torch.float32)), -1))


def crop_boxes(env, box: Tensor, image_idx: Tensor, size: int, context: float, images: Tensor | None = None,
               grid: int = 16) -> Tensor:
    """uint8 rectified crops (n, 3, size, size) of world boxes ``box`` (n, 5) on the dataset images
    ``image_idx`` (n,) of an :class:`~omnidrl.envs.OmniDetectionEnv` (or of ``images`` (M, 3, H, W),
    uint8 or float, in its place), with ``context`` around each box; ``grid`` points a side are
    projected through the camera and the rest interpolated (the env's ``crop_grid``).

    Float images are read in place, and so are uint8 ones with the env's ``"opencv"`` crop
    backend (fastest channels-last: :meth:`~omnidrl.envs.BoxSearchEnv.crop_images`); otherwise of
    uint8 images only those the boxes lie on are converted to float, so the memory used is that
    of the batch, not of the dataset.
    """
    source = env.data_images if images is None else images
    if source.dtype == torch.float32 or env.crop_backend == "opencv":
        floats, slots = source, image_idx.to(source.device)
    else:
        used, slots = torch.unique(image_idx, return_inverse=True)
        floats = source[used.to(source.device)].to(torch.float32)
    crops, _ = env.crop(box, floats, slots, image_idx, size=size, context=context, mode="rectified", grid=grid)
    return as_pixels(crops)


def draw_samples(env, count: int, draw, *, seed: int = 0, batch: int = 64, augment=None, progress: bool = False,
                 what: str = "box refiner", failure: str = "boxes") -> TensorDict:
    """``count`` training samples drawn in batches: ``draw(people, generator, room)`` returns a TensorDict
    of at most ``room`` samples (or None when none of its batch is kept), ``people`` (K, 2) the (image,
    person) rows of ``env``'s valid people; ``augment`` is applied to each part once. The loop of
    :func:`make_refine_samples` and :func:`omnidrl.verify.make_verify_samples` (``what`` names the model
    in the errors, ``failure`` what could not be drawn)."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    people = env.data_valid.cpu().nonzero()  # (K, 2): image, person
    if people.shape[0] == 0:
        raise ValueError(f"the dataset holds no person to train a {what} on")
    g = torch.Generator().manual_seed(seed)
    parts, have, tries = [], 0, 0
    with torch.no_grad(), tqdm(total=count, desc=f"{what.split()[-1]} samples", unit="crop", disable=not progress) as bar:
        while have < count:
            tries += 1
            if tries > 50 * (count // batch + 1):
                raise RuntimeError(f"could not draw {count} {failure}; drew {have}")
            part = draw(people, g, count - have)
            if part is None:
                continue
            parts.append(augment(part) if augment is not None else part)
            have += part.shape[0]
            bar.update(part.shape[0])
    return torch.cat(parts)


def make_refine_samples(env, count: int, settings: RefineSettings = RefineSettings(), *, crop_size: int = 84,
                        crop_context: float = 0.25, seed: int = 0, batch: int = 64, per_person: int = 4,
                        augment=None, progress: bool = False) -> TensorDict:
    """``count`` training samples for a :class:`BoxRefiner`: ``pixels`` (uint8 crops), ``features``
    and ``offsets`` of boxes drawn around the people of ``env``'s images (an
    :class:`~omnidrl.envs.OmniDetectionEnv` over a training split), ``per_person`` boxes around
    each person drawn. ``augment`` (e.g. :class:`omnidrl.augment.PhotometricAugment`) is applied
    to each crop once, as it is drawn: a fraction of the cost of augmenting every batch."""

    def draw(people, g, room):
        # a few boxes around each person drawn: only the batch's images are converted for cropping
        pick = people[torch.randint(0, people.shape[0], (max(batch // per_person, 1),), generator=g)]
        pick = pick.repeat_interleave(per_person, 0)
        img, person = pick[:, 0].to(env.device), pick[:, 1].to(env.device)
        gt = env.data_boxes[img, person]
        box = perturb_boxes(gt, settings, g)
        seen = env._per_camera(img, lambda cam, r: cam.visible_world(box_corners(box if r is None else box[r])).all(-1))
        iou, _ = env.image_overlap(box, img)
        iou = torch.where(env.data_valid[img], iou, torch.full_like(iou, -1.0))
        best, who = iou.max(-1)
        keep = seen & (who == person) & (best >= settings.min_iou)
        if not keep.any():
            return None
        box, img, gt = box[keep][:room], img[keep][:room], gt[keep][:room]
        return TensorDict({"pixels": crop_boxes(env, box, img, crop_size, crop_context).cpu(),
                           "features": box_features(box).cpu(), "offsets": encode_offsets(box, gt).cpu()},
                          batch_size=[box.shape[0]])

    return draw_samples(env, count, draw, seed=seed, batch=batch, augment=augment, progress=progress,
                        failure=f"boxes overlapping their person by IoU >= {settings.min_iou}")


def _mirrored_features(features: Tensor) -> Tensor:
    """:func:`box_features` (n, 5) of the boxes mirrored left to right: sin β → −sin β."""
    out = features.clone()
    out[:, 2] = -out[:, 2]
    return out


def _mirrored_offsets(offsets: Tensor) -> Tensor:
    """Offsets (n, 4) mirrored left to right: the azimuth offset negated."""
    out = offsets.clone()
    out[:, 1] = -out[:, 1]
    return out


def mirror(td: TensorDict) -> TensorDict:
    """The samples mirrored left to right: the crop's columns reversed, the azimuth offset negated
    (and the box's azimuth mirrored, sin β → −sin β)."""
    out = td.clone()
    out["pixels"] = td["pixels"].flip(-1)
    out["offsets"] = _mirrored_offsets(td["offsets"])
    out["features"] = _mirrored_features(td["features"])
    return out


def fit_samples(net: nn.Module, samples: TensorDict, loss_fn, mirrored, *, updates: int, batch_size: int = 64,
                lr: float = 1e-3, augment=None, seed: int = 0, progress: bool = False, what: str = "box refiner") -> list[float]:
    """Fit ``net`` to ``samples`` with Adam (its rate cosine-annealed to 0), minimising ``loss_fn(net, batch)``;
    a random half of every batch is replaced by ``mirrored(half)`` and ``augment``, if given, applied to
    every batch. Returns the losses. The loop of :func:`train_refiner` and
    :func:`omnidrl.verify.train_verifier`."""
    if updates < 1 or batch_size < 1:
        raise ValueError(f"updates and batch_size must be >= 1, got {updates}, {batch_size}")
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, updates)
    losses = []
    net.train()
    n = samples.shape[0]
    for _ in tqdm(range(updates), desc=f"training the {what}", unit="update", disable=not progress):
        idx = torch.randint(0, n, (min(batch_size, n),), generator=g)
        td = samples[idx]
        flip = torch.rand(td.shape[0], generator=g) < 0.5
        if flip.any():
            td[flip] = mirrored(td[flip])
        if augment is not None:
            td = augment(td)
        loss = loss_fn(net, td)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        schedule.step()
        losses.append(float(loss.detach()))
    net.eval()
    return losses


def train_refiner(net: BoxRefiner, samples: TensorDict, *, updates: int = 3000, batch_size: int = 64, lr: float = 1e-3,
                  augment=None, seed: int = 0, progress: bool = False) -> list[float]:
    """Fit ``net`` to ``samples`` (:func:`make_refine_samples`) by Huber regression (δ = 0.1) with
    Adam (its rate cosine-annealed to 0); a random half of every batch is mirrored and
    ``augment``, if given, applied to every batch. Returns the losses."""

    def huber(net, td):
        return nn.functional.huber_loss(net(td["pixels"], td["features"]), td["offsets"], delta=0.1)

    return fit_samples(net, samples, huber, mirror, updates=updates, batch_size=batch_size, lr=lr, augment=augment,
                       seed=seed, progress=progress)


class Refiner:
    """A trained :class:`BoxRefiner` applied to detections (``iterations`` times in a row).

    ``mirror``: each refinement averages the offsets of the crop and of its mirror image (the
    crop's columns reversed, sin β negated, the azimuth offset read back negated, as the
    refiner was trained on: :func:`mirror`), at twice the network's passes (:attr:`passes`).
    """

    def __init__(self, net: BoxRefiner, iterations: int = 1, mirror: bool = False) -> None:
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.net = net.eval()
        self.iterations = int(iterations)
        self.mirror = bool(mirror)
        self.path: Path | None = None  # the file it was loaded from (load)

    @property
    def passes(self) -> int:
        """Network passes per refined box."""
        return self.iterations * (2 if self.mirror else 1)

    def offsets(self, pixels: Tensor, features: Tensor) -> Tensor:
        """The network's offsets (n, 4) of crops ``pixels`` and :func:`box_features` ``features`` (averaged with
        those of the mirrored crops when :attr:`mirror`)."""
        out = self.net(pixels, features)
        if self.mirror:
            out = (out + _mirrored_offsets(self.net(pixels.flip(-1), _mirrored_features(features)))) / 2
        return out

    @torch.no_grad()
    def refine(self, env, box: Tensor, image_idx: Tensor, images: Tensor | None = None, chunk: int = 256) -> Tensor:
        """Refined world boxes (n, 5) of ``box`` (n, 5) on ``env``'s dataset images ``image_idx`` (n,)
        (or on ``images``, see :func:`crop_boxes`)."""
        if box.ndim != 2 or box.shape[-1] != 5 or image_idx.shape != box.shape[:1]:
            raise ValueError(f"box must be (n, 5) world boxes with image_idx (n,), got {tuple(box.shape)} and "
                             f"{tuple(image_idx.shape)}")
        if not torch.isfinite(box).all():
            raise ValueError("box holds NaN or infinite values")
        out = box.clone()
        device = next(self.net.parameters()).device
        for _ in range(self.iterations):
            for s in range(0, box.shape[0], chunk):
                b, i = out[s : s + chunk], image_idx[s : s + chunk]
                pixels = crop_boxes(env, b, i, self.net.crop_size, self.net.crop_context, images)
                offsets = self.offsets(pixels.to(device), box_features(b).to(device)).to(b)
                out[s : s + chunk] = decode_offsets(b, offsets)
        return out

    def refine_runs(self, env, image_index: Tensor, runs: dict[str, Tensor], every_run: bool = False) -> dict[str, Tensor]:
        """:func:`~omnidrl.evaluation.run_pairs`' results with every triggered run's ``box`` refined
        (``every_run``: those that ran out of steps too), and its ``iou`` and ``target_box`` those of
        the person the refined box now overlaps most."""
        rows = (torch.ones_like(runs["triggered"]) if every_run else runs["triggered"]).nonzero().flatten()
        if rows.numel() == 0:
            return runs
        dev = env.device
        img = image_index[rows].to(dev)
        box = self.refine(env, runs["box"][rows].to(dev), img)
        iou, _ = env.image_overlap(box, img)
        best, who = torch.where(env.data_valid[img], iou, torch.full_like(iou, -1.0)).max(-1)
        out = {k: v.clone() for k, v in runs.items()}
        out["box"][rows] = box.cpu().to(out["box"].dtype)
        out["iou"][rows] = best.clamp_min(0).cpu()
        out["target_box"][rows] = env.data_boxes[img, who].cpu()
        return out

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, *, run: dict[str, Any]) -> None:
        """Write the refiner's checkpoint (weights and plain data, atomically)."""
        save_checkpoint(path, network=self.net, config={"refiner": {"iterations": self.iterations}}, run=run)

    @classmethod
    def load(cls, path: str | os.PathLike, *, iterations: int | None = None, mirror: bool = False,
             device="cpu") -> "Refiner":
        """A refiner from a checkpoint :meth:`save` wrote (read weights-only); ``mirror``: see the class."""
        state = load_checkpoint(path)
        spec = state["network"]
        if not str(spec.get("class", "")).endswith(":BoxRefiner"):
            raise CheckpointError(f"{path}: not a box refiner's checkpoint (it holds {spec.get('class')!r}); "
                                  "train one with recipes/refine_boxes.py")
        net = build_network(spec, str(path))
        net.load_state_dict(spec["state_dict"])
        stored = (state.get("config") or {}).get("refiner", {}).get("iterations", 1)
        refiner = cls(net.to(device), iterations=iterations or stored, mirror=mirror)
        refiner.path = Path(path)
        return refiner
