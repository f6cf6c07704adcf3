"""Atomic file writes: the one mechanism behind calibrations, datasets, checkpoints and metrics."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

__all__ = ["atomic_write", "write_json", "decode_image", "current_umask"]


def current_umask() -> int:
    """The process's umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[str], None], suffix: str = ".tmp") -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it onto ``path``.

    A crash or an exception in ``write`` never leaves a half-written ``path`` (the old file,
    if any, stays) nor a temporary file. ``suffix`` ends the temporary name, for writers
    that pick the format from the extension (OpenCV's FileStorage). The file gets the
    permissions a plain ``open`` would give it (0666 less the umask), not the temporary
    file's private 0600, so shared caches and results folders stay readable.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".tmp-{path.name}-", suffix=suffix)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~current_umask())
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


def decode_image(data: bytes | "np.ndarray", where: str):
    """The image file contents ``data`` as an ``(3, H, W)`` uint8 RGB tensor: the one way every
    image is read (datasets, detection), so a frame gives the same input wherever it is read.

    OpenCV decodes it to 3 channels and 8 bits, ignoring EXIF orientation (the calibration
    refers to the sensor's pixels); a 16-bit file loses its low byte (value // 256), a grey
    one is repeated in the three channels, an alpha channel is dropped.

    Raises :class:`ValueError` naming ``where`` when the data is not a complete, decodable image
    (OpenCV decodes some truncated files with a warning; those are refused too).
    """
    import cv2
    import numpy as np
    import torch

    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray)) else data
    if buf.size == 0:
        raise ValueError(f"{where}: empty file")
    if not _complete(buf):
        raise ValueError(f"{where}: the file is truncated (its end marker is missing)")
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise ValueError(f"{where}: not a readable image")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).contiguous()


def _complete(buf) -> bool:
    """Whether a PNG ends with its IEND chunk and a JPEG with its EOI marker (other formats: assumed complete)."""
    head = bytes(buf[:8])
    if head.startswith(b"\x89PNG"):
        return bytes(buf[-12:]).find(b"IEND") >= 0
    if head.startswith(b"\xff\xd8"):
        return bytes(buf[-64:]).rstrip(b"\x00").endswith(b"\xff\xd9")
    return True
