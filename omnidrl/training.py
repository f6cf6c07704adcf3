"""Factories and helpers that the training recipes wire together.

``make_*`` functions build one part each from a :class:`Preset`; a recipe composes them
and owns the loop. Swapping a part (network, environment, exploration) is one line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate
from tqdm.auto import tqdm

from .envs import OmniDetectionEnv
from .io import atomic_write
from .envs.base import BoxSearchEnv
from .envs.image_box import ImageBoxEnv
from .envs.oracle import GreedyIoUPolicy
from .modules import BoltzmannExploration, ClassifierHead, DQNNet, GuidedExploration, MultiTaskNet

__all__ = [
    "Preset",
    "PRESETS",
    "get_preset",
    "preset_from_config",
    "load_weights",
    "parse_overrides",
    "make_env",
    "env_options",
    "make_network",
    "make_optimizer",
    "make_actor",
    "make_classifier",
    "make_exploration",
    "make_expert_modules",
    "make_oracle",
    "make_start_crops",
    "start_crops_per_batch",
    "FlipHalf",
    "make_dqn_loss",
    "make_replay_buffer",
    "REPLAY_KEYS",
    "save_checkpoint",
    "load_checkpoint",
    "write_json",
    "seed_everything",
    "rng_state",
    "set_rng_state",
    "EnvFactory",
    "log_collected",
    "classifier_scorer",
    "replay_view",
    "observation_keys",
]


@dataclass(frozen=True)
class Preset:
    """Every knob of a training run. See :data:`PRESETS` for the named ones."""

    name: str
    crop_size: int = 84
    num_envs: int = 16
    total_frames: int = 100_000
    frames_per_batch: int = 64
    updates_per_batch: int = 16
    warmup_frames: int = 2_000
    buffer_size: int = 30_000
    memmap_buffer: bool = False
    batch_size: int = 32
    lr: float = 1e-4
    gamma: float = 0.9
    target_update: int = 1_000  # C: hard target update period, in updates
    temperature: tuple[float, float] = (1.0, 0.05)  # Boltzmann T, annealed over
    anneal_frames: int = 60_000  # frames
    exploration: str = "boltzmann"  # or "egreedy"
    history_length: int = 10
    box_features: bool = True
    max_steps: int = 100
    reward_iou: float = 0.0  # the IoU from which a trigger is rewarded (0: the env's tau, which still judges detections)
    no_undo: bool = False  # a move may not reverse the last one (the env's action_mask; see omnidrl.envs.base)
    train_start: str = "mixed"
    crop_mode: str = "enclosing"
    crop_context: float = 0.0  # world-box crops: context added on every side, a fraction of the box (R-CNN's padding)
    demo_frames: int = 0  # oracle transitions put in the buffer before training
    pretrain_updates: int = 0  # updates on those demonstrations alone before collection starts (DQfD)
    guided: tuple[float, float] = (0.0, 0.0)  # guided exploration: P(oracle's positive action), annealed over
    guided_frames: int = 50_000  # frames
    expert_margin: float = 0.0  # weight of DQfD's large-margin loss on the oracle's labels (0: off)
    expert_trigger_iou: float = 0.0  # the IoU at which the labelling oracle triggers (0: the env's tau)
    cls_mode: str = "alternate"  # "alternate" (the paper) or "sum"
    cls_weight: float = 1.0
    cls_start_crops: int = 0  # crops of jittered test starts on training images, for the classifier (0: off)
    cls_start_fraction: float = 0.5  # the share of each classifier batch drawn from those crops
    cls_flip: bool = False  # mirror a random half of those crops, left to right, as they are drawn
    eval_every: int = 0  # frames between evaluations on a test subset (0: only at the end)
    eval_images: int = 0  # images of that subset (0: the whole test split)
    checkpoint_every: int = 20_000  # frames
    grad_clip: float = 10.0

    def replace(self, **changes) -> "Preset":
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown preset fields: {sorted(unknown)}")
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, Preset] = {
    # seconds: used by the tests
    "smoke": Preset(
        name="smoke", crop_size=48, num_envs=4, total_frames=96, frames_per_batch=16, updates_per_batch=2,
        warmup_frames=16, buffer_size=512, batch_size=8, target_update=10, anneal_frames=64, history_length=2,
        demo_frames=16, eval_every=48, eval_images=2, checkpoint_every=48,
    ),
    # the CPU default: at most 30 minutes on a 2-core machine (one core per run)
    # (rectified crops: a person looks the same, upright, at every azimuth, which the CNN learns far sooner than the
    # rotated person of the paper's enclosing crop; see the README's results)
    "quick": Preset(name="quick", total_frames=88_000, updates_per_batch=15, no_undo=True, lr=2.5e-4, buffer_size=40_000,
                    anneal_frames=50_000, demo_frames=5_000, guided=(0.5, 0.05), expert_margin=2.0, expert_trigger_iou=0.8,
                    cls_start_crops=20_000, cls_flip=True, crop_mode="rectified", eval_every=16_000, eval_images=46),
    # the paper's scale, for a GPU: 224x224 crops, about 1e6 steps, C = 15000, lr 1e-4
    "paper": Preset(
        name="paper", crop_size=224, num_envs=32, total_frames=1_000_000, frames_per_batch=128, updates_per_batch=32,
        warmup_frames=10_000, buffer_size=200_000, memmap_buffer=True, target_update=15_000, anneal_frames=500_000,
        eval_every=100_000, eval_images=100, checkpoint_every=50_000,
    ),
}


def get_preset(name: str, **overrides) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides) if overrides else PRESETS[name]


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["field=value", ...]`` (the recipes' ``--set``) as preset overrides, each value parsed
    as its field's type (tuples comma-separated). Unknown fields and bad values are a
    :class:`ValueError` naming the item."""
    fields = {f.name: f for f in dataclasses.fields(Preset)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or key not in fields or key == "name":
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(set(fields) - {'name'})}")
        default = getattr(PRESETS["smoke"], key)
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value: Any = text.lower() in ("true", "1")
            elif isinstance(default, tuple):
                value = tuple(type(d)(v) for d, v in zip(default, text.split(",", len(default) - 1)))
                if len(value) != len(default):
                    raise ValueError(text)
            else:
                value = type(default)(text)
        except ValueError:
            raise ValueError(f"--set {item!r}: {key} takes a {type(default).__name__} like {default!r}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"--set {item!r}: {key} must be finite")
        out[key] = value
    return out


def load_weights(net: torch.nn.Module, weights: dict, source, preset: Preset) -> torch.nn.Module:
    """``net.load_state_dict(weights)``; a mismatch (another network, crop size or inputs) is a
    :class:`ValueError` naming ``source`` (the checkpoint's path)."""
    try:
        net.load_state_dict(weights)
    except (RuntimeError, KeyError) as exc:
        raise ValueError(f"{source}: its weights do not fit a {type(net).__name__} for {preset.crop_size}x{preset.crop_size} "
                         f"crops with these inputs ({str(exc).splitlines()[0]})") from None
    return net


def preset_from_config(config: dict) -> Preset:
    """The preset a checkpoint's ``config`` recorded: its named preset with every stored field
    (so a checkpoint keeps the crop size, crop mode and episode rules it was trained with)."""
    try:
        fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in config["preset"].items()}
        base = get_preset(fields.pop("name"))
        # a field the checkpoint lacks is newer than the run, which ran as the field's default does
        absent = {f.name: f.default for f in dataclasses.fields(Preset) if f.name not in fields and f.name != "name"}
        return base.replace(**absent).replace(**fields)
    except (KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"the checkpoint's configuration has no valid preset ({type(exc).__name__}: {exc})") from None


# ---------------------------------------------------------------------- environment
def make_env(
    dataset,
    preset: Preset,
    *,
    kind: str = "omni",
    mode: str = "train",
    num_envs: int | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    unwarper=None,
    images: torch.Tensor | None = None,
) -> BoxSearchEnv:
    """An environment over ``dataset`` (an :class:`omnidrl.data.OmniDataset`).

    ``images``: the dataset's images if already loaded (``dataset.load_images()``).

    ``kind``: ``"omni"`` (:class:`OmniDetectionEnv`), ``"image"`` (Caicedo on the distorted
    image, "SotA") or ``"panorama"`` (Caicedo on the unwarped panorama, "SotAU"; needs
    ``unwarper``).
    """
    common = dict(num_envs=num_envs or preset.num_envs, mode=mode, train_start=preset.train_start, device=device, seed=seed,
                  **env_options(preset, kind))
    boxes, valid = dataset.boxes()
    if images is None:
        images = dataset.load_images()
    elif images.shape[0] != len(dataset):
        raise ValueError(f"images holds {images.shape[0]} images but the dataset {len(dataset)}")
    if kind == "omni":
        return OmniDetectionEnv(dataset.camera, images, boxes, valid, **common)
    if kind == "image":
        return ImageBoxEnv.distorted(dataset.camera, images, boxes, valid, **common)
    if kind == "panorama":
        if unwarper is None:
            raise ValueError("kind='panorama' needs an unwarper")
        return ImageBoxEnv.panorama(unwarper, images, boxes, valid, **common)
    raise ValueError(f"kind must be 'omni', 'image' or 'panorama', got {kind!r}")


