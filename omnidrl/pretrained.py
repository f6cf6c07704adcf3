"""Agents shipped with the package, and the export that makes one from a training run.

A shipped agent is a checkpoint (see :mod:`omnidrl.checkpoint`) stripped of its training state
(optimizer, replay position, random generators): the network's weights, what rebuilds it, the
configuration it was trained with and the run's record. It loads weights-only like any other
checkpoint, so ``recipes/detect.py --checkpoint`` takes a shipped agent's name or a file alike.

    from omnidrl.detect import Detector
    from omnidrl.pretrained import pretrained_path
    detector = Detector.for_agent(camera, "catadioptric")   # recipes/detect.py's detector, its settings included
    search = Detector.from_checkpoint(pretrained_path("catadioptric"), camera)  # the agent's search alone

Every entry of :data:`PRETRAINED` names the command that trained it; ``omnidrl export
CHECKPOINT OUT.pt`` writes the shipped file from that run's checkpoint. An agent's entry may
name the refiner and the box verifier that go with it (``--refiner auto``, ``--verifier auto``)
and, under ``"detect"``, the settings ``recipes/detect.py`` uses with it unless told otherwise
(:func:`detect_settings`): the ceiling agent's detector was chosen on renders, and a user
should not have to copy its options from the README.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .checkpoint import CheckpointError, load_checkpoint
from .io import atomic_write

__all__ = ["PRETRAINED", "DEFAULT_AGENT", "AGENTS_DIR", "pretrained_path", "resolve_checkpoint", "shipped_name", "companion",
           "companion_refiner", "detect_settings", "load_refiner", "load_verifier", "export_agent"]

AGENTS_DIR = Path(__file__).resolve().parent / "agents"

# name -> the file under omnidrl/agents/ and how it was made (README, "Shipped agents")
PRETRAINED: dict[str, dict[str, Any]] = {
    "catadioptric": {
        "file": "catadioptric.pt",
        "camera": "catadioptric (unified model) at robot height, looking up at its mirror",
        "command": "python recipes/multitask_ddqn.py --preset quick --set augment=photometric --seed 0",
        "refiner": "catadioptric-refiner",  # what --refiner auto adds to this agent (evaluate.py; detect.py's below)
        # recipes/detect.py's settings with this agent unless given (docs/results.md, "One detector for both cameras"):
        # its classifier scores grid boxes refined by the ceiling refiner, with the ceiling verifier, both trained on
        # randomised scenes: the same AP50 on synth-multi as its search, more on scenes it never saw, 8x slower
        "detect": {"proposals": "grid", "refiner": "ceiling-refiner", "verifier": "ceiling-verifier",
                   "verifier_weight": 0.3, "show_score": 0.7},
    },
    # a box refiner (omnidrl.refine), not an agent: evaluate.py / detect.py --refiner catadioptric-refiner
    "catadioptric-refiner": {
        "file": "catadioptric-refiner.pt",
        "camera": "the catadioptric camera's scenes (synth-921's train split); corrects any agent's world boxes",
        "command": "python recipes/refine_boxes.py --samples 80000 --updates 12000 --seed 0",
        "kind": "refiner",
    },
    "ceiling": {
        "file": "ceiling.pt",
        "camera": "fisheye on the ceiling (2.2-3.5 m) looking straight down, people standing and seated",
        "command": "python recipes/multitask_ddqn.py --preset ceiling --seed 0",
        "refiner": "ceiling-refiner",
        "verifier": "ceiling-verifier",  # what recipes/detect.py --verifier auto adds to this agent
        # recipes/detect.py's settings with this agent unless given (chosen on the ceiling renders, docs/results.md:
        # "Proposals without a search: refined grid boxes"): its classifier and the verifier score refined grid boxes
        "detect": {"proposals": "grid", "verifier_weight": 0.3, "show_score": 0.5},
    },
    "ceiling-refiner": {
        "file": "ceiling-refiner.pt",
        "camera": "the ceiling fisheyes' scenes, both looks (synth-ceiling, synth-ceiling-everyday)",
        "command": "python recipes/refine_boxes.py --data synth-ceiling+synth-ceiling-everyday --samples 160000 "
                   "--updates 24000 --seed 0",
        "kind": "refiner",
    },
    # a box verifier (omnidrl.verify): detect.py --verifier ceiling-verifier
    "ceiling-verifier": {
        "file": "ceiling-verifier.pt",
        "camera": "the ceiling fisheyes' scenes, both looks (synth-ceiling, synth-ceiling-everyday)",
        "command": "python recipes/verify_boxes.py --data synth-ceiling+synth-ceiling-everyday --seed 0",
        "kind": "verifier",
    },
}
DEFAULT_AGENT = "catadioptric"


def pretrained_path(name: str = DEFAULT_AGENT) -> Path:
    """The file of the shipped agent ``name`` (a ``ValueError`` naming the known ones otherwise)."""
    if name not in PRETRAINED:
        raise ValueError(f"no shipped agent named {name!r}; shipped: {', '.join(sorted(PRETRAINED))}")
    path = AGENTS_DIR / PRETRAINED[name]["file"]
    if not path.is_file():
        raise FileNotFoundError(f"the shipped agent {name!r} is missing from this installation ({path})")
    return path


def resolve_checkpoint(value: str | os.PathLike | None) -> Path:
    """A ``--checkpoint`` value as a file: an existing path, else a shipped agent's name; ``None``: the default agent."""
    if value is None:
        return pretrained_path(DEFAULT_AGENT)
    path = Path(value)
    if path.exists():
        return path
    if str(value) in PRETRAINED:
        return pretrained_path(str(value))
    raise FileNotFoundError(f"checkpoint not found: {path} (nor is it a shipped agent: {', '.join(sorted(PRETRAINED))})")


