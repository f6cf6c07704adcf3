"""The greedy IoU oracle: proves an environment solvable and supplies demonstrations."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import OneHot, Unbounded
from torchrl.envs.transforms import Transform
from tensordict.nn import TensorDictModuleBase

from .base import NUM_ACTIONS, TRIGGER, BoxSearchEnv

__all__ = ["GreedyIoUPolicy", "OracleLabels"]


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
        env = getattr(env, "base_env", env)  # a TransformedEnv's own environment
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
        allowed = tensordict.get("action_mask")[:, :TRIGGER] if env.no_undo and "action_mask" in tensordict.keys() else None
        action, value = self.label(box, tensordict.get("iou").reshape(-1), torch.arange(box.shape[0], device=box.device),
                                   allowed)
        tensordict.set(self.action_key, action)
        tensordict.set(self.value_key, value)
        return tensordict

    @torch.no_grad()
    def label(self, box: Tensor, current: Tensor, slots: Tensor, allowed: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The oracle's action (n, 9) one-hot and values (n, 9) for env slots ``slots`` (n,) holding
        boxes ``box`` (n, D) of IoU ``current`` (n,); ``allowed`` (n, 8): the moves the env's no-undo
        rule permits (read from the env when None)."""
        env = self.env
        n = box.shape[0]
        moves = torch.arange(TRIGGER, device=box.device)
        candidates = env.apply_action(box[:, None, :].expand(n, TRIGGER, box.shape[-1]), moves.expand(n, TRIGGER), slots)
        iou = env.pairwise_iou(candidates, slots)  # (n, 8, P)
        usable = (env.data_valid[env.image_index[slots]] & ~env.found[slots])[:, None, :]
        gains = torch.where(usable, iou, torch.full_like(iou, -1.0)).amax(-1).clamp_min(0.0)  # (n, 8)
        if env.no_undo:  # a move the env forbids gains nothing (nor does a pair that begins with it)
            allowed = env.action_mask(slots)[:, :TRIGGER] if allowed is None else allowed
            gains = torch.where(allowed, gains, torch.zeros_like(gains))
        else:
            allowed = None
        best_gain, best = gains.max(-1)
        # look two moves ahead only where the box already overlaps someone: from nowhere, two
        # moves rarely reach a person either, and the look-ahead costs 64 IoUs a slot
        stuck = (best_gain <= current + self.min_gain) & (current < env.iou_threshold) & (current > 0)
        if stuck.any():
            best, best_gain = self._look_ahead(candidates, slots, stuck, best, best_gain, usable, allowed)
        trigger = (current >= self.trigger_iou) | (best_gain <= current + self.min_gain)
        action = torch.where(trigger, torch.full_like(best, TRIGGER), best)
        return (torch.nn.functional.one_hot(action, NUM_ACTIONS).to(torch.long),
                torch.cat((gains, current[:, None]), dim=-1).to(torch.float32))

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


class OracleLabels(Transform):
    """The greedy IoU oracle's labels as part of the environment's observation (a TorchRL transform).

    Every observation the wrapped :class:`BoxSearchEnv` emits, at reset and after each step,
    gains ``expert_action`` (one-hot, N × 9) and ``expert_value`` (N × 9): what
    :class:`GreedyIoUPolicy` would do from that state and the IoU each move reaches (then
    the current IoU). Guided exploration and DQfD's margin loss read them from there, so a
    collector in another process, or on another machine, carries them with the rest of the
    transition: the oracle runs beside the environment that holds the ground truth.

    After a partial reset only the reset slots are labelled (the others keep the labels of
    their last step, as TorchRL's reset keeps the rest of their observation).

    >>> from torchrl.envs import TransformedEnv
    >>> env = TransformedEnv(base_env, OracleLabels(trigger_iou=0.8))  # doctest: +SKIP
    """

    def __init__(self, trigger_iou: float | None = None, min_gain: float = 1e-4, action_key: str = "expert_action",
                 value_key: str = "expert_value") -> None:
        super().__init__(in_keys=[], out_keys=[action_key, value_key])
        self.trigger_iou, self.min_gain = trigger_iou, min_gain
        self.action_key, self.value_key = action_key, value_key
        self._oracle: GreedyIoUPolicy | None = None

    @property
    def oracle(self) -> GreedyIoUPolicy:
        if self._oracle is None:
            base = self.parent.base_env if self.parent is not None else None
            if not isinstance(base, BoxSearchEnv):
                raise TypeError(f"OracleLabels needs a BoxSearchEnv to wrap, got {type(base).__name__}")
            self._oracle = GreedyIoUPolicy(base, min_gain=self.min_gain, trigger_iou=self.trigger_iou)
        return self._oracle

    def _label(self, td: TensorDictBase, rows: Tensor | None = None) -> TensorDictBase:
        oracle = self.oracle
        env = oracle.env
        n = env.num_envs
        slots = torch.arange(n, device=env.device) if rows is None else rows
        box, current = td.get("box"), td.get("iou").reshape(-1)
        allowed = td.get("action_mask")[:, :TRIGGER] if env.no_undo and "action_mask" in td.keys() else None
        pick = (lambda t: t) if rows is None else (lambda t: t[rows])  # noqa: E731
        action, value = oracle.label(pick(box), pick(current), slots, None if allowed is None else pick(allowed))
        if rows is not None:
            full_action = torch.zeros(n, NUM_ACTIONS, dtype=action.dtype, device=action.device)
            full_value = torch.zeros(n, NUM_ACTIONS, dtype=value.dtype, device=value.device)
            full_action[rows], full_value[rows] = action, value
            action, value = full_action, full_value
        td.set(self.action_key, action)
        td.set(self.value_key, value)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._label(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        rows = None if reset is None or bool(reset.all()) else reset.reshape(-1).nonzero().flatten()
        return self._label(tensordict_reset, rows)

    def transform_observation_spec(self, observation_spec):
        shape = (*observation_spec.shape, NUM_ACTIONS)
        observation_spec[self.action_key] = OneHot(NUM_ACTIONS, shape=shape, dtype=torch.long, device=observation_spec.device)
        observation_spec[self.value_key] = Unbounded(shape=shape, dtype=torch.float32, device=observation_spec.device)
        return observation_spec
