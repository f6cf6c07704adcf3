"""Checkpoints: one definition, written and read here, holding only tensors and plain data.

A checkpoint (``checkpoint.pt``, written by :func:`save_checkpoint` with ``torch.save``,
atomically) is a dict::

    {"format": "omnidrl-checkpoint", "version": 2,
     "network": {"class": "omnidrl.modules.networks:MultiTaskNet",   # what to rebuild ...
                 "file": None,                                        # ... (or a recipe file's path)
                 "kwargs": {"crop_size": 84, "extra_dim": 95, ...},   # its constructor's arguments
                 "state_dict": {...}},                                # and its weights
     "config": {...},         # omnidrl.config.Config.to_dict()
     "run": {...},            # recipe, environment kind, data, seed, ... (plain data)
     "training": {...}}       # frames, updates, the learning curve, optimizer, loss and
                              # exploration states, RNG states: what --resume needs (None for
                              # a checkpoint that only holds an agent)

:func:`load_checkpoint` reads it with ``torch.load(weights_only=True)``: a file that needs
anything beyond tensors and plain containers to unpickle (a crafted pickle that would run
code) is refused with a :class:`CheckpointError` and nothing of it executes. Checkpoints of
version 1 (written before this module; their RNG state holds NumPy arrays) are read the
same way with NumPy's array reconstruction allowed, which builds arrays and nothing else.

The network is rebuilt by :func:`build_network` from ``class`` and ``kwargs``: importing a
module a file names would run that module's code, so only classes from the ``omnidrl``
package, or defined in a Python file inside a trusted folder (the project's ``recipes/``
folder, or a folder listed in ``$OMNIDRL_TRUSTED_CODE``, separated by ``os.pathsep``), are
imported, and the class must be a ``torch.nn.Module`` taking plain-data arguments.
Networks record their constructor's arguments by subclassing :class:`RecordsArgs`
(:class:`omnidrl.modules.QNetwork` does).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import inspect
import math
import os
import pickle
import random
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .io import atomic_write

__all__ = [
    "FORMAT",
    "VERSION",
    "CheckpointError",
    "RecordsArgs",
    "network_spec",
    "build_network",
    "save_checkpoint",
    "load_checkpoint",
    "state_tensors",
    "rng_state",
    "set_rng_state",
    "seed_everything",
    "trusted_code_dirs",
]

FORMAT = "omnidrl-checkpoint"
VERSION = 2


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, is not one of ours, or names a network we will not build."""


# ---------------------------------------------------------------------- what to rebuild
class RecordsArgs:
    """Mixin that records a module's constructor arguments in ``init_args`` (a dict).

    The most derived ``__init__`` records its bound arguments (defaults applied) before it
    runs, so a checkpoint can rebuild the module with :func:`build_network`. Arguments must
    be plain data (numbers, strings, booleans, None, lists, tuples, dicts of those).
    """

    init_args: dict

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return
        signature = inspect.signature(init)

        @functools.wraps(init)
        def recorded_init(self, *args, **kw):
            if "init_args" not in self.__dict__:  # the outermost (most derived) call records
                bound = signature.bind(self, *args, **kw)
                bound.apply_defaults()
                arguments = dict(bound.arguments)
                arguments.pop(next(iter(signature.parameters)))  # self
                object.__setattr__(self, "init_args", arguments)
            init(self, *args, **kw)

        cls.__init__ = recorded_init


