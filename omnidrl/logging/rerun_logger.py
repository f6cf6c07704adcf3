"""Rerun recordings of the agent's search: the distorted image, its crop, the 3D room, the curves.

Frames and pixels are those of :mod:`omnidrl.camera`. Two conversions happen here, at the
border with Rerun, and nowhere else:

* Pixels. Rerun's image space puts the top-left *corner* of the image at ``(0, 0)`` and the
  centre of pixel (row 0, column 0) at ``(0.5, 0.5)``; the project puts that centre at
  ``(0, 0)``. Every 2D coordinate logged is therefore shifted by :data:`PIXEL_OFFSET`.
* Boxes. A box ``(ρ, β, z, w, h)`` (see :mod:`omnidrl.geometry`, ``z`` is its bottom edge)
  becomes a Rerun ``Boxes3D`` in metres: centre at its middle
  ``(ρ cos β, ρ sin β, z + h/2)``, half sizes ``(thickness/2, w/2, h/2)`` along its local axes
  (normal, tangent, world Z), rotated by β about world Z (:func:`boxes3d_arrays`).

Entity layout (``env_i`` is the environment slot ``i`` of the batch; colours in :data:`BOX_LOOKS`)::

    world                         view coordinates (right handed, Z up), static
    world/floor                   floor grid, 1 m grey cells, static; grows to a metre beyond the scene
    world/camera/viewpoint        the single effective viewpoint (camera.center), slate-blue point
    world/camera/mirror_axis      the mirror axis, an arrow from the viewpoint to the floor
    world/env_i/ground_truth      all people of the image (Boxes3D, green, thin), once per episode
    world/env_i/target            the person the agent is matched to (Boxes3D, yellow, thick, 5 cm
                                  outside the person so both show), per step
    world/env_i/agent             the agent's box (Boxes3D, red), per step
    world/env_i/path              the agent's box centres over the episode (LineStrips3D, orange)
    image/env_i/image             the omnidirectional image (JPEG), once per episode
    image/env_i/ground_truth      outlines of all people (LineStrips2D, thin green), once per episode
    image/env_i/target            outline of the target (LineStrips2D, a wide yellow band drawn under
                                  the ground truth), per step
    image/env_i/agent             outline of the agent's box (LineStrips2D, red, on top), per step
    image/env_i/crop_bounds       the crop rectangle (Boxes2D, blue), per step
    crop/env_i                    the crop the network sees (JPEG), per step
    agent/env_i/action            the action taken (TextLog), per step
    agent/env_i/episode           which image each episode searches (TextLog)
    agent/env_i/q_values          the Q-values, one series per action (Scalars; a forbidden action's
                                  value is NaN, a gap), per step
    agent/env_i/reward, /iou      reward and IoU (Scalars), per step
    train/<group>/<name>          per update, one plot per group (TRAIN_SERIES, TRAIN_PLOTS):
                                  loss, accuracy, schedule, optim (learning rate), count, q, other
    eval/<group>/<name>           per evaluation (EVAL_SERIES, EVAL_PLOTS): correct, iou, steps,
                                  error, count, speed, time, progress, precision, other
    image/detect/..., world/detect/..., agent/detect/frame, detect/detections   log_detections
    video/<name>, hparams, histograms/<name>   TorchRL's logger interface

Each box entity also holds its labels, on points at an anchor of each box (a ``Points2D`` or
``Points3D`` in the same entity): a person's at its feet, the target's at its head, the agent's
at the middle of its β⁺ side, so that the labels of coinciding boxes do not pile up. The path
is labelled at its start and the mirror axis at its foot.

Timelines: ``step`` (the global step given by the caller), ``episode`` (per environment slot)
and ``wall_time`` (seconds since the logger was created), besides Rerun's own ``log_time``.
"""

from __future__ import annotations

import atexit
import functools
import math
import os
import time
import uuid
import warnings
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.record.loggers import Logger

from ..camera import CameraModel, UnifiedCamera
from ..geometry import box_corners, box_outline, check_boxes

__all__ = [
    "BOX_LOOKS",
    "DEFAULT_ACTION_NAMES",
    "EVAL_PLOTS",
    "EVAL_SERIES",
    "PIXEL_OFFSET",
    "PLOT_LIMIT",
    "ROOM_RADIUS",
    "TRAIN_PLOTS",
    "TRAIN_SERIES",
    "BoxLook",
    "PlotGroup",
    "RerunLogger",
    "boxes3d",
    "boxes3d_arrays",
    "default_blueprint",
    "detection_blueprint",
    "inflate_boxes",
    "label_anchors",
    "outline_strips",
]

#: The environment's action order (a local copy of ``omnidrl.envs.ACTION_NAMES``).
DEFAULT_ACTION_NAMES = ("rho+", "rho-", "beta+", "beta-", "w+", "w-", "h+", "h-", "trigger")

#: Added to project pixels to get Rerun image coordinates (pixel centres at half integers there).
PIXEL_OFFSET = 0.5

#: A plotted value that is not finite or whose magnitude exceeds this is logged as NaN, which
#: Rerun's plots draw as a gap: TorchRL's ``QValueActor`` gives an action forbidden by the
#: environment's mask the lowest float (about -3.4e38), which would stretch the axis so far
#: that every real value lies flat on it.
PLOT_LIMIT = 1e30

#: Half side in metres of the room the 3D view's default eye frames (see :func:`default_blueprint`).
ROOM_RADIUS = 5.0

GROUND_TRUTH_COLOR = (40, 200, 80)
TARGET_COLOR = (255, 200, 0)
AGENT_COLOR = (235, 50, 50)
CROP_COLOR = (40, 170, 255)
PATH_COLOR = (255, 120, 60)
CAMERA_COLOR = (100, 100, 220)
FLOOR_COLOR = (120, 120, 120)


@dataclass(frozen=True)
class BoxLook:
    """How one kind of box is drawn, in the image and in the 3D room.

    ``line_2d`` and ``line_3d`` are line radii in UI points (the same on screen at any zoom);
    a higher ``draw_order`` is drawn over a lower one in the image. ``inflate`` (metres) grows
    the 3D box on every side, so that it encloses a box it coincides with instead of hiding
    behind it. ``label_at`` is where the label goes: ``"bottom"``, ``"top"`` or ``"side"``
    (the middle of the bottom edge, of the top edge, of the β⁺ edge), so that the labels of
    coinciding boxes do not pile on each other.
    """

    color: tuple[int, int, int]
    line_2d: float
    line_3d: float
    draw_order: float
    label_at: str
    inflate: float = 0.0


#: The looks of the logged boxes. The target is a wide yellow band under the thin green ground
#: truth in the image, and a thicker yellow box 5 cm outside it in 3D, so that both show when
#: the target is (as it usually is) one of the people.
BOX_LOOKS = {
    "ground_truth": BoxLook(GROUND_TRUTH_COLOR, 1.0, 1.0, 30.0, "bottom"),
    "target": BoxLook(TARGET_COLOR, 4.0, 2.5, 20.0, "top", inflate=0.05),
    "agent": BoxLook(AGENT_COLOR, 1.5, 1.5, 40.0, "side"),
    "detections": BoxLook(AGENT_COLOR, 1.5, 1.5, 40.0, "top"),
}

#: Scalars of :meth:`RerunLogger.log_update`: name → (plot group under ``train/``, legend name).
TRAIN_SERIES = {
    "dqn_loss": ("loss", "DQN loss"),
    "margin_loss": ("loss", "margin loss"),
    "classification_loss": ("loss", "classification loss"),
    "cls_accuracy": ("accuracy", "classifier accuracy"),
    "expert_agreement": ("accuracy", "expert agreement"),
    "temperature": ("schedule", "temperature"),
    "epsilon": ("schedule", "epsilon"),
    "guided_probability": ("schedule", "guided-exploration probability"),
    "lr": ("optim", "learning rate"),
    "replay_fill": ("count", "replay fill"),
    "updates": ("count", "updates"),
    "mean_q": ("q", "mean Q"),
}

