"""Augmentations of the crops the networks learn from: a component a recipe swaps.

Each is a callable on a TensorDict that changes its crops (``pixels``, uint8
(n, 3, S, S)) in place and returns it, so it serves as a replay buffer's ``transform`` or is
called on a sampled batch before the update (:class:`omnidrl.trainer.Learner`'s
``augment``). Labels stay valid: none of them moves the box, so a crop's
``person_coverage`` and its transition's reward are those of the original.

- :class:`FlipHalf` mirrors a random half of a batch left to right.
- :class:`PhotometricAugment` is colour jitter (:class:`ColourJitter`), greyscale and
  kornia's Gaussian blur, Gaussian noise and random erasing (cutout): the variation of
  real sensors and scenes that a rendered training set lacks.
- :class:`LeanPhotometricAugment` is the same augmentation with the same distributions,
  drawing random numbers only for the images each step picks and applying each step
  directly (one affine colour product, a separable blur of the picked images, noise
  drawn for them alone, one rectangle each erased): less than half the time of
  :class:`PhotometricAugment`, whose draws are kornia's to the bit.
- :class:`ColourJitter` draws brightness, contrast, saturation and hue changes as one
  affine colour transform per crop (hue a rotation about the grey axis in YIQ space), so
  a batch costs one small matrix product: kornia's ``ColorJitter`` goes through HSV and
  takes about 30 times longer on a CPU, more than the update it would serve.

:func:`make_augmentation` builds the one ``config.augment`` names.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase

from .config import AUGMENTATIONS, AugmentConfig

__all__ = ["FlipHalf", "colour_transform", "ColourJitter", "PhotometricAugment", "LeanPhotometricAugment", "Compose",
           "make_augmentation", "AUGMENTATIONS"]

# RGB -> YIQ (NTSC): Y is the luminance; a hue change turns the chroma plane (I, Q) about the Y axis
_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], dtype=torch.float64)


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


def _colour_matrix(x: torch.Tensor, hue: torch.Tensor, saturation: torch.Tensor, brightness: torch.Tensor) -> torch.Tensor:
    """The (n, 3, 3) matrices of :func:`colour_transform`'s first three changes, in ``x``'s dtype and device."""
    n = x.shape[0]
    yiq = _YIQ.to(x)
    theta = 2 * math.pi * hue.to(x)
    rot = torch.zeros(n, 3, 3, dtype=x.dtype, device=x.device)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2] = torch.cos(theta), -torch.sin(theta)
    rot[:, 2, 1], rot[:, 2, 2] = torch.sin(theta), torch.cos(theta)
    grey = torch.ones(3, 1, dtype=x.dtype, device=x.device) @ yiq[:1]  # every channel takes the luminance
    sat = saturation.to(x)[:, None, None]
    m = brightness.to(x)[:, None, None] * (sat * torch.eye(3, dtype=x.dtype, device=x.device) + (1 - sat) * grey)
    return m @ torch.linalg.inv(yiq) @ rot @ yiq


def colour_transform(x: torch.Tensor, hue: torch.Tensor, saturation: torch.Tensor, brightness: torch.Tensor,
                     contrast: torch.Tensor) -> torch.Tensor:
    """Images (n, 3, H, W) in [0, 1] with per-image colour changes (n,) each, clipped to [0, 1].

    ``hue`` turns (1: a full turn) of the chroma about the grey axis in YIQ space (the
    luminance stays); ``saturation`` blends with the luminance (0: grey, 1: unchanged);
    ``brightness`` scales; ``contrast`` blends with the image's mean luminance (1: unchanged).
    Applied in that order; the first three make one 3×3 matrix per image.
    """
    n = x.shape[0]
    yiq = _YIQ.to(x)
    m = _colour_matrix(x, hue, saturation, brightness)
    y = torch.bmm(m, x.reshape(n, 3, -1)).reshape(x.shape)
    luma = torch.einsum("j,njhw->nhw", yiq[0], y).mean((-1, -2))
    c = contrast.to(x)[:, None, None, None]
    return y.mul_(c).add_((1 - c) * luma[:, None, None, None]).clamp_(0, 1)  # c y + (1 - c) luma, in place


class ColourJitter(torch.nn.Module):
    """Random brightness, contrast, saturation and hue (:func:`colour_transform`) of images in [0, 1].

    Per image, with probability ``p``: hue ``U(-hue, hue)`` turns, saturation, brightness and
    contrast factors ``U(1 - v, 1 + v)`` for their ``v``. Draws from torch's global generator.
    """

    def __init__(self, brightness: float = 0.4, contrast: float = 0.4, saturation: float = 0.4, hue: float = 0.08,
                 p: float = 0.8) -> None:
        super().__init__()
        for name, v in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if not 0 <= hue <= 0.5 or not 0 <= p <= 1:
            raise ValueError(f"hue must be in [0, 0.5] and p in [0, 1], got {hue}, {p}")
        self.brightness, self.contrast, self.saturation, self.hue, self.p = brightness, contrast, saturation, hue, p

    def factors(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Hue, saturation, brightness and contrast (n,) each from uniforms ``u`` (n, ≥ 5): column 4 decides
        whether an image is jittered, columns 0-3 draw its changes."""
        on = u[:, 4] < self.p
        draw = lambda k, v: torch.where(on, 1 + (2 * u[:, k] - 1) * v, 1.0)  # noqa: E731
        hue = torch.where(on, (2 * u[:, 0] - 1) * self.hue, 0.0)
        return hue, draw(1, self.saturation), draw(2, self.brightness), draw(3, self.contrast)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return colour_transform(x, *self.factors(torch.rand(x.shape[0], 5)))


