"""The configuration of a training run, nested by component, and the named presets.

A :class:`Config` holds one frozen section per component a recipe builds:

=============  =====================================================================
``data``       the dataset trained and evaluated on (``--data`` overrides it)
``env``        the environment: crop, observation extras, episode rules, start boxes
``network``    the Q-network's (and classifier's) layer sizes
``exploration`` Boltzmann temperature (or ε for ε-greedy) and its annealing
``buffer``     the replay buffer: size, storage, batch, priorities
``loss``       Double-DQN (γ, target period), the expert margin, the classifier's loss
``optim``      Adam's learning rate and its decay, gradient clipping
``train``      frames, updates per batch, warm-up, evaluations, checkpoints
``expert``     the greedy IoU oracle's aids: demonstrations, guided exploration
``classifier`` the classifier's extra batches of start crops
``augment``    augmentation of the crops the networks learn from
=============  =====================================================================

Every field has a name unique across sections, so ``--set lr=1e-4`` and
``--set optim.lr=1e-4`` mean the same (:func:`parse_overrides`); the recipes also show every
field as ``--optim.lr`` and so on in ``--help`` (:func:`add_config_arguments`). A config
is stored in checkpoints as plain data (:meth:`Config.to_dict`); :meth:`Config.from_dict`
reads that, and the flat ``preset`` dictionaries of older checkpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "DataConfig",
    "EnvConfig",
    "NetworkConfig",
    "ExplorationConfig",
    "BufferConfig",
    "LossConfig",
    "OptimConfig",
    "TrainConfig",
    "ExpertConfig",
    "ClassifierConfig",
    "AugmentConfig",
    "AUGMENTATIONS",
    "Config",
    "SECTIONS",
    "PRESETS",
    "get_preset",
    "parse_overrides",
    "add_config_arguments",
    "config_from_arguments",
]


def _f(default, help: str):
    """A dataclass field with its ``--help`` text."""
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class DataConfig:
    dataset: str = _f("synth-921", "a built-in dataset name or a dataset folder (the recipes' --data)")


@dataclass(frozen=True)
class EnvConfig:
    crop_size: int = _f(84, "side S of the square crop the networks see (224 in the paper)")
    num_envs: int = _f(16, "training environment slots stepped together")
    history_length: int = _f(10, "past actions in the observation (0: none)")
    box_features: bool = _f(True, "add the normalised box to the observation")
    max_steps: int = _f(100, "steps before an episode is truncated")
    reward_iou: float = _f(0.0, "IoU from which a trigger is rewarded (0: the env's tau, which still judges detections)")
    no_undo: bool = _f(False, "a move may not reverse the last one (the env's action_mask)")
    train_start: str = _f("mixed", "training starts: 'test' (jittered test starts), 'random' boxes, or 'mixed'")
    crop_mode: str = _f("enclosing", "world-box crop: 'enclosing' rectangle (the paper) or 'rectified' 3D rectangle")
    crop_context: float = _f(0.0, "context added on every side of a world-box crop, a fraction of the box")
    crop_backend: str = _f("kornia", "crop resampling: 'kornia' (kornia's remap) or 'torch' (grid_sample); same numbers")
    start_rho: tuple[float, ...] = _f((1.0,), "distances (m) of the test start boxes from the axis, one ring of starts each")
    start_size: tuple[float, float] = _f((1.6, 2.0), "width and height (m) of the test start boxes")
    num_starts: int = _f(6, "test start boxes per ring, evenly spaced in azimuth")


@dataclass(frozen=True)
class NetworkConfig:
    hidden: int = _f(512, "units of the Q-head's hidden layer")
    cls_hidden: int = _f(256, "units of the classifier head's hidden layer")


@dataclass(frozen=True)
class ExplorationConfig:
    temperature: tuple[float, float] = _f((1.0, 0.05), "Boltzmann temperature T, initial and final")
    epsilon: tuple[float, float] = _f((1.0, 0.05), "epsilon-greedy exploration's epsilon, initial and final")
    anneal_frames: int = _f(60_000, "frames over which T (or epsilon) anneals linearly")


@dataclass(frozen=True)
class BufferConfig:
    buffer_size: int = _f(30_000, "replay buffer capacity, transitions")
    memmap_buffer: bool = _f(False, "memory-mapped storage in the run folder (for large buffers)")
    batch_size: int = _f(32, "transitions per update")
    priority_alpha: float = _f(0.6, "prioritized replay: priority exponent alpha")
    priority_beta: float = _f(0.4, "prioritized replay: importance-sampling exponent beta")


@dataclass(frozen=True)
class LossConfig:
    gamma: float = _f(0.9, "discount factor")
    target_update: int = _f(1_000, "C: updates between hard target-network updates")
    n_steps: int = _f(1, "n of the n-step returns stored for the TD target (1: one-step, the paper's)")
    expert_margin: float = _f(0.0, "weight of DQfD's large-margin loss on the oracle's labels (0: off)")
    cls_mode: str = _f("alternate", "classifier steps: 'alternate' with the DQN step (the paper) or 'sum' of the losses")
    cls_weight: float = _f(1.0, "weight of the classification loss")


@dataclass(frozen=True)
class OptimConfig:
    lr: float = _f(1e-4, "Adam's learning rate")
    lr_end: float = _f(1.0, "learning rate at the last planned update, a fraction of lr, reached linearly (1: constant)")
    lr_decay_from: float = _f(0.5, "share of the planned updates after which that linear decay begins")
    grad_clip: float = _f(10.0, "gradient norm clip")

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lr_end) and 0 < self.lr_end <= 1):
            raise ValueError(f"optim.lr_end must be in (0, 1], got {self.lr_end}")
        if not (math.isfinite(self.lr_decay_from) and 0 <= self.lr_decay_from <= 1):
            raise ValueError(f"optim.lr_decay_from must be in [0, 1], got {self.lr_decay_from}")


@dataclass(frozen=True)
class TrainConfig:
    total_frames: int = _f(100_000, "environment steps collected in all")
    frames_per_batch: int = _f(64, "steps collected between updates")
    updates_per_batch: int = _f(16, "updates after each collected batch")
    warmup_frames: int = _f(2_000, "transitions in the buffer before updates start")
    eval_every: int = _f(0, "frames between evaluations on a test subset (0: only at the end)")
    eval_images: int = _f(0, "images of that subset (0: the whole test split)")
    checkpoint_every: int = _f(20_000, "frames between checkpoints")


@dataclass(frozen=True)
class ExpertConfig:
    demo_frames: int = _f(0, "oracle transitions put in the buffer before training (DQfD)")
    pretrain_updates: int = _f(0, "updates on those demonstrations alone before collection (DQfD)")
    guided: tuple[float, float] = _f((0.0, 0.0), "guided exploration: P(an action the oracle rates positive), initial and final")
    guided_frames: int = _f(50_000, "frames over which that probability anneals")
    expert_trigger_iou: float = _f(0.0, "IoU at which the labelling oracle triggers (0: the env's tau)")


@dataclass(frozen=True)
class ClassifierConfig:
    cls_start_crops: int = _f(0, "crops of jittered test starts on training images for the classifier (0: off)")
    cls_start_fraction: float = _f(0.5, "share of each classifier batch drawn from those crops")
    cls_flip: bool = _f(False, "mirror a random half of those crops, left to right")


# the augmentations omnidrl.augment.make_augmentation builds, by name
AUGMENTATIONS = ("none", "photometric", "photometric-lean")


@dataclass(frozen=True)
class AugmentConfig:
    augment: str = _f("none", "augmentation of replayed crops: 'none', 'photometric' or 'photometric-lean' (see omnidrl.augment)")
    augment_strength: float = _f(1.0, "scale of the augmentation's ranges, in [0, 1]")

    def __post_init__(self) -> None:
        if self.augment not in AUGMENTATIONS:
            raise ValueError(f"augment must be one of {AUGMENTATIONS}, got {self.augment!r}")
        if not (math.isfinite(self.augment_strength) and 0 <= self.augment_strength <= 1):
            raise ValueError(f"augment.augment_strength must be in [0, 1], got {self.augment_strength}")


SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "env": EnvConfig,
    "network": NetworkConfig,
    "exploration": ExplorationConfig,
    "buffer": BufferConfig,
    "loss": LossConfig,
    "optim": OptimConfig,
    "train": TrainConfig,
    "expert": ExpertConfig,
    "classifier": ClassifierConfig,
    "augment": AugmentConfig,
}

# the section of every field (names are unique across sections)
FIELD_SECTION: dict[str, str] = {}
for _section, _cls in SECTIONS.items():
    for _field in dataclasses.fields(_cls):
        assert _field.name not in FIELD_SECTION, f"field {_field.name} appears in two sections"
        FIELD_SECTION[_field.name] = _section

# flat names of older checkpoints that are no longer fields, and what they meant
_RETIRED = {"exploration": "boltzmann"}


@dataclass(frozen=True)
class Config:
    """Every setting of a training run, one section per component (see the module docstring)."""

    name: str
    data: DataConfig = DataConfig()
    env: EnvConfig = EnvConfig()
    network: NetworkConfig = NetworkConfig()
    exploration: ExplorationConfig = ExplorationConfig()
    buffer: BufferConfig = BufferConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    train: TrainConfig = TrainConfig()
    expert: ExpertConfig = ExpertConfig()
    classifier: ClassifierConfig = ClassifierConfig()
    augment: AugmentConfig = AugmentConfig()

    def replace(self, **changes) -> "Config":
        """A copy with fields changed; keys are field names (``lr``) or dotted (``optim.lr``).

        Unknown fields are a :class:`ValueError` naming them.
        """
        by_section: dict[str, dict[str, Any]] = {}
        unknown = []
        for key, value in changes.items():
            section, _, name = key.rpartition(".")
            if not section:
                section = FIELD_SECTION.get(name, "")
            if section not in SECTIONS or name not in {f.name for f in dataclasses.fields(SECTIONS[section])}:
                unknown.append(key)
                continue
            by_section.setdefault(section, {})[name] = value
        if unknown:
            raise ValueError(f"unknown config fields: {sorted(unknown)}")
        return dataclasses.replace(self, **{s: dataclasses.replace(getattr(self, s), **c) for s, c in by_section.items()})

    def flat(self) -> dict[str, Any]:
        """``{field: value}`` over every section."""
        return {f.name: getattr(getattr(self, s), f.name) for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)}

    def to_dict(self) -> dict[str, Any]:
        """Plain nested data (tuples as lists), as checkpoints store it."""
        def plain(v):
            return list(v) if isinstance(v, tuple) else v

        return {"name": self.name, **{s: {f.name: plain(getattr(getattr(self, s), f.name)) for f in dataclasses.fields(cls)}
                                      for s, cls in SECTIONS.items()}}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        """The config of :meth:`to_dict`, or of an older checkpoint's flat ``preset`` dict.

        The named preset (``data["name"]``) gives the base; every stored field replaces its
        value, and a field the data lacks (one newer than the run) keeps its default (the
        run behaved as the default does). Raises :class:`ValueError` for anything else.
        """
        if not isinstance(data, dict) or not isinstance(data.get("name"), str):
            raise ValueError("the stored configuration has no preset name")
        base = PRESETS.get(data["name"], Config(data["name"]))
        nested = any(isinstance(data.get(s), dict) for s in SECTIONS)
        items = {f"{s}.{k}": v for s in SECTIONS for k, v in (data.get(s) or {}).items()} if nested else {
            k: v for k, v in data.items() if k != "name" and _RETIRED.get(k, object()) != v}
        absent = {f"{s}.{f.name}": f.default for s, c in SECTIONS.items() for f in dataclasses.fields(c)}
        absent = {k: v for k, v in absent.items() if k not in items and k.rpartition(".")[2] not in items}
        try:
            fresh = dataclasses.replace(base)
            fresh = fresh.replace(**absent).replace(**{k: tuple(v) if isinstance(v, list) else v for k, v in items.items()})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"the stored configuration is not valid ({exc})") from None
        return fresh


_QUICK = Config(
    "quick",
    env=EnvConfig(no_undo=True, crop_mode="rectified"),
    exploration=ExplorationConfig(anneal_frames=50_000),
    buffer=BufferConfig(buffer_size=40_000),
    loss=LossConfig(expert_margin=2.0),
    optim=OptimConfig(lr=2.5e-4),
    train=TrainConfig(total_frames=88_000, updates_per_batch=15, eval_every=16_000, eval_images=46),
    expert=ExpertConfig(demo_frames=5_000, guided=(0.5, 0.05), expert_trigger_iou=0.8),
    classifier=ClassifierConfig(cls_start_crops=20_000, cls_flip=True),
)

PRESETS: dict[str, Config] = {
    # seconds: used by the tests
    "smoke": Config(
        "smoke",
        env=EnvConfig(crop_size=48, num_envs=4, history_length=2),
        exploration=ExplorationConfig(anneal_frames=64),
        buffer=BufferConfig(buffer_size=512, batch_size=8),
        loss=LossConfig(target_update=10),
        train=TrainConfig(total_frames=96, frames_per_batch=16, updates_per_batch=2, warmup_frames=16, eval_every=48,
                          eval_images=2, checkpoint_every=48),
        expert=ExpertConfig(demo_frames=16),
    ),
    # the paper's setting on a CPU (synth-921; the paper's tables): 27-28 minutes on one core of the fastest CPU timed
    # (rectified crops: a person looks the same, upright, at every azimuth, which the CNN learns far sooner than the
    # rotated person of the paper's enclosing crop; see docs/results.md)
    "quick": _QUICK,
    # the main job: quick's training with photometric augmentation of the crops the networks learn from (colour
    # jitter, greyscale, blur, noise, cutout); it scored higher than quick and than training on domain-randomised
    # scenes on every test set it did not train on (docs/results.md, "Generalisation")
    "general": dataclasses.replace(_QUICK, name="general", augment=AugmentConfig(augment="photometric")),
    # quick's training on domain-randomised scenes (synth-dr): every randomisation of the renderer on
    "dr": dataclasses.replace(_QUICK, name="dr").replace(dataset="synth-dr"),
    # a ceiling fisheye looking down at seated and standing people: two rings of eight start boxes (people sit all
    # over the room, far from the axis too); both looks of the ceiling scenes, the wild and the everyday (classifiers
    # trained on the everyday look told real people from the rest better, docs/results.md); 40k frames, what
    # fits the half hour on one core (docs/results.md); quick's training otherwise
    "ceiling": dataclasses.replace(_QUICK, name="ceiling").replace(dataset="synth-ceiling+synth-ceiling-everyday",
                                                                    start_rho=(1.0, 2.2), start_size=(1.2, 1.8), num_starts=8,
                                                                    total_frames=40_000),  # 625 batches of 64
    # the paper's scale, for a GPU: 224x224 crops, about 1e6 steps, C = 15000, lr 1e-4
    "paper": Config(
        "paper",
        env=EnvConfig(crop_size=224, num_envs=32),
        exploration=ExplorationConfig(anneal_frames=500_000),
        buffer=BufferConfig(buffer_size=200_000, memmap_buffer=True),
        loss=LossConfig(target_update=15_000),
        train=TrainConfig(total_frames=1_000_000, frames_per_batch=128, updates_per_batch=32, warmup_frames=10_000,
                          eval_every=100_000, eval_images=100, checkpoint_every=50_000),
    ),
}


def get_preset(name: str, **overrides) -> Config:
    """The named preset, with ``overrides`` (flat or dotted field names) applied."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides) if overrides else PRESETS[name]


