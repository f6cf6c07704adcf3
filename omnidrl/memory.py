"""Keep freed memory for reuse: glibc's allocator tuned for the training loop's tensors.

Every update allocates and frees the same few-megabyte tensors (a batch of crops as
floats, the convolutions' activations and gradients). glibc's ``malloc`` hands blocks of
that size to the kernel and back (``mmap``, or trimming the heap's top), so each new
tensor is fresh pages whose first touch is a page fault. With a higher ``mmap`` threshold
and a higher trim threshold, freed blocks stay in the heap and the next tensor reuses them:
on the 2-core CPU the main job was timed on, two thirds fewer minor faults and about 5 %
more updates a second (``bench/allocator.py``). The arithmetic is the same (torch aligns every block the
same way), so a run's numbers do not change; only its time does.

:func:`reuse_freed_memory` is called by the recipes once their arguments are parsed
(:func:`omnidrl.cli.parse_training_args` for the training recipes, and ``evaluate.py``,
``detect.py``, ``refine_boxes.py``, ``verify_boxes.py``).
It leaves the allocator alone where glibc is not the C library, and where the user set
glibc's own ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` or ``MALLOC_TOP_PAD_``,
or ``OMNIDRL_MALLOC=default`` (the allocator as it comes).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

__all__ = ["reuse_freed_memory", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]

MMAP_THRESHOLD = 64 << 20  # blocks below 64 MiB come from the heap (glibc's own ceiling for its adaptive one: 32 MiB)
TRIM_THRESHOLD = 256 << 20  # the heap keeps up to 256 MiB of freed memory at its top
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")
_applied: bool | None = None


def reuse_freed_memory() -> bool:
    """Raise glibc's ``mmap`` and trim thresholds for this process (once); True if they are set.

    False, and nothing changed, on a C library other than glibc, when ``OMNIDRL_MALLOC`` is
    ``default``, or when one of glibc's ``MALLOC_*`` tunables is set in the environment (the
    user's choice stands).
    """
    global _applied
    if _applied is not None:
        return _applied
    choice = os.environ.get("OMNIDRL_MALLOC", "").strip().lower()
    if choice not in ("", "reuse", "default"):
        raise ValueError(f"OMNIDRL_MALLOC must be 'reuse' or 'default', got {os.environ['OMNIDRL_MALLOC']!r}")
    _applied = False
    if choice == "default" or any(name in os.environ for name in _USER_SETTINGS):
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied
