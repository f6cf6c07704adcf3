"""Verification of a detection's world box: a network that scores whether the box is on a person.

A detector ranks its detections by a score, and the average precision it reaches is decided by
that ranking. The multi-task agents' classifiers score a detection by P(pedestrian) of its
crop, but they were trained on another question: whether a *start* crop covers half of
someone. A start is a loose box, so the classifier learns "a person is somewhere in here", and
calls chairs beside people, tables and partial views pedestrian alike; how confident it is
on boxes that are not on people differs from one agent seed to the next. R-CNN's answer is a
second stage trained on the boxes the first stage proposes (Girshick et al. 2014);
:class:`BoxVerifier` is that for world boxes: it sees the same rectified crop with context as
the box refiner (:class:`~omnidrl.refine.BoxRefiner`, whose convolutions it shares in kind) and
the normalised box, and predicts the logit of "this box overlaps a person by image IoU ≥ 0.5",
the criterion every detection is scored by.

It is trained by logistic regression on boxes drawn from a dataset's training images
(:func:`make_verify_samples`): three in five around the people (jittered as the refiner's boxes
are, the boxes an agent triggers on: on the ceiling renders about 30 % of them overlap their
person by IoU ≥ 0.5, the rest are near misses down to boxes beside the person) and the others
anywhere a person could stand (a person's size at another person's distance, any
azimuth: chairs, tables, furniture and the gaps between people), each labelled by its best IoU
with anyone in the image. Crops are augmented photometrically as they are drawn and mirrored
in training. It is a separate model with its own checkpoint, so it scores any agent's
detections (:class:`~omnidrl.detect.Detector`'s ``verifier``); ``recipes/verify_boxes.py``
trains it.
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

from .checkpoint import CheckpointError, build_network, load_checkpoint, save_checkpoint
from .evaluation import blend_scores, roc_auc  # noqa: F401 - re-exported: the verifier's measures
from .geometry import box_corners
from .refine import (H_BOUNDS, RHO_BOUNDS, W_BOUNDS, BoxRefiner, RefineSettings, _mirrored_features, box_features,
                     crop_boxes, draw_samples, fit_samples, perturb_boxes)

__all__ = ["BoxVerifier", "Verifier", "VerifySettings", "blend_scores", "make_verify_samples", "mirror_samples", "train_verifier",
           "roc_auc"]


class BoxVerifier(BoxRefiner):
    """Crop (n, 3, S, S) uint8 of a box with ``crop_context`` around it and its
    :func:`~omnidrl.refine.box_features` (n, 5) → the logit (n, 1) of "the box overlaps a person
    by IoU ≥ 0.5". The refiner's layers (32-8-4, 64-4-2, 64-3-1 convolutions, FC ``hidden``)
    with one output."""

    def __init__(self, crop_size: int = 64, crop_context: float = 0.25, hidden: int = 256) -> None:
        super().__init__(crop_size, crop_context, hidden)
        self.head[-1] = nn.Linear(hidden, 1)  # PyTorch's default initialisation: a score, not an identity refinement


@dataclass(frozen=True)
class VerifySettings:
    """How a verifier's training boxes are drawn.

    ``around``: the fraction drawn around people, by ``jitter``'s ranges (see
    :class:`~omnidrl.refine.RefineSettings`; ``min_iou`` is not used: every box is kept, labelled
    by its IoU); the rest are placed anywhere a person could stand: a random person's box (its
    height above the floor and size) at another random person's distance, times
    exp(±``rho_spread``), at any azimuth. ``positive_iou``: a box is a positive when it overlaps
    someone at least this much (AP50's criterion).
    """

    around: float = 0.6
    jitter: RefineSettings = RefineSettings()
    rho_spread: float = 0.3
    positive_iou: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.around <= 1.0:
            raise ValueError(f"around must be a fraction in [0, 1], got {self.around!r}")
        if not (math.isfinite(self.rho_spread) and self.rho_spread >= 0):
            raise ValueError(f"rho_spread must be >= 0, got {self.rho_spread!r}")
        if not 0.0 < self.positive_iou <= 1.0:
            raise ValueError(f"positive_iou must be in (0, 1], got {self.positive_iou!r}")


def _anywhere(gt: Tensor, elsewhere: Tensor, spread: float, generator: torch.Generator) -> Tensor:
    """Boxes (n, 5): the people ``gt`` (n, 5) moved to the distance of the people ``elsewhere`` (n, 5),
    times exp(U(−spread, spread)), at a uniform azimuth."""
    u = torch.rand(gt.shape[0], 2, generator=generator).to(gt)
    out = gt.clone()
    out[:, 0] = (elsewhere[:, 0] * ((2 * u[:, 0] - 1) * spread).exp()).clamp(*RHO_BOUNDS)
    out[:, 1] = (2 * u[:, 1] - 1) * math.pi
    return out


def make_verify_samples(env, count: int, settings: VerifySettings = VerifySettings(), *, crop_size: int = 64,
                        crop_context: float = 0.25, seed: int = 0, batch: int = 64, augment=None,
                        keep_boxes: bool = False, progress: bool = False) -> TensorDict:
    """``count`` training samples for a :class:`BoxVerifier`: ``pixels`` (uint8 crops), ``features``,
    ``iou`` (the box's best image IoU with a person of its image, 0 for none) and ``label``
    (``iou >= settings.positive_iou``, float) of boxes drawn from ``env``'s images (an
    :class:`~omnidrl.envs.OmniDetectionEnv` over a training split) as ``settings`` says; only boxes
    wholly in the camera's view are kept. ``augment`` is applied to each crop once, as it is drawn;
    ``keep_boxes`` adds each sample's world ``box`` (5,) and its dataset ``image`` index."""

    def draw(people, g, room):
        pick = people[torch.randint(0, people.shape[0], (batch,), generator=g)]
        other = people[torch.randint(0, people.shape[0], (batch,), generator=g)]
        img = pick[:, 0].to(env.device)
        gt = env.data_boxes[img, pick[:, 1].to(env.device)]
        near = torch.rand(batch, generator=g) < settings.around
        box = torch.where(near[:, None].to(env.device), perturb_boxes(gt, settings.jitter, g),
                          _anywhere(gt, env.data_boxes[other[:, 0].to(env.device), other[:, 1].to(env.device)],
                                    settings.rho_spread, g))
        box[:, 3] = box[:, 3].clamp(*W_BOUNDS)
        box[:, 4] = box[:, 4].clamp(*H_BOUNDS)
        seen = env._per_camera(img, lambda cam, r: cam.visible_world(box_corners(box if r is None else box[r])).all(-1))
        if not seen.any():
            return None
        box, img = box[seen][:room], img[seen][:room]
        iou, _ = env.image_overlap(box, img)
        best = torch.where(env.data_valid[img], iou, torch.zeros_like(iou)).amax(-1).clamp_min(0)
        part = TensorDict({"pixels": crop_boxes(env, box, img, crop_size, crop_context).cpu(),
                           "features": box_features(box).cpu(), "iou": best.float().cpu(),
                           "label": (best >= settings.positive_iou).float().cpu()}, batch_size=[box.shape[0]])
        if keep_boxes:
            part["box"], part["image"] = box.cpu(), img.cpu()
        return part

    return draw_samples(env, count, draw, seed=seed, batch=batch, augment=augment, progress=progress, what="box verifier",
                        failure="boxes inside the camera's view")


def mirror_samples(td: TensorDict) -> TensorDict:
    """Verifier samples mirrored left to right: the crop's columns reversed, sin β negated (the label is unchanged)."""
    out = td.clone()
    out["pixels"] = td["pixels"].flip(-1)
    out["features"] = _mirrored_features(td["features"])
    return out


def train_verifier(net: BoxVerifier, samples: TensorDict, *, updates: int = 6000, batch_size: int = 64, lr: float = 1e-3,
                   augment=None, seed: int = 0, progress: bool = False) -> list[float]:
    """Fit ``net`` to ``samples`` (:func:`make_verify_samples`) by logistic regression on their labels
    with Adam (its rate cosine-annealed to 0); a random half of every batch is mirrored
    (:func:`mirror_samples`) and ``augment``, if given, applied to every batch. Returns the losses."""

    def logistic(net, td):
        return nn.functional.binary_cross_entropy_with_logits(net(td["pixels"], td["features"]).reshape(-1), td["label"])

    return fit_samples(net, samples, logistic, mirror_samples, updates=updates, batch_size=batch_size, lr=lr,
                       augment=augment, seed=seed, progress=progress, what="box verifier")


class Verifier:
    """A trained :class:`BoxVerifier` scoring detections: P(the box overlaps a person by IoU ≥ 0.5).

    ``mirror``: each score is the mean of the crop's and of its mirror image's (twice the
    network's passes, :attr:`passes`).
    """

    def __init__(self, net: BoxVerifier, mirror: bool = False) -> None:
        self.net = net.eval()
        self.mirror = bool(mirror)
        self.path: Path | None = None  # the file it was loaded from (load)

    @property
    def passes(self) -> int:
        """Network passes per scored box."""
        return 2 if self.mirror else 1

    def probabilities(self, pixels: Tensor, features: Tensor) -> Tensor:
        """P (n,) of crops ``pixels`` and :func:`~omnidrl.refine.box_features` ``features``."""
        p = torch.sigmoid(self.net(pixels, features).reshape(-1))
        if self.mirror:
            p = (p + torch.sigmoid(self.net(pixels.flip(-1), _mirrored_features(features)).reshape(-1))) / 2
        return p

    @torch.no_grad()
    def score(self, env, box: Tensor, image_idx: Tensor, images: Tensor | None = None, chunk: int = 256) -> Tensor:
        """P (n,) of world boxes ``box`` (n, 5) on ``env``'s dataset images ``image_idx`` (n,) (or on
        ``images``, see :func:`~omnidrl.refine.crop_boxes`)."""
        if box.ndim != 2 or box.shape[-1] != 5 or image_idx.shape != box.shape[:1]:
            raise ValueError(f"box must be (n, 5) world boxes with image_idx (n,), got {tuple(box.shape)} and "
                             f"{tuple(image_idx.shape)}")
        if not torch.isfinite(box).all():
            raise ValueError("box holds NaN or infinite values")
        out = torch.empty(box.shape[0])
        device = next(self.net.parameters()).device
        for s in range(0, box.shape[0], chunk):
            b, i = box[s : s + chunk], image_idx[s : s + chunk]
            pixels = crop_boxes(env, b, i, self.net.crop_size, self.net.crop_context, images)
            out[s : s + chunk] = self.probabilities(pixels.to(device), box_features(b).to(device)).float().cpu()
        return out

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, *, run: dict[str, Any]) -> None:
        """Write the verifier's checkpoint (weights and plain data, atomically)."""
        save_checkpoint(path, network=self.net, config={"verifier": {}}, run=run)

    @classmethod
    def load(cls, path: str | os.PathLike, *, mirror: bool = False, device="cpu") -> "Verifier":
        """A verifier from a checkpoint :meth:`save` wrote (read weights-only)."""
        state = load_checkpoint(path)
        spec = state["network"]
        if not str(spec.get("class", "")).endswith(":BoxVerifier"):
            raise CheckpointError(f"{path}: not a box verifier's checkpoint (it holds {spec.get('class')!r}); "
                                  "train one with recipes/verify_boxes.py")
        net = build_network(spec, str(path))
        net.load_state_dict(spec["state_dict"])
        verifier = cls(net.to(device), mirror=mirror)
        verifier.path = Path(path)
        return verifier