def _field(key: str):
    """``(section.field, the dataclass field)`` of a flat or dotted name, or ``(None, None)``."""
    section, _, name = key.rpartition(".")
    section = section or FIELD_SECTION.get(name, "")
    if section not in SECTIONS:
        return None, None
    for f in dataclasses.fields(SECTIONS[section]):
        if f.name == name:
            return f"{section}.{name}", f
    return None, None


def _field_default(key: str):
    dotted, f = _field(key)
    return dotted, None if f is None else f.default


def parse_value(key: str, text: str):
    """``text`` parsed as field ``key``'s type (tuples comma-separated); :class:`ValueError` naming it."""
    dotted, f = _field(key)
    if dotted is None:
        raise ValueError(f"unknown config field {key!r}")
    default = f.default
    try:
        if isinstance(default, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(text)
            value: Any = text.lower() in ("true", "1")
        elif isinstance(default, tuple) and "..." in str(f.type):  # any length: tuple[float, ...]
            value = tuple(type(default[0])(v) for v in text.split(","))
        elif isinstance(default, tuple):
            value = tuple(type(d)(v) for d, v in zip(default, text.split(",", len(default) - 1)))
            if len(value) != len(default):
                raise ValueError(text)
        else:
            value = type(default)(text)
    except ValueError:
        raise ValueError(f"{dotted.rpartition('.')[2]} takes a {type(default).__name__} like {default!r}") from None
    if any(isinstance(v, float) and not math.isfinite(v) for v in (value if isinstance(value, tuple) else (value,))):
        raise ValueError(f"{dotted.rpartition('.')[2]} must be finite")
    return dotted, value


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["field=value", ...]`` (the recipes' ``--set``; ``field`` flat or dotted) as
    ``{section.field: value}``. Unknown fields and bad values are a :class:`ValueError`
    naming the item."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or _field_default(key)[0] is None:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(FIELD_SECTION)} "
                             "(or SECTION.FIELD)")
        try:
            dotted, value = parse_value(key, text)
        except ValueError as exc:
            raise ValueError(f"--set {item!r}: {exc}") from None
        out[dotted] = value
    return out


def add_config_arguments(parser: argparse.ArgumentParser, base: Config) -> None:
    """An argument group per section with ``--section.field`` for every field (shown with
    ``base``'s value), parsed like ``--set``; :func:`config_from_arguments` applies them."""
    for section, cls in SECTIONS.items():
        group = parser.add_argument_group(f"{section} ({cls.__name__}; {base.name!r} values shown)")
        for f in dataclasses.fields(cls):
            value = getattr(getattr(base, section), f.name)
            shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
            group.add_argument(f"--{section}.{f.name}", dest=f"config:{section}.{f.name}", default=argparse.SUPPRESS, metavar="V",
                               help=f"{f.metadata.get('help', '')} [{shown}]".replace("%", "%%"))


def config_from_arguments(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--section.field`` values given on the command line, parsed (``{section.field: value}``)."""
    out = {}
    for key, text in vars(args).items():
        if key.startswith("config:") and text is not None:
            dotted = key.removeprefix("config:")
            try:
                out.update([parse_value(dotted, text)])
            except ValueError as exc:
                raise ValueError(f"--{dotted} {text!r}: {exc}") from None
    return out
