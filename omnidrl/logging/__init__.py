"""Logging of training runs: a TorchRL logger writing Rerun recordings (see :mod:`.rerun_logger`)."""

from .rerun_logger import (
    DEFAULT_ACTION_NAMES,
    PIXEL_OFFSET,
    RerunLogger,
    boxes3d,
    boxes3d_arrays,
    default_blueprint,
    outline_strips,
)

__all__ = [
    "DEFAULT_ACTION_NAMES",
    "PIXEL_OFFSET",
    "RerunLogger",
    "boxes3d",
    "boxes3d_arrays",
    "default_blueprint",
    "outline_strips",
]
