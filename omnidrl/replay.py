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

__all__ = ["REPLAY_KEYS", "replay_view", "n_step_returns", "SumTree", "MinTree", "TorchPrioritizedSampler",
           "make_start_crops", "start_crops_per_batch"]

REPLAY_KEYS = ("pixels", "action_history", "box_features", "action_mask", "person_coverage", "action", "expert_action", "iou",
               "steps_to_next_obs")
_NEXT_KEYS = ("pixels", "action_history", "box_features", "action_mask", "reward", "done", "terminated", "truncated")


def replay_view(data: TensorDictBase) -> TensorDictBase:
    """The entries of collected data worth storing: observations, action, and the next step's."""
    root = [k for k in REPLAY_KEYS if k in data.keys()]
    nxt = [("next", k) for k in _NEXT_KEYS if k in data["next"].keys()]
    return data.select(*root, *nxt)


def n_step_returns(data: TensorDictBase, n: int, gamma: float) -> TensorDictBase:
    """Collected transitions (..., T) (the last dimension time, as a collector's batch of a batched environment)
    as n-step transitions: the reward of step t becomes ``r_t + γ r_{t+1} + … + γ^{m-1} r_{t+m-1}`` and every other
    ``next`` entry (observation, ``done``, ``terminated``, ``truncated``) that of step ``t+m-1``, where ``m`` (at
    most ``n``) stops at the episode's end (a step that is done) and at the end of the batch;
    ``steps_to_next_obs`` = m, from which TorchRL's TD(0) estimator discounts the bootstrapped value by γ^m
    (``n`` = 1: the transitions as they are, with m = 1). A new TensorDict; ``data`` is left as it was.

    (TorchRL's ``MultiStep`` post-processor keeps step t's own ``done`` beside the shifted observation, so a
    transition that runs into the end of its episode would bootstrap from the terminal observation; here the
    flags move with it.)"""
    if int(n) != n or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if not 0 < gamma <= 1:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    lead = data if data.ndim >= 2 else data.unsqueeze(0)
    dims, t_len = lead.ndim, lead.shape[-1]

    def at(x: torch.Tensor, step: torch.Tensor) -> torch.Tensor:  # x's entries of time step ``step`` (batch shape), trailing dims kept
        return x.gather(dims - 1, step.reshape(*step.shape, *([1] * (x.ndim - dims))).expand_as(x))

    nxt = lead.get("next")
    done = nxt.get("done").reshape(lead.shape)
    reward = nxt.get("reward")
    t = torch.arange(t_len, device=done.device).expand(lead.shape)
    # m: steps until (and including) the first done step, at most n, within the batch
    steps = torch.ones(lead.shape, dtype=torch.long, device=done.device)
    open_ = ~done  # whether the transition's lookahead may still go on
    summed = reward.clone()
    for k in range(1, int(n)):
        can = open_ & (t + k < t_len)
        later = (t + k).clamp_max(t_len - 1)
        summed = torch.where(can.reshape(*can.shape, *([1] * (reward.ndim - dims))), summed + gamma ** k * at(reward, later), summed)
        steps = torch.where(can, steps + 1, steps)
        open_ = can & ~at(done, later)
    out = lead.clone(False)
    shifted = nxt.exclude("reward").apply(lambda x: at(x, t + steps - 1))  # the step whose next entries it takes
    out.set("next", shifted.set("reward", summed))
    out.set("steps_to_next_obs", steps.reshape(*lead.shape, 1))
    return out if data.ndim >= 2 else out.squeeze(0)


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
