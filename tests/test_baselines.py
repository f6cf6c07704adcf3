"""The HOG and exhaustive-search baselines: rectangle-to-box rules, the detector's window count,
the grid and the search, the metrics on hand-built detections, and both recipes in smoke mode."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from omnidrl.baselines import (
    BoxLimits,
    ExhaustiveSearch,
    GridSpec,
    HOGBaseline,
    HOGSettings,
    baseline_metrics,
    box_from_pixels,
    exhaustive_grid,
    exhaustive_search,
    hog_detect,
    hog_window_count,
    image_rect_to_box,
    match_people,
    panorama_rect_to_box,
    square_panorama,
)
from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.data.unwarp import Unwarper
from omnidrl.geometry import box_iou, box_outline
from omnidrl.agent import Agent, extra_dim
from omnidrl.config import get_preset
from omnidrl.envs import make_env
from omnidrl.modules import DQNNet, MultiTaskNet

HEIGHT = 1.3  # the viewpoint above the floor, metres
RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def make_camera(size: int = 160, focal: float = 50.0, xi: float = 0.9, distortion=(0.0, 0.0, 0.0, 0.0)) -> UnifiedCamera:
    c = (size - 1) / 2
    return UnifiedCamera.from_opencv([[focal, 0.0, c], [0.0, focal, c], [0.0, 0.0, 1.0]], distortion, xi, (size, size), look_down_pose(HEIGHT))


BOXES = torch.tensor(
    [
        [2.0, 0.3, 0.0, 0.5, 1.7],  # a person
        [1.0, -2.0, 0.0, 0.6, 1.9],  # close: head above the viewpoint
        [3.5, 3.1, 0.0, 0.4, 1.6],  # across the seam β = ±π
        [1.5, 1.2, 0.0, 1.4, 1.0],  # wide and low: its top is below the viewpoint
    ],
    dtype=torch.float64,
)


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------------- rectangle -> world box
def test_panorama_rect_inverts_box_to_panorama():
    uw = Unwarper(make_camera(), width=512, height=128)
    rect = uw.box_to_panorama(BOXES)
    box, valid = panorama_rect_to_box(uw, rect)
    assert valid.all()
    torch.testing.assert_close(box, BOXES, rtol=0, atol=1e-9)


def test_panorama_rect_hand_derived():
    # elevation ±45°: ζ = 1 − 2 (v + 0.5) / 90, β = π − 2π (u + 0.5) / 360 (one degree a column)
    uw = Unwarper(make_camera(), width=360, height=90, elevation=(-math.pi / 4, math.pi / 4))
    v_of = lambda zeta: 45 * (1 - zeta) - 0.5  # noqa: E731
    # columns 170..189 entirely: β from +10° (left) to −10°; feet at ζ = −0.65, head at ζ = 0.25
    rect = torch.tensor([169.5, v_of(0.25), 189.5, v_of(-0.65)], dtype=torch.float64)
    box, valid = panorama_rect_to_box(uw, rect)
    rho = HEIGHT / 0.65  # feet on the floor: 1.3 m below the viewpoint at ζ = −0.65
    expected = torch.tensor([rho, 0.0, 0.0, 2 * rho * math.tan(math.radians(10)), HEIGHT + 0.25 * rho], dtype=torch.float64)
    assert bool(valid)
    torch.testing.assert_close(box, expected, rtol=0, atol=1e-9)
    # head below the viewpoint: the highest points are the top corners, at ρ / cos(Δβ / 2)
    rect = torch.tensor([169.5, v_of(-0.1), 189.5, v_of(-0.65)], dtype=torch.float64)
    box, _ = panorama_rect_to_box(uw, rect)
    assert box[4].item() == pytest.approx(HEIGHT - 0.1 * rho / math.cos(math.radians(10)), abs=1e-9)


def test_rectangles_that_fit_no_box_are_refused():
    uw = Unwarper(make_camera(), width=360, height=90, elevation=(-math.pi / 4, math.pi / 4))
    above = torch.tensor([100.0, 5.0, 120.0, 40.0], dtype=torch.float64)  # bottom row above the horizon (ζ > 0)
    too_wide = torch.tensor([0.0, 50.0, 200.0, 80.0], dtype=torch.float64)  # 200° of azimuth
    _, valid = panorama_rect_to_box(uw, torch.stack((above, too_wide)))
    assert not valid.any()
    cam = make_camera()
    around_centre = torch.tensor([60.0, 60.0, 100.0, 100.0], dtype=torch.float64)  # holds the image of the axis
    _, valid = image_rect_to_box(cam, around_centre)
    assert not bool(valid)


@pytest.mark.parametrize("distortion", [(0.0, 0.0, 0.0, 0.0), (-0.05, 0.01, 1e-3, -1e-3)])
def test_box_from_pixels_recovers_a_box_from_its_outline(distortion):
    # the outline holds the box's extreme directions: the side edges (azimuth), the bottom
    # edge's centre (lowest; 17 samples per edge include it) and the top centre or corners
    cam = make_camera(distortion=distortion)
    box, valid = box_from_pixels(cam, box_outline(cam, BOXES, 17))
    assert valid.all()
    torch.testing.assert_close(box, BOXES, rtol=0, atol=1e-6)


def test_image_rect_hand_derived():
    # a rectangle on the distorted image straddling the vertical above the centre (β = π/2):
    # its nearest point to the centre is its bottom-edge middle (the feet), its farthest its
    # top corners (the head), its widest azimuths its bottom corners
    f, xi = 50.0, 0.9
    cam = make_camera(focal=f, xi=xi)
    c = 79.5
    a, v0, v1 = 6.0, 20.0, 55.0
    rect = torch.tensor([c - a, v0, c + a, v1], dtype=torch.float64)

    def zeta(r: float) -> float:
        # unified model, no distortion: m = r / f lifts to the sphere point (λ m, λ − ξ),
        # λ = (ξ + √(1 + (1 − ξ²) m²)) / (m² + 1); camera z points down
        m = r / f
        lam = (xi + math.sqrt(1 + (1 - xi * xi) * m * m)) / (m * m + 1)
        return -(lam - xi) / (lam * m)

    rho = HEIGHT / -zeta(c - v1)
    span = 2 * math.atan(a / (c - v1))
    top = zeta(math.hypot(a, c - v0))
    h = HEIGHT + top * (rho if top >= 0 else rho / math.cos(span / 2))
    expected = torch.tensor([rho, math.pi / 2, 0.0, 2 * rho * math.tan(span / 2), h], dtype=torch.float64)
    box, valid = image_rect_to_box(cam, rect)
    assert bool(valid)
    torch.testing.assert_close(box, expected, rtol=0, atol=1e-9)


def test_square_panorama_has_square_pixels():
    uw = square_panorama(make_camera(), width=1024)
    lo, hi = uw.elevation
    per_column = 2 * math.pi / uw.width  # metres of the unit cylinder per column
    per_row = (math.tan(hi) - math.tan(lo)) / uw.height
    assert per_row == pytest.approx(per_column, rel=2e-3)


# ---------------------------------------------------------------------- HOG
@pytest.mark.parametrize(
    "size, settings",
    [((200, 300), HOGSettings()), ((333, 257), HOGSettings(padding=(0, 0))), ((150, 200), HOGSettings(win_stride=(4, 4), padding=(5, 3), scale=1.2))],
)
def test_hog_window_count_matches_opencv(size, settings):
    # with every window a hit and no grouping, detectMultiScale returns one rectangle per window scored
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    img = np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    rects, _ = hog.detectMultiScale(img, hitThreshold=-1e9, winStride=settings.win_stride, padding=settings.padding,
                                    scale=settings.scale, groupThreshold=0)
    assert hog_window_count(size, settings) == len(rects)


def test_hog_detect_margins_and_small_images():
    img = np.random.default_rng(1).integers(0, 255, (200, 120, 3), dtype=np.uint8)
    loose = HOGSettings(hit_threshold=-1e9, group_threshold=0, margin=(0.0, 0.0), padding=(0, 0), scale=2.0)
    rects, scores = hog_detect(img, loose)
    assert rects.shape == (len(scores), 4) and len(scores) == hog_window_count((120, 200), loose)
    # a window over columns x..x+63 spans x−0.5..x+63.5; the margins trim 16 of 64 and 16 of 128 pixels
    trimmed, _ = hog_detect(img, HOGSettings(hit_threshold=-1e9, group_threshold=0, padding=(0, 0), scale=2.0))
    np.testing.assert_allclose(trimmed[:, 2] - trimmed[:, 0], (rects[:, 2] - rects[:, 0]) * 0.5)
    np.testing.assert_allclose(trimmed[:, 3] - trimmed[:, 1], (rects[:, 3] - rects[:, 1]) * 0.75)
    assert np.all(rects[:, 2] - rects[:, 0] >= 64)
    tiny = hog_detect(np.zeros((40, 30, 3), np.uint8), HOGSettings(padding=(0, 0)))
    assert tiny[0].shape == (0, 4)


def test_rotated_mode_turns_each_sector_upright():
    cam = make_camera(size=320, focal=100.0)
    hog = HOGBaseline(cam, "rotated", rotations=6)
    c = 159.5
    for k, (m, inv) in enumerate(hog._turns):
        psi = 2 * math.pi * k / 6  # the sector's direction, counter-clockwise in the displayed image
        p = np.array([c + 100 * math.cos(psi), c - 100 * math.sin(psi)])
        q = m[:, :2] @ p + m[:, 2]
        np.testing.assert_allclose(q, [c, c - 100], atol=1e-9)  # straight above the centre: upright
        np.testing.assert_allclose(inv[:, :2] @ q + inv[:, 2], p, atol=1e-9)


@pytest.fixture(scope="module")
def rendered():
    from omnidrl.data.render import SceneRenderer, synthetic_camera

    cam = synthetic_camera(640)
    scene = SceneRenderer(cam).render(921)
    return cam, np.ascontiguousarray(scene.image.permute(1, 2, 0).numpy()), scene


@pytest.mark.parametrize("mode, options", [("panorama", dict(panorama_width=1024)), ("distorted", {}), ("rotated", dict(rotations=4))])
def test_hog_on_a_rendered_scene(rendered, mode, options):
    cam, image, scene = rendered
    limits = BoxLimits()
    det = HOGBaseline(cam, mode, **options).detect(image)
    assert det.windows > 0 and det.boxes.shape[1:] == (5,) and det.scores.shape == det.boxes.shape[:1]
    if mode == "panorama":
        assert det.unwarp_s > 0
    if det.box is not None:
        assert bool(limits.contains(det.boxes).all())
        assert (det.boxes[:, 2] == 0).all() and (det.boxes[:, 1].abs() <= math.pi).all()
        assert det.score == pytest.approx(float(det.scores.max()))
    if mode == "panorama":  # this scene's pedestrian is found, and the box overlaps it
        assert det.box is not None
        person = torch.tensor(scene.people[0].box, dtype=torch.float64)
        assert box_iou(cam, det.box, person).item() > 0.3


def test_hog_window_count_of_panorama_mode(rendered):
    cam, image, _ = rendered
    hog = HOGBaseline(cam, "panorama", panorama_width=1024)
    tiled = (hog.unwarper.width + hog.wrap, hog.unwarper.height)
    assert hog.detect(image).windows == hog_window_count(tiled, hog.settings)


# ---------------------------------------------------------------------- exhaustive search
def test_grid_size_and_coverage():
    spec = GridSpec(rho=(1.0, 2.0), rho_ratio=2.0, sizes=((0.5, 1.7),), beta_step=0.5)
    grid = exhaustive_grid(spec)
    # ρ = 1: angular width 2 atan(0.25) = 0.4900 rad, step ≤ 0.2450 → ⌈2π / 0.2450⌉ = 26 azimuths;
    # ρ = 2: 2 atan(0.125) = 0.2487 rad → ⌈2π / 0.1244⌉ = 51
    assert grid.shape == (26 + 51, 5)
    assert grid[:, 0].unique().tolist() == [1.0, 2.0]
    for rho, n in ((1.0, 26), (2.0, 51)):
        beta = torch.sort(grid[grid[:, 0] == rho, 1]).values
        gaps = torch.diff(torch.cat((beta, beta[:1] + 2 * math.pi)))
        torch.testing.assert_close(gaps, torch.full((n,), 2 * math.pi / n, dtype=torch.float64))
        assert gaps.max() <= 0.5 * 2 * math.atan(0.5 / (2 * rho))
    default = exhaustive_grid()
    assert default[:, 0].min() == pytest.approx(0.6) and default[:, 0].max() == pytest.approx(4.5)
    assert len(torch.unique(default[:, 0])) == math.ceil(math.log(4.5 / 0.6) / math.log(1.1)) + 1
    with pytest.raises(ValueError, match="rho_ratio"):
        GridSpec(rho_ratio=1.0)


def test_search_returns_the_best_box_of_a_known_scorer():
    grid = exhaustive_grid(GridSpec(rho=(1.0, 3.0), rho_ratio=1.3, sizes=((0.4, 1.6), (0.6, 1.8)), beta_step=0.6))
    target = torch.tensor([2.2, -2.9, 0.0, 0.55, 1.75], dtype=torch.float64)

    def distance(boxes: torch.Tensor) -> torch.Tensor:
        d_beta = torch.atan2(torch.sin(boxes[:, 1] - target[1]), torch.cos(boxes[:, 1] - target[1]))
        return (boxes[:, 0] - target[0]) ** 2 + d_beta**2 + (boxes[:, 3:] - target[3:]).pow(2).sum(-1)

    calls = []
    k, scores = exhaustive_search(lambda b: (calls.append(len(b)), -distance(b))[1], grid, batch_size=37)
    assert k == int(torch.argmin(distance(grid))) and sum(calls) == len(grid) and max(calls) == 37
    torch.testing.assert_close(scores, -distance(grid))
    # scored by the true IoU with a person, the search returns the grid box overlapping it most
    cam = make_camera()
    k, scores = exhaustive_search(lambda b: box_iou(cam, b, target), grid, batch_size=64)
    ious = torch.stack([box_iou(cam, g, target) for g in grid])
    assert k == int(torch.argmax(ious)) and scores[k] == pytest.approx(float(ious.max()))




@pytest.fixture(scope="module")
def tiny(tmp_path_factory, write_tiny_dataset):
    from omnidrl.data import get_dataset

    root = write_tiny_dataset(tmp_path_factory.mktemp("baselines") / "tiny", train=2)
    return root, get_dataset(root).split("test")


@pytest.mark.parametrize("kind", ["omni", "image"])
def test_make_env_takes_the_presets_reward_iou(tiny, kind):
    _, test_set = tiny
    for value, expected in ((0.0, 0.6), (0.7, 0.7)):  # 0: the env's tau
        env = make_env(test_set, get_preset("smoke", reward_iou=value), kind=kind, mode="eval", num_envs=1)
        assert env.iou_threshold == 0.6 and env.reward_iou == pytest.approx(expected)


def test_exhaustive_search_with_a_small_network(tiny, one_thread):
    _, test_set = tiny
    preset = get_preset("smoke")
    env = make_env(test_set, preset, kind="omni", mode="eval", num_envs=1)
    torch.manual_seed(0)
    net = MultiTaskNet(preset.env.crop_size, extra_dim(env)).eval()
    grid = exhaustive_grid(GridSpec(rho=(1.0, 3.0), rho_ratio=1.5, sizes=((0.5, 1.7),), beta_step=1.0))
    search = ExhaustiveSearch(env, net, grid, batch_size=16)
    assert search.evaluations == int(env.valid_boxes(grid.float()).sum()) > 0
    det = search.detect(env.data_images[0])
    assert det.windows == search.evaluations and det.scores.shape == (search.evaluations,)
    assert any(torch.equal(det.box.float(), g) for g in search.grid)
    # the score is the classifier's logit margin on the environment's own crop of the box
    box = search.grid[:3]
    crops, _ = env.crop(box, env.data_images[0:1].float().expand(3, -1, -1, -1))
    with torch.no_grad():
        logits = net.classify(crops.round().clamp(0, 255).to(torch.uint8))
    torch.testing.assert_close(det.scores[:3].float(), logits[:, 1] - logits[:, 0], rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------- scoring
def test_match_people_picks_the_overlapped_or_nearest_person():
    cam = make_camera()
    gt = torch.tensor([[[2.0, 0.3, 0.0, 0.5, 1.7], [2.5, -1.5, 0.0, 0.5, 1.7], [0.0, 0.0, 0.0, 0.0, 0.0]]] * 2)
    valid = torch.tensor([[True, True, False]] * 2)
    boxes = torch.tensor([[2.5, -1.5, 0.0, 0.5, 1.7], [3.0, 0.9, 0.0, 0.5, 1.7]])  # the second person; nobody
    iou, target = match_people(cam, boxes, gt, valid)
    assert iou[0].item() == pytest.approx(1.0, abs=1e-4) and iou[1].item() == 0.0
    torch.testing.assert_close(target[0], gt[0, 1])
    # no overlap (azimuths 0.82..0.98 against 0.18..0.42 and −1.6..−1.4); on the floor (3, 0.9) is
    # 1.76 m from (2, 0.3) and 5.1 m from (2.5, −1.5): the first person is the nearest
    torch.testing.assert_close(target[1], gt[1, 0])


def test_metrics_of_hand_built_detections():
    found = torch.tensor([True, True, True, False])
    iou = torch.tensor([0.7, 0.3, 0.0, 0.9])  # the last image has no detection: its IoU must not count
    targets = torch.tensor([[2.0, 3.1, 0.0, 0.5, 1.7], [1.0, 0.0, 0.0, 0.5, 1.7], [3.0, 1.0, 0.0, 0.5, 1.7], [2.0, 0.0, 0.0, 0.5, 1.7]])
    boxes = targets.clone()
    boxes[:, 0] += torch.tensor([0.3, -0.4, 1.2, 5.0])
    boxes[0, 1] = -3.1  # across the seam: the error is 2π − 6.2 rad, not 6.2
    boxes[1, 1] = 0.1
    metrics = baseline_metrics(found, iou, boxes, targets, torch.tensor([1.0, 2.0, 3.0, math.nan]), 0.6,
                               elapsed=2.0, net_evals_per_image=100.0)
    assert metrics["images"] == 4 and metrics["detections"] == 3
    assert metrics["correct_pct"] == pytest.approx(25.0)  # one of four images has IoU ≥ 0.6
    assert metrics["overlap_pct"] == pytest.approx(50.0)  # two of four overlap their person
    assert metrics["avg_iou"] == pytest.approx((0.7 + 0.3 + 0.0) / 3)
    assert metrics["rmse_rho"] == pytest.approx(math.sqrt((0.3**2 + 0.4**2 + 1.2**2) / 3), rel=1e-5)
    seam = 2 * math.pi - 6.2
    assert metrics["rmse_beta"] == pytest.approx(math.sqrt((seam**2 + 0.1**2 + 0.0) / 3), rel=1e-4)
    assert math.isnan(metrics["avg_steps"])
    assert metrics["detections_per_s"] == pytest.approx(2.0) and metrics["net_evals_per_image"] == 100.0


# ---------------------------------------------------------------------- recipes
def test_hog_recipe_smoke(tiny, tmp_path, capsys):
    root, _ = tiny
    hog = load_recipe("hog")
    metrics = hog.main(["--data", str(root), "--images", "2", "--mode", "panorama", "--panorama-width", "512",
                        "--out", str(tmp_path / "hog"), "--no-progress"])
    saved = json.loads((tmp_path / "hog" / "metrics.json").read_text())
    assert saved["images"] == 2 and saved["method"] == "HOG (panorama)" and saved["avg_steps"] is None
    for key in ("avg_iou", "correct_pct", "overlap_pct", "rmse_rho", "detections_per_s", "net_evals_per_image", "unwarp_ms_per_image"):
        assert key in saved
    assert saved["net_evals_per_image"] > 0 and saved["unwarp_ms_per_image"] > 0 and metrics["detections_per_s"] > 0
    assert "| HOG (panorama) |" in capsys.readouterr().out
    hog.main(["--data", str(root), "--images", "1", "--mode", "rotated", "--rotations", "2", "--upscale", "1",
              "--out", str(tmp_path / "rot"), "--no-progress"])
    assert json.loads((tmp_path / "rot" / "metrics.json").read_text())["images"] == 1
    with pytest.raises(SystemExit, match="error: --data"):
        hog.main(["--data", str(tmp_path / "missing"), "--no-progress"])


def test_exhaustive_recipe_smoke(tiny, tmp_path, capsys, one_thread):
    root, test_set = tiny
    preset = get_preset("smoke")
    env = make_env(test_set, preset, kind="omni", mode="eval", num_envs=1)
    run = {"recipe": "multitask_ddqn", "env": "omni", "data": str(root), "seed": 0}
    Agent(MultiTaskNet(preset.env.crop_size, extra_dim(env)), env).save(tmp_path / "mt" / "checkpoint.pt", config=preset, run=run,
                                                                         training={"frames": 96})
    exhaustive = load_recipe("exhaustive")
    grid = ["--rho-min", "1.5", "--rho-max", "2.5", "--rho-ratio", "1.3", "--beta-step", "1.0", "--sizes", "0.6x1.7"]
    metrics = exhaustive.main(["--checkpoint", str(tmp_path / "mt" / "checkpoint.pt"), "--images", "2", *grid, "--oracle",
                               "--out", str(tmp_path / "ex"), "--no-progress"])
    saved = json.loads((tmp_path / "ex" / "metrics.json").read_text())
    n = len(exhaustive_grid(GridSpec(rho=(1.5, 2.5), rho_ratio=1.3, sizes=((0.6, 1.7),), beta_step=1.0)))
    assert saved["images"] == 2 and saved["detections"] == 2 and saved["train_steps"] == 96
    assert 0 < saved["net_evals_per_image"] <= n and metrics["detections_per_s"] > 0
    assert saved["grid_oracle_avg_iou"] >= saved["avg_iou"]  # the ceiling is the best grid box by true IoU
    out = capsys.readouterr().out
    assert "| exhaustive search (classifier) |" in out and "| grid ceiling (true IoU) |" in out
    with pytest.raises(SystemExit, match="checkpoint not found"):
        exhaustive.main(["--checkpoint", str(tmp_path / "none.pt")])
    Agent(DQNNet(preset.env.crop_size, extra_dim(env)), env).save(tmp_path / "dqn" / "checkpoint.pt", config=preset, run=run)
    with pytest.raises(SystemExit, match="classification branch"):
        exhaustive.main(["--checkpoint", str(tmp_path / "dqn" / "checkpoint.pt")])
    with pytest.raises(SystemExit, match="error: --data"):
        exhaustive.main(["--checkpoint", str(tmp_path / "mt" / "checkpoint.pt"), "--data", str(tmp_path / "missing")])