class PhotometricAugment:
    """kornia's photometric augmentations of uint8 crops (see the module docstring).

    Args:
        strength: scales every range (0: identity, 1: the defaults below).
        keys: the crop entries to augment, each with its own random draw (the current and
            the next observation of a transition, as DrQ augments both).

    At ``strength=1``: colour jitter (:class:`ColourJitter`: brightness, contrast, saturation
    ±0.4, hue ±0.08 turns) with p = 0.8, greyscale with p = 0.1 (kornia), Gaussian blur
    (σ 0.1–1.6 px) with p = 0.3, Gaussian noise (σ 0.04) with p = 0.3 and random erasing of
    2–15 % of the crop with p = 0.3 (kornia's). Draws from torch's global generator.
    """

    def __init__(self, strength: float = 1.0, keys: Sequence = ("pixels", ("next", "pixels"))) -> None:
        import kornia.augmentation as K

        if not 0 <= strength <= 1:
            raise ValueError(f"strength must be in [0, 1], got {strength}")
        s = float(strength)
        self.strength, self.keys = s, tuple(keys)
        noise = K.RandomGaussianNoise(mean=0.0, std=0.04 * s, p=0.3)
        self.pipeline = torch.nn.Sequential(
            ColourJitter(brightness=0.4 * s, contrast=0.4 * s, saturation=0.4 * s, hue=0.08 * s, p=0.8),
            K.RandomGrayscale(p=0.1 * s),
            K.RandomGaussianBlur((5, 5), (0.1, 0.1 + 1.5 * s), p=0.3),
            noise,
            K.RandomErasing(scale=(0.02, 0.02 + 0.13 * s), ratio=(0.3, 3.3), p=0.3),
        )
        # the fast path reads kornia's parameter draws (kornia >= 0.9, whose noise is one of them); with an older
        # kornia the modules run as they are
        self._fast = all(hasattr(m, "forward_parameters") and hasattr(m, "apply_transform") for m in self.pipeline[1:]) and \
            getattr(noise, "_param_generator", None) is not None

    @torch.no_grad()
    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if self.strength == 0:
            return td
        for key in self.keys:
            if key not in td.keys(include_nested=True):
                continue
            x = self._crops(td, key)
            if x.shape[0] == 0:
                continue
            td.set(key, self._augment_uint8(x).contiguous())
        return td

    @staticmethod
    def _crops(td: TensorDictBase, key) -> torch.Tensor:
        """``td[key]``, which must be a batch of colour crops (n, 3, H, W): else a ValueError naming the key."""
        x = td.get(key)
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"augmentation: {key!r} must hold crops of shape (n, 3, H, W), got {tuple(x.shape)}")
        return x

    def _augment_uint8(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`augment` of uint8 crops, as uint8 again (rounded)."""
        return self.augment(x.to(torch.float32) / 255.0).clamp_(0, 1).mul_(255.0).round_().to(torch.uint8)

    def augment(self, x: torch.Tensor) -> torch.Tensor:
        """The pipeline on float images (n, 3, H, W) in [0, 1]: the very numbers ``self.pipeline(x)`` gives.

        Each kornia step draws its parameters as its own ``forward`` does (``forward_parameters``,
        for the whole batch, from torch's global generator) and applies its transform to the
        images it selected only; kornia transforms every image and then keeps the selected ones,
        with checks and bookkeeping around each call that cost more than the transforms (1.7x the
        time of this path for a batch of 32 crops of 84 px on one core).
        """
        if not self._fast:
            return self.pipeline(x)
        x = self.pipeline[0](x)
        n = x.shape[0]
        for step in self.pipeline[1:]:
            params = step.forward_parameters(x.shape)  # per image, the noise included: the chosen rows are picked
            chosen = (params["batch_prob"] > 0.5).nonzero().squeeze(1)
            if chosen.numel() == 0:
                continue
            picked = {k: v[chosen] if k != "forward_input_shape" and v.ndim and v.shape[0] == n else v
                      for k, v in params.items()}
            x.index_copy_(0, chosen, step.apply_transform(x[chosen], picked, step.flags))
        return x


class LeanPhotometricAugment(PhotometricAugment):
    """:class:`PhotometricAugment`'s steps, in its order and with its distributions, drawn lean.

    Per image, one row of uniforms (torch's global generator) decides every step and its
    parameters; Gaussian noise is drawn for the images that get it alone. The steps:

    1. colour jitter with p = 0.8 (:class:`ColourJitter`'s ranges; its contrast blend is
       folded into the colour matrix: the blend target, the mean luminance, is linear in
       the image, so the step is one ``baddbmm`` of each image with a 3×3 matrix and an
       offset, then clipped to [0, 1]);
    2. greyscale with p = 0.1 (luminance 0.299 R + 0.587 G + 0.114 B, kornia's weights);
    3. Gaussian blur with p = 0.3: σ ~ U(0.1, 0.1 + 1.5 s) px, 5 taps a side, reflected
       borders, separable (as kornia's ``RandomGaussianBlur((5, 5), ...)``);
    4. Gaussian noise with p = 0.3, σ 0.04 s;
    5. random erasing with p = 0.3: a rectangle of U(0.02, 0.02 + 0.13 s) of the area, its
       height over width from U(0.3, 1) or U(1, 3.3) by a fair coin, sides rounded and
       clamped to the crop, its corner uniform over the places it fits, filled with 0
       (kornia's ``RandomErasing`` draw).

    The numbers differ from :class:`PhotometricAugment`'s (other draws, and every key's crops
    are augmented as one batch); the distributions are the same (tested against kornia's on the
    statistics of many draws). ``pipeline`` is the parent's (kornia's modules, for reference);
    :meth:`augment` does not call it.
    """

    def __init__(self, strength: float = 1.0, keys: Sequence = ("pixels", ("next", "pixels"))) -> None:
        super().__init__(strength, keys)
        s = self.strength
        self.colour = self.pipeline[0]
        self.p_grey, self.sigma = 0.1 * s, (0.1, 0.1 + 1.5 * s)
        self.noise_std, self.erase_scale, self.erase_ratio = 0.04 * s, (0.02, 0.02 + 0.13 * s), (0.3, 3.3)

    @torch.no_grad()
    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        """Every key's crops augmented in one batch (each crop with its own draw), as uint8 again."""
        if self.strength == 0:
            return td
        crops = {k: self._crops(td, k) for k in self.keys if k in td.keys(include_nested=True)}
        crops = {k: x for k, x in crops.items() if x.shape[0] > 0}
        if not crops:
            return td
        out = self._augment_uint8(torch.cat(list(crops.values())))
        for key, part in zip(crops, out.split([x.shape[0] for x in crops.values()])):
            td.set(key, part.contiguous())
        return td

    def _colour(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        hue, sat, bright, contrast = self.colour.factors(u)
        n = x.shape[0]
        m = _colour_matrix(x, hue, sat, bright)  # (n, 3, 3): saturation, brightness and hue
        flat = x.reshape(n, 3, -1)
        # contrast: c (M x) + (1 - c) * mean luminance of M x, which is yiq[0] M mean(x)
        luma = ((_YIQ[0].to(x) @ m) * flat.mean(-1)).sum(-1).reshape(n, 1, 1)
        k = contrast[:, None, None]
        return torch.baddbmm((1 - k) * luma, k * m, flat).clamp_(0, 1).reshape(x.shape)

    def augment(self, x: torch.Tensor) -> torch.Tensor:
        """The five steps on float images (n, 3, H, W) in [0, 1], in place where it can."""
        n, _, h, w = x.shape
        u = torch.rand(n, 15).to(x)  # torch's global generator, as every augmentation here draws
        x = self._colour(x, u)
        picked = lambda col, p: (u[:, col] < p).nonzero().squeeze(1)  # noqa: E731
        grey = picked(5, self.p_grey)
        if grey.numel():
            luma = torch.einsum("c,nchw->nhw", _YIQ[0].to(x), x[grey])
            x.index_copy_(0, grey, luma[:, None].expand(-1, 3, -1, -1))
        blur = picked(6, 0.3)
        if blur.numel():
            x.index_copy_(0, blur, self._blur(x[blur], self.sigma[0] + (self.sigma[1] - self.sigma[0]) * u[blur, 7]))
        noisy = picked(8, 0.3)
        if noisy.numel():
            x.index_add_(0, noisy, torch.randn(noisy.numel(), *x.shape[1:]).to(x).mul_(self.noise_std))
        erase = picked(9, 0.3)
        if erase.numel():
            v = u[erase]
            lo, hi = self.erase_scale
            area = (lo + (hi - lo) * v[:, 10]) * (h * w)
            r0, r1 = self.erase_ratio
            ratio = torch.where(v[:, 11] < 0.5, r0 + (1 - r0) * v[:, 12], 1 + (r1 - 1) * v[:, 12])
            bh = torch.round((area * ratio).sqrt()).clamp(1, h)
            bw = torch.round((area / ratio).sqrt()).clamp(1, w)
            ys = (v[:, 13] * (h - bh + 1)).floor()
            xs = (v[:, 14] * (w - bw + 1)).floor()
            for i, y0, x0, hh, ww in zip(erase.tolist(), ys.tolist(), xs.tolist(), bh.tolist(), bw.tolist()):
                x[i, :, int(y0):int(y0 + hh), int(x0):int(x0 + ww)] = 0
        return x

    @staticmethod
    def _blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """Images (k, C, H, W) blurred by a separable 5-tap Gaussian of σ (k,) each, borders reflected."""
        k, c, h, w = x.shape
        taps = torch.arange(-2, 3, dtype=x.dtype, device=x.device)
        g = torch.exp(-(taps[None] ** 2) / (2 * sigma[:, None].to(x.dtype) ** 2))
        g = (g / g.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (k C, 5)
        y = torch.nn.functional.pad(x.reshape(1, k * c, h, w), (2, 2, 2, 2), mode="reflect")
        y = torch.nn.functional.conv2d(y, g[:, None, None, :], groups=k * c)
        y = torch.nn.functional.conv2d(y, g[:, None, :, None], groups=k * c)
        return y.reshape(k, c, h, w)


class Compose:
    """Apply several augmentations in turn."""

    def __init__(self, *steps: Callable[[TensorDictBase], TensorDictBase]) -> None:
        self.steps = [s for s in steps if s is not None]

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        for step in self.steps:
            td = step(td)
        return td


def make_augmentation(config: AugmentConfig) -> PhotometricAugment | None:
    """The augmentation ``config.augment`` names (None for ``"none"``; the config admits only
    :data:`AUGMENTATIONS`)."""
    if config.augment == "none":
        return None
    return {"photometric": PhotometricAugment, "photometric-lean": LeanPhotometricAugment}[config.augment](config.augment_strength)
