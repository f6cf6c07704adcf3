"""What the training recipes share on the command line, and their one-line errors.

:func:`training_parser` gives every recipe the same options (``--preset``, ``--data``,
``--seed``, ``--out``, ``--resume``, ``--overwrite``, ``--set FIELD=VALUE``, one
``--section.field`` per config field, ...); :func:`parse_training_args` turns them into a
:class:`~omnidrl.config.Config`. :func:`user_errors` turns a bad value, file or folder
into one ``error: ...`` line and exit status 1, before anything is written.
"""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager
from pathlib import Path

import torch

from .checkpoint import CheckpointError
from .config import PRESETS, Config, add_config_arguments, config_from_arguments, get_preset, parse_overrides
from .memory import reuse_freed_memory

__all__ = ["training_parser", "parse_training_args", "user_errors", "load_splits", "load_split", "run_info", "default_out"]


@contextmanager
def user_errors(prefix: str = ""):
    """Exit with ``error: <prefix><message>`` (status 1) on a ValueError, FileNotFoundError or CheckpointError."""
    try:
        yield
    except (ValueError, FileNotFoundError, CheckpointError, NotADirectoryError, PermissionError) as exc:
        sys.exit(f"error: {prefix}{exc}")


def training_parser(description: str, *, default_preset: str = "quick", unwarp: bool = False) -> argparse.ArgumentParser:
    """The options every training recipe takes (``unwarp``: also ``--unwarp``, for the image-domain agent)."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default=default_preset, choices=sorted(PRESETS))
    p.add_argument("--data", default=None, help="a built-in dataset name or a dataset folder (default: the preset's, "
                   "data.dataset)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run folder (default logs/<recipe>-<preset>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    p.add_argument("--device", default="cpu")
    p.add_argument("--workers", type=int, default=1, help="collector processes (TorchRL's multi-process collector), "
                   "or remote collectors with --collector ray")
    p.add_argument("--collector", default="multiprocess", choices=("multiprocess", "ray"),
                   help="ray: TorchRL's RayCollector on the cluster $RAY_ADDRESS names, or a local one (README, 'A cluster')")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's choice); small batched ops "
                   "run far faster on one thread, so run one training per core instead")
    if unwarp:
        p.add_argument("--unwarp", action="store_true", help="search the unwarped panorama instead of the distorted image")
    short = p.add_argument_group("shorthands for config fields")
    short.add_argument("--frames", type=int, default=None, help="train.total_frames")
    short.add_argument("--demos", type=int, default=None, help="expert.demo_frames: oracle demonstrations seeding the buffer")
    short.add_argument("--pretrain", type=int, default=None, help="expert.pretrain_updates on the demonstrations (DQfD)")
    short.add_argument("--guided", type=float, default=None, help="expert.guided: initial probability of guided exploration")
    short.add_argument("--margin", type=float, default=None, help="loss.expert_margin: weight of the expert margin loss")
    short.add_argument("--crop-mode", default=None, choices=("enclosing", "rectified"), help="env.crop_mode (default: the preset's)")
    short.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                       help="set any config field (FIELD or SECTION.FIELD, see below), e.g. --set lr=1e-4; repeatable")
    p.add_argument("--eval-images", type=int, default=0, help="final evaluation on the first N test images (0: all)")
    p.add_argument("--rerun-spawn", action="store_true", help="also open the Rerun viewer")
    p.add_argument("--rerun-connect", default=None, metavar="URL", help="also stream to a running Rerun viewer")
    p.add_argument("--rerun-every", type=int, default=1, help="log every k-th step of env 0")
    p.add_argument("--no-progress", action="store_true")
    add_config_arguments(p, PRESETS[default_preset])
    return p


def parse_training_args(argv, parser: argparse.ArgumentParser) -> tuple[argparse.Namespace, Config]:
    """Parse, set torch's threads (and :func:`~omnidrl.memory.reuse_freed_memory`), and build the config (preset,
    then shorthands, ``--section.field``, ``--set``)."""
    args = parser.parse_args(argv)
    if args.threads < 0 or args.workers < 1 or args.rerun_every < 1 or args.eval_images < 0:
        parser.error("--threads and --eval-images must be >= 0, --workers and --rerun-every >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    with user_errors():
        reuse_freed_memory()  # freed tensors' memory kept for the next ones
        preset = get_preset(args.preset)
        overrides = {k: v for k, v in (("train.total_frames", args.frames), ("expert.demo_frames", args.demos),
                                       ("loss.expert_margin", args.margin), ("expert.pretrain_updates", args.pretrain),
                                       ("env.crop_mode", args.crop_mode)) if v is not None}
        if args.guided is not None:
            overrides["expert.guided"] = (args.guided, min(args.guided, preset.expert.guided[1]))
        overrides.update(config_from_arguments(args))
        overrides.update(parse_overrides(args.overrides))
        if args.data is not None:
            overrides["data.dataset"] = args.data
        config = preset.replace(**overrides)
    args.data = config.data.dataset
    return args, config


def load_splits(data: str, progress: bool = True):
    """The dataset ``data`` and its train and test splits, every image decoded once (so a damaged
    file stops the run now, naming it, not at its first evaluation); a one-line exit when it
    cannot be read or lacks either split."""
    from .data import get_dataset

    with user_errors(f"--data {data}: "):
        dataset = get_dataset(data, progress=progress)
        dataset.verify_images(progress=progress)
    train, test = dataset.split("train"), dataset.split("test")
    if len(train) == 0 or len(test) == 0:
        sys.exit(f"error: --data {data} needs images in both the 'train' and 'test' splits")
    return dataset, train, test


def load_split(data: str, split: str = "test", images: int = 0, progress: bool = True):
    """The dataset ``data`` and its ``split`` (its first ``images`` records; 0: all); a one-line
    exit when it cannot be read or the split is empty."""
    from .data import get_dataset
    from .envs.factory import first_images

    with user_errors(f"--data {data}: "):
        dataset = get_dataset(data, progress=progress)
        part = first_images(dataset.split(split), images)
    if len(part) == 0:
        sys.exit(f"error: the {split!r} split of {data} has no images")
    return dataset, part


def run_info(args: argparse.Namespace, recipe: str, env: str) -> dict:
    """What a checkpoint records of the run besides its config."""
    return {"recipe": recipe, "env": env, "data": args.data, "seed": args.seed, "device": args.device, "workers": args.workers}


def default_out(args: argparse.Namespace, recipe: str, config: Config) -> Path:
    return Path(args.out or f"logs/{recipe}-{config.name}-s{args.seed}")
