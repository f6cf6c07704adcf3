"""Example: the main recipe (``recipes/multitask_ddqn.py``) with a Q-network defined here.

    python recipes/examples/residual_qnet.py --preset smoke --out logs/example-residual
    python recipes/evaluate.py --checkpoint logs/example-residual/checkpoint.pt

The one change: ``ResidualQNet`` (a small residual CNN whose trunk a classifier shares)
replaces ``MultiTaskNet``. It subclasses ``omnidrl.modules.QNetwork``, so it records its
constructor's arguments and the checkpoint names this file and class: ``evaluate.py``,
``detect.py`` and ``--resume`` rebuild it with no further flags (files under ``recipes/``
are trusted to define networks; see ``omnidrl.checkpoint``). Every option of the main
recipe works here too.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # recipes/, for the main recipe
import multitask_ddqn  # noqa: E402

from omnidrl.agent import extra_dim  # noqa: E402
from omnidrl.modules import QNetwork, check_pixels  # noqa: E402


class ResidualQNet(QNetwork):
    """conv 32-5-2 → two residual blocks (32 channels, stride 2) → shared features; a Q-head on them
    and the observation's extras (→ 9 Q-values) and a classifier head (→ none, pedestrian)."""

    def __init__(self, crop_size: int = 84, extra_dim: int = 0, channels: int = 32, hidden: int = 256) -> None:
        super().__init__(crop_size, extra_dim)
        self.stem = nn.Sequential(nn.Conv2d(3, channels, 5, 2, 2), nn.ReLU())
        self.blocks = nn.ModuleList(nn.Sequential(nn.Conv2d(channels, channels, 3, 2, 1), nn.ReLU(),
                                                  nn.Conv2d(channels, channels, 3, 1, 1)) for _ in range(2))
        self.pool = nn.AdaptiveAvgPool2d(4)
        feat = channels * 16
        self.q_head = nn.Sequential(nn.Linear(feat + extra_dim, hidden), nn.ReLU(), nn.Linear(hidden, 9))
        self.cls_head = nn.Sequential(nn.Linear(feat, hidden), nn.ReLU(), nn.Linear(hidden, 2))

    def features(self, pixels):
        x = self.stem(check_pixels(pixels, self.crop_size))
        for block in self.blocks:
            x = torch.relu(block(x) + nn.functional.avg_pool2d(x, 2, ceil_mode=True))  # the skip, downsampled to match
        return self.pool(x).flatten(1)

    def forward(self, pixels, *extras):
        lead = pixels.shape[:-3]
        extra = [e.reshape(-1, e.shape[-1]).float() for e in extras]
        return self.q_head(torch.cat([self.features(pixels), *extra], -1)).reshape(*lead, -1)

    def classify(self, pixels):
        return self.cls_head(self.features(pixels)).reshape(*pixels.shape[:-3], 2)


def make_network(cfg, env):
    """THE CHANGE: the residual network above instead of the paper's multi-task network."""
    return ResidualQNet(cfg.env.crop_size, extra_dim(env))


if __name__ == "__main__":
    multitask_ddqn.main(recipe="residual_qnet", make_network=make_network)
