"""The greedy IoU oracle: proves an environment solvable and supplies demonstrations."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .base import NUM_ACTIONS, TRIGGER, BoxSearchEnv

__all__ = ["GreedyIoUPolicy"]


class GreedyIoUPolicy(TensorDictModuleBase):
    """Take the move with the largest IoU gain; trigger once IoU ≥ τ or when no move gains.

    It reads the ground truth through ``env`` (any :class:`BoxSearchEnv`), so it only
    works on TensorDicts of that env's batch. Writes ``action`` (one-hot, N × 9) and
    ``action_value`` (N × 9): the IoU each move would reach, and the current IoU for the
    trigger (so the trigger's value is the oracle's confidence, as for a Q-network).

    Args:
        env: the environment whose ground truth the oracle sees.
        min_gain: a move must raise the IoU by more than this to be taken.
    """

    in_keys = ["box", "iou"]
    out_keys = ["action", "action_value"]

    def __init__(self, env: BoxSearchEnv, min_gain: float = 1e-4) -> None:
        super().__init__()
        if not isinstance(env, BoxSearchEnv):
            raise TypeError(f"env must be a BoxSearchEnv, got {type(env).__name__}")
        self.env = env
        self.min_gain = min_gain

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        env = self.env
        box = tensordict.get("box")
        if tuple(box.shape[:-1]) != (env.num_envs,):
            raise ValueError(f"GreedyIoUPolicy needs the env's batch ({env.num_envs},), got box of shape {tuple(box.shape)}")
        n = box.shape[0]
        moves = torch.arange(TRIGGER, device=box.device)
        candidates = env.apply_action(box[:, None, :].expand(n, TRIGGER, box.shape[-1]), moves.expand(n, TRIGGER))
        slots = torch.arange(n, device=box.device)
        iou = env.pairwise_iou(candidates, slots)  # (n, 8, P)
        usable = (env.data_valid[env.image_index] & ~env.found)[:, None, :]
        gains = torch.where(usable, iou, torch.full_like(iou, -1.0)).amax(-1).clamp_min(0.0)  # (n, 8)
        current = tensordict.get("iou").reshape(n)
        best_gain, best = gains.max(-1)
        trigger = (current >= env.iou_threshold) | (best_gain <= current + self.min_gain)
        action = torch.where(trigger, torch.full_like(best, TRIGGER), best)
        tensordict.set("action", torch.nn.functional.one_hot(action, NUM_ACTIONS).to(torch.long))
        tensordict.set("action_value", torch.cat((gains, current[:, None]), dim=-1).to(torch.float32))
        return tensordict