def shipped_name(checkpoint: str | os.PathLike | None) -> str | None:
    """The :data:`PRETRAINED` name of ``checkpoint`` (a shipped agent's name or its file; None: the default
    agent), or None when it is a user's own file."""
    if checkpoint is None:
        return DEFAULT_AGENT
    if str(checkpoint) in PRETRAINED and not Path(checkpoint).exists():
        return str(checkpoint)
    path = Path(checkpoint).resolve()
    return next((name for name, entry in PRETRAINED.items() if path == (AGENTS_DIR / entry["file"]).resolve()), None)


def companion(checkpoint: str | os.PathLike | None, kind: str) -> Path | None:
    """The shipped ``kind`` (``"refiner"`` or ``"verifier"``) that goes with ``checkpoint`` when it is a shipped
    agent whose :data:`PRETRAINED` entry names one, else None (a user's own agent: no guess)."""
    if kind not in ("refiner", "verifier"):
        raise ValueError(f"kind must be 'refiner' or 'verifier', got {kind!r}")
    name = shipped_name(checkpoint)
    entry = PRETRAINED.get(name, {}) if name else {}
    return pretrained_path(entry[kind]) if kind in entry else None


def companion_refiner(checkpoint: str | os.PathLike) -> Path | None:
    """:func:`companion` ``(checkpoint, "refiner")``."""
    return companion(checkpoint, "refiner")


def detect_settings(checkpoint: str | os.PathLike | None) -> dict[str, Any]:
    """``recipes/detect.py``'s settings for a shipped agent (its entry's ``"detect"``: option names with ``_``
    for ``-``), ``{}`` for the others and a user's own file."""
    name = shipped_name(checkpoint)
    return dict(PRETRAINED[name].get("detect", {})) if name else {}


def _companion_file(choice: str | os.PathLike | None, checkpoint, kind: str) -> Path | None:
    """The file a ``--refiner`` / ``--verifier`` value names (see :func:`load_refiner`), or None for none."""
    if choice is None or str(choice) == "none":
        return None
    if str(choice) == "auto":
        if checkpoint is None:
            raise ValueError(f"'auto' is the {kind} shipped with a shipped agent: it needs the agent's checkpoint")
        return companion(resolve_checkpoint(checkpoint), kind)
    return resolve_checkpoint(choice)


def load_refiner(choice: str | os.PathLike | None, checkpoint: str | os.PathLike | None = None, *, device="cpu",
                 iterations: int | None = None, mirror: bool = False):
    """The :class:`~omnidrl.refine.Refiner` a ``--refiner`` value names: ``"auto"`` the shipped refiner going with
    the agent ``checkpoint`` (a file or a shipped agent's name; :func:`companion`: None for a user's own
    agent), ``"none"`` or None no refiner, else a refiner file or a shipped refiner's name
    (:func:`resolve_checkpoint`). ``iterations``: the refiner's own setting unless given; ``mirror``: see
    :class:`~omnidrl.refine.Refiner`. A missing file is a
    :class:`FileNotFoundError`, a bad one a ``ValueError`` naming it; so is ``"auto"`` without a checkpoint."""
    from .refine import Refiner

    path = _companion_file(choice, checkpoint, "refiner")
    return None if path is None else Refiner.load(path, iterations=iterations, mirror=mirror, device=device)


def load_verifier(choice: str | os.PathLike | None, checkpoint: str | os.PathLike | None = None, *, device="cpu",
                  mirror: bool = False):
    """The :class:`~omnidrl.verify.Verifier` a ``--verifier`` value names, read as :func:`load_refiner` reads
    ``--refiner``: ``"auto"`` the verifier shipped with the agent ``checkpoint`` (None for the others),
    ``"none"`` or None none, else a verifier file or a shipped verifier's name."""
    from .verify import Verifier

    path = _companion_file(choice, checkpoint, "verifier")
    return None if path is None else Verifier.load(path, mirror=mirror, device=device)


def export_agent(checkpoint: str | os.PathLike, out: str | os.PathLike, *, overwrite: bool = False,
                 note: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``checkpoint``'s agent without its training state to ``out`` (atomically); its dict.

    ``note`` (plain data) is kept under ``run["export"]``, e.g. where the agent came from.
    Refuses to replace an existing ``out`` unless ``overwrite``.
    """
    import torch

    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists: choose another file or pass overwrite")
    state = load_checkpoint(checkpoint)
    training = state.get("training") or {}
    if not isinstance(training, dict):
        raise CheckpointError(f"{checkpoint}: its training record is not a dict")
    run = dict(state["run"])
    run["export"] = {"frames": training.get("frames"), "updates": training.get("updates"),
                     "curve": training.get("curve"), **(note or {})}
    shipped = {**state, "run": run, "training": None}
    atomic_write(out, lambda tmp: torch.save(shipped, tmp))
    load_checkpoint(out)  # what was written reads back weights-only
    return shipped
