"""Replay: what collected data is stored, the classifier's start crops, and prioritized
sampling without TorchRL's compiled extension.

TorchRL's :class:`~torchrl.data.PrioritizedSampler` keeps priorities in sum and min
segment trees from its C++ extension (``torchrl._torchrl``); where that extension does not
load against the installed torch (it is built for one torch release), the sampler raises
``SumSegmentTreeFp32 is not available``. :class:`TorchPrioritizedSampler` is that same
TorchRL sampler, with the same sampling, importance weights and priority updates, whose
trees are plain torch tensors (:class:`SumTree`, :class:`MinTree`: O(capacity) per query
instead of O(log capacity), a few microseconds for the buffers used here). It plugs into
:class:`~torchrl.data.TensorDictPrioritizedReplayBuffer` as ``sampler=``.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer
from tqdm.auto import tqdm

from .config import Config

__all__ = ["REPLAY_KEYS", "replay_view", "SumTree", "MinTree", "TorchPrioritizedSampler", "make_start_crops",
           "start_crops_per_batch"]

REPLAY_KEYS = ("pixels", "action_history", "box_features", "action_mask", "person_coverage", "action", "expert_action", "iou")
_NEXT_KEYS = ("pixels", "action_history", "box_features", "action_mask", "reward", "done", "terminated", "truncated")


def replay_view(data: TensorDictBase) -> TensorDictBase:
    """The entries of collected data worth storing: observations, action, and the next step's."""
    root = [k for k in REPLAY_KEYS if k in data.keys()]
    nxt = [("next", k) for k in _NEXT_KEYS if k in data["next"].keys()]
    return data.select(*root, *nxt)


# ---------------------------------------------------------------------- priorities
class _Tree:
    """A flat array of ``capacity`` float64 values with the segment-tree interface TorchRL's
    sampler uses: item get/set by index tensors, ``query(start, end)`` and (for sums)
    ``scan_lower_bound(mass)``."""

    neutral = 0.0

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.values = torch.full((int(capacity),), self.neutral, dtype=torch.float64)

    def __len__(self) -> int:
        return self.values.numel()

    @staticmethod
    def _index(index) -> torch.Tensor:
        return torch.as_tensor(index, dtype=torch.long).reshape(-1)

    def __getitem__(self, index):
        if isinstance(index, (int, np.integer)):
            return float(self.values[int(index)])
        return self.values[self._index(index)]

    def __setitem__(self, index, value) -> None:
        idx = self._index(index)
        if idx.numel():
            self.values[idx] = torch.as_tensor(value, dtype=torch.float64).reshape(-1).expand(idx.numel())

    def query(self, start, end) -> float:
        raise NotImplementedError


class SumTree(_Tree):
    """Sums of priorities; ``scan_lower_bound(mass)`` is the first index whose prefix sum reaches each mass."""

    def query(self, start, end) -> float:
        return float(self.values[int(start) : int(end)].sum())

    def scan_lower_bound(self, mass) -> torch.Tensor:
        prefix = torch.cumsum(self.values, 0)
        mass = torch.as_tensor(mass, dtype=torch.float64).reshape(-1)
        return torch.searchsorted(prefix, mass, right=True).clamp_max(len(self) - 1)


class MinTree(_Tree):
    """Minima of priorities (unwritten entries are +inf, neutral for a minimum)."""

    neutral = float("inf")

    def query(self, start, end) -> float:
        part = self.values[int(start) : int(end)]
        return float(part.min()) if part.numel() else float("inf")


class TorchPrioritizedSampler(PrioritizedSampler):
    """TorchRL's :class:`~torchrl.data.PrioritizedSampler` with torch-tensor trees (see the module docstring).

    Args are those of ``PrioritizedSampler``: ``max_capacity``, ``alpha`` (priority
    exponent), ``beta`` (importance-sampling exponent), ``eps``, ...
    """

    def _init(self) -> None:
        self._sum_tree = SumTree(self._max_capacity)
        self._min_tree = MinTree(self._max_capacity)
        self._max_priority = None

    def _tree_argmax(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self._sum_tree.values.max(0)


# ---------------------------------------------------------------------- the classifier's start crops
def start_crops_per_batch(config: Config) -> int:
    """How many of a classifier batch's ``batch_size`` crops are start crops (at least one)."""
    fraction = config.classifier.cls_start_fraction
    if not 0 < fraction <= 1:
        raise ValueError(f"cls_start_fraction must be in (0, 1], got {fraction}")
    return max(1, round(config.buffer.batch_size * fraction))


def make_start_crops(dataset, config: Config, *, kind: str = "omni", device="cpu", seed: int = 0, unwarper=None,
                     images: torch.Tensor | None = None, transform=None, progress: bool = False) -> TensorDictReplayBuffer:
    """``config.classifier.cls_start_crops`` crops of jittered test starts on ``dataset``'s
    images, with their ``person_coverage``, in a uniform replay buffer that samples
    :func:`start_crops_per_batch` of them at a time (``transform``, e.g.
    :class:`omnidrl.augment.FlipHalf`, applied to each sampled batch).

    At test time the classifier scores the large start boxes; the agent's replayed crops
    hold few of those (one per episode), so part of each classifier batch comes from here.
    Starts are drawn uniformly (not biased to those holding a person, as training episodes
    are), so both classes appear as they do at test time.
    """
    from .envs.factory import make_env

    count = config.classifier.cls_start_crops
    if count < 1:
        raise ValueError(f"cls_start_crops must be >= 1, got {count}")
    env = make_env(dataset, config.replace(train_start="test"), kind=kind, num_envs=min(64, count), device=device,
                   seed=seed + 7919, unwarper=unwarper, images=images)
    env.positive_start_prob = 0.0
    parts, have = [], 0
    with torch.no_grad(), tqdm(total=count, desc="start crops for the classifier", unit="crop", disable=not progress) as bar:
        while have < count:
            td = env.reset().select("pixels", "person_coverage")
            parts.append(td[: count - have])
            have += parts[-1].shape[0]
            bar.update(parts[-1].shape[0])
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(count), batch_size=start_crops_per_batch(config),
                                    transform=transform)
    buffer.extend(torch.cat(parts).to("cpu"))
    return buffer
