"""Tests of omnidrl.logging: recordings written through RerunLogger and read back from the .rrd file.

Expected values come from the hand-built transitions and from hand-derived geometry (the
unified model written out with numpy, Rodrigues' rotation, box corners from the module
docstring of omnidrl.geometry), never from the logger itself.
"""

from __future__ import annotations

import math
import os
import signal
import shutil
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import rerun.blueprint as rrb
import torch
from rerun.chunk import RrdReader
from tensordict import TensorDict
from torchrl.record.loggers import Logger

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.logging import DEFAULT_ACTION_NAMES, RerunLogger, boxes3d_arrays, default_blueprint, detection_blueprint
from omnidrl.logging.rerun_logger import PIXEL_OFFSET

HEIGHT = 2.5  # camera height (m)
FOCAL, CENTRE, SIZE = 40.0, 48.0, 96
N, P, S = 3, 2, 16  # environments, people per image, crop side


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def camera() -> UnifiedCamera:
    return UnifiedCamera.from_opencv(
        [[FOCAL, 0, CENTRE], [0, FOCAL, CENTRE], [0, 0, 1]], [0, 0, 0, 0], 1.0, (SIZE, SIZE), look_down_pose(HEIGHT)
    )


def smooth_images(n: int) -> torch.Tensor:
    """(n, 3, SIZE, SIZE) uint8 gradients that JPEG keeps within a few grey levels."""
    v, u = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    out = torch.stack([(u * 2 + 20 * k) % 256 for k in range(3 * n)]).reshape(n, 3, SIZE, SIZE)
    out[:, 1] = (v * 2)[None]
    return out.to(torch.uint8)


def make_transition(t: int, episode_length: int = 4) -> TensorDict:
    """The t-th transition of a batch of N envs whose episodes last ``episode_length`` steps."""
    g = torch.Generator().manual_seed(t)
    beta = torch.tensor([0.7, -1.2, 2.5]) + 0.05 * t
    box = torch.stack(
        (torch.tensor([1.5, 2.0, 1.2]), beta, torch.tensor([0.0, 0.1, 0.0]), torch.tensor([0.6, 0.5, 0.7]), torch.tensor([1.7, 1.6, 1.8])),
        dim=-1,
    )
    done = torch.full((N, 1), t % episode_length == episode_length - 1)
    return TensorDict(
        {
            "pixels": torch.randint(0, 256, (N, 3, S, S), dtype=torch.uint8, generator=g),
            "box": box,
            "iou": torch.rand(N, 1, generator=g),
            "target_box": box + torch.tensor([0.0, 0.1, 0.0, 0.0, 0.0]),
            "crop_bounds": torch.tensor([[10.0, 12.0, 40.0, 44.0]] * N),
            "step_count": torch.full((N, 1), t % episode_length),
            "image_index": torch.arange(N) + 10 * (t // episode_length),
            "action": torch.nn.functional.one_hot(torch.full((N,), (2 * t + 1) % 9), 9),
            "action_value": torch.randn(N, 9, generator=g),
            "next": {"reward": torch.randn(N, 1, generator=g), "done": done, "box": box + torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0])},
        },
        batch_size=[N],
    )


GT_BOXES = torch.tensor([[[1.5, 0.8, 0.0, 0.6, 1.7], [2.0, -1.0, 0.0, 0.5, 1.6]]] * N)
GT_VALID = torch.tensor([[True, True], [True, False], [False, False]])


# ---------------------------------------------------------------------------- reading back
def read_rrd(path) -> dict[str, list[dict]]:
    """Entity path → its rows (column name → Python value), in logging order (row id)."""
    rows: dict[str, list[tuple[bytes, dict]]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = {}
        for name in batch.schema.names:
            col = batch.column(name)
            if pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type):
                col = col.cast(pa.int64())
            columns[name] = col.to_pylist()
        for r in range(batch.num_rows):
            row = {name: values[r] for name, values in columns.items()}
            rows.setdefault(chunk.entity_path, []).append((row.pop("rerun.controls.RowId"), row))
    return {entity: [row for _, row in sorted(items, key=lambda x: x[0])] for entity, items in rows.items()}


def column(rows: dict, entity: str, component: str) -> list:
    """The values of ``component`` in the rows of ``entity`` that hold it (in logging order)."""
    return [row[component] for row in rows.get(entity, []) if row.get(component) is not None]


def timeline(rows: dict, entity: str, component: str, name: str) -> list:
    return [row[name] for row in rows.get(entity, []) if row.get(component) is not None]


# ---------------------------------------------------------------------------- hand-derived geometry
def hand_pixel(x: float, y: float, z: float) -> tuple[float, float]:
    """Project a world point with the unified model written out for look_down_pose(HEIGHT), ξ = 1, no distortion."""
    xc, yc, zc = x, -y, HEIGHT - z  # camera x = X, y = -Y, z = -Z, viewpoint at height HEIGHT
    r = math.sqrt(xc * xc + yc * yc + zc * zc)
    m1, m2 = (xc / r) / (zc / r + 1.0), (yc / r) / (zc / r + 1.0)
    return FOCAL * m1 + CENTRE, FOCAL * m2 + CENTRE


