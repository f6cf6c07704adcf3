"""Losses beyond TorchRL's: the classification branch's cross-entropy on replayed crops."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import LossModule

__all__ = ["ClassificationLoss", "ExpertMarginLoss", "dqn_loss_with_values", "pedestrian_labels"]


def pedestrian_labels(person_coverage: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """The classifier's labels (...,) int64 from ``person_coverage`` (..., 1).

    The rule: a crop shows a pedestrian (label 1) when its box holds at least
    ``threshold`` (half, by default) of some person's image region; otherwise it is
    background (label 0). Coverage, unlike IoU, keeps the paper's large test starts
    positive when a person stands inside them, which is what the classifier must tell.
    """
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold must be in (0, 1], got {threshold}")
    return (person_coverage.squeeze(-1) >= threshold).to(torch.long)


class ClassificationLoss(LossModule):
    """Cross-entropy of the classification branch on crops sampled from the replay buffer.

    Args:
        classifier: a TensorDictModule reading ``pixels`` and writing ``class_logits`` (..., 2).
        coverage_threshold: see :func:`pedestrian_labels`.
        balance: weight the two classes by the inverse of their frequency in the batch
            (replayed crops are mostly background early in training).

    ``forward(batch)`` returns a TensorDict with ``loss_classification`` (the loss to
    minimise) and the batch ``accuracy`` and ``positive_fraction`` (detached).
    The input TensorDict is not modified.
    """

    def __init__(self, classifier: TensorDictModule, coverage_threshold: float = 0.5, balance: bool = True) -> None:
        super().__init__()
        self.classifier = classifier
        self.coverage_threshold = coverage_threshold
        self.balance = balance

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        logits = self.classifier(tensordict.select(*self.classifier.in_keys).copy()).get(self.classifier.out_keys[0])
        labels = pedestrian_labels(tensordict.get("person_coverage"), self.coverage_threshold)
        weight = None
        if self.balance:
            counts = torch.bincount(labels.reshape(-1), minlength=2).to(logits.dtype)
            weight = torch.where(counts > 0, counts.sum() / (2 * counts.clamp_min(1)), torch.zeros_like(counts))
        loss = F.cross_entropy(logits.reshape(-1, 2), labels.reshape(-1), weight=weight)
        with torch.no_grad():
            acc = (logits.argmax(-1) == labels).to(logits.dtype).mean()
        return TensorDict(
            {"loss_classification": loss, "accuracy": acc, "positive_fraction": labels.to(logits.dtype).mean()},
            batch_size=[],
        )


class ExpertMarginLoss(LossModule):
    """DQfD's large-margin loss on transitions labelled with an expert's action.

    ``J = E[ max_a (Q(s, a) + margin · [a ≠ a_E]) − Q(s, a_E) ]`` (Hester et al., 2018): it
    pushes the expert's action above every other by at least ``margin``. Added to the
    Double-DQN loss it turns the oracle's labels (``expert_action``, written during
    collection by :class:`~omnidrl.envs.oracle.GreedyIoUPolicy`) into a fast learning
    signal, while the TD loss keeps the Q-values consistent with the rewards.

    Args:
        value_network: a module writing ``action_value`` (e.g. the QValueActor).
        margin: the margin (DQfD uses 0.8).
        expert_key: the one-hot expert action entry.
        iou_threshold: labels that trigger below this IoU (read from ``iou_key``) are left
            out. The oracle triggers there only because no move gains, e.g. on a box that
            overlaps nobody: that is no example to copy (it would teach triggering on the
            background, which costs −η), so only the TD loss learns from those states.
            None keeps every label.
        iou_key: the current IoU entry (..., 1).

    ``forward(batch, action_value=None)`` returns ``loss_margin`` and ``expert_agreement``
    (the fraction of the kept samples whose greedy action is the expert's) and
    ``expert_kept`` (the fraction of samples kept); the input is not modified. Pass
    ``action_value`` (..., A), the value network's output on the batch (e.g. from
    :func:`dqn_loss_with_values`), to skip its forward pass here.
    """

    def __init__(self, value_network: TensorDictModule, margin: float = 0.8, expert_key: str = "expert_action",
                 iou_threshold: float | None = 0.6, iou_key: str = "iou") -> None:
        super().__init__()
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        if iou_threshold is not None and not 0 < iou_threshold <= 1:
            raise ValueError(f"iou_threshold must be in (0, 1] or None, got {iou_threshold}")
        self.value_network = value_network
        self.margin = margin
        self.expert_key = expert_key
        self.iou_threshold, self.iou_key = iou_threshold, iou_key

    def forward(self, tensordict: TensorDictBase, action_value: torch.Tensor | None = None) -> TensorDict:
        if self.expert_key not in tensordict.keys():
            raise KeyError(f"ExpertMarginLoss needs '{self.expert_key}' in the batch (collect with an expert labeller)")
        expert = tensordict.get(self.expert_key).to(torch.float32)
        if action_value is None:
            q = self.value_network(tensordict.select(*self.value_network.in_keys).copy()).get("action_value")
        elif action_value.shape != expert.shape:
            raise ValueError(f"action_value must have the expert actions' shape {tuple(expert.shape)}, got {tuple(action_value.shape)}")
        else:
            q = action_value
        keep = torch.ones(q.shape[:-1], dtype=torch.bool, device=q.device)
        if self.iou_threshold is not None:
            if self.iou_key not in tensordict.keys():
                raise KeyError(f"ExpertMarginLoss needs '{self.iou_key}' in the batch to leave out triggers below IoU {self.iou_threshold}")
            iou = tensordict.get(self.iou_key).reshape(q.shape[:-1])
            keep = ~((expert.argmax(-1) == expert.shape[-1] - 1) & (iou < self.iou_threshold))
        weight = keep.to(q.dtype)
        q_expert = (q * expert).sum(-1)
        augmented = q + self.margin * (1 - expert)
        loss = ((augmented.max(-1).values - q_expert) * weight).sum() / weight.sum().clamp_min(1.0)
        with torch.no_grad():
            agree = ((q.argmax(-1) == expert.argmax(-1)).to(q.dtype) * weight).sum() / weight.sum().clamp_min(1.0)
        return TensorDict({"loss_margin": loss, "expert_agreement": agree, "expert_kept": weight.mean().detach()}, batch_size=[])


def dqn_loss_with_values(loss_module: LossModule, tensordict: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
    """``loss_module(tensordict)`` (TorchRL's :class:`~torchrl.objectives.DQNLoss`), and the
    online network's ``action_value`` on the batch's observations, with its graph.

    Those are the values the TD loss differentiates; an extra loss on them (the expert
    margin) then needs neither a second forward pass nor a second backward pass through the
    network. They are read by a forward hook on the value network: the loss's first call
    of it is the online network on the current observations (then the next observations,
    online and target, without gradients).
    """
    seen: list[torch.Tensor] = []

    def keep(module, args, output):
        if not seen:
            seen.append(output.get("action_value"))

    handle = loss_module.value_network.register_forward_hook(keep)
    try:
        out = loss_module(tensordict)
    finally:
        handle.remove()
    if not seen:
        raise RuntimeError(f"{type(loss_module).__name__} did not call its value network")
    return out, seen[0]
