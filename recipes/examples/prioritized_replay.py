"""Example: the main recipe (``recipes/multitask_ddqn.py``) with prioritized replay.

    python recipes/examples/prioritized_replay.py --preset smoke --out logs/example-per

The one change: TorchRL's prioritized sampler (Schaul et al., 2016: P(i) ∝ p_i^α,
importance weights (N P(i))^-β, ``--set priority_alpha=0.6 --set priority_beta=0.4``)
replaces uniform sampling, with each replayed transition's priority updated from its TD
error after every update (the Trainer calls the buffer's ``update_tensordict_priority``;
TorchRL's ``DQNLoss`` writes ``td_error`` and weights its loss by ``priority_weight``). The
sampler is ``omnidrl.replay.TorchPrioritizedSampler``: TorchRL's own ``PrioritizedSampler``
with its segment trees as torch tensors, for builds of TorchRL whose compiled extension does
not load against the installed torch (``SumSegmentTreeFp32 is not available``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # recipes/, for the main recipe
import multitask_ddqn  # noqa: E402

from omnidrl.replay import TorchPrioritizedSampler  # noqa: E402


def make_replay_buffer(cfg, folder):
    """THE CHANGE: prioritized sampling, priorities from the TD errors (memory-mapped for big buffers)."""
    storage = (LazyMemmapStorage(cfg.buffer.buffer_size, scratch_dir=folder.path / "replay") if cfg.buffer.memmap_buffer
               else LazyTensorStorage(cfg.buffer.buffer_size))
    sampler = TorchPrioritizedSampler(cfg.buffer.buffer_size, alpha=cfg.buffer.priority_alpha, beta=cfg.buffer.priority_beta)
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, priority_key="td_error", batch_size=cfg.buffer.batch_size)


if __name__ == "__main__":
    multitask_ddqn.main(recipe="prioritized_replay", make_replay_buffer=make_replay_buffer)