#: Metrics of :meth:`RerunLogger.log_eval` (those of :mod:`omnidrl.evaluation`): name → (plot group
#: under ``eval/``, legend name).
EVAL_SERIES = {
    "correct_pct": ("correct", "correct %"),
    "avg_iou": ("iou", "mean IoU"),
    "precision": ("precision", "precision"),
    "recall": ("precision", "recall"),
    "ap50": ("precision", "AP50"),
    "avg_steps": ("steps", "steps per image"),
    "net_evals_per_image": ("steps", "network evaluations per image"),
    "rmse_rho": ("error", "RMSE ρ (m)"),
    "std_rho": ("error", "std ρ (m)"),
    "rmse_beta": ("error", "RMSE β (rad)"),
    "std_beta": ("error", "std β (rad)"),
    "images": ("count", "images"),
    "people": ("count", "people"),
    "detections": ("count", "detections"),
    "true_positives": ("count", "true positives"),
    "detections_per_s": ("speed", "images per second"),
    "eval_seconds": ("time", "evaluation (s)"),
    "train_seconds": ("time", "training (s)"),
    "wall_seconds": ("time", "wall clock (s)"),
    "train_steps": ("progress", "training steps"),
    "updates": ("progress", "updates"),
}


@dataclass(frozen=True)
class PlotGroup:
    """One plot of the default layout: the entity group it shows, its title and its y range."""

    path: str
    title: str
    y_range: tuple[float, float] | None = None


#: The plots of ``train/`` (one view each, in this order); names outside :data:`TRAIN_SERIES` go to ``train/other``.
TRAIN_PLOTS = (
    PlotGroup("train/loss", "losses"),
    PlotGroup("train/accuracy", "accuracy and agreement", (0.0, 1.0)),
    PlotGroup("train/schedule", "exploration schedules"),
    PlotGroup("train/optim", "learning rate"),
    PlotGroup("train/count", "replay fill and updates"),
    PlotGroup("train/q", "mean Q"),
    PlotGroup("train/other", "other training scalars"),
)

#: The plots of ``eval/``; names outside :data:`EVAL_SERIES` go to ``eval/other``.
EVAL_PLOTS = (
    PlotGroup("eval/correct", "correct %", (0.0, 100.0)),
    PlotGroup("eval/iou", "mean IoU", (0.0, 1.0)),
    PlotGroup("eval/steps", "steps per image"),
    PlotGroup("eval/error", "position error"),
    PlotGroup("eval/count", "images and detections"),
    PlotGroup("eval/speed", "speed"),
    PlotGroup("eval/time", "time"),
    PlotGroup("eval/progress", "training progress"),
    PlotGroup("eval/precision", "precision, recall, AP50", (0.0, 1.0)),
    PlotGroup("eval/other", "other metrics"),
)

_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


# ---------------------------------------------------------------------------- visual helpers
def boxes3d_arrays(box: Tensor, thickness: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rerun ``Boxes3D`` parameters of boxes ``(..., 5)`` (world frame, metres).

    Returns ``centres`` (..., 3) at the middle of each rectangle, ``half_sizes`` (..., 3)
    ``(thickness/2, w/2, h/2)`` along the box's (normal, tangent, Z) axes and ``angles`` (...),
    the rotation about world Z (β) that takes the box's local x axis to its normal. float64.

    >>> c, hs, a = boxes3d_arrays(torch.tensor([2.0, 0.0, 0.0, 0.5, 2.0]))
    >>> c.tolist(), hs.tolist(), float(a)
    ([2.0, 0.0, 1.0], [0.01, 0.25, 1.0], 0.0)
    """
    check_boxes(box)
    if not math.isfinite(thickness) or thickness <= 0:
        raise ValueError(f"thickness must be a positive number of metres, got {thickness}")
    rho, beta, z, w, h = np.moveaxis(box.detach().to("cpu", torch.float64).numpy(), -1, 0)
    centres = np.stack((rho * np.cos(beta), rho * np.sin(beta), z + h / 2), axis=-1)
    half_sizes = np.stack((np.full_like(rho, thickness / 2), w / 2, h / 2), axis=-1)
    return centres, half_sizes, beta


def boxes3d(
    box: Tensor,
    thickness: float = 0.02,
    *,
    color: Sequence[int] | None = None,
    labels: Sequence[str] | None = None,
    line_radius: float | None = None,
) -> rr.Boxes3D:
    """A Rerun ``Boxes3D`` of boxes ``(..., 5)``, flattened to one batch (see :func:`boxes3d_arrays`).

    ``line_radius``: the radius of the box's edges in metres, or in UI points when negative
    (``rr.components.Radius.ui_points``); ``None`` leaves Rerun's default.
    """
    centres, half_sizes, angles = boxes3d_arrays(box.reshape(-1, 5), thickness)
    return rr.Boxes3D(
        centers=centres,
        half_sizes=half_sizes,
        rotation_axis_angles=[rr.RotationAxisAngle(axis=(0.0, 0.0, 1.0), radians=float(a)) for a in angles],
        colors=color,
        labels=labels,
        radii=line_radius,
    )


def outline_strips(camera: UnifiedCamera, box: Tensor, samples_per_edge: int = 16) -> list[np.ndarray]:
    """Closed image outlines of boxes ``(B, 5)`` in Rerun image coordinates.

    Each is :func:`omnidrl.geometry.box_outline` with its first point repeated at the end and
    :data:`PIXEL_OFFSET` added: an array ``(4 * (samples_per_edge - 1) + 1, 2)`` (fewer where
    points project to non-finite pixels, which are dropped). Boxes are assumed to be imaged
    (the outline of a box behind the mirror's limit is meaningless, as in ``box_outline``).
    """
    if box.ndim != 2:
        raise ValueError(f"box must have shape (B, 5), got {tuple(box.shape)}")
    pixels = box_outline(camera, box.detach().to(camera.device, camera.dtype), samples_per_edge)
    pixels = pixels.cpu().numpy() + PIXEL_OFFSET
    strips = []
    for loop in pixels:
        loop = np.concatenate((loop, loop[:1]), axis=0)
        strips.append(loop[np.isfinite(loop).all(-1)])
    return strips


#: Corner pairs of :func:`omnidrl.geometry.box_corners` (x1, x2 bottom, x3, x4 top; x2, x4 on
#: the β⁺ side) whose middle holds a label.
_LABEL_EDGES = {"bottom": (0, 1), "top": (2, 3), "side": (1, 3)}


def label_anchors(box: Tensor, where: str) -> Tensor:
    """Where the labels of boxes go: the middle of an edge (see :class:`BoxLook`).

    World boxes ``(B, 5)`` give world points ``(B, 3)``; pixel rectangles ``(B, 4)``
    ``(x, y, w, h)`` (centre and size, v pointing down) give pixels ``(B, 2)``.

    >>> label_anchors(torch.tensor([[2.0, 0.0, 0.0, 0.5, 1.5]]), "top").tolist()
    [[2.0, 0.0, 1.5]]
    >>> label_anchors(torch.tensor([[10.0, 20.0, 4.0, 8.0]]), "side").tolist()
    [[12.0, 20.0]]
    """
    if where not in _LABEL_EDGES:
        raise ValueError(f"where must be one of {tuple(_LABEL_EDGES)}, got {where!r}")
    if box.shape[-1] == 4:
        x, y, w, h = box.unbind(-1)
        offset = {"bottom": (0, h / 2), "top": (0, -h / 2), "side": (w / 2, 0)}[where]
        return torch.stack((x + offset[0], y + offset[1]), dim=-1)
    i, j = _LABEL_EDGES[where]
    corners = box_corners(box)
    return (corners[..., i, :] + corners[..., j, :]) / 2


def inflate_boxes(box: Tensor, margin: float) -> Tensor:
    """Boxes ``(..., 5)`` grown by ``margin`` metres on every side (bottom lowered, w and h + 2 margin).

    >>> inflate_boxes(torch.tensor([2.0, 0.5, 0.0, 0.5, 1.5], dtype=torch.float64), 0.25).tolist()
    [2.0, 0.5, -0.25, 1.0, 2.0]
    """
    return box + box.new_tensor([0.0, 0.0, -margin, 2 * margin, 2 * margin])


def _plot_views(groups: Sequence[PlotGroup], ranges: Mapping[str, tuple[float, float]] | None = None) -> list[rrb.TimeSeriesView]:
    ranges = ranges or {}
    views = []
    for g in groups:
        y_range = ranges.get(g.path, g.y_range)
        views.append(rrb.TimeSeriesView(origin=g.path, name=g.title, axis_y=None if y_range is None else rrb.ScalarAxis(range=y_range)))
    return views


def learning_rate_range(lr: float) -> tuple[float, float]:
    """The learning-rate plot's y range for a run starting at ``lr``: 0 to 1.5 ``lr``. (Left to itself the viewer
    draws a constant 2.5e-4 as a flat line at 0 on an axis from −1 to 1.)"""
    return (0.0, 1.5 * float(lr))


def _room_view(room_radius: float) -> rrb.Spatial3DView:
    """The 3D room, seen from above and behind a corner, without Rerun's endless grid (the floor grid is logged)."""
    r = float(room_radius)
    if not math.isfinite(r) or r <= 0:
        raise ValueError(f"room_radius must be a positive number of metres, got {room_radius!r}")
    # 2.2 r away at 42° elevation: a point r from the centre stays within about 25° of the line of sight
    eye = rrb.EyeControls3D(position=(-1.0 * r, -1.3 * r, 1.5 * r), look_target=(0.0, 0.0, 0.5), eye_up=(0.0, 0.0, 1.0))
    return rrb.Spatial3DView(origin="world", name="room (metres)", line_grid=rrb.LineGrid3D(visible=False), eye_controls=eye)


def default_blueprint(env_index: int = 0, room_radius: float = ROOM_RADIUS, lr: float | None = None) -> rrb.Blueprint:
    """The default layout for slot ``env_index``: the image with its outlines and the crop, the
    3D room (its eye framing ``room_radius`` metres around the camera), the agent's plots and
    actions, then one plot per group of :data:`TRAIN_PLOTS` and :data:`EVAL_PLOTS` (the learning
    rate's from 0 to 1.5 ``lr`` when given, :func:`learning_rate_range`)."""
    env = f"env_{int(env_index)}"
    train = _plot_views(TRAIN_PLOTS, None if lr is None else {"train/optim": learning_rate_range(lr)})
    evaluation = _plot_views(EVAL_PLOTS)
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(origin=f"image/{env}", name="omnidirectional image"),
                    rrb.Spatial2DView(origin=f"crop/{env}", name="crop (network input)"),
                    row_shares=[2, 1],
                ),
                _room_view(room_radius),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin=f"agent/{env}/iou", name="IoU", axis_y=rrb.ScalarAxis(range=(0.0, 1.0))),
                    rrb.TimeSeriesView(origin=f"agent/{env}/reward", name="reward"),
                    rrb.TimeSeriesView(origin=f"agent/{env}/q_values", name="Q-values (forbidden actions: gaps)"),
                    rrb.TextLogView(origin=f"agent/{env}", name="actions"),
                    row_shares=[1.5, 1.5, 2.5, 1.5],
                ),
                column_shares=[2, 2, 1.6],
            ),
            rrb.Horizontal(
                rrb.Grid(*train[:-2], rrb.Tabs(*train[-2:]), grid_columns=3, name="training"),
                rrb.Vertical(
                    rrb.Horizontal(*evaluation[:3]), rrb.Horizontal(evaluation[3], rrb.Tabs(*evaluation[4:])), name="evaluation"
                ),
            ),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step", state="collapsed"),
        collapse_panels=True,
    )