def env_options(preset: Preset, kind: str = "omni") -> dict[str, Any]:
    """The environment arguments a preset fixes: the crop size, the observation's extras, the
    episode rules and, for ``kind`` ``"omni"`` (:class:`OmniDetectionEnv`), the world-box crop's
    mode and context. Every env built for a checkpoint's agent takes these."""
    options = dict(crop_size=preset.crop_size, history_length=preset.history_length, box_features=preset.box_features,
                   max_steps=preset.max_steps, no_undo=preset.no_undo, reward_iou=preset.reward_iou or None)
    if kind == "omni":
        options.update(crop_mode=preset.crop_mode, crop_context=preset.crop_context)
    return options


def observation_keys(env: BoxSearchEnv) -> list[str]:
    """The observation entries a network reads: the crop, then the optional extras."""
    keys = ["pixels"]
    if env.history_length:
        keys.append("action_history")
    if env.use_box_features:
        keys.append("box_features")
    return keys


def extra_dim(env: BoxSearchEnv) -> int:
    spec = env.observation_spec
    return sum(spec[k].shape[-1] for k in observation_keys(env)[1:])


# ---------------------------------------------------------------------- networks
def make_network(kind: str, env: BoxSearchEnv, preset: Preset) -> torch.nn.Module:
    """``"multitask"`` (:class:`MultiTaskNet`) or ``"dqn"`` (:class:`DQNNet`) sized for ``env``."""
    if kind == "multitask":
        return MultiTaskNet(preset.crop_size, extra_dim(env))
    if kind == "dqn":
        return DQNNet(preset.crop_size, extra_dim(env))
    raise ValueError(f"network must be 'multitask' or 'dqn', got {kind!r}")


def make_actor(net: torch.nn.Module, env: BoxSearchEnv) -> QValueActor:
    """The greedy Q-value actor: writes ``action_value``, ``action`` (one-hot), ``chosen_action_value``."""
    module = TensorDictModule(net, in_keys=observation_keys(env), out_keys=["action_value"])
    # with the env's no-undo rule, a forbidden action's value is set to the lowest float, so no
    # argmax, Boltzmann draw or Double-DQN target ever picks it
    mask = "action_mask" if env.no_undo else None
    return QValueActor(module, spec=env.action_spec, action_space="one-hot", action_mask_key=mask)


def make_classifier(net: MultiTaskNet) -> TensorDictModule:
    """The classification branch as a TensorDictModule: ``pixels`` → ``class_logits``."""
    return TensorDictModule(ClassifierHead(net), in_keys=["pixels"], out_keys=["class_logits"])


def classifier_scorer(classifier: TensorDictModule) -> Callable[[TensorDictBase], torch.Tensor]:
    """P(pedestrian) (N,) of the crops of a TensorDict: the start scorer of the test protocol."""

    def score(td: TensorDictBase) -> torch.Tensor:
        logits = classifier(td.select("pixels").copy()).get("class_logits")
        return torch.softmax(logits, -1)[..., 1]

    return score


def make_exploration(preset: Preset, env: BoxSearchEnv) -> torch.nn.Module:
    """Boltzmann (the paper) or ε-greedy exploration, annealed over ``preset.anneal_frames``."""
    t0, t1 = preset.temperature
    if preset.exploration == "boltzmann":
        return BoltzmannExploration(t0, t1, preset.anneal_frames)
    if preset.exploration == "egreedy":
        return EGreedyModule(env.action_spec, eps_init=1.0, eps_end=0.05, annealing_num_steps=preset.anneal_frames)
    raise ValueError(f"exploration must be 'boltzmann' or 'egreedy', got {preset.exploration!r}")


