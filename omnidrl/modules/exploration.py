"""Exploration modules: Boltzmann (softmax) exploration, the paper's strategy, and
Caicedo & Lazebnik's guided exploration."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["BoltzmannExploration", "GuidedExploration"]


class _Annealed(TensorDictModuleBase):
    """A module with a value annealed linearly from ``init`` to ``end`` over ``steps`` frames."""

    def __init__(self, init: float, end: float, steps: int) -> None:
        super().__init__()
        if steps < 1:
            raise ValueError(f"annealing_num_steps must be >= 1, got {steps}")
        self._init, self._end, self.annealing_num_steps = float(init), float(end), int(steps)
        self.register_buffer("num_steps", torch.zeros((), dtype=torch.long))

    def _annealed(self) -> float:
        frac = min(int(self.num_steps) / self.annealing_num_steps, 1.0)
        return self._init + frac * (self._end - self._init)

    def step(self, frames: int = 1) -> None:
        """Advance the annealing by ``frames`` steps (call once per collected batch)."""
        self.num_steps += int(frames)

    # a collector in another process receives a pickled copy; torch's shared-memory pickling of a generator's
    # state fails there ("unable to resize file"), so the generator travels as its device and state bytes
    def __getstate__(self):
        state = dict(super().__getstate__())
        g = state.get("generator")
        if isinstance(g, torch.Generator):
            state["generator"] = ("torch.Generator", str(g.device), g.get_state().numpy().tobytes())
        return state

    def __setstate__(self, state):
        g = state.get("generator")
        if isinstance(g, tuple) and g and g[0] == "torch.Generator":
            generator = torch.Generator(device=g[1])
            generator.set_state(torch.frombuffer(bytearray(g[2]), dtype=torch.uint8))
            state = {**state, "generator": generator}
        super().__setstate__(state)


class BoltzmannExploration(_Annealed):
    """Sample ``action`` from softmax(Q / T) over ``action_value``; T anneals linearly.

    Placed after a :class:`torchrl.modules.QValueActor` (like TorchRL's ``EGreedyModule``):
    under random exploration (the default, and collectors' training mode) it replaces the
    greedy one-hot ``action`` by a sample; under deterministic/mode exploration
    (``set_exploration_type(ExplorationType.DETERMINISTIC)``) it leaves the greedy action.
    Call :meth:`step` once per collected frame batch to anneal the temperature from
    ``temperature_init`` to ``temperature_end`` over ``annealing_num_steps`` calls.

    Args:
        temperature_init, temperature_end: T at the start and after annealing (> 0).
        annealing_num_steps: how many :meth:`step` calls (frames) the annealing takes.
        action_key, action_value_key: TensorDict keys.
        generator: an optional ``torch.Generator`` for the samples.
    """

    def __init__(
        self,
        temperature_init: float = 1.0,
        temperature_end: float = 0.05,
        annealing_num_steps: int = 100_000,
        *,
        action_key="action",
        action_value_key="action_value",
        generator: torch.Generator | None = None,
    ) -> None:
        if not (temperature_init > 0 and temperature_end > 0):
            raise ValueError(f"temperatures must be > 0, got {temperature_init}, {temperature_end}")
        super().__init__(temperature_init, temperature_end, annealing_num_steps)
        self.in_keys = [action_value_key]
        self.out_keys = [action_key]
        self.action_key = action_key
        self.action_value_key = action_value_key
        self.temperature_init = float(temperature_init)
        self.temperature_end = float(temperature_end)
        self.generator = generator

    @property
    def temperature(self) -> float:
        return self._annealed()

    def probabilities(self, action_value: torch.Tensor) -> torch.Tensor:
        """softmax(Q / T) (..., A) at the current temperature."""
        return torch.softmax(action_value / self.temperature, dim=-1)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        q = tensordict.get(self.action_value_key)
        if not torch.isfinite(q).all():
            raise ValueError(f"{self.action_value_key} holds non-finite Q-values")
        probs = self.probabilities(q.to(torch.float32))
        flat = probs.reshape(-1, probs.shape[-1])
        idx = torch.multinomial(flat, 1, generator=self.generator).reshape(probs.shape[:-1])
        action = tensordict.get(self.action_key)
        one_hot = torch.nn.functional.one_hot(idx, probs.shape[-1]).to(action.dtype)
        tensordict.set(self.action_key, one_hot)
        return tensordict


class GuidedExploration(_Annealed):
    """With probability p, replace ``action`` by one of the actions an expert rates positive.

    Caicedo & Lazebnik's guided exploration: some exploratory actions are drawn uniformly
    among those with a positive reward (moves that raise the IoU, or the trigger once the
    IoU reaches τ), so that successful searches reach the replay buffer early. It reads
    an expert's labels written earlier in the policy (by
    :class:`~omnidrl.envs.oracle.GreedyIoUPolicy` with ``action_key="expert_action"``,
    ``value_key="expert_value"``: the IoU each move reaches, then the current IoU), and
    falls back to the expert's own action when nothing is positive. p anneals linearly
    from ``prob_init`` to ``prob_end`` over ``annealing_num_steps`` :meth:`step` calls;
    under deterministic exploration the module does nothing.
    """

    def __init__(
        self,
        prob_init: float = 0.5,
        prob_end: float = 0.0,
        annealing_num_steps: int = 50_000,
        *,
        iou_threshold: float = 0.6,
        action_key="action",
        expert_action_key="expert_action",
        expert_value_key="expert_value",
        generator: torch.Generator | None = None,
    ) -> None:
        if not (0 <= prob_end <= 1 and 0 <= prob_init <= 1):
            raise ValueError(f"probabilities must be in [0, 1], got {prob_init}, {prob_end}")
        super().__init__(prob_init, prob_end, annealing_num_steps)
        self.in_keys = [action_key, expert_action_key, expert_value_key]
        self.out_keys = [action_key]
        self.action_key, self.expert_action_key, self.expert_value_key = action_key, expert_action_key, expert_value_key
        self.iou_threshold = iou_threshold
        self.prob_init, self.prob_end = float(prob_init), float(prob_end)
        self.generator = generator

    @property
    def probability(self) -> float:
        return self._annealed()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p = self.probability
        if exploration_type() not in (ExplorationType.RANDOM, None) or p <= 0:
            return tensordict
        action = tensordict.get(self.action_key)
        value = tensordict.get(self.expert_value_key, None)  # (..., 9): IoU after each move, then the current IoU
        if value is None:
            raise KeyError(f"GuidedExploration reads the oracle's labels {self.expert_value_key!r}, which this tensordict "
                           "lacks: build the environment with make_env(..., oracle_labels=True) (omnidrl.envs.OracleLabels)")
        current = value[..., -1:]
        positive = torch.cat((value[..., :-1] > current + 1e-4, current >= self.iou_threshold), dim=-1)
        expert = tensordict.get(self.expert_action_key).to(torch.float32)
        weights = torch.where(positive.any(-1, keepdim=True), positive.to(torch.float32), expert)
        flat = weights.reshape(-1, weights.shape[-1]).cpu()
        idx = torch.multinomial(flat, 1, generator=self.generator).reshape(weights.shape[:-1])
        guided = torch.nn.functional.one_hot(idx, weights.shape[-1]).to(action.dtype).to(action.device)
        coin = torch.rand(action.shape[:-1], generator=self.generator) < p
        tensordict.set(self.action_key, torch.where(coin.to(action.device)[..., None], guided, action))
        return tensordict
