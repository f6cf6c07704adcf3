"""Logging of training runs: a TorchRL logger writing Rerun recordings (see :mod:`.rerun_logger`)."""

from .rerun_logger import (
    DEFAULT_ACTION_NAMES,
    PIXEL_OFFSET,
    RerunLogger,
    boxes3d,
    boxes3d_arrays,
    default_blueprint,
    detection_blueprint,
    outline_strips,
)

from .rerun_logger import __all__  # noqa: E402,F401 - one list of public names