def make_expert_modules(preset: Preset, env: BoxSearchEnv) -> list[torch.nn.Module]:
    """The policy's expert part: the oracle labelling each step (``expert_action``,
    ``expert_value``) and, when on, guided exploration acting on those labels.

    Empty when the preset uses neither guided exploration nor the expert margin loss.
    """
    p0, p1 = preset.guided
    guided = p0 > 0 or p1 > 0
    if not guided and preset.expert_margin <= 0:
        return []
    labeller = make_oracle(preset, env, action_key="expert_action", value_key="expert_value")
    if not guided:
        return [labeller]
    return [labeller, GuidedExploration(p0, p1, preset.guided_frames, iou_threshold=env.iou_threshold, generator=env.rng)]


def make_oracle(preset: Preset, env: BoxSearchEnv, **kwargs) -> GreedyIoUPolicy:
    """The oracle that labels and demonstrates: it triggers at ``preset.expert_trigger_iou``
    (τ when 0), so its examples refine boxes past τ before triggering."""
    return GreedyIoUPolicy(env, trigger_iou=preset.expert_trigger_iou or None, **kwargs)


def make_start_crops(dataset, preset: Preset, *, kind: str = "omni", device: str | torch.device = "cpu", seed: int = 0,
                     unwarper=None, images: torch.Tensor | None = None, progress: bool = False) -> TensorDictReplayBuffer | None:
    """``preset.cls_start_crops`` crops of jittered test starts on ``dataset``'s images, with their
    ``person_coverage``, in a uniform replay buffer that samples ``preset.cls_start_fraction``
    of a batch (None when the preset asks for none).

    At test time the classifier scores the large start boxes; the agent's replayed crops
    hold few of those (one per episode), so part of each classifier batch comes from here.
    Starts are drawn uniformly (not biased to those holding a person, as training episodes
    are), so both classes appear as they do at test time. With ``preset.cls_flip`` each
    drawn batch has a random half of its crops mirrored (:class:`FlipHalf`).
    """
    count = preset.cls_start_crops
    if count <= 0:
        return None
    env = make_env(dataset, preset.replace(train_start="test"), kind=kind, num_envs=min(64, count), device=device,
                   seed=seed + 7919, unwarper=unwarper, images=images)
    env.positive_start_prob = 0.0
    parts, have = [], 0
    with torch.no_grad(), tqdm(total=count, desc="start crops for the classifier", unit="crop", disable=not progress) as bar:
        while have < count:
            td = env.reset().select("pixels", "person_coverage")
            parts.append(td[: count - have])
            have += parts[-1].shape[0]
            bar.update(parts[-1].shape[0])
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(count), batch_size=start_crops_per_batch(preset),
                                    transform=FlipHalf() if preset.cls_flip else None)
    buffer.extend(torch.cat(parts).to("cpu"))
    return buffer


class FlipHalf:
    """Mirror a random half of a batch's images (``key``, (n, C, H, W)) left to right.

    An augmentation for the classifier's start crops: a mirrored crop shows the same
    scene, and its box covers the same share of each person, so the label stands. Draws
    from torch's global generator (saved in checkpoints with the rest of the RNG state).
    """

    def __init__(self, key: str = "pixels", p: float = 0.5) -> None:
        if not 0 <= p <= 1:
            raise ValueError(f"p must be in [0, 1], got {p}")
        self.key, self.p = key, p

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        x = td.get(self.key)
        flip = (torch.rand(x.shape[0]) < self.p).to(x.device).reshape(-1, *([1] * (x.ndim - 1)))
        td.set(self.key, torch.where(flip, x.flip(-1), x))
        return td


def start_crops_per_batch(preset: Preset) -> int:
    """How many of a classifier batch's ``preset.batch_size`` crops are start crops (at least one)."""
    if not 0 < preset.cls_start_fraction <= 1:
        raise ValueError(f"cls_start_fraction must be in (0, 1], got {preset.cls_start_fraction}")
    return max(1, round(preset.batch_size * preset.cls_start_fraction))


def make_optimizer(net: torch.nn.Module, preset: Preset) -> torch.optim.Adam:
    """Adam at ``preset.lr`` over every parameter (both heads and the shared layers), with
    PyTorch's fused kernel where the parameters' device has one (4x faster a step on a CPU)."""
    fused = True if next(net.parameters()).device.type in ("cpu", "cuda") else None  # None: torch's default
    return torch.optim.Adam(net.parameters(), lr=preset.lr, fused=fused)