def detection_blueprint(room_radius: float = ROOM_RADIUS) -> rrb.Blueprint:
    """The layout of ``recipes/detect.py``: each frame with its outlines, and the room in 3D."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="image/detect", name="frame"),
            _room_view(room_radius),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="detect", name="detections per frame"),
                rrb.TextLogView(origin="agent/detect", name="frames"),
            ),
            column_shares=[2, 2, 1],
        ),
        rrb.TimePanel(timeline="frame", state="collapsed"),
        collapse_panels=True,
    )


# ---------------------------------------------------------------------------- small converters
def _entity_path(name: str, what: str = "name") -> str:
    if not isinstance(name, str):
        raise TypeError(f"{what} must be a string, got {type(name).__name__}")
    parts = [p for p in name.split("/") if p]
    if not parts:
        raise ValueError(f"{what} must name an entity, got {name!r}")
    return "/".join(rr.escape_entity_path_part(p) for p in parts)


def _to_float(value: Any, name: str) -> float:
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(f"{name}: expected a single number, got a tensor of shape {tuple(value.shape)}")
        return float(value.detach().cpu().item())
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}") from None


def _plottable(values: np.ndarray) -> np.ndarray:
    """float64 ``values`` with those a plot cannot show (see :data:`PLOT_LIMIT`) set to NaN, a gap."""
    values = np.array(values, dtype=np.float64)
    values[~(np.abs(values) <= PLOT_LIMIT)] = np.nan  # NaN compares false: it stays NaN
    return values


def _series_path(prefix: str, name: Any, table: Mapping[str, tuple[str, str]]) -> tuple[str, str]:
    """Entity path and legend name of a ``train/`` or ``eval/`` scalar.

    A name of ``table`` goes to its group, any other plain name to ``<prefix>/other``; a name
    with a ``/`` (after an optional ``<prefix>/``) already names its group and is kept.
    """
    text = str(name)
    if text.startswith(f"{prefix}/"):
        text = text[len(prefix) + 1 :]
    if "/" in text.strip("/"):
        return _entity_path(f"{prefix}/{text}"), text.rstrip("/").rsplit("/", 1)[-1]
    group, legend = table.get(text, ("other", text))
    return _entity_path(f"{prefix}/{group}/{text}"), legend


def _to_step(step: Any) -> int | None:
    if step is None:
        return None
    if isinstance(step, Tensor):
        step = step.detach().cpu().item()
    if isinstance(step, bool) or int(step) != step or int(step) < 0:
        raise ValueError(f"step must be a non-negative integer, got {step!r}")
    return int(step)


def _hwc_uint8(image: Tensor, name: str) -> np.ndarray:
    """(C, H, W) uint8, C in {1, 3} → (H, W, C) numpy for Rerun."""
    if image.ndim != 3 or image.shape[0] not in (1, 3):
        raise ValueError(f"{name} must have shape (C, H, W) with C in (1, 3), got {tuple(image.shape)}")
    if image.dtype != torch.uint8:
        raise TypeError(f"{name} must be uint8, got {image.dtype}")
    return np.ascontiguousarray(image.detach().cpu().permute(1, 2, 0).numpy())


def _flatten(cfg: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def _close_at_exit(ref: weakref.ReferenceType) -> None:
    logger = ref()
    if logger is not None:
        logger.close()


@dataclass
class _EnvTrack:
    """What the logger remembers about one environment slot."""

    episode: int = -1
    path: list = field(default_factory=list)  # box centres (3,) of the current episode
    visuals_pending: bool = True  # the image and ground truth of the episode are still to be logged
    previous_done: bool = False


# ---------------------------------------------------------------------------- the logger
class RerunLogger(Logger):
    """A TorchRL logger that writes a Rerun recording of training and of the agent's search.

    The recording always goes to ``<log_dir>/<exp_name>/<file_name>`` (an ``.rrd`` file, no
    viewer needed; a file of that name is replaced). It is written as a stream, not through
    a temporary file, so that a viewer can follow it live and a crash keeps what was
    flushed; ``spawn=True`` also opens a local viewer and ``connect=URL`` also streams
    to a running one (``rerun+http://host:port/proxy``). Each logger owns its own
    ``rr.RecordingStream``: several loggers in one process never mix their data, and the
    global recording is left alone.

    The file stays readable whatever happens: the stream is flushed every ``flush_every_s``
    seconds, on :meth:`flush`, on :meth:`close` (also reached through ``with``, even when the
    block raises) and at interpreter exit. A file cut short by a hard kill lacks its footer
    but still reads with ``rerun.chunk.RrdReader(path).stream()``.

    Args:
        exp_name: experiment name, the run folder's name (no path separators).
        log_dir: folder holding the run folders.
        spawn: also start a Rerun viewer on ``port`` and stream to it.
        connect: URL of a running viewer or proxy to stream to as well.
        port: port of the spawned viewer.
        env_indices: environment slots whose steps are logged (``None``: all).
        max_envs: at most this many of them (the first ones).
        log_every: log the step visuals and scalars of every ``log_every``-th transition
            (episode bookkeeping and images still follow every transition).
        jpeg_quality: JPEG quality (1-100) of the logged images and crops.
        outline_samples: points per edge of the distorted outlines.
        box_thickness: thickness in metres of the boxes in the 3D view.
        floor_half_extent: half side in metres of the floor grid (1 m cells); ``None``: the
            grid grows with the scene, to a whole metre beyond every box logged so far and the
            camera. A number also sets the distance the 3D view's default eye frames
            (otherwise :data:`ROOM_RADIUS`).
        action_names: names of the actions, in the order of the one-hot ``"action"``.
        flush_every_s: at a log call, flush the stream (blocking) when this many seconds
            have passed since the last flush (``None``: only on flush/close/exit).
        blueprint: the viewer layout; ``None`` gives :func:`default_blueprint` of the first
            logged slot.

    Plotted values that are not finite or beyond :data:`PLOT_LIMIT` in magnitude (a masked
    action's Q-value) are logged as NaN, which Rerun draws as a gap.
        application_id: Rerun application id (groups recordings in the viewer).
        file_name: name of the ``.rrd`` file in the run folder.

    Example (``td`` a transition with batch ``[N]``, see :meth:`log_transition`)::

        with RerunLogger("dqn", "logs") as logger:
            logger.log_hparams({"lr": 1e-4})
            logger.log_env_step(env, td, step=frames)
            logger.log_update(frames, dqn_loss=loss, mean_q=q, lr=1e-4)
    """

    def __init__(
        self,
        exp_name: str,
        log_dir: str | os.PathLike = "logs",
        *,
        spawn: bool = False,
        connect: str | None = None,
        port: int = 9876,
        env_indices: Sequence[int] | None = (0,),
        max_envs: int | None = None,
        log_every: int = 1,
        jpeg_quality: int = 75,
        outline_samples: int = 16,
        box_thickness: float = 0.02,
        floor_half_extent: float | None = None,
        action_names: Sequence[str] = DEFAULT_ACTION_NAMES,
        flush_every_s: float | None = 5.0,
        blueprint: rrb.Blueprint | None = None,
        application_id: str = "omnidrl",
        file_name: str = "recording.rrd",
    ) -> None:
        if not isinstance(exp_name, str) or not exp_name or "/" in exp_name or os.sep in exp_name:
            raise ValueError(f"exp_name must be a non-empty name without path separators, got {exp_name!r}")
        if connect is not None and (not isinstance(connect, str) or not connect.startswith(_URL_SCHEMES)):
            raise ValueError(f"connect must be a URL starting with one of {_URL_SCHEMES}, got {connect!r}")
        if int(port) != port or not 0 < int(port) < 65536:
            raise ValueError(f"port must be an integer in 1..65535, got {port!r}")
        self.env_indices = None if env_indices is None else self._check_indices(env_indices, "env_indices")
        if max_envs is not None and (int(max_envs) != max_envs or max_envs < 1):
            raise ValueError(f"max_envs must be a positive integer or None, got {max_envs!r}")
        if int(log_every) != log_every or log_every < 1:
            raise ValueError(f"log_every must be a positive integer, got {log_every!r}")
        if int(jpeg_quality) != jpeg_quality or not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be an integer in 1..100, got {jpeg_quality!r}")
        if int(outline_samples) != outline_samples or outline_samples < 2:
            raise ValueError(f"outline_samples must be an integer >= 2, got {outline_samples!r}")
        for name, value in (("box_thickness", box_thickness), ("floor_half_extent", floor_half_extent)):
            if value is not None and (not math.isfinite(value) or value <= 0):
                raise ValueError(f"{name} must be a positive number of metres, got {value!r}")
        if isinstance(action_names, str) or not all(isinstance(a, str) for a in action_names) or not action_names:
            raise ValueError(f"action_names must be a non-empty sequence of strings, got {action_names!r}")
        if flush_every_s is not None and (not math.isfinite(flush_every_s) or flush_every_s < 0):
            raise ValueError(f"flush_every_s must be a non-negative number of seconds or None, got {flush_every_s!r}")
        if not isinstance(file_name, str) or not file_name.endswith(".rrd") or "/" in file_name or os.sep in file_name:
            raise ValueError(f"file_name must be a file name ending in .rrd, got {file_name!r}")

        self.spawn = bool(spawn)
        self.connect = connect
        self.port = int(port)
        self.max_envs = None if max_envs is None else int(max_envs)
        self.log_every = int(log_every)
        self.jpeg_quality = int(jpeg_quality)
        self.outline_samples = int(outline_samples)
        self.box_thickness = float(box_thickness)
        self.floor_half_extent = None if floor_half_extent is None else float(floor_half_extent)
        self.action_names = tuple(action_names)
        self.flush_every_s = flush_every_s
        self.application_id = application_id
        self.file_name = file_name
        first_env = self.env_indices[0] if self.env_indices else 0
        room = ROOM_RADIUS if self.floor_half_extent is None else self.floor_half_extent
        self.blueprint = default_blueprint(first_env, room) if blueprint is None else blueprint
        # the default layout is sent again with the learning rate's plot ranged once the first rate is known
        self._lr_ranged = blueprint is not None
        self._layout = (first_env, room)

        self._t0 = time.monotonic()
        self._last_flush = self._t0
        self._closed = False
        self._transitions = 0
        self._envs: dict[int, _EnvTrack] = {}
        self._series: set[str] = set()
        self._camera_source: UnifiedCamera | None = None
        self._camera: UnifiedCamera | None = None
        self._camera_logged = False
        self._floor_logged = 0.0  # half side of the floor grid logged so far (0: none yet)
        super().__init__(exp_name=exp_name, log_dir=str(log_dir))
        self._atexit_hook = functools.partial(_close_at_exit, weakref.ref(self))
        atexit.register(self._atexit_hook)

    # ------------------------------------------------------------------ TorchRL's interface
    def _create_experiment(self) -> rr.RecordingStream:
        """Open the recording stream with its sinks, send the blueprint and the static world."""
        run_dir = Path(self.log_dir) / self.exp_name
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / self.file_name
        rec = rr.RecordingStream(self.application_id, recording_id=uuid.uuid4(), make_default=False)
        rec.send_recording_name(self.exp_name)
        sinks: list = [rr.FileSink(self.path)]
        urls = []
        if self.spawn:
            rr.spawn(port=self.port, connect=False, recording=rec)
            urls.append(f"rerun+http://127.0.0.1:{self.port}/proxy")
        if self.connect is not None and self.connect not in urls:
            urls.append(self.connect)
        sinks.extend(rr.GrpcSink(url) for url in urls)
        rec.set_sinks(*sinks, default_blueprint=self.blueprint)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if self.floor_half_extent is not None:
            self._floor_logged = self.floor_half_extent
            rec.log("world/floor", self._floor_grid(self.floor_half_extent), static=True)
        return rec

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        """Log a scalar ``value`` as ``rr.Scalars`` at entity ``name`` (``/`` separates levels).

        Without ``step`` the scalar goes to the last step set on this recording.
        """
        self._log_series(_entity_path(name), name.rstrip("/").rsplit("/", 1)[-1], value, step, name)

    def _log_series(self, path: str, legend: str, value: Any, step: Any, name: str) -> None:
        """One scalar at entity ``path`` (series ``legend``); a value a plot cannot show becomes a gap."""
        self._check_open()
        number = _plottable([_to_float(value, name)])
        self._set_time(_to_step(step))
        self._name_series(path, [legend])
        self.experiment.log(path, rr.Scalars(number))
        self._maybe_flush()

    def log_video(self, name: str, video: Tensor, step: int | None = None, **kwargs) -> None:
        """Log a video as JPEG frames at ``video/<name>`` on the ``video_frame`` timeline.

        ``video`` is ``(T, C, H, W)`` or ``(N, T, C, H, W)`` (TorchRL's VideoRecorder), C in
        {1, 3}, uint8 or floating point in [0, 1]; with N > 1 each video goes to
        ``video/<name>/<n>``. Extra keyword arguments (``fps``...) are accepted and ignored.
        """
        self._check_open()
        path = _entity_path(name)
        if not isinstance(video, Tensor) or video.ndim not in (4, 5) or video.shape[-3] not in (1, 3):
            shape = tuple(video.shape) if isinstance(video, Tensor) else type(video).__name__
            raise ValueError(f"video {name!r} must be a tensor (T, C, H, W) or (N, T, C, H, W) with C in (1, 3), got {shape}")
        if video.is_floating_point():
            video = (video.detach().clamp(0, 1) * 255).round().to(torch.uint8)
        elif video.dtype != torch.uint8:
            raise TypeError(f"video {name!r} must be uint8 or floating point, got {video.dtype}")
        videos = video if video.ndim == 5 else video[None]
        rec = self.experiment
        self._set_time(_to_step(step))
        for n, frames in enumerate(videos):
            entity = f"video/{path}" if len(videos) == 1 else f"video/{path}/{n}"
            for t, frame in enumerate(frames):
                rec.set_time("video_frame", sequence=t)
                rec.log(entity, rr.Image(_hwc_uint8(frame, f"video {name!r} frame {t}")).compress(self.jpeg_quality))
        rec.disable_timeline("video_frame")
        self._maybe_flush()

    def log_hparams(self, cfg: Mapping) -> None:
        """Log the configuration (nested mappings flattened to ``a.b`` keys) as a static table at ``hparams``."""
        self._check_open()
        if not isinstance(cfg, Mapping):
            raise TypeError(f"cfg must be a mapping of hyperparameters, got {type(cfg).__name__}")
        rows = "\n".join(f"| `{k}` | `{v}` |" for k, v in sorted(_flatten(cfg).items()))
        text = f"| hyperparameter | value |\n|---|---|\n{rows}\n"
        self.experiment.log("hparams", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
        self._maybe_flush()

    def log_histogram(self, name: str, data: Sequence, step: int | None = None, bins: int = 64, **kwargs) -> None:
        """Log a histogram of ``data`` (any shape, finite values) as a bar chart at ``histograms/<name>``."""
        self._check_open()
        path = _entity_path(name)
        if isinstance(data, Tensor):
            data = data.detach().cpu().to(torch.float64).numpy()
        values = np.asarray(data, dtype=np.float64).reshape(-1)
        if values.size == 0 or not np.isfinite(values).all():
            raise ValueError(f"histogram {name!r}: data must be non-empty and finite")
        if int(bins) != bins or bins < 1:
            raise ValueError(f"bins must be a positive integer, got {bins!r}")
        counts, edges = np.histogram(values, bins=int(bins))
        self._set_time(_to_step(step))
        self.experiment.log(f"histograms/{path}", rr.BarChart(counts, abscissa=(edges[:-1] + edges[1:]) / 2))
        self._maybe_flush()

    def __repr__(self) -> str:
        sinks = [str(self.path)] + ([f"viewer:{self.port}"] if self.spawn else []) + ([self.connect] if self.connect else [])
        return f"RerunLogger(exp_name={self.exp_name!r}, sinks={sinks}, closed={self._closed})"

    # ------------------------------------------------------------------ life cycle
    def flush(self, timeout: float | None = None) -> None:
        """Write everything logged so far to the sinks (blocks at most ``timeout`` seconds)."""
        if self._closed:
            return
        self.experiment.flush(timeout_sec=math.inf if timeout is None else float(timeout))
        self._last_flush = time.monotonic()

    def shutdown(self, timeout: float | None = None) -> None:
        """Flush and close the recording (the file gets its footer). Safe to call twice."""
        if self._closed:
            return
        try:
            self.flush(timeout)
        finally:
            self._closed = True
            self._service_shutdown = True
            self.experiment.disconnect()
            atexit.unregister(self._atexit_hook)

    def __enter__(self) -> "RerunLogger":
        self._check_open()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.close()
        return False

    # ------------------------------------------------------------------ per update / evaluation
    def log_update(
        self,
        step: int,
        *,
        dqn_loss: Any = None,
        classification_loss: Any = None,
        mean_q: Any = None,
        temperature: Any = None,
        lr: Any = None,
        replay_fill: Any = None,
        updates: Any = None,
        margin_loss: Any = None,
        expert_agreement: Any = None,
        cls_accuracy: Any = None,
        epsilon: Any = None,
        guided_probability: Any = None,
        **extra: Any,
    ) -> None:
        """Log the scalars of one optimisation update (``None`` values are skipped).

        Each goes to ``train/<group>/<name>``, its group and legend name given by
        :data:`TRAIN_SERIES`: ``loss`` (DQN, margin and classification losses), ``accuracy``
        (classifier accuracy, expert agreement), ``schedule`` (temperature, epsilon,
        guided-exploration probability), ``optim`` (learning rate), ``count`` (replay fill,
        updates) and ``q`` (mean Q), so that each group, whose values share a scale, gets its
        own plot. ``replay_fill`` is the replay buffer's fill (a count or a fraction, as the
        caller prefers); ``extra`` adds any other scalar, under ``train/other/<key>``.
        """
        values = dict(
            dqn_loss=dqn_loss,
            margin_loss=margin_loss,
            classification_loss=classification_loss,
            cls_accuracy=cls_accuracy,
            expert_agreement=expert_agreement,
            temperature=temperature,
            epsilon=epsilon,
            guided_probability=guided_probability,
            lr=lr,
            replay_fill=replay_fill,
            updates=updates,
            mean_q=mean_q,
            **extra,
        )
        for key, value in values.items():
            if value is not None:
                path, legend = _series_path("train", key, TRAIN_SERIES)
                self._log_series(path, legend, value, step, f"train/{key}")
        if lr is not None and not self._lr_ranged:
            rate = float(lr)
            if math.isfinite(rate) and rate > 0:
                self.blueprint = default_blueprint(*self._layout, lr=rate)
                self.experiment.send_blueprint(self.blueprint, make_active=True, make_default=True)
                self._lr_ranged = True

    def log_eval(self, metrics: Mapping[str, Any], step: int | None = None) -> None:
        """Log every evaluation metric as ``eval/<group>/<name>``.

        The groups of :data:`EVAL_SERIES`: ``correct`` (correct %), ``iou`` (mean IoU),
        ``steps`` (steps and network evaluations per image), ``error`` (position errors),
        ``precision`` (precision, recall, AP50), ``count``, ``speed``, ``time`` and
        ``progress``; other names go to ``eval/other/<name>``. A leading ``eval/`` is dropped
        first, and a name that still holds a ``/`` (``"correct/top1"``) is kept as its group.
        """
        if not isinstance(metrics, Mapping):
            raise TypeError(f"metrics must be a mapping of names to numbers, got {type(metrics).__name__}")
        for key, value in metrics.items():
            path, legend = _series_path("eval", key, EVAL_SERIES)
            self._log_series(path, legend, value, step, str(key))

    # ------------------------------------------------------------------ detections (recipes/detect.py)
    def log_detections(
        self,
        frame: int,
        image: Tensor,
        camera: UnifiedCamera,
        boxes: Tensor,
        scores: Sequence[float],
        *,
        name: str | None = None,
        gt_boxes: Tensor | None = None,
    ) -> None:
        """One frame's detections: the image at ``image/detect/image``, the outlines at
        ``image/detect/detections``, the 3D boxes at ``world/detect/detections`` and the floor
        positions at ``world/detect/positions``, on the ``frame`` timeline (plus
        ``image/detect/ground_truth`` and ``world/detect/ground_truth`` when given).

        ``image`` (3, H, W) uint8, ``boxes`` (K, 5) world boxes, ``scores`` (K,).
        """
        self._check_open()
        if int(frame) != frame or frame < 0:
            raise ValueError(f"frame must be a non-negative integer, got {frame!r}")
        if not isinstance(boxes, Tensor) or boxes.ndim != 2 or boxes.shape[-1] != 5:
            raise ValueError(f"boxes must be a (K, 5) tensor of world boxes, got {getattr(boxes, 'shape', type(boxes).__name__)}")
        if len(scores) != boxes.shape[0]:
            raise ValueError(f"scores ({len(scores)}) must give one score per box ({boxes.shape[0]})")
        self._use_camera(camera)
        rec = self.experiment
        rec.set_time("frame", sequence=int(frame))
        rec.set_time("wall_time", duration=time.monotonic() - self._t0)
        self._log_camera()  # after the time: the first frame's camera is on the frame timeline
        rec.log("image/detect/image", rr.Image(_hwc_uint8(image, "image")).compress(self.jpeg_quality))
        if name is not None:
            rec.log("agent/detect/frame", rr.TextLog(f"frame {frame}: {name}, {len(scores)} detection(s)", level="INFO"))
        boxes = boxes.detach().to("cpu", torch.float64)
        self._log_boxes("detect", "detections", boxes, [f"person {k} ({s:.2f})" for k, s in enumerate(scores)])
        if gt_boxes is not None:
            gt_boxes = gt_boxes.detach().to("cpu", torch.float64)
            self._log_boxes("detect", "ground_truth", gt_boxes, [f"person {k}" for k in range(len(gt_boxes))])
        feet = label_anchors(boxes, "bottom").numpy() if len(boxes) else np.zeros((0, 3))
        rec.log("world/detect/positions", rr.Points3D(feet, colors=AGENT_COLOR, radii=0.06))
        self.log_scalar("detect/detections", float(len(scores)), None)
        self._maybe_flush()

    # ------------------------------------------------------------------ per environment step
    def log_env_step(
        self,
        env: Any,
        td: TensorDictBase,
        *,
        step: int | None = None,
        env_indices: Sequence[int] | None = None,
        new_episode_mask: Tensor | None = None,
    ) -> None:
        """:meth:`log_transition` with the camera, images and ground truth read off ``env``.

        ``env`` needs the attributes ``camera``, ``images``, ``gt_boxes`` and ``gt_valid``
        (see :meth:`log_transition`). Call it after ``env.step(td)`` and before the finished
        environments are reset, so that ``env.images`` still shows ``td``'s scenes.
        """
        missing = [a for a in ("images", "gt_boxes", "gt_valid") if not hasattr(env, a)]
        if missing:
            raise TypeError(f"env ({type(env).__name__}) lacks the attribute(s) {missing} that log_env_step reads")
        self.log_transition(
            td,
            getattr(env, "camera", None),
            env.images,
            env.gt_boxes,
            env.gt_valid,
            step=step,
            env_indices=env_indices,
            new_episode_mask=new_episode_mask,
        )

    def log_transition(
        self,
        td: TensorDictBase,
        camera: UnifiedCamera,
        images: Tensor,
        gt_boxes: Tensor,
        gt_valid: Tensor,
        *,
        step: int | None = None,
        env_indices: Sequence[int] | None = None,
        new_episode_mask: Tensor | None = None,
    ) -> None:
        """Log one environment step for the chosen slots of a batch of ``N`` environments.

        Args:
            td: the transition, batch ``[N]``: ``"box"`` (N, 5) current box, ``"iou"`` (N, 1),
                ``"pixels"`` (N, C, S, S) uint8 crop, ``"action"`` (N, A) one-hot and
                ``("next", "reward")`` (N, 1) are required; ``"target_box"`` (N, 5),
                ``"crop_bounds"`` (N, 4) (u0, v0, u1, v1) pixels, ``"action_value"`` (N, A),
                ``"step_count"`` (N, 1), ``"image_index"`` (N,), ``("next", "done")`` (N, 1) and
                ``("next", "box")`` (N, 5) are used when present.
            camera: the camera of the images (world frame of :mod:`omnidrl.camera`).
            images: (N, 3, H, W) uint8, the omnidirectional image of each slot, ``(W, H)`` equal
                to ``camera.image_size``.
            gt_boxes: (N, P, 5) every person of each slot's image, padded.
            gt_valid: (N, P) bool, which rows of ``gt_boxes`` are people.
            step: the global step (default: the number of transitions logged so far).
            env_indices: slots to log (default: the logger's ``env_indices``/``max_envs``).
            new_episode_mask: (N,) bool, which slots start an episode with this transition.
                Default: ``step_count == 0`` when ``td`` has it, else the slot was done at its
                previous transition (a slot's first transition always starts one).

        The omnidirectional image and the ground truth are logged once per episode, at its
        first logged transition; the rest every ``log_every``-th transition.
        """
        self._check_open()
        n = self._check_transition(td, camera, images, gt_boxes, gt_valid)
        selected = self._select(n, env_indices)
        step = self._transitions if step is None else _to_step(step)
        log_now = self._transitions % self.log_every == 0
        self._transitions += 1
        if not selected:
            return
        world = td.get("box").shape[-1] == 5
        if world:
            self._use_camera(camera)
        starts = self._episode_starts(td, selected, new_episode_mask, n)
        for env, start in zip(selected, starts):
            one = td[env].cpu()  # this slot's transition, batch []; an integer index is a view
            track = self._envs.setdefault(env, _EnvTrack())
            if start or track.episode < 0:
                track.episode += 1
                track.path.clear()
                track.visuals_pending = True
            if world:
                track.path.append(boxes3d_arrays(one["box"], self.box_thickness)[0])
            if log_now:
                self._set_time(step, track.episode)
                if world:
                    self._log_camera()
                if track.visuals_pending:
                    self._log_episode_visuals(env, track, one, images[env], gt_boxes[env], gt_valid[env])
                self._log_step_visuals(env, track, one)
            done = one.get(("next", "done"), None)
            track.previous_done = bool(done.any()) if done is not None else False
            if world and track.previous_done and ("next", "box") in one.keys(include_nested=True):
                track.path.append(boxes3d_arrays(one["next", "box"], self.box_thickness)[0])
                if log_now:
                    self._log_path(env, track)
        self._maybe_flush()

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self!r} is closed")

    @staticmethod
    def _check_indices(indices: Sequence[int], name: str) -> tuple[int, ...]:
        if isinstance(indices, (str, bytes)) or not isinstance(indices, Sequence) or not indices:
            raise ValueError(f"{name} must be a non-empty sequence of environment indices, got {indices!r}")
        out = []
        for i in indices:
            if isinstance(i, bool) or int(i) != i or i < 0:
                raise ValueError(f"{name} must hold non-negative integers, got {indices!r}")
            out.append(int(i))
        if len(set(out)) != len(out):
            raise ValueError(f"{name} must not repeat an index, got {indices!r}")
        return tuple(out)

    def _select(self, n: int, env_indices: Sequence[int] | None) -> tuple[int, ...]:
        if env_indices is not None:
            chosen = self._check_indices(env_indices, "env_indices")
        elif self.env_indices is not None:
            chosen = self.env_indices
        else:
            chosen = tuple(range(n))
        bad = [i for i in chosen if i >= n]
        if bad:
            raise IndexError(f"env_indices {bad} out of range for a batch of {n} environments")
        return chosen if self.max_envs is None else chosen[: self.max_envs]

    def _check_transition(self, td, camera, images, gt_boxes, gt_valid) -> int:
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"td must be a TensorDict, got {type(td).__name__}")
        if td.batch_dims != 1:
            raise ValueError(f"td must have a batch [N], got batch_size {tuple(td.batch_size)}")
        n = td.batch_size[0]
        keys = td.keys(include_nested=True)
        for key in ("box", "iou", "pixels", "action", ("next", "reward")):
            if key not in keys:
                raise KeyError(f"td lacks the key {key!r} needed to log a transition")
        d = td.get("box").shape[-1]
        if d not in (4, 5):
            raise ValueError(f"td['box'] must hold world boxes (N, 5) or pixel rectangles (N, 4), got {tuple(td.get('box').shape)}")
        expect = {"box": (d,), "target_box": (d,), "crop_bounds": (4,), "iou": (1,), ("next", "reward"): (1,)}
        for key, tail in expect.items():
            if key in keys and tuple(td.get(key).shape) != (n, *tail):
                raise ValueError(f"td[{key!r}] must have shape {(n, *tail)}, got {tuple(td.get(key).shape)}")
        pixels = td.get("pixels")
        if pixels.ndim != 4 or pixels.shape[1] not in (1, 3) or pixels.dtype != torch.uint8:
            got = f"{pixels.dtype} {tuple(pixels.shape)}"
            raise ValueError(f"td['pixels'] must be uint8 (N, C, S, S) with C in (1, 3), got {got}")
        actions = len(self.action_names)
        for key in ("action", "action_value"):
            if key in keys and tuple(td.get(key).shape) != (n, actions):
                got = tuple(td.get(key).shape)
                raise ValueError(f"td[{key!r}] must have shape {(n, actions)} (one column per action name), got {got}")
        if d == 5 and not isinstance(camera, CameraModel):
            raise TypeError(f"camera must be a camera model (omnidrl.camera.UnifiedCamera, omnidrl.ocam.OCamCamera) for world boxes, got {type(camera).__name__}")
        if not isinstance(images, Tensor) or images.dtype != torch.uint8 or tuple(images.shape[:2]) != (n, 3) or images.ndim != 4:
            got = f"{images.dtype} {tuple(images.shape)}" if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"images must be uint8 (N={n}, 3, H, W), got {got}")
        if camera is not None and d == 5 and (images.shape[3], images.shape[2]) != tuple(camera.image_size):
            raise ValueError(f"images are {images.shape[3]}x{images.shape[2]} but camera.image_size is {camera.image_size}")
        if not isinstance(gt_boxes, Tensor) or gt_boxes.ndim != 3 or gt_boxes.shape[0] != n or gt_boxes.shape[2] != d:
            got = tuple(gt_boxes.shape) if isinstance(gt_boxes, Tensor) else type(gt_boxes).__name__
            raise ValueError(f"gt_boxes must have shape (N={n}, P, {d}) like td['box'], got {got}")
        if not isinstance(gt_valid, Tensor) or gt_valid.dtype != torch.bool or tuple(gt_valid.shape) != tuple(gt_boxes.shape[:2]):
            got = f"{gt_valid.dtype} {tuple(gt_valid.shape)}" if isinstance(gt_valid, Tensor) else type(gt_valid).__name__
            raise ValueError(f"gt_valid must be bool with shape {tuple(gt_boxes.shape[:2])}, got {got}")
        return n

    def _episode_starts(self, td: TensorDictBase, selected, new_episode_mask, n: int) -> list[bool]:
        if new_episode_mask is not None:
            mask = torch.as_tensor(new_episode_mask)
            if mask.dtype != torch.bool or tuple(mask.shape) != (n,):
                raise ValueError(f"new_episode_mask must be bool with shape ({n},), got {mask.dtype} {tuple(mask.shape)}")
            return mask.cpu()[list(selected)].tolist()
        if "step_count" in td.keys():
            first = (td["step_count"].reshape(n, -1)[:, 0] == 0).cpu()
            return first[list(selected)].tolist()
        return [self._envs[e].previous_done if e in self._envs else True for e in selected]

    def _use_camera(self, camera: UnifiedCamera) -> None:
        """Keep a CPU float64 copy of ``camera`` for the geometry; a new camera is logged again."""
        if camera is not self._camera_source:
            self._camera_source = camera
            self._camera = camera.to("cpu", torch.float64)
            self._camera_logged = False

    def _set_time(self, step: int | None, episode: int | None = None) -> None:
        rec = self.experiment
        if step is not None:
            rec.set_time("step", sequence=step)
        if episode is not None:
            rec.set_time("episode", sequence=episode)
        rec.set_time("wall_time", duration=time.monotonic() - self._t0)

    def _name_series(self, path: str, names: Sequence[str]) -> None:
        if path not in self._series:
            self.experiment.log(path, rr.SeriesLines(names=list(names)), static=True)
            self._series.add(path)

    def _maybe_flush(self) -> None:
        if self.flush_every_s is None or time.monotonic() - self._last_flush < self.flush_every_s:
            return
        try:
            self.flush(timeout=30.0)
        except Exception as exc:  # a slow sink must not stop training
            warnings.warn(f"RerunLogger: flushing {self.path} failed: {exc}", RuntimeWarning, stacklevel=3)

    @staticmethod
    def _floor_grid(half_extent: float) -> rr.LineStrips3D:
        r = half_extent
        ticks = np.arange(-math.floor(r), math.floor(r) + 1, dtype=np.float64)
        strips = [np.array([[t, -r, 0.0], [t, r, 0.0]]) for t in ticks] + [np.array([[-r, t, 0.0], [r, t, 0.0]]) for t in ticks]
        return rr.LineStrips3D(strips, colors=FLOOR_COLOR, radii=rr.components.Radius.ui_points(0.5))

    def _grow_floor(self, points: np.ndarray) -> None:
        """Without a fixed ``floor_half_extent``, (re)log the floor grid to reach a whole metre beyond ``points`` (..., 3)."""
        if self.floor_half_extent is not None or points.size == 0:
            return
        needed = float(math.floor(np.abs(points[..., :2]).max()) + 1)
        if needed > self._floor_logged:
            self._floor_logged = needed
            self.experiment.log("world/floor", self._floor_grid(needed), static=True)

    def _log_camera(self) -> None:
        """The viewpoint and the mirror axis (down to the floor), once per camera."""
        if self._camera_logged:
            return
        self._camera_logged = True
        cam = self._camera
        centre = cam.center.numpy()
        axis = cam.rays_to_world(torch.tensor([0.0, 0.0, 1.0], dtype=cam.dtype)).numpy()
        length = centre[2] / -axis[2] if axis[2] < -1e-6 and centre[2] > 0 else 1.0
        rec = self.experiment
        rec.log("world/camera/viewpoint", rr.Points3D([centre], colors=CAMERA_COLOR, radii=0.04, labels=["viewpoint"]))
        rec.log(  # labelled at its foot: Rerun puts an arrow's label near its origin, on the viewpoint's
            "world/camera/mirror_axis",
            rr.Arrows3D(origins=[centre], vectors=[axis * length], colors=CAMERA_COLOR, radii=0.01),
            rr.Points3D([centre + axis * length], colors=CAMERA_COLOR, radii=0.02, labels=["mirror axis"]),
        )
        self._grow_floor(np.stack((centre, centre + axis * length)))

    def _log_boxes(self, space: str, name: str, boxes: Tensor, labels: list[str]) -> None:
        """Boxes (B, 5) as outlines at ``image/<space>/<name>`` and as 3D boxes at ``world/<space>/<name>``,
        drawn as :data:`BOX_LOOKS` says, each label on a point at its anchor (a Points2D/Points3D
        in the same entity; pixel rectangles (B, 4) are Boxes2D and have no 3D view)."""
        rec = self.experiment
        look = BOX_LOOKS[name]
        image_path, world_path = f"image/{space}/{name}", f"world/{space}/{name}"
        if len(boxes) == 0:
            rec.log(image_path, rr.Clear(recursive=False))
            rec.log(world_path, rr.Clear(recursive=False))
            return
        line_2d, line_3d = rr.components.Radius.ui_points([look.line_2d, look.line_3d])
        pin = rr.components.Radius.ui_points(look.line_2d + 1.5)
        boxes = boxes.detach().to("cpu", torch.float64)
        if boxes.shape[-1] == 4:  # pixel rectangles (x, y, w, h) of the image-domain baseline: no 3D view
            centres = boxes[:, :2].numpy() + PIXEL_OFFSET
            anchors = label_anchors(boxes, look.label_at).numpy() + PIXEL_OFFSET
            rec.log(image_path, rr.Boxes2D(centers=centres, sizes=boxes[:, 2:].numpy(), colors=look.color, radii=line_2d,
                                           draw_order=look.draw_order),
                    rr.Points2D(anchors, colors=look.color, labels=labels, radii=pin, draw_order=look.draw_order))
            return
        anchors_2d = self._camera.project_world(label_anchors(boxes, look.label_at)).numpy() + PIXEL_OFFSET
        rec.log(image_path, rr.LineStrips2D(outline_strips(self._camera, boxes, self.outline_samples), colors=look.color,
                                            radii=line_2d, draw_order=look.draw_order),
                rr.Points2D(anchors_2d, colors=look.color, labels=labels, radii=pin, draw_order=look.draw_order))
        drawn = inflate_boxes(boxes, look.inflate)
        anchors_3d = label_anchors(drawn, look.label_at).numpy()
        rec.log(world_path, boxes3d(drawn, self.box_thickness + 2 * look.inflate, color=look.color, line_radius=line_3d),
                rr.Points3D(anchors_3d, colors=look.color, labels=labels, radii=pin))
        self._grow_floor(box_corners(drawn).numpy())

    def _log_episode_visuals(
        self, env: int, track: _EnvTrack, one: TensorDictBase, image: Tensor, gt_boxes: Tensor, gt_valid: Tensor
    ) -> None:
        """The image, the ground truth and the episode's text, at an episode's first logged step."""
        rec = self.experiment
        rec.log(f"image/env_{env}/image", rr.Image(_hwc_uint8(image, f"images[{env}]")).compress(self.jpeg_quality))
        people = gt_boxes[gt_valid.to(gt_boxes.device)].cpu()
        self._log_boxes(f"env_{env}", "ground_truth", people, [f"person {k}" for k in range(len(people))])
        text = f"episode {track.episode}"
        if "image_index" in one.keys():
            text += f" on image {int(one['image_index'].reshape(-1)[0])}"
        rec.log(f"agent/env_{env}/episode", rr.TextLog(text, level="INFO"))
        track.visuals_pending = False

    def _log_step_visuals(self, env: int, track: _EnvTrack, one: TensorDictBase) -> None:
        """Outlines, boxes, crop, action, Q-values, reward, IoU and path of one slot's step."""
        rec = self.experiment
        keys = one.keys(include_nested=True)
        iou = float(one["iou"][0])
        self._log_boxes(f"env_{env}", "agent", one["box"][None], [f"agent (IoU {iou:.2f})"])
        if "target_box" in keys:
            self._log_boxes(f"env_{env}", "target", one["target_box"][None], ["target"])
        if "crop_bounds" in keys:
            bounds = one["crop_bounds"].to(torch.float64).numpy()[None] + PIXEL_OFFSET
            line = rr.components.Radius.ui_points(1.0)
            rec.log(  # labelled at its top-left corner: Rerun puts a box's label under it, where the agent's often is
                f"image/env_{env}/crop_bounds",
                rr.Boxes2D(array=bounds, array_format=rr.Box2DFormat.XYXY, colors=CROP_COLOR, radii=line, draw_order=10.0),
                rr.Points2D(bounds[:, :2], colors=CROP_COLOR, labels=["crop"], radii=line, draw_order=10.0),
            )
        rec.log(f"crop/env_{env}", rr.Image(_hwc_uint8(one["pixels"], "td['pixels']")).compress(self.jpeg_quality))
        rec.log(f"agent/env_{env}/action", rr.TextLog(self.action_names[int(one["action"].argmax())], level="TRACE"))
        if "action_value" in keys:
            self._name_series(f"agent/env_{env}/q_values", self.action_names)
            rec.log(f"agent/env_{env}/q_values", rr.Scalars(_plottable(one["action_value"].to(torch.float64).numpy())))
        self._name_series(f"agent/env_{env}/reward", ["reward"])
        rec.log(f"agent/env_{env}/reward", rr.Scalars(_plottable([float(one["next", "reward"][0])])))
        self._name_series(f"agent/env_{env}/iou", ["IoU"])
        rec.log(f"agent/env_{env}/iou", rr.Scalars(_plottable([iou])))
        self._log_path(env, track)

    def _log_path(self, env: int, track: _EnvTrack) -> None:
        if not track.path:  # pixel rectangles have no 3D path
            return
        strip = np.stack(track.path)
        self.experiment.log(
            f"world/env_{env}/path",
            rr.LineStrips3D([strip], colors=PATH_COLOR, radii=0.01),
            rr.Points3D(strip[:1], colors=PATH_COLOR, radii=0.03, labels=["path start"]),
        )