def _plain(value, where: str):
    """``value`` if it is plain data (checkpoint-safe), else a :class:`CheckpointError`."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise CheckpointError(f"{where}: {value!r} is not finite")
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v, where) for v in value]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: _plain(v, f"{where}.{k}") for k, v in value.items()}
    raise CheckpointError(f"{where}: {type(value).__name__} is not plain data (numbers, strings, lists, dicts)")


def _project_recipes() -> Path:
    return Path(__file__).resolve().parents[1] / "recipes"


def trusted_code_dirs() -> list[Path]:
    """Folders whose Python files may define a checkpoint's network: the project's ``recipes/``
    and those in ``$OMNIDRL_TRUSTED_CODE``."""
    extra = [Path(p).expanduser().resolve() for p in os.environ.get("OMNIDRL_TRUSTED_CODE", "").split(os.pathsep) if p]
    return [_project_recipes(), *extra]


def network_spec(net: torch.nn.Module) -> dict[str, Any]:
    """What :func:`build_network` needs to rebuild ``net``: its class, where it is defined, its
    recorded constructor arguments (see :class:`RecordsArgs`)."""
    cls = type(net)
    args = getattr(net, "init_args", None)
    if not isinstance(args, dict):
        raise CheckpointError(f"{cls.__name__} does not record its constructor's arguments: subclass "
                              "omnidrl.modules.QNetwork (or omnidrl.checkpoint.RecordsArgs)")
    module = sys.modules.get(cls.__module__)
    file = None
    if cls.__module__ == "__main__" or not cls.__module__.startswith("omnidrl"):
        path = getattr(module, "__file__", None)
        if path is None:
            raise CheckpointError(f"{cls.__name__} is defined where no file holds it ({cls.__module__}); define it in a file")
        file = str(Path(path).resolve())
    return {"class": f"{cls.__module__}:{cls.__qualname__}", "file": file, "kwargs": _plain(args, cls.__name__)}


def _module_from_file(path: Path, source: str):
    resolved = path.resolve()
    if not any(resolved.is_relative_to(d) for d in trusted_code_dirs()):
        raise CheckpointError(f"{source}: its network is defined in {path}, outside the folders trusted to define networks "
                              f"({', '.join(map(str, trusted_code_dirs()))}); add its folder to OMNIDRL_TRUSTED_CODE to allow it")
    if not resolved.is_file():
        raise CheckpointError(f"{source}: its network is defined in {path}, which does not exist here")
    name = "omnidrl_network_" + hashlib.sha1(str(resolved).encode()).hexdigest()[:12]
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, resolved)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look classes up here
    try:
        spec.loader.exec_module(module)  # its `if __name__ == "__main__":` block does not run
    except Exception as exc:  # noqa: BLE001 - any failure of that file is the checkpoint's problem to report
        del sys.modules[name]
        raise CheckpointError(f"{source}: importing {path} failed ({type(exc).__name__}: {exc})") from None
    return module


def build_network(spec: dict[str, Any], source: str = "checkpoint") -> torch.nn.Module:
    """The network a :func:`network_spec` describes, freshly initialised (see the module docstring)."""
    try:
        module_name, _, qualname = spec["class"].partition(":")
        kwargs, file = spec["kwargs"], spec.get("file")
    except (KeyError, TypeError, AttributeError):
        raise CheckpointError(f"{source}: its network entry has no class and kwargs") from None
    if not qualname or not isinstance(kwargs, dict):
        raise CheckpointError(f"{source}: its network entry has no class and kwargs")
    if file:
        module = _module_from_file(Path(file), source)
    elif module_name == "omnidrl" or module_name.startswith("omnidrl."):
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise CheckpointError(f"{source}: its network class {spec['class']} cannot be imported ({exc})") from None
    else:
        raise CheckpointError(f"{source}: its network class {spec['class']} is neither in omnidrl nor in a file")
    obj = module
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
    if not (inspect.isclass(obj) and issubclass(obj, torch.nn.Module)):
        raise CheckpointError(f"{source}: {spec['class']} is not a torch.nn.Module class")
    try:
        return obj(**_plain(kwargs, "kwargs"))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{source}: {spec['class']}(**kwargs) failed ({exc})") from None


# ---------------------------------------------------------------------- RNG states as plain data
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Python's, NumPy's and torch's global RNG states as tensors and plain data."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"python": random.getstate(), "torch": torch.get_rng_state(),
            "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}


def set_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    if isinstance(n, dict):
        n = (n["kind"], np.asarray(n["keys"], dtype=np.int64).astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    np.random.set_state(n)
    torch.set_rng_state(state["torch"])


# ---------------------------------------------------------------------- files
def save_checkpoint(path: str | os.PathLike, *, network: torch.nn.Module, config: dict, run: dict,
                    training: dict | None = None) -> None:
    """Write a checkpoint (see the module docstring) atomically: a crash never leaves half of one."""
    state = {"format": FORMAT, "version": VERSION,
             "network": {**network_spec(network), "state_dict": network.state_dict()},
             "config": _plain(config, "config"), "run": _plain(run, "run"), "training": training}
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def _numpy_globals() -> list:
    core = getattr(np, "_core", None) or np.core
    return [core.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def _torch_load(path: Path, legacy: bool):
    if not legacy:
        return torch.load(path, map_location="cpu", weights_only=True)
    with torch.serialization.safe_globals(_numpy_globals()):
        return torch.load(path, map_location="cpu", weights_only=True)


def state_tensors(tree: Any, prefix: str = "") -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint's state (nested dicts and lists) by their path, e.g.
    ``"/network/state_dict/trunk.0.weight"``: two runs' states compare key by key."""
    if isinstance(tree, torch.Tensor):
        return {prefix: tree}
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, (list, tuple)) else ()
    return {k: v for key, value in items for k, v in state_tensors(value, f"{prefix}/{key}").items()}


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint's dict in the current layout (version 2), read weights-only.

    Raises :class:`FileNotFoundError` for a missing file and :class:`CheckpointError`
    naming ``path`` for a file that is not a weights-only OmniDRL checkpoint (a pickle
    needing code to load is refused unread).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a readable checkpoint (not a torch.save file)")
    state = None
    for legacy in (False, True):
        try:
            state = _torch_load(path, legacy)
            break
        except pickle.UnpicklingError as exc:
            reason = str(exc).split("Unsupported global:")[-1].split(" was not")[0].strip() if "Unsupported global" in str(exc) else ""
            if legacy or "numpy" not in reason:
                what = f" (it needs {reason})" if reason else ""
                raise CheckpointError(f"{path}: refused: not a weights-only checkpoint{what}; it was not unpickled, "
                                      "and nothing in it ran") from None
        except Exception as exc:  # noqa: BLE001 - a damaged archive is a bad file, whatever torch raises
            raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not an OmniDRL checkpoint (no dict inside)")
    if state.get("format") == FORMAT:
        if state.get("version") != VERSION:
            raise CheckpointError(f"{path}: checkpoint version {state.get('version')!r} is not one this version reads ({VERSION})")
        return state
    if "network" in state and "config" in state:  # version 1
        return _upgrade_v1(state, path)
    raise CheckpointError(f"{path}: not an OmniDRL checkpoint (no 'format' entry)")


