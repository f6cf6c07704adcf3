"""Atomic file writes: the one mechanism behind calibrations, datasets, checkpoints and metrics."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

__all__ = ["atomic_write", "write_json"]


def atomic_write(path: str | os.PathLike, write: Callable[[str], None], suffix: str = ".tmp") -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it onto ``path``.

    A crash or an exception in ``write`` never leaves a half-written ``path`` (the old file,
    if any, stays) nor a temporary file. ``suffix`` ends the temporary name, for writers
    that pick the format from the extension (OpenCV's FileStorage).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".tmp-{path.name}-", suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write JSON atomically (NaN and infinities written as null)."""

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