def make_dqn_loss(actor: QValueActor, preset: Preset) -> tuple[DQNLoss, HardUpdate]:
    """TorchRL's Double-DQN loss (delayed target) and its hard target updater (every C updates)."""
    loss = DQNLoss(actor, loss_function="l2", delay_value=True, double_dqn=True, action_space="one-hot")
    loss.make_value_estimator(gamma=preset.gamma)
    # TorchRL's HardUpdate copies once its counter passes the interval, i.e. every interval + 1 steps
    updater = HardUpdate(loss, value_network_update_interval=max(preset.target_update - 1, 1))
    return loss, updater


REPLAY_KEYS = ("pixels", "action_history", "box_features", "action_mask", "person_coverage", "action", "expert_action", "iou")


def replay_view(data: TensorDictBase) -> TensorDictBase:
    """The entries of collected data worth storing: observations, action, and the next step's."""
    root = [k for k in REPLAY_KEYS if k in data.keys()]
    nxt = [("next", k) for k in ("pixels", "action_history", "box_features", "action_mask", "reward", "done", "terminated", "truncated")
           if k in data["next"].keys()]
    return data.select(*root, *nxt)


def make_replay_buffer(preset: Preset, scratch_dir: str | os.PathLike | None = None) -> TensorDictReplayBuffer:
    """A uniform replay buffer; memory-mapped storage under ``scratch_dir`` for big buffers."""
    if preset.memmap_buffer:
        storage = LazyMemmapStorage(preset.buffer_size, scratch_dir=scratch_dir)
    else:
        storage = LazyTensorStorage(preset.buffer_size)
    return TensorDictReplayBuffer(storage=storage, batch_size=preset.batch_size)


# ---------------------------------------------------------------------- checkpoints
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """``torch.save`` to a temporary file, then rename: a crash never leaves half a checkpoint."""
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from None
    if not isinstance(state, dict) or "network" not in state or "config" not in state:
        raise ValueError(f"{path}: not an OmniDRL checkpoint (no 'network'/'config' entries)")
    return state


def write_json(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write JSON atomically (NaN written as null)."""

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(clean(data), f, indent=2, sort_keys=True)
            f.write("\n")

    atomic_write(path, write)


@dataclass
class EnvFactory:
    """A picklable recipe for an environment: what multi-process collectors need.

    Calling it loads the dataset by name or path (cached datasets load quickly), takes
    ``split`` and builds the environment with :func:`make_env`.
    """

    data: str
    split: str
    preset: Preset
    kind: str = "omni"
    mode: str = "train"
    num_envs: int | None = None
    device: str = "cpu"
    seed: int = 0

    def __call__(self) -> BoxSearchEnv:
        from .data import get_dataset
        from .data.unwarp import Unwarper

        dataset = get_dataset(self.data, progress=False).split(self.split)
        unwarper = Unwarper(dataset.camera) if self.kind == "panorama" else None
        return make_env(dataset, self.preset, kind=self.kind, mode=self.mode, num_envs=self.num_envs,
                        device=self.device, seed=self.seed, unwarper=unwarper)


def log_collected(logger, env: BoxSearchEnv, data: TensorDictBase, step: int, env_index: int = 0) -> None:
    """Stream one env slot's transitions of a collected batch (N, T) to a :class:`RerunLogger`.

    Images and ground truth are looked up by each transition's ``image_index``, so this
    stays right across the resets that happened inside the batch.
    """
    if data.ndim != 2:
        raise ValueError(f"data must be a collected batch with dims (N, T), got batch size {tuple(data.batch_size)}")
    one = data[env_index : env_index + 1]
    for t in range(one.shape[1]):
        td = one[:, t]
        idx = td.get("image_index")
        logger.log_transition(
            td, getattr(env, "camera", None), env.data_images[idx], env.data_boxes[idx], env.data_valid[idx],
            step=step - one.shape[1] + t + 1, env_indices=(0,),
        )


def first_images(dataset, n: int):
    """The dataset restricted to its first ``n`` records (all when n <= 0)."""
    if n <= 0 or n >= len(dataset):
        return dataset
    return type(dataset)(dataset.root, dataset.camera, dataset.records[:n], f"{dataset.name}[:{n}]", dataset.meta)
