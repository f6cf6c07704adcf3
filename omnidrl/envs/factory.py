"""Environments built from a dataset and a :class:`~omnidrl.config.Config`.

:func:`env_options` is the one mapping from a config to environment arguments: every env
built for a checkpoint's agent (training, evaluation, detection, benchmarks) takes them, so
the agent always meets the crop and episode rules it was trained with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from ..config import Config
from .base import BoxSearchEnv
from .image_box import ImageBoxEnv
from .omni import OmniDetectionEnv

__all__ = ["ENV_KINDS", "env_options", "make_env", "EnvFactory", "first_images"]

ENV_KINDS = ("omni", "image", "panorama")


def env_options(config: Config, kind: str = "omni") -> dict[str, Any]:
    """The environment arguments ``config.env`` fixes: the crop size, the observation's
    extras, the episode rules, the crops' sampling backend and, for ``kind`` ``"omni"``
    (:class:`OmniDetectionEnv`), the world-box crop's mode and context."""
    e = config.env
    options = dict(crop_size=e.crop_size, history_length=e.history_length, box_features=e.box_features,
                   max_steps=e.max_steps, no_undo=e.no_undo, reward_iou=e.reward_iou or None, crop_backend=e.crop_backend)
    if kind == "omni":
        options.update(crop_mode=e.crop_mode, crop_context=e.crop_context, start_rho=e.start_rho, start_size=e.start_size,
                       num_starts=e.num_starts)
    return options


def _dataset_cameras(dataset) -> tuple[list, torch.Tensor | None]:
    """``(cameras, camera_index)`` of ``dataset``: an :class:`~omnidrl.data.OmniDataset`'s, or the one
    ``camera`` of an object that has no ``cameras`` (a minimal stand-in: ``boxes``, ``load_images``, ``camera``)."""
    if hasattr(dataset, "cameras"):
        return list(dataset.cameras), dataset.camera_index
    return [dataset.camera], None


def _single_camera(dataset, kind: str):
    """The one camera of ``dataset``; a clear error for a dataset of several (environments of ``kind`` take one)."""
    cameras, _ = _dataset_cameras(dataset)
    if len(cameras) > 1:
        raise ValueError(f"kind={kind!r} needs a dataset of one camera, but {dataset.name!r} holds {len(cameras)} "
                         f"(one per image); use kind='omni', which takes each image's camera")
    return cameras[0]


def make_env(dataset, config: Config, *, kind: str = "omni", mode: str = "train", num_envs: int | None = None,
             device: str | torch.device = "cpu", seed: int = 0, unwarper=None, images: torch.Tensor | None = None,
             oracle_labels: bool = False) -> BoxSearchEnv:
    """An environment over ``dataset`` (an :class:`omnidrl.data.OmniDataset`).

    ``kind``: ``"omni"`` (:class:`OmniDetectionEnv`, over all the dataset's cameras, each
    image with its own), ``"image"`` (Caicedo on the distorted image, "SotA") or
    ``"panorama"`` (Caicedo on the unwarped panorama, "SotAU"; needs ``unwarper``); those two
    need a dataset of one camera. ``images``: the dataset's images if already loaded.
    ``oracle_labels``: the environment in a TorchRL ``TransformedEnv`` whose
    :class:`~omnidrl.envs.oracle.OracleLabels` adds the greedy oracle's labels (climbing to
    ``config.expert.expert_trigger_iou``) to every observation; the base environment's
    attributes stay readable through it.
    """
    env = _make_env(dataset, config, kind=kind, mode=mode, num_envs=num_envs, device=device, seed=seed, unwarper=unwarper,
                    images=images)
    if not oracle_labels:
        return env
    from torchrl.envs import TransformedEnv

    from .oracle import OracleLabels

    return TransformedEnv(env, OracleLabels(trigger_iou=config.expert.expert_trigger_iou or None))


def _make_env(dataset, config: Config, *, kind: str, mode: str, num_envs: int | None, device, seed: int, unwarper,
              images: torch.Tensor | None) -> BoxSearchEnv:
    if kind not in ENV_KINDS:
        raise ValueError(f"kind must be one of {ENV_KINDS}, got {kind!r}")
    common = dict(num_envs=num_envs or config.env.num_envs, mode=mode, train_start=config.env.train_start, device=device,
                  seed=seed, **env_options(config, kind))
    boxes, valid = dataset.boxes()
    if images is None:
        images = dataset.load_images()
    elif images.shape[0] != len(dataset):
        raise ValueError(f"images holds {images.shape[0]} images but the dataset {len(dataset)}")
    if kind == "omni":
        cameras, camera_index = _dataset_cameras(dataset)
        return OmniDetectionEnv(cameras, images, boxes, valid, camera_index=camera_index, **common)
    camera = _single_camera(dataset, kind)
    if kind == "image":
        return ImageBoxEnv.distorted(camera, images, boxes, valid, **common)
    if unwarper is None:
        raise ValueError("kind='panorama' needs an unwarper")
    return ImageBoxEnv.panorama(unwarper, images, boxes, valid, **common)


@dataclass
class EnvFactory:
    """A picklable recipe for an environment: what multi-process collectors need.

    Calling it loads the dataset by name or path (cached datasets load quickly), takes
    ``split`` and builds the environment with :func:`make_env` (``oracle_labels``: with the
    oracle's labels in its observations, so a collector in another process carries them).
    """

    data: str
    split: str
    config: Config
    kind: str = "omni"
    mode: str = "train"
    num_envs: int | None = None
    device: str = "cpu"
    seed: int = 0
    oracle_labels: bool = False

    def __call__(self) -> BoxSearchEnv:
        from ..data import get_dataset
        from ..data.unwarp import Unwarper

        dataset = get_dataset(self.data, progress=False).split(self.split)
        unwarper = Unwarper(_single_camera(dataset, self.kind)) if self.kind == "panorama" else None
        return make_env(dataset, self.config, kind=self.kind, mode=self.mode, num_envs=self.num_envs,
                        device=self.device, seed=self.seed, unwarper=unwarper, oracle_labels=self.oracle_labels)


def first_images(dataset, n: int):
    """The dataset restricted to its first ``n`` records (all when n <= 0)."""
    if n <= 0 or n >= len(dataset):
        return dataset
    return dataset.subset(dataset.records[:n], f"{dataset.name}[:{n}]")