_V1_CLASSES = {"multitask": "omnidrl.modules.networks:MultiTaskNet", "dqn": "omnidrl.modules.networks:DQNNet"}


def _upgrade_v1(state: dict, path: Path) -> dict[str, Any]:
    """A version-1 checkpoint (a recipe's flat dict) in the version-2 layout."""
    try:
        config = dict(state["config"])
        preset = config.pop("preset")
        network = config.pop("network")
        observation = state["observation"]
        kwargs = {"crop_size": int(observation["crop_size"]), "extra_dim": int(observation["extra_dim"])}
    except (KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: a version-1 checkpoint without its configuration ({type(exc).__name__}: {exc})") from None
    if network not in _V1_CLASSES:
        raise CheckpointError(f"{path}: unknown network {network!r} in a version-1 checkpoint")
    training = {k: state[k] for k in ("frames", "updates", "elapsed", "curve", "rng", "env_rng") if k in state}
    training["state"] = {k: state[k] for k in ("dqn_loss", "optimizer", "exploration", "guided") if k in state}
    return {"format": FORMAT, "version": VERSION, "upgraded_from": 1,
            "network": {"class": _V1_CLASSES[network], "file": None, "kwargs": kwargs, "state_dict": state["network"]},
            "config": preset, "run": {**config, "network": network}, "training": training}
