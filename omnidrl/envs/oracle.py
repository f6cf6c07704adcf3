"""The greedy IoU oracle: proves an environment solvable and supplies demonstrations."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .base import NUM_ACTIONS, TRIGGER, BoxSearchEnv

__all__ = ["GreedyIoUPolicy"]


class GreedyIoUPolicy(TensorDictModuleBase):
    """Take the move with the largest IoU gain; trigger once IoU ≥ ``trigger_iou`` (τ by
    default) or when no move gains.

    When no single move gains, it looks two moves ahead and takes the first move of the
    best pair if that pair gains (a box can need a move that only pays after another,
    e.g. widening before shifting); when no pair gains either, it triggers.

    With the env's ``no_undo`` rule it never takes a forbidden move (``action_mask``).

    It reads the ground truth through ``env`` (any :class:`BoxSearchEnv`), so it only
    works on TensorDicts of that env's batch. Writes ``action`` (one-hot, N × 9) and
    ``action_value`` (N × 9): the IoU each move would reach, and the current IoU for the
    trigger (so the trigger's value is the oracle's confidence, as for a Q-network).

    Args:
        env: the environment whose ground truth the oracle sees.
        min_gain: a move must raise the IoU by more than this to be taken.
        trigger_iou: the IoU at which it triggers without climbing further (default: the
            env's τ). A higher value makes it refine a correct box before triggering, which
            gives demonstrations some margin above τ; it still triggers wherever no move
            gains, so a box whose best reachable IoU lies between τ and this is kept.
        action_key, value_key: where to write the action and the values; training uses
            ``("expert_action", "expert_value")`` to label transitions without acting.
    """

    def __init__(self, env: BoxSearchEnv, min_gain: float = 1e-4, trigger_iou: float | None = None, action_key: str = "action", value_key: str = "action_value") -> None:
        super().__init__()
        if not isinstance(env, BoxSearchEnv):
            raise TypeError(f"env must be a BoxSearchEnv, got {type(env).__name__}")
        self.env = env
        self.min_gain = min_gain
        self.trigger_iou = env.iou_threshold if trigger_iou is None else float(trigger_iou)
        if not 0 < self.trigger_iou <= 1:
            raise ValueError(f"trigger_iou must be in (0, 1], got {trigger_iou}")
        self.action_key, self.value_key = action_key, value_key
        self.in_keys = ["box", "iou"]
        self.out_keys = [action_key, value_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        env = self.env
        box = tensordict.get("box")
        if tuple(box.shape[:-1]) != (env.num_envs,):
            raise ValueError(f"GreedyIoUPolicy needs the env's batch ({env.num_envs},), got box of shape {tuple(box.shape)}")
        n = box.shape[0]
        moves = torch.arange(TRIGGER, device=box.device)
        slots = torch.arange(n, device=box.device)
        candidates = env.apply_action(box[:, None, :].expand(n, TRIGGER, box.shape[-1]), moves.expand(n, TRIGGER), slots)
        iou = env.pairwise_iou(candidates, slots)  # (n, 8, P)
        usable = (env.data_valid[env.image_index] & ~env.found)[:, None, :]
        gains = torch.where(usable, iou, torch.full_like(iou, -1.0)).amax(-1).clamp_min(0.0)  # (n, 8)
        allowed = None
        if env.no_undo:  # a move the env forbids gains nothing (nor does a pair that begins with it)
            allowed = tensordict.get("action_mask")[:, :TRIGGER] if "action_mask" in tensordict.keys() else env.action_mask()[:, :TRIGGER]
            gains = torch.where(allowed, gains, torch.zeros_like(gains))
        current = tensordict.get("iou").reshape(n)
        best_gain, best = gains.max(-1)
        # look two moves ahead only where the box already overlaps someone: from nowhere, two
        # moves rarely reach a person either, and the look-ahead costs 64 IoUs a slot
        stuck = (best_gain <= current + self.min_gain) & (current < env.iou_threshold) & (current > 0)
        if stuck.any():
            best, best_gain = self._look_ahead(candidates, slots, stuck, best, best_gain, usable, allowed)
        trigger = (current >= self.trigger_iou) | (best_gain <= current + self.min_gain)
        action = torch.where(trigger, torch.full_like(best, TRIGGER), best)
        tensordict.set(self.action_key, torch.nn.functional.one_hot(action, NUM_ACTIONS).to(torch.long))
        tensordict.set(self.value_key, torch.cat((gains, current[:, None]), dim=-1).to(torch.float32))
        return tensordict

    def _look_ahead(self, candidates, slots, stuck, best, best_gain, usable, allowed=None):
        """For stuck slots, the first move (and IoU) of the best two-move sequence."""
        env = self.env
        s = slots[stuck]
        first = candidates[stuck]  # (m, 8, D)
        m, d = first.shape[0], first.shape[-1]
        second = env.apply_action(
            first[:, :, None, :].expand(m, TRIGGER, TRIGGER, d),
            torch.arange(TRIGGER, device=first.device).expand(m, TRIGGER, TRIGGER),
            s,
        )
        iou = env.pairwise_iou(second.reshape(m, TRIGGER * TRIGGER, d), s)  # (m, 64, P)
        iou = torch.where(usable[stuck], iou, torch.full_like(iou, -1.0)).amax(-1).clamp_min(0.0)
        if allowed is not None:
            iou = torch.where(allowed[stuck].repeat_interleave(TRIGGER, dim=-1), iou, torch.zeros_like(iou))
        pair_gain, pair = iou.max(-1)
        best, best_gain = best.clone(), best_gain.clone()
        best[stuck] = torch.div(pair, TRIGGER, rounding_mode="floor")
        best_gain[stuck] = pair_gain
        return best, best_gain
