"""The paper's networks: a DQN-only net and the multi-task net with a classification branch.

Both take the crop ``pixels`` (..., 3, S, S) as uint8 (or float in [0, 255]) and scale it
to [0, 1] themselves, so replay buffers keep compact uint8 crops. Optional extra inputs
(the action history, the normalised box) are flattened and joined before the first
fully connected layer. Any input size S works (224 in the paper, 84 on CPUs): the
flattened size is found by a dry run at construction.

Layers (conv: out channels, kernel, stride; all followed by ReLU):

========================  =====================================================
DQN-only                  conv 32-8-4, 64-4-2, 64-3-1, 32-3-1, 32-3-1 → FC 512 → 9
multi-task, shared        conv 32-8-4, 64-4-2, 64-3-1
multi-task, DQN branch    conv 32-3-1, 32-3-1 → FC 512 → 9
multi-task, classifier    conv 32-3-1, 32-3-1 → FC 256 → 2 (none, pedestrian)
========================  =====================================================

The shared layers are those of Mnih et al.'s DQN (an 84×84 crop leaves them as 7×7×64);
the branch layers pad by one, so they keep that size, and use 32 channels to keep the
cost of an update near that of the classic DQN on a CPU. Both agents evaluate the same
layers on the way to their Q-values, so their comparison is like for like.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..checkpoint import RecordsArgs

__all__ = ["QNetwork", "DQNNet", "MultiTaskNet", "ClassifierHead", "check_pixels"]


def _conv(cin: int, cout: int, k: int, s: int, pad: int = 0) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, s, padding=pad), nn.ReLU(inplace=True)]


def _trunk() -> nn.Sequential:
    return nn.Sequential(*_conv(3, 32, 8, 4), *_conv(32, 64, 4, 2), *_conv(64, 64, 3, 1))


def _branch() -> nn.Sequential:
    return nn.Sequential(*_conv(64, 32, 3, 1, 1), *_conv(32, 32, 3, 1, 1), nn.Flatten())


def check_pixels(pixels: Tensor, size: int) -> Tensor:
    """Pixels (..., 3, S, S) as a float batch (n, 3, S, S) in [0, 1], channels-last (the
    layout oneDNN's convolutions run fastest in, like the networks' weights)."""
    if pixels.ndim < 4 or pixels.shape[-3:] != (3, size, size):
        raise ValueError(f"pixels must have shape (..., 3, {size}, {size}), got {tuple(pixels.shape)}")
    x = pixels.reshape(-1, 3, size, size).to(torch.float32) / 255.0
    return x.contiguous(memory_format=torch.channels_last)


def _join(features: Tensor, extras: Sequence[Tensor], lead: torch.Size) -> Tensor:
    if not extras:
        return features
    flat = [e.reshape(*lead, -1).to(features.dtype).reshape(features.shape[0], -1) for e in extras]
    return torch.cat([features, *flat], dim=-1)


class QNetwork(RecordsArgs, nn.Module):
    """Base class of Q-networks that checkpoints can rebuild.

    A subclass's ``forward(pixels, *extras)`` maps crops (..., 3, S, S) and the
    observation's extra inputs to Q-values (..., 9); one that also defines
    ``classify(pixels)`` → logits (..., 2) (none, pedestrian) has a classification branch,
    which :class:`omnidrl.agent.Agent` then uses to pick starts. The constructor's
    arguments (plain data) are recorded (:class:`omnidrl.checkpoint.RecordsArgs`), so a
    checkpoint names the class and its arguments and any reader rebuilds the network.
    """

    def __init__(self, crop_size: int, extra_dim: int) -> None:
        super().__init__()
        if crop_size < 36:
            raise ValueError(f"crop_size must be >= 36 for these networks, got {crop_size}")
        if extra_dim < 0:
            raise ValueError(f"extra_dim must be >= 0, got {extra_dim}")
        self.crop_size = crop_size
        self.extra_dim = extra_dim

    def _features_dim(self, *modules: nn.Module) -> int:
        with torch.no_grad():
            x = torch.zeros(1, 3, self.crop_size, self.crop_size)
            for m in modules:
                x = m(x)
        return x.shape[-1]


class DQNNet(QNetwork):
    """The DQN-only network: 5 conv + 2 FC → 9 Q-values.

    ``forward(pixels, *extras)``: pixels (..., 3, S, S), extras (..., k_i) with
    Σ k_i = ``extra_dim`` → Q-values (..., num_actions).
    """

    def __init__(self, crop_size: int = 84, extra_dim: int = 0, num_actions: int = 9, hidden: int = 512) -> None:
        super().__init__(crop_size, extra_dim)
        self.trunk = _trunk()
        self.branch = _branch()
        feat = self._features_dim(self.trunk, self.branch)
        self.head = nn.Sequential(nn.Linear(feat + extra_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, num_actions))
        self.to(memory_format=torch.channels_last)

    def forward(self, pixels: Tensor, *extras: Tensor) -> Tensor:
        lead = pixels.shape[:-3]
        x = check_pixels(pixels, self.crop_size)
        x = _join(self.branch(self.trunk(x)), extras, lead)
        return self.head(x).reshape(*lead, -1)


class MultiTaskNet(QNetwork):
    """The multi-task network: 3 shared conv; DQN branch (2 conv + 2 FC → 9 Q-values);
    classification branch (2 conv + 2 FC → 2 logits: none, pedestrian).

    ``forward(pixels, *extras)`` gives Q-values (..., 9) like :class:`DQNNet`;
    ``classify(pixels)`` gives class logits (..., 2). Both share ``trunk``.
    """

    def __init__(self, crop_size: int = 84, extra_dim: int = 0, num_actions: int = 9, hidden: int = 512, cls_hidden: int = 256) -> None:
        super().__init__(crop_size, extra_dim)
        self.trunk = _trunk()
        self.q_branch = _branch()
        self.cls_branch = _branch()
        feat = self._features_dim(self.trunk, self.q_branch)
        self.q_head = nn.Sequential(nn.Linear(feat + extra_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, num_actions))
        self.cls_head = nn.Sequential(nn.Linear(feat, cls_hidden), nn.ReLU(inplace=True), nn.Linear(cls_hidden, 2))
        self.to(memory_format=torch.channels_last)

    def forward(self, pixels: Tensor, *extras: Tensor) -> Tensor:
        lead = pixels.shape[:-3]
        x = check_pixels(pixels, self.crop_size)
        x = _join(self.q_branch(self.trunk(x)), extras, lead)
        return self.q_head(x).reshape(*lead, -1)

    def classify(self, pixels: Tensor) -> Tensor:
        lead = pixels.shape[:-3]
        x = check_pixels(pixels, self.crop_size)
        return self.cls_head(self.cls_branch(self.trunk(x))).reshape(*lead, 2)


class ClassifierHead(nn.Module):
    """``MultiTaskNet.classify`` as a module of its own (for a TensorDictModule)."""

    def __init__(self, net: MultiTaskNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, pixels: Tensor) -> Tensor:
        return self.net.classify(pixels)
