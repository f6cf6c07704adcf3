"""Augmentations of the crops the networks learn from: a component a recipe swaps.

Each is a callable on a TensorDict that changes its crops (``pixels``, uint8
(n, 3, S, S)) in place and returns it, so it serves as a replay buffer's ``transform`` or is
called on a sampled batch before the update (:class:`omnidrl.trainer.Learner`'s
``augment``). Labels stay valid: none of them moves the box, so a crop's
``person_coverage`` and its transition's reward are those of the original.

- :class:`FlipHalf` mirrors a random half of a batch left to right.
- :class:`PhotometricAugment` is kornia's colour jitter, greyscale, Gaussian blur,
  Gaussian noise and random erasing (cutout): the variation of real sensors and scenes
  that a rendered training set lacks.

:func:`make_augmentation` builds the one ``config.augment`` names.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase

from .config import AugmentConfig

__all__ = ["FlipHalf", "PhotometricAugment", "Compose", "make_augmentation", "AUGMENTATIONS"]

AUGMENTATIONS = ("none", "photometric")


class FlipHalf:
    """Mirror a random half of a batch's images (``key``, (n, C, H, W)) left to right.

    A mirrored crop shows the same scene, and its box covers the same share of each
    person, so the label stands. Draws from torch's global generator (saved in
    checkpoints with the rest of the RNG state).
    """

    def __init__(self, key: str = "pixels", p: float = 0.5) -> None:
        if not 0 <= p <= 1:
            raise ValueError(f"p must be in [0, 1], got {p}")
        self.key, self.p = key, p

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        x = td.get(self.key)
        flip = (torch.rand(x.shape[0]) < self.p).to(x.device).reshape(-1, *([1] * (x.ndim - 1)))
        td.set(self.key, torch.where(flip, x.flip(-1), x))
        return td


class PhotometricAugment:
    """kornia's photometric augmentations of uint8 crops (see the module docstring).

    Args:
        strength: scales every range (0: identity, 1: the defaults below).
        keys: the crop entries to augment, each with its own random draw (the current and
            the next observation of a transition, as DrQ augments both).

    At ``strength=1``: colour jitter (brightness, contrast, saturation ±0.4, hue ±0.08) with
    p = 0.8, greyscale with p = 0.1, Gaussian blur (σ 0.1–1.6 px) with p = 0.3, Gaussian
    noise (σ 0.04) with p = 0.3, random erasing of 2–15 % of the crop with p = 0.3. Draws
    from torch's global generator.
    """

    def __init__(self, strength: float = 1.0, keys: Sequence = ("pixels", ("next", "pixels"))) -> None:
        import kornia.augmentation as K

        if not 0 <= strength <= 1:
            raise ValueError(f"strength must be in [0, 1], got {strength}")
        s = float(strength)
        self.strength, self.keys = s, tuple(keys)
        self.pipeline = torch.nn.Sequential(
            K.ColorJitter(brightness=0.4 * s, contrast=0.4 * s, saturation=0.4 * s, hue=0.08 * s, p=0.8),
            K.RandomGrayscale(p=0.1 * s),
            K.RandomGaussianBlur((5, 5), (0.1, 0.1 + 1.5 * s), p=0.3),
            K.RandomGaussianNoise(mean=0.0, std=0.04 * s, p=0.3),
            K.RandomErasing(scale=(0.02, 0.02 + 0.13 * s), ratio=(0.3, 3.3), p=0.3),
        )

    @torch.no_grad()
    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if self.strength == 0:
            return td
        for key in self.keys:
            if key not in td.keys(include_nested=True):
                continue
            x = td.get(key)
            if x.shape[0] == 0:
                continue
            out = self.pipeline(x.to(torch.float32) / 255.0).clamp_(0, 1).mul_(255.0).round_().to(torch.uint8)
            td.set(key, out.contiguous())
        return td


class Compose:
    """Apply several augmentations in turn."""

    def __init__(self, *steps: Callable[[TensorDictBase], TensorDictBase]) -> None:
        self.steps = [s for s in steps if s is not None]

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        for step in self.steps:
            td = step(td)
        return td


def make_augmentation(config: AugmentConfig) -> PhotometricAugment | None:
    """The augmentation ``config.augment`` names (None for ``"none"``)."""
    if config.augment == "none":
        return None
    if config.augment == "photometric":
        return PhotometricAugment(config.augment_strength)
    raise ValueError(f"augment must be one of {AUGMENTATIONS}, got {config.augment!r}")
