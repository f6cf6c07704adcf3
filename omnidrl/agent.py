"""The agent: a Q-network, its greedy TorchRL actor and, when it has one, its classifier.

Any ``torch.nn.Module`` whose ``forward(pixels, *extras)`` gives Q-values (..., 9) can be
the network (see :class:`omnidrl.modules.QNetwork`); one with a ``classify(pixels)``
method → logits (..., 2) also has a pedestrian classifier, which the test protocol and the
detector use to choose where to start. What the agent has is read off the network, never
off a name.

:meth:`Agent.save` writes the network and whatever else a run records into a checkpoint
(:mod:`omnidrl.checkpoint`); :meth:`Agent.load` rebuilds it from one for an environment,
whichever recipe trained it.
"""

from __future__ import annotations

import math
import os
from typing import Callable, Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.modules import QValueActor

from .checkpoint import CheckpointError, build_network, load_checkpoint, save_checkpoint
from .config import Config
from .envs.base import TRIGGER, BoxSearchEnv

__all__ = ["Agent", "observation_keys", "extra_dim", "ClassifierHead", "check_trigger_bias"]


def check_trigger_bias(trigger_bias) -> float:
    """``trigger_bias`` as a float: a finite number, else a :class:`ValueError` naming it."""
    try:
        value = float(trigger_bias)
    except (TypeError, ValueError):
        raise ValueError(f"trigger_bias must be a number, got {trigger_bias!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"trigger_bias must be a finite number, got {trigger_bias!r}")
    return value


def observation_keys(env: BoxSearchEnv) -> list[str]:
    """The observation entries a network reads: the crop, then the optional extras."""
    keys = ["pixels"]
    if env.history_length:
        keys.append("action_history")
    if env.use_box_features:
        keys.append("box_features")
    return keys


def extra_dim(env: BoxSearchEnv) -> int:
    """The width of the extra inputs (action history, box features) of ``env``'s observation."""
    spec = env.observation_spec
    return sum(spec[k].shape[-1] for k in observation_keys(env)[1:])


class ClassifierHead(torch.nn.Module):
    """A network's ``classify`` as a module of its own (for a TensorDictModule)."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, pixels: Tensor) -> Tensor:
        return self.net.classify(pixels)


class Agent:
    """A Q-network acting in a box-search environment.

    Args:
        network: the Q-network (``forward(pixels, *extras)`` → Q-values (..., 9)).
        env: the environment it acts in (gives the observation keys, the action spec and
            whether the no-undo rule's ``action_mask`` applies).

    Attributes:
        network: the module itself.
        actor: TorchRL's :class:`~torchrl.modules.QValueActor` over it: writes
            ``action_value``, the greedy one-hot ``action`` and ``chosen_action_value``;
            with the env's no-undo rule a forbidden action's value is set to the lowest
            float, so no argmax, Boltzmann draw or Double-DQN target ever picks it.
        classifier: a TensorDictModule ``pixels`` → ``class_logits`` when the network has
            ``classify``, else None.
    """

    def __init__(self, network: torch.nn.Module, env: BoxSearchEnv) -> None:
        if not isinstance(network, torch.nn.Module):
            raise TypeError(f"network must be a torch.nn.Module, got {type(network).__name__}")
        self.network = network
        self.in_keys = observation_keys(env)
        module = TensorDictModule(network, in_keys=self.in_keys, out_keys=["action_value"])
        self.action_mask_key = "action_mask" if env.no_undo else None
        self.actor = QValueActor(module, spec=env.action_spec, action_space="one-hot", action_mask_key=self.action_mask_key)
        has_classifier = callable(getattr(network, "classify", None))
        self.classifier = (TensorDictModule(ClassifierHead(network), in_keys=["pixels"], out_keys=["class_logits"])
                           if has_classifier else None)

    @property
    def has_classifier(self) -> bool:
        return self.classifier is not None

    def scorer(self) -> Callable[[TensorDictBase], Tensor] | None:
        """P(pedestrian) (N,) of the crops of a TensorDict (the test protocol's start scorer), or None."""
        if self.classifier is None:
            return None
        network = self.network

        def score(td: TensorDictBase) -> Tensor:
            return torch.softmax(network.classify(td.get("pixels")), -1)[..., 1]

        return score

    def greedy(self, trigger_bias: float = 0.0) -> Callable[[TensorDictBase], TensorDictBase]:
        """The :attr:`actor`'s greedy step as a plain function of a TensorDict: the network on the
        observation's entries, forbidden actions (``action_mask``) at the lowest float, the one-hot
        ``action`` of the highest value, ``action_value`` and ``chosen_action_value``, as TorchRL's
        ``QValueActor`` writes them (the same numbers, tested), without a TensorDict module's
        per-call bookkeeping: what a detector calls for every step of its search.

        ``trigger_bias`` (test time only): added to the trigger's value before the highest is
        taken (see :meth:`greedy_values`); ``action_value`` holds the values with it."""
        keys, mask_key, q_values = list(self.in_keys), self.action_mask_key, self.greedy_values(trigger_bias)

        def act(td: TensorDictBase) -> TensorDictBase:
            values = q_values(td)
            action = (values == values.max(-1, keepdim=True)[0]).to(torch.long)
            td.set("action_value", values)
            td.set("action", action)
            td.set("chosen_action_value", (action * values).sum(-1, True))
            return td

        act.in_keys = keys + ([mask_key] if mask_key else [])  # what it reads, as a TensorDict module would say
        return act

    def greedy_values(self, trigger_bias: float = 0.0) -> Callable[[Mapping[str, Tensor]], Tensor]:
        """The Q-values (n, 9) the greedy step picks from, as a plain function of the observation's entries (a
        dict of tensors or a TensorDict: :attr:`in_keys` and, with the no-undo rule, ``action_mask``), forbidden
        actions at the lowest float: what :meth:`omnidrl.envs.BoxSearchEnv.search` calls.

        ``trigger_bias`` is added to the trigger's value (test time only; training's actor is
        :attr:`actor`, unbiased): a positive bias ends a run where the agent rates stopping within
        that much of its best move, so a search that has reached its person stops sooner (a run's
        ``confidence`` then includes the bias). A :class:`ValueError` if it is not a finite number."""
        network, keys, mask_key = self.network, list(self.in_keys), self.action_mask_key
        bias = check_trigger_bias(trigger_bias)

        def q_values(inputs: Mapping[str, Tensor]) -> Tensor:
            values = network(*(inputs.get(k) for k in keys))
            if bias:  # on a copy: the network's own output stays as it gave it
                values = values.clone()
                values[..., TRIGGER] += bias
            if mask_key is not None:
                values = torch.where(inputs.get(mask_key), values, torch.finfo(values.dtype).min)
            return values

        q_values.in_keys = keys + ([mask_key] if mask_key else [])
        return q_values

    def to(self, device) -> "Agent":
        self.network.to(device)
        return self

    def eval(self) -> "Agent":
        self.network.eval()
        return self

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str | os.PathLike, *, config: Config, run: dict, training: dict | None = None) -> None:
        """Write a checkpoint of this agent (see :mod:`omnidrl.checkpoint`) atomically."""
        save_checkpoint(path, network=self.network, config=config.to_dict(), run=run, training=training)

    @classmethod
    def load(cls, path: str | os.PathLike, env: BoxSearchEnv | None = None, *, env_factory: Callable | None = None,
             device: str | torch.device = "cpu") -> tuple["Agent", dict]:
        """The agent of a checkpoint, for ``env`` (or for ``env_factory(config)`` when the
        environment depends on the checkpoint's configuration), and the checkpoint's dict.

        Raises :class:`FileNotFoundError` and :class:`~omnidrl.checkpoint.CheckpointError`
        (a ``ValueError``) naming ``path`` for anything that cannot be loaded.
        """
        state = load_checkpoint(path)
        config = checkpoint_config(state, path)
        if env is None:
            if env_factory is None:
                raise TypeError("Agent.load needs env or env_factory")
            env = env_factory(config)
        network = build_network(state["network"], str(path))
        try:
            network.load_state_dict(state["network"]["state_dict"])
        except (RuntimeError, KeyError, TypeError) as exc:
            raise CheckpointError(f"{path}: its weights do not fit {state['network']['class']} "
                                  f"({str(exc).splitlines()[0]})") from None
        agent = cls(network.to(device), env)
        try:  # a dry run: the network must read this env's observation
            with torch.no_grad():
                agent.actor(env.fake_tensordict()[:1].to(device))
        except (RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{path}: its network does not fit this environment's observation "
                                  f"({str(exc).splitlines()[0]})") from None
        return agent, state


def checkpoint_config(state: dict, path) -> Config:
    """The :class:`~omnidrl.config.Config` a checkpoint recorded (a :class:`CheckpointError` if invalid)."""
    try:
        return Config.from_dict(state["config"])
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: {exc}") from None