def rodrigues_z(angle: float) -> np.ndarray:
    axis = np.array([0.0, 0.0, 1.0])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def hand_corners(box) -> np.ndarray:
    """x1..x4 of the geometry module docstring: bottom edge centred at (ρ cos β, ρ sin β, z)."""
    rho, beta, z, w, h = (float(v) for v in box)
    c = np.array([rho * math.cos(beta), rho * math.sin(beta), z])
    t = np.array([-math.sin(beta), math.cos(beta), 0.0])
    x1, x2 = c - w / 2 * t, c + w / 2 * t
    up = np.array([0.0, 0.0, h])
    return np.stack((x1, x2, x1 + up, x2 + up))


# ---------------------------------------------------------------------------- tests
def test_is_a_torchrl_logger(tmp_path):
    logger = RerunLogger("run", tmp_path)
    try:
        assert isinstance(logger, Logger)
        assert logger.path == tmp_path / "run" / "recording.rrd"
        assert "run" in repr(logger)
    finally:
        logger.close()
    assert "closed=True" in repr(logger)


def test_boxes3d_arrays_match_the_box_corners():
    box = torch.tensor([[1.5, 0.7, 0.2, 0.6, 1.7], [2.2, -2.9, 0.0, 0.4, 1.5]], dtype=torch.float32)
    centres, half, angles = boxes3d_arrays(box, thickness=0.04)
    for b, c, hs, a in zip(box, centres, half, angles):
        # the four corners of the thin box's mid-plane (local x = 0), rotated by the angle about Z
        local = np.array([[0, -hs[1], -hs[2]], [0, hs[1], -hs[2]], [0, -hs[1], hs[2]], [0, hs[1], hs[2]]])
        corners = c + local @ rodrigues_z(a).T
        np.testing.assert_allclose(corners, hand_corners(b), atol=1e-6)
        assert hs[0] == pytest.approx(0.02)


