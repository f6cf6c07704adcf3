"""Logging of training runs: a TorchRL logger writing Rerun recordings (see :mod:`.rerun_logger`)."""

from .rerun_logger import (
    BOX_LOOKS,
    DEFAULT_ACTION_NAMES,
    EVAL_PLOTS,
    EVAL_SERIES,
    PIXEL_OFFSET,
    PLOT_LIMIT,
    ROOM_RADIUS,
    TRAIN_PLOTS,
    TRAIN_SERIES,
    BoxLook,
    PlotGroup,
    RerunLogger,
    boxes3d,
    boxes3d_arrays,
    default_blueprint,
    detection_blueprint,
    inflate_boxes,
    label_anchors,
    outline_strips,
)

from .rerun_logger import __all__  # noqa: E402,F401 - one list of public names
