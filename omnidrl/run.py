"""A training run's folder: never overwritten by accident, resumed only as the same run.

``RunFolder.prepare`` checks, before anything is loaded or written:

- a folder holding a started or finished run (``checkpoint.pt``, ``metrics.json`` or a
  ``recording*.rrd``) is refused unless ``--resume`` continues it or ``--overwrite``
  replaces it (its run files are then deleted when the run starts);
- ``--resume`` needs that folder's checkpoint, and the same run: the same recipe,
  environment, data and seed and the same configuration, except the fields a continued run
  may change (:data:`RESUMABLE_FIELDS`: how many frames in all, how often to checkpoint);
- the folder can be created and written (not a file, not under a file, writable).

A resumed run records into a new numbered segment (``recording-2.rrd``, ``recording-3.rrd``,
...), so everything recorded before an interruption stays. Temporary files of writes that
a hard kill interrupted (``.tmp-*``) are removed when a run starts.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .checkpoint import load_checkpoint
from .config import Config

__all__ = ["RunError", "RunFolder", "RESUMABLE_FIELDS", "check_writable_folder"]

RESUMABLE_FIELDS = ("train.total_frames", "train.checkpoint_every")
RUN_FILES = ("checkpoint.pt", "metrics.json")
_SEGMENT = re.compile(r"^recording(?:-(\d+))?\.rrd$")


class RunError(ValueError):
    """A run folder that must not be used as asked (one line, naming the way out)."""


def check_writable_folder(path: Path, flag: str = "--out") -> None:
    """Raise :class:`RunError` unless ``path`` is (or can be created as) a writable folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunError(f"{flag} {path}: exists and is not a folder")
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise RunError(f"{flag} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunError(f"{flag} {path}: {parent} is not writable")
    try:  # what permissions do not tell (read-only or pseudo file systems): a probe, removed at once
        os.rmdir(tempfile.mkdtemp(prefix=".probe-", dir=parent))
    except OSError as exc:
        raise RunError(f"{flag} {path}: cannot create anything in {parent} ({exc.strerror})") from None


def _flat(config: dict) -> dict:
    return {f"{s}.{k}": v for s, fields in config.items() if isinstance(fields, dict) for k, v in fields.items()}


@dataclass
class RunFolder:
    """The checked folder of a run (see the module docstring); build it with :meth:`prepare`."""

    path: Path
    resume: bool
    overwrite: bool
    checkpoint: dict | None = None  # the checkpoint to resume from
    recording_name: str = "recording.rrd"  # the file this run records into (fixed by prepare)

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint.pt"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.json"

    def segments(self) -> list[Path]:
        """The folder's recordings, in order."""
        if not self.path.is_dir():
            return []
        found = [(int(m.group(1) or 1), p) for p in self.path.iterdir() if (m := _SEGMENT.match(p.name))]
        return [p for _, p in sorted(found)]

    def _next_segment(self) -> str:
        """``recording.rrd``, or the next numbered segment when resuming."""
        segments = self.segments()
        if not self.resume or not segments:
            return "recording.rrd"
        last = _SEGMENT.match(segments[-1].name).group(1)
        return f"recording-{int(last or 1) + 1}.rrd"

    def holds_run(self) -> list[str]:
        """The run files in the folder (empty: a fresh folder)."""
        if not self.path.is_dir():
            return []
        return [n for n in RUN_FILES if (self.path / n).exists()] + [p.name for p in self.segments()]

    @classmethod
    def prepare(cls, path, *, resume: bool, overwrite: bool, config: Config, run: dict) -> "RunFolder":
        """Check the folder for a run of ``config`` described by ``run`` (recipe, env, data, seed).

        Raises :class:`RunError` (one line) for any case the module docstring refuses.
        """
        folder = cls(Path(path), resume, overwrite)
        if resume and overwrite:
            raise RunError("--resume and --overwrite contradict each other: choose one")
        check_writable_folder(folder.path)
        held = folder.holds_run()
        if resume:
            if not folder.checkpoint_path.is_file():
                raise RunError(f"--resume: no checkpoint at {folder.checkpoint_path}")
            folder.checkpoint = load_checkpoint(folder.checkpoint_path)
            if folder.checkpoint.get("training") is None:
                raise RunError(f"--resume: {folder.checkpoint_path} holds an agent only, no training state to continue")
            differences = folder._differences(config, run)
            if differences:
                raise RunError(f"--resume: {folder.path} is another run ({'; '.join(differences)}); continue it with its "
                               "own settings, or start this one in a fresh --out")
        elif held and not overwrite:
            raise RunError(f"{folder.path} already holds a run ({', '.join(held)}): continue it with --resume, choose a "
                           "fresh --out, or replace it with --overwrite")
        folder.recording_name = folder._next_segment()
        return folder

    def _differences(self, config: Config, run: dict) -> list[str]:
        old_run, out = self.checkpoint.get("run", {}), []
        for key in ("recipe", "env", "data", "seed"):
            if key in run and key in old_run and old_run[key] != run[key]:
                out.append(f"{key} {old_run[key]!r} there, {run[key]!r} asked")
        old = _flat(Config.from_dict(self.checkpoint["config"]).to_dict())
        new = _flat(config.to_dict())
        for key in sorted(set(old) | set(new)):
            if key not in RESUMABLE_FIELDS and old.get(key) != new.get(key):
                out.append(f"{key} {old.get(key)!r} there, {new.get(key)!r} asked")
        return out

    def start(self) -> None:
        """Create the folder; with ``--overwrite`` delete the old run's files; remove stale temporary files."""
        self.path.mkdir(parents=True, exist_ok=True)
        if self.overwrite:
            for name in self.holds_run():
                (self.path / name).unlink()
            shutil.rmtree(self.path / "replay", ignore_errors=True)
        for stale in self.path.glob(".tmp-*"):
            if stale.is_file():
                stale.unlink()