def test_transition_recording(tmp_path, camera):
    images = smooth_images(N)
    transitions = [make_transition(t) for t in range(6)]  # two episodes of 4 steps: 0..3, 4..5
    steps = [10 * t for t in range(6)]
    with RerunLogger("run", tmp_path, env_indices=(0, 2), outline_samples=9, box_thickness=0.04) as logger:
        for td, step in zip(transitions, steps):
            logger.log_transition(td, camera, images, GT_BOXES, GT_VALID, step=step)
    rows = read_rrd(logger.path)
    assert len(RrdReader(logger.path).blueprints()) == 1

    for env in (0, 2):
        # IoU, reward, Q-values: one row per step with the given values, on the given steps
        iou = column(rows, f"/agent/env_{env}/iou", "Scalars:scalars")
        np.testing.assert_allclose([v[0] for v in iou], [float(td["iou"][env, 0]) for td in transitions], rtol=1e-7)
        assert timeline(rows, f"/agent/env_{env}/iou", "Scalars:scalars", "step") == steps
        assert timeline(rows, f"/agent/env_{env}/iou", "Scalars:scalars", "episode") == [0, 0, 0, 0, 1, 1]
        wall = timeline(rows, f"/agent/env_{env}/iou", "Scalars:scalars", "wall_time")
        assert wall == sorted(wall) and wall[0] >= 0
        reward = column(rows, f"/agent/env_{env}/reward", "Scalars:scalars")
        np.testing.assert_allclose([v[0] for v in reward], [float(td["next", "reward"][env, 0]) for td in transitions], rtol=1e-7)
        q = column(rows, f"/agent/env_{env}/q_values", "Scalars:scalars")
        np.testing.assert_allclose(q, [td["action_value"][env].tolist() for td in transitions], rtol=1e-6)
        assert column(rows, f"/agent/env_{env}/q_values", "SeriesLines:names") == [list(DEFAULT_ACTION_NAMES)]
        actions = column(rows, f"/agent/env_{env}/action", "TextLog:text")
        assert actions == [[DEFAULT_ACTION_NAMES[(2 * t + 1) % 9]] for t in range(6)]
        # the omnidirectional image once per episode, JPEG, close to the original
        blobs = column(rows, f"/image/env_{env}/image", "EncodedImage:blob")
        assert len(blobs) == 2
        assert column(rows, f"/image/env_{env}/image", "EncodedImage:media_type") == [["image/jpeg"]] * 2
        decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(bytes(blobs[0][0]), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.abs(decoded.astype(float) - images[env].permute(1, 2, 0).numpy()).mean() < 4
        episode_text = column(rows, f"/agent/env_{env}/episode", "TextLog:text")
        assert episode_text == [[f"episode 0 on image {env}"], [f"episode 1 on image {env + 10}"]]
        # a crop per step
        assert len(column(rows, f"/crop/env_{env}", "EncodedImage:blob")) == 6
    assert "/agent/env_1/iou" not in rows and "/image/env_1/image" not in rows

    # 3D boxes: centre at the middle of the rectangle, half sizes (thickness/2, w/2, h/2), rotation β about Z
    centres = column(rows, "/world/env_0/agent", "Boxes3D:centers")
    halves = column(rows, "/world/env_0/agent", "Boxes3D:half_sizes")
    rotations = column(rows, "/world/env_0/agent", "Boxes3D:rotation_axis_angles")
    assert len(centres) == len(halves) == len(rotations) == 6
    for td, c, hs, rot in zip(transitions, centres, halves, rotations):
        rho, beta, z, w, h = td["box"][0].tolist()
        np.testing.assert_allclose(c[0], [rho * math.cos(beta), rho * math.sin(beta), z + h / 2], atol=1e-6)
        np.testing.assert_allclose(hs[0], [0.02, w / 2, h / 2], atol=1e-6)
        np.testing.assert_allclose(rot[0]["axis"], [0, 0, 1])
        assert rot[0]["angle"] == pytest.approx(beta, abs=1e-6)
    gt3d = column(rows, "/world/env_0/ground_truth", "Boxes3D:centers")
    assert len(gt3d) == 2 and len(gt3d[0]) == 2  # two episodes, both people of env 0's image
    assert column(rows, "/world/env_0/ground_truth", "Points3D:labels")[0] == ["person 0", "person 1"]
    assert len(column(rows, "/world/env_2/ground_truth", "Clear:is_recursive")) == 2  # env 2 has nobody

    # distorted outlines, closed, in Rerun's image coordinates (pixel centres at +0.5)
    strips = column(rows, "/image/env_0/agent", "LineStrips2D:strips")
    assert len(strips) == 6
    for td, strip in zip(transitions, strips):
        loop = np.array(strip[0])
        assert loop.shape == (4 * 8 + 1, 2)
        np.testing.assert_allclose(loop[0], loop[-1])
        rho, beta, z, w, h = td["box"][0].tolist()
        u, v = hand_pixel(rho * math.cos(beta), rho * math.sin(beta), z)  # middle of the bottom edge
        np.testing.assert_allclose(loop[4], [u + 0.5, v + 0.5], atol=1e-3)
    labels = column(rows, "/image/env_0/agent", "Points2D:labels")
    assert labels[0] == [f"agent (IoU {float(transitions[0]['iou'][0, 0]):.2f})"]
    gt_strips = column(rows, "/image/env_0/ground_truth", "LineStrips2D:strips")
    assert len(gt_strips) == 2 and len(gt_strips[0]) == 2
    assert len(column(rows, "/image/env_0/target", "LineStrips2D:strips")) == 6
    crop_centres = column(rows, "/image/env_0/crop_bounds", "Boxes2D:centers")
    np.testing.assert_allclose(crop_centres[0], [[25.5, 28.5]])  # (10 + 40) / 2 + 0.5, (12 + 44) / 2 + 0.5

    # the path: one centre per step, plus the final box when the episode ends; reset per episode
    paths = column(rows, "/world/env_0/path", "LineStrips3D:strips")
    assert [len(p[0]) for p in paths] == [1, 2, 3, 4, 5, 1, 2]
    final = transitions[3]["next", "box"][0].tolist()
    np.testing.assert_allclose(paths[4][0][-1], [final[0] * math.cos(final[1]), final[0] * math.sin(final[1]), final[2] + final[4] / 2], atol=1e-6)

    # the camera: viewpoint and mirror axis down to the floor
    assert column(rows, "/world/camera/viewpoint", "Points3D:positions") == [[[0.0, 0.0, HEIGHT]]]
    np.testing.assert_allclose(column(rows, "/world/camera/mirror_axis", "Arrows3D:vectors"), [[[0.0, 0.0, -HEIGHT]]], atol=1e-6)
    # the floor grid grows to a whole metre beyond the scene: the farthest coordinate is a corner of
    # person 1 of env 0 (rho 2, beta -1, w 0.5): y = -2 sin 1 - 0.25 cos 1 ≈ -1.82 → lines at -2..2 m
    floors = column(rows, "/world/floor", "LineStrips3D:strips")
    last = np.array([p for strip in floors[-1] for p in strip])
    assert np.abs(last[:, :2]).max() == 2.0 and len(floors[-1]) == 2 * 5  # lines at -2..2 in x and in y


def test_throttling_and_inferred_episodes(tmp_path, camera):
    images = smooth_images(N)
    transitions = [make_transition(t) for t in range(8)]
    for td in transitions:  # infer episode starts from ("next", "done") only
        del td["step_count"]
    with RerunLogger("run", tmp_path, env_indices=None, max_envs=2, log_every=3) as logger:
        for td in transitions:
            logger.log_transition(td, camera, images, GT_BOXES, GT_VALID)
    rows = read_rrd(logger.path)
    logged = [0, 3, 6]  # every third transition
    assert timeline(rows, "/agent/env_1/iou", "Scalars:scalars", "step") == logged
    np.testing.assert_allclose([v[0] for v in column(rows, "/agent/env_1/iou", "Scalars:scalars")], [float(transitions[t]["iou"][1, 0]) for t in logged], rtol=1e-7)
    # episodes 0: t 0-3, 1: t 4-7; the second starts on a skipped step, its image comes at t 6
    assert timeline(rows, "/image/env_0/image", "EncodedImage:blob", "step") == [0, 6]
    assert timeline(rows, "/agent/env_0/iou", "Scalars:scalars", "episode") == [0, 0, 1]
    assert "/agent/env_2/iou" not in rows  # max_envs = 2


def test_update_eval_and_torchrl_interface(tmp_path):
    with RerunLogger("run", tmp_path) as logger:
        for step in range(5):
            logger.log_update(step, dqn_loss=torch.tensor(0.5 * step), classification_loss=0.1, mean_q=1.0 + step, temperature=2.0, lr=1e-4, replay_fill=step / 10)
        logger.log_eval({"avg_iou": 0.72, "eval/correct": torch.tensor([0.865])}, step=5)
        logger.log_metrics({"time/fps": torch.tensor(100.0)}, step=5)  # the base class's entry point
        logger.log_scalar("custom value", 3.0)
        logger.log_video("rollout", torch.rand(1, 4, 3, 8, 8), step=5)
        logger.log_histogram("q", [0.0, 0.0, 1.0, 1.0, 1.0, 2.0], step=5, bins=3)
        logger.log_hparams({"lr": 1e-4, "net": {"width": 64}})
    rows = read_rrd(logger.path)
    np.testing.assert_allclose([v[0] for v in column(rows, "/train/loss/dqn_loss", "Scalars:scalars")], [0, 0.5, 1.0, 1.5, 2.0])
    for path, legend in (("loss/classification_loss", "classification loss"), ("q/mean_q", "mean Q"),
                         ("schedule/temperature", "temperature"), ("optim/lr", "learning rate"), ("count/replay_fill", "replay fill")):
        assert len(column(rows, f"/train/{path}", "Scalars:scalars")) == 5
        assert column(rows, f"/train/{path}", "SeriesLines:names") == [[legend]]
    assert timeline(rows, "/train/q/mean_q", "Scalars:scalars", "step") == [0, 1, 2, 3, 4]
    assert column(rows, "/eval/iou/avg_iou", "Scalars:scalars") == [[0.72]]
    assert column(rows, "/eval/other/correct", "Scalars:scalars") == [[pytest.approx(0.865)]]  # not a metric name of omnidrl.evaluation
    assert column(rows, "/time/fps", "Scalars:scalars") == [[100.0]]
    assert timeline(rows, r"/custom\ value", "Scalars:scalars", "step") == [5]  # the last step set
    assert column(rows, r"/custom\ value", "SeriesLines:names") == [["custom value"]]
    assert timeline(rows, "/video/rollout", "EncodedImage:blob", "video_frame") == [0, 1, 2, 3]
    assert column(rows, "/histograms/q", "BarChart:values")[0][0]["buffer"] == [2, 3, 1]  # bins [0, 2/3), [2/3, 4/3), [4/3, 2]
    np.testing.assert_allclose(column(rows, "/histograms/q", "BarChart:abscissa")[0][0]["buffer"], [1 / 3, 1, 5 / 3])
    text = column(rows, "/hparams", "TextDocument:text")[0][0]
    assert "| `lr` | `0.0001` |" in text and "| `net.width` | `64` |" in text


def test_masked_q_values_are_logged_as_gaps(tmp_path, camera):
    """QValueActor gives an action forbidden by the env's mask the lowest float32: the plot gets a gap (NaN)."""
    td = make_transition(0)
    lowest = torch.finfo(torch.float32).min  # about -3.4e38
    values = td["action_value"].clone()
    values[0, 1], values[0, 8] = lowest, float("-inf")
    td["action_value"] = values
    with RerunLogger("run", tmp_path) as logger:
        logger.log_transition(td, camera, smooth_images(N), GT_BOXES, GT_VALID, step=0)
        logger.log_update(0, mean_q=lowest, dqn_loss=float("inf"), lr=1e-4)
        logger.log_scalar("train/custom", -1e38, step=0)
    rows = read_rrd(logger.path)
    q = np.array(column(rows, "/agent/env_0/q_values", "Scalars:scalars")[0], dtype=np.float64)
    assert q.shape == (9,) and not (q < -1e30).any()
    assert np.isnan(q[[1, 8]]).all()
    kept = [0, 2, 3, 4, 5, 6, 7]
    np.testing.assert_array_equal(q[kept], values[0, kept].double().numpy())
    for entity in ("/train/q/mean_q", "/train/loss/dqn_loss", "/train/custom"):
        assert math.isnan(column(rows, entity, "Scalars:scalars")[0][0])
    assert column(rows, "/train/optim/lr", "Scalars:scalars") == [[1e-4]]


# the plot groups of the default layout, written out here rather than read off the module
PLOT_GROUPS = ["train/loss", "train/accuracy", "train/schedule", "train/optim", "train/count", "train/q", "train/other",
               "eval/correct", "eval/iou", "eval/steps", "eval/error", "eval/count", "eval/speed", "eval/time",
               "eval/progress", "eval/precision", "eval/other"]


def _views(container):
    for item in container.contents:
        if isinstance(item, rrb.View):
            yield item
        else:
            yield from _views(item)


def test_each_scalar_group_lands_under_its_own_entity_path(tmp_path):
    with RerunLogger("run", tmp_path) as logger:
        logger.log_update(3, dqn_loss=0.5, margin_loss=0.2, classification_loss=0.7, cls_accuracy=0.9, expert_agreement=0.6,
                          temperature=1.5, epsilon=0.1, guided_probability=0.3, lr=1e-4, replay_fill=512, updates=40,
                          mean_q=2.5, grad_norm=3.0)
        logger.log_eval({"correct_pct": 86.5, "avg_iou": 0.7, "avg_steps": 12.0, "rmse_rho": 0.1, "std_beta": 0.05,
                         "images": 30.0, "detections": 28.0, "detections_per_s": 50.0, "eval_seconds": 2.0,
                         "train_steps": 1000, "ap50": 0.8, "novel": 1.0, "eval/correct/top1": 0.5}, step=3)
    rows = read_rrd(logger.path)
    expected = {
        "/train/loss/dqn_loss": (0.5, "DQN loss"), "/train/loss/margin_loss": (0.2, "margin loss"),
        "/train/loss/classification_loss": (0.7, "classification loss"),
        "/train/accuracy/cls_accuracy": (0.9, "classifier accuracy"), "/train/accuracy/expert_agreement": (0.6, "expert agreement"),
        "/train/schedule/temperature": (1.5, "temperature"), "/train/schedule/epsilon": (0.1, "epsilon"),
        "/train/schedule/guided_probability": (0.3, "guided-exploration probability"),
        "/train/optim/lr": (1e-4, "learning rate"), "/train/count/replay_fill": (512, "replay fill"),
        "/train/count/updates": (40, "updates"), "/train/q/mean_q": (2.5, "mean Q"), "/train/other/grad_norm": (3.0, "grad_norm"),
        "/eval/correct/correct_pct": (86.5, "correct %"), "/eval/iou/avg_iou": (0.7, "mean IoU"),
        "/eval/steps/avg_steps": (12.0, "steps per image"), "/eval/error/rmse_rho": (0.1, "RMSE ρ (m)"),
        "/eval/error/std_beta": (0.05, "std β (rad)"), "/eval/count/images": (30, "images"),
        "/eval/count/detections": (28, "detections"), "/eval/speed/detections_per_s": (50, "images per second"),
        "/eval/time/eval_seconds": (2, "evaluation (s)"), "/eval/progress/train_steps": (1000, "training steps"),
        "/eval/precision/ap50": (0.8, "AP50"), "/eval/other/novel": (1.0, "novel"), "/eval/correct/top1": (0.5, "top1"),
    }
    scalars = {entity: column(rows, entity, "Scalars:scalars") for entity in rows}
    assert {entity for entity, values in scalars.items() if values} == set(expected)
    for entity, (value, legend) in expected.items():
        assert scalars[entity] == [[pytest.approx(value)]]
        assert timeline(rows, entity, "Scalars:scalars", "step") == [3]
        assert column(rows, entity, "SeriesLines:names") == [[legend]]
        # exactly one plot of the default layout shows it, the one of its group
        origins = [str(v.origin).strip("/") for v in _views(default_blueprint().root_container) if isinstance(v, rrb.TimeSeriesView)]
        showing = [o for o in origins if entity.strip("/") == o or entity.strip("/").startswith(o + "/")]
        assert showing == ["/".join(entity.strip("/").split("/")[:2])]


def test_the_blueprints_give_each_plot_group_one_view_and_frame_the_room():
    views = list(_views(default_blueprint(2).root_container))
    plots = [str(v.origin).strip("/") for v in views if isinstance(v, rrb.TimeSeriesView)]
    assert sorted(p for p in plots if p.split("/")[0] in ("train", "eval")) == sorted(PLOT_GROUPS)  # one view each, no mixed plot
    assert {"agent/env_2/iou", "agent/env_2/reward", "agent/env_2/q_values"} <= set(plots)  # IoU (0-1) apart from the reward
    for blueprint in (default_blueprint(2, room_radius=3.0), detection_blueprint(room_radius=3.0)):
        (room,) = [v for v in _views(blueprint.root_container) if isinstance(v, rrb.Spatial3DView)]
        eye = room.properties["EyeControls3D"]
        position, target = (np.array(x.as_arrow_array().to_pylist()[0]) for x in (eye.position, eye.look_target))
        # the eye looks down at the room's centre from above it, a few room radii away (not from the origin)
        assert np.abs(target[:2]).max() < 1e-9 and 0 <= target[2] <= 2
        assert position[2] > target[2] and 3.0 < np.linalg.norm(position - target) < 4 * 3.0
        assert room.properties["LineGrid3D"].visible.as_arrow_array().to_pylist() == [False]  # the logged floor grid only


def test_a_target_on_a_person_is_drawn_apart_from_it_with_labels_apart(tmp_path, camera):
    person = GT_BOXES[0, 0]  # person 0 of env 0: rho 1.5, beta 0.8, z 0, w 0.6, h 1.7
    td = make_transition(0)
    td["box"][0] = person  # agent, target and ground truth coincide
    td["target_box"][0] = person
    with RerunLogger("run", tmp_path, box_thickness=0.02) as logger:
        logger.log_transition(td, camera, smooth_images(N), GT_BOXES, GT_VALID, step=0)
    rows = read_rrd(logger.path)

    def one(entity, component):
        return column(rows, entity, component)[0]

    # image: the same outline, the target a wider band of another colour, drawn under the ground truth
    np.testing.assert_allclose(one("/image/env_0/target", "LineStrips2D:strips")[0], one("/image/env_0/ground_truth", "LineStrips2D:strips")[0])
    gt_radius, target_radius = (one(f"/image/env_0/{n}", "LineStrips2D:radii")[0] for n in ("ground_truth", "target"))
    assert gt_radius < 0 and target_radius < 0 and -target_radius >= 3 * -gt_radius  # UI points: wider on screen at any zoom
    assert one("/image/env_0/target", "LineStrips2D:draw_order") < one("/image/env_0/ground_truth", "LineStrips2D:draw_order")
    assert one("/image/env_0/target", "LineStrips2D:colors") != one("/image/env_0/ground_truth", "LineStrips2D:colors")
    # 3D: the target box encloses the person 5 cm out on every side, same centre and rotation, another colour
    rho, beta, z, w, h = person.tolist()
    x, y, tx, ty = rho * math.cos(beta), rho * math.sin(beta), -math.sin(beta), math.cos(beta)
    for name, half in (("ground_truth", [0.01, 0.3, 0.85]), ("target", [0.06, 0.35, 0.9])):
        np.testing.assert_allclose(one(f"/world/env_0/{name}", "Boxes3D:centers")[0], [x, y, z + h / 2], atol=1e-6)
        np.testing.assert_allclose(one(f"/world/env_0/{name}", "Boxes3D:half_sizes")[0], half, atol=1e-6)
        assert one(f"/world/env_0/{name}", "Boxes3D:rotation_axis_angles")[0]["angle"] == pytest.approx(beta, abs=1e-6)
    assert one("/world/env_0/target", "Boxes3D:colors") != one("/world/env_0/ground_truth", "Boxes3D:colors")

    # labels: the person's at its feet, the target's at its head, the agent's at the middle of its beta+ side
    feet, head, side = (x, y, z), (x, y, z + h), (x + w / 2 * tx, y + w / 2 * ty, z + h / 2)
    pins = {}
    for name, point in (("ground_truth", feet), ("target", head), ("agent", side)):
        pins[name] = np.array(one(f"/image/env_0/{name}", "Points2D:positions")[0])
        np.testing.assert_allclose(pins[name], np.array(hand_pixel(*point)) + 0.5, atol=1e-3)
    assert one("/image/env_0/target", "Points2D:labels") == ["target"]
    tall = np.linalg.norm(pins["target"] - pins["ground_truth"])  # the person's height in the image
    assert tall > 10
    for a, b in (("ground_truth", "agent"), ("target", "agent")):  # the side's middle: half a height from each end
        assert np.linalg.norm(pins[a] - pins[b]) > 0.3 * tall
    # in 3D at the same anchors, the target's on the enlarged box (5 cm higher)
    for name, point in (("ground_truth", feet), ("target", (x, y, z + h + 0.05)), ("agent", side)):
        np.testing.assert_allclose(one(f"/world/env_0/{name}", "Points3D:positions")[0], point, atol=1e-6)
    assert one("/world/env_0/ground_truth", "Points3D:labels") == ["person 0", "person 1"]


def test_detections_and_their_ground_truth_are_labelled_apart(tmp_path, camera):
    box = GT_BOXES[0, :1]
    with RerunLogger("detect", tmp_path, floor_half_extent=3.0) as logger:
        logger.log_detections(0, smooth_images(1)[0], camera, box, [0.9], name="frame.png", gt_boxes=box)
    rows = read_rrd(logger.path)
    rho, beta, z, w, h = box[0].tolist()
    x, y = rho * math.cos(beta), rho * math.sin(beta)
    np.testing.assert_allclose(column(rows, "/world/detect/detections", "Points3D:positions")[0], [[x, y, z + h]], atol=1e-6)
    np.testing.assert_allclose(column(rows, "/world/detect/ground_truth", "Points3D:positions")[0], [[x, y, z]], atol=1e-6)
    assert column(rows, "/world/detect/detections", "Points3D:labels") == [["person 0 (0.90)"]]
    assert column(rows, "/world/detect/positions", "Points3D:labels") == []  # the box carries the label
    assert timeline(rows, "/world/camera/viewpoint", "Points3D:positions", "frame") == [0]  # shown on the frame timeline
    floors = column(rows, "/world/floor", "LineStrips3D:strips")  # a fixed extent: one grid, lines at -3..3 m
    assert len(floors) == 1 and len(floors[0]) == 2 * 7 and np.abs(np.array(floors[0])).max() == 3.0


def test_exception_inside_with_leaves_a_readable_file(tmp_path, camera):
    images = smooth_images(N)
    with pytest.raises(ZeroDivisionError):
        with RerunLogger("run", tmp_path) as logger:
            for t in range(3):
                logger.log_transition(make_transition(t), camera, images, GT_BOXES, GT_VALID, step=t)
            1 / 0
    assert "closed=True" in repr(logger)
    with pytest.raises(RuntimeError, match="closed"):
        logger.log_scalar("train/x", 1.0)
    rows = read_rrd(logger.path)
    assert len(column(rows, "/agent/env_0/iou", "Scalars:scalars")) == 3
    RrdReader(logger.path).store()  # the footer was written: random access works


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
@pytest.mark.parametrize("ending", ["hard kill", "exit without close"])
def test_file_survives_the_end_of_the_process(tmp_path, ending):
    # a hard kill skips close and atexit: what the regular flushes wrote must read back;
    # a plain exit without close goes through the atexit hook, which writes the footer
    last_line = "os._exit(3)" if ending == "hard kill" else "raise SystemExit(3)"
    script = textwrap.dedent(
        f"""
        import os
        from omnidrl.logging import RerunLogger
        logger = RerunLogger("run", {str(tmp_path)!r}, flush_every_s=0.0 if {ending == "hard kill"} else None)
        for step in range(7):
            logger.log_update(step, dqn_loss=float(step))
        {last_line}
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert result.returncode == 3, result.stderr.decode()
    path = tmp_path / "run" / "recording.rrd"
    rows = read_rrd(path)
    np.testing.assert_allclose([v[0] for v in column(rows, "/train/loss/dqn_loss", "Scalars:scalars")], range(7))
    if ending == "exit without close":
        RrdReader(path).store()  # the footer is there


def test_two_recordings_without_cross_talk(tmp_path):
    first = RerunLogger("first", tmp_path)
    first.log_scalar("train/a", 1.0, step=0)
    second = RerunLogger("second", tmp_path)
    second.log_scalar("train/b", 2.0, step=0)
    first.log_scalar("train/a", 3.0, step=1)
    first.close()
    second.log_scalar("train/b", 4.0, step=1)
    second.close()
    third = RerunLogger("third", tmp_path)  # one after the other
    third.log_scalar("train/c", 5.0, step=0)
    third.close()
    a, b, c = (read_rrd(tmp_path / name / "recording.rrd") for name in ("first", "second", "third"))
    assert column(a, "/train/a", "Scalars:scalars") == [[1.0], [3.0]] and "/train/b" not in a
    assert column(b, "/train/b", "Scalars:scalars") == [[2.0], [4.0]] and "/train/a" not in b
    assert column(c, "/train/c", "Scalars:scalars") == [[5.0]] and "/train/a" not in c and "/train/b" not in c
    ids = {RrdReader(tmp_path / n / "recording.rrd").recordings()[0].recording_id for n in ("first", "second", "third")}
    assert len(ids) == 3
    assert rr.get_global_data_recording() is None  # the global recording is left alone


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def saving_server(tmp_path):
    """A `rerun` process that serves gRPC on a free port and saves what it receives."""
    exe = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun executable is not installed")
    port, out = _free_port(), tmp_path / "server.rrd"
    env = dict(os.environ, RERUN_APP_ONLY="true")
    # its own process group: the `rerun` entry point starts the real server as a child, which must go too
    proc = subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(port), "--save", str(out)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if time.monotonic() > deadline or proc.poll() is not None:
                pytest.skip("the rerun server did not start")
            time.sleep(0.05)
        yield port, out
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        proc.wait(timeout=30)


def _wait_for_rows(path: Path, entity: str, count: int) -> dict:
    deadline = time.monotonic() + 20
    while True:
        try:
            rows = read_rrd(path)
            if len(column(rows, entity, "Scalars:scalars")) >= count or time.monotonic() > deadline:
                return rows
        except Exception:
            if time.monotonic() > deadline:
                raise
        time.sleep(0.1)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_connect_streams_to_a_server_and_keeps_the_file(tmp_path, saving_server):
    port, served = saving_server
    with RerunLogger("run", tmp_path, connect=f"rerun+http://127.0.0.1:{port}/proxy") as logger:
        for step in range(4):
            logger.log_scalar("train/x", float(step), step=step)
    for path in (logger.path, served):
        rows = _wait_for_rows(path, "/train/x", 4)
        assert column(rows, "/train/x", "Scalars:scalars") == [[0.0], [1.0], [2.0], [3.0]]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_spawn_starts_a_viewer_and_streams_to_it(tmp_path, saving_server, monkeypatch):
    port, served = saving_server
    calls = []
    monkeypatch.setattr(rr, "spawn", lambda **kwargs: calls.append(kwargs))  # the server stands in for the viewer
    with RerunLogger("run", tmp_path, spawn=True, port=port) as logger:
        logger.log_scalar("train/y", 7.0, step=0)
    assert calls and calls[0]["port"] == port and calls[0]["connect"] is False
    assert column(_wait_for_rows(served, "/train/y", 1), "/train/y", "Scalars:scalars") == [[7.0]]


def test_log_env_step_reads_the_env(tmp_path, camera):
    class Env:
        pass

    env = Env()
    env.camera, env.images, env.gt_boxes, env.gt_valid = camera, smooth_images(N), GT_BOXES, GT_VALID
    td = make_transition(0)
    with RerunLogger("run", tmp_path) as logger:
        logger.log_env_step(env, td, step=3)
        del env.gt_valid
        with pytest.raises(TypeError, match="gt_valid"):
            logger.log_env_step(env, td)
    rows = read_rrd(logger.path)
    assert column(rows, "/agent/env_0/iou", "Scalars:scalars") == [[pytest.approx(float(td["iou"][0, 0]))]]


def test_invalid_inputs_raise_clear_errors(tmp_path, camera):
    images = smooth_images(N)
    with pytest.raises(ValueError, match="log_every"):
        RerunLogger("run", tmp_path, log_every=0)
    with pytest.raises(ValueError, match="connect"):
        RerunLogger("run", tmp_path, connect="http://localhost:9876")
    with pytest.raises(ValueError, match="exp_name"):
        RerunLogger("a/b", tmp_path)
    with RerunLogger("run", tmp_path) as logger:
        td = make_transition(0)
        del td["iou"]
        with pytest.raises(KeyError, match="iou"):
            logger.log_transition(td, camera, images, GT_BOXES, GT_VALID)
        td = make_transition(0)
        td["box"] = torch.zeros(N, 4)
        with pytest.raises(ValueError, match="box"):
            logger.log_transition(td, camera, images, GT_BOXES, GT_VALID)
        with pytest.raises(ValueError, match="image_size"):
            logger.log_transition(make_transition(0), camera, images[..., :50], GT_BOXES, GT_VALID)
        with pytest.raises(ValueError, match="gt_valid"):
            logger.log_transition(make_transition(0), camera, images, GT_BOXES, GT_VALID.int())
        with pytest.raises(IndexError, match="env_indices"):
            logger.log_transition(make_transition(0), camera, images, GT_BOXES, GT_VALID, env_indices=(5,))
        with pytest.raises(ValueError, match="new_episode_mask"):
            logger.log_transition(make_transition(0), camera, images, GT_BOXES, GT_VALID, new_episode_mask=torch.ones(2, dtype=torch.bool))
        with pytest.raises(TypeError, match="train/x"):
            logger.log_scalar("train/x", "high")
        with pytest.raises(ValueError, match="video"):
            logger.log_video("v", torch.zeros(4, 4, 8, 8))


def test_a_real_environment_rollout_is_recorded_as_the_env_reports_it(tmp_path, camera):
    """IoU and 3D agent box read back from the file equal what OmniDetectionEnv reported."""
    from torchrl.envs.utils import step_mdp

    from omnidrl.envs import OmniDetectionEnv
    from omnidrl.envs.oracle import GreedyIoUPolicy

    images = smooth_images(2)
    gt = torch.tensor([[[1.5, 0.8, 0.0, 0.6, 1.7]], [[2.0, -1.0, 0.0, 0.5, 1.6]]])
    env = OmniDetectionEnv(camera, images, gt, torch.ones(2, 1, dtype=torch.bool), num_envs=2, crop_size=32,
                           mode="eval", start_size=(1.2, 1.8))
    policy = GreedyIoUPolicy(env)
    td = env.reset()
    ious, boxes = [], []
    with RerunLogger("real", tmp_path) as logger:
        for t in range(6):
            td = env.step(policy(td))
            logger.log_env_step(env, td, step=t)
            ious.append(float(td["iou"][0, 0]))
            boxes.append(td["box"][0].clone())
            td = step_mdp(td)
            if bool(td["done"].any()):
                break
    rows = read_rrd(logger.path)
    logged = [v[0] for v in column(rows, "/agent/env_0/iou", "Scalars:scalars")]
    assert logged == pytest.approx(ious, abs=1e-6)
    centres = column(rows, "/world/env_0/agent", "Boxes3D:centers")
    assert len(centres) == len(boxes)
    for c, box in zip(centres, boxes):
        rho, beta, z, w, h = box.tolist()
        assert c[0] == pytest.approx([rho * math.cos(beta), rho * math.sin(beta), z + h / 2], abs=1e-5)


def test_pixel_rectangles_of_the_image_domain_env_are_recorded(tmp_path, camera):
    """ImageBoxEnv (no world boxes): rectangles become Boxes2D with the env's centre and size, no 3D path."""
    from torchrl.envs.utils import step_mdp

    from omnidrl.envs.image_box import ImageBoxEnv
    from omnidrl.envs.oracle import GreedyIoUPolicy

    gt = torch.tensor([[[1.5, 0.8, 0.0, 0.6, 1.7]]])
    env = ImageBoxEnv.distorted(camera, smooth_images(1), gt, torch.ones(1, 1, dtype=torch.bool), num_envs=1,
                                crop_size=32, mode="eval", mask_scale=2)
    policy = GreedyIoUPolicy(env)
    td = env.reset()
    boxes, ious = [], []
    with RerunLogger("pixels", tmp_path, action_names=env.action_names) as logger:
        for t in range(3):
            td = env.step(policy(td))
            logger.log_env_step(env, td, step=t)
            boxes.append(td["box"][0].clone())
            ious.append(float(td["iou"][0, 0]))
            td = step_mdp(td)
    rows = read_rrd(logger.path)
    assert [v[0] for v in column(rows, "/agent/env_0/iou", "Scalars:scalars")] == pytest.approx(ious, abs=1e-6)
    centres = column(rows, "/image/env_0/agent", "Boxes2D:centers")
    halves = column(rows, "/image/env_0/agent", "Boxes2D:half_sizes")
    assert len(centres) == len(boxes) == len(halves)
    for c, h, box in zip(centres, halves, boxes):
        x, y, w, hh = box.tolist()
        assert c[0] == pytest.approx([x + PIXEL_OFFSET, y + PIXEL_OFFSET], abs=1e-4)
        assert h[0] == pytest.approx([w / 2, hh / 2], abs=1e-4)
    assert "/world/env_0/path" not in rows and "/world/env_0/agent" not in rows


def _time_series(container) -> dict[str, rrb.TimeSeriesView]:
    """The blueprint's time-series views by name."""
    out = {}
    for child in getattr(container, "contents", None) or []:
        out.update(_time_series(child))
    if isinstance(container, rrb.TimeSeriesView):
        out[container.name] = container
    return out


def test_the_learning_rate_plot_is_ranged_by_the_first_rate(tmp_path):
    """The default layout is sent again once, with the learning-rate plot from 0 to 1.5 times the first rate logged
    (Rerun would draw a constant 2.5e-4 flat at 0 on a −1…1 axis); a layout of the user's own is left alone."""
    with RerunLogger("run", tmp_path) as logger:
        first = logger.blueprint
        assert "ScalarAxis" not in _time_series(first.root_container)["learning rate"].properties
        logger.log_update(0, dqn_loss=1.0)
        assert logger.blueprint is first  # no rate yet
        logger.log_update(1, dqn_loss=1.0, lr=torch.tensor(2.5e-4))
        ranged = logger.blueprint
        axis = _time_series(ranged.root_container)["learning rate"].properties["ScalarAxis"]
        assert np.allclose(np.asarray(axis.range.as_arrow_array().to_pylist()), [[0.0, 3.75e-4]])
        logger.log_update(2, dqn_loss=1.0, lr=1e-4)
        assert logger.blueprint is ranged  # once
    own = default_blueprint(0)
    with RerunLogger("mine", tmp_path, blueprint=own) as logger:
        logger.log_update(0, lr=2.5e-4)
        assert logger.blueprint is own
