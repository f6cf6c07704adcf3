"""Shipped agents: the export that makes one, the names --checkpoint takes, and the shipped file itself."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from omnidrl.agent import Agent, extra_dim
from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.checkpoint import CheckpointError, load_checkpoint
from omnidrl.config import Config, get_preset
from omnidrl.detect import Detector
from omnidrl.envs import OmniDetectionEnv
from omnidrl.modules import MultiTaskNet
from omnidrl.pretrained import DEFAULT_AGENT, PRETRAINED, export_agent, pretrained_path, resolve_checkpoint

REPO = Path(__file__).resolve().parents[1]
SIZE = 128


@pytest.fixture(scope="module")
def cam():
    f = 0.375 * SIZE
    return UnifiedCamera.from_opencv([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1]], [0, 0, 0, 0], 0.9, (SIZE, SIZE),
                                     look_down_pose(1.3))


@pytest.fixture(scope="module")
def trained(cam, tmp_path_factory):
    """A checkpoint as a training run leaves it: weights, config, run, and a training state."""
    root = tmp_path_factory.mktemp("pretrained")
    preset = get_preset("smoke")
    probe = OmniDetectionEnv(cam, torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8), torch.zeros(1, 1, 5),
                             torch.zeros(1, 1, dtype=torch.bool), crop_size=preset.env.crop_size,
                             history_length=preset.env.history_length, box_features=preset.env.box_features)
    torch.manual_seed(0)
    net = MultiTaskNet(preset.env.crop_size, extra_dim(probe))
    opt = torch.optim.Adam(net.parameters())
    net(torch.zeros(1, 3, preset.env.crop_size, preset.env.crop_size), torch.zeros(1, extra_dim(probe)))[0].sum().backward()
    opt.step()
    training = {"frames": 96, "updates": 4, "curve": [{"frames": 48, "correct": 0.5}],
                "state": {"optimizer": opt.state_dict()}, "rng": {"torch": torch.get_rng_state()}}
    run = {"recipe": "multitask_ddqn", "env": "omni", "data": "synth-921", "seed": 0}
    Agent(net, probe).save(root / "checkpoint.pt", config=preset, run=run, training=training)
    return root


def test_export_keeps_the_agent_and_drops_the_training_state(trained, cam):
    out = trained / "agent.pt"
    export_agent(trained / "checkpoint.pt", out)
    raw = torch.load(out, weights_only=True)  # plain data and tensors only
    assert raw["training"] is None
    assert raw["run"]["export"]["frames"] == 96 and raw["run"]["export"]["curve"] == [{"frames": 48, "correct": 0.5}]
    before, after = load_checkpoint(trained / "checkpoint.pt"), load_checkpoint(out)
    assert after["config"] == before["config"] and after["network"]["class"] == before["network"]["class"]
    for k, v in before["network"]["state_dict"].items():
        assert torch.equal(after["network"]["state_dict"][k], v)
    assert out.stat().st_size < (trained / "checkpoint.pt").stat().st_size  # the optimizer's moments are gone
    # the same agent: identical detections on a frame
    frame = torch.randint(0, 255, (1, 3, SIZE, SIZE), dtype=torch.uint8)
    a = Detector.from_checkpoint(trained / "checkpoint.pt", cam).detect(frame)
    b = Detector.from_checkpoint(out, cam).detect(frame)
    assert [d.to_json() for d in a[0]] == [d.to_json() for d in b[0]]


def test_export_refuses_to_replace_a_file_and_a_bad_checkpoint(trained, tmp_path):
    out = tmp_path / "agent.pt"
    out.write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="agent.pt exists"):
        export_agent(trained / "checkpoint.pt", out)
    assert out.read_bytes() == b"keep me"
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        export_agent(tmp_path / "junk.pt", tmp_path / "other.pt")
    assert not (tmp_path / "other.pt").exists()


def test_export_command(trained, tmp_path):
    out = tmp_path / "cmd.pt"
    r = subprocess.run([sys.executable, "-m", "omnidrl", "export", str(trained / "checkpoint.pt"), str(out)],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "96 frames" in r.stdout and load_checkpoint(out)["training"] is None
    r = subprocess.run([sys.executable, "-m", "omnidrl", "export", str(trained / "checkpoint.pt"), str(out)],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 1 and r.stderr.strip().startswith("error:") and "overwrite" in r.stderr and "Traceback" not in r.stderr


def test_checkpoint_values_name_files_or_shipped_agents(trained, tmp_path):
    assert resolve_checkpoint(None) == pretrained_path(DEFAULT_AGENT)
    assert resolve_checkpoint(DEFAULT_AGENT) == pretrained_path(DEFAULT_AGENT)
    assert resolve_checkpoint(trained / "checkpoint.pt") == trained / "checkpoint.pt"
    with pytest.raises(FileNotFoundError, match="nor is it a shipped agent"):
        resolve_checkpoint(tmp_path / "absent.pt")
    with pytest.raises(ValueError, match="no shipped agent named 'nobody'"):
        pretrained_path("nobody")


AGENTS = sorted(n for n, entry in PRETRAINED.items() if entry.get("kind", "agent") == "agent")
REFINERS = sorted(n for n, entry in PRETRAINED.items() if entry.get("kind") == "refiner")


@pytest.mark.parametrize("name", AGENTS)
def test_shipped_agents_are_weights_only_and_say_how_they_were_made(name):
    path = pretrained_path(name)
    assert path.stat().st_size < 8 * 2**20
    raw = torch.load(path, weights_only=True)
    assert raw["training"] is None
    config = Config.from_dict(raw["config"])
    command = PRETRAINED[name]["command"]
    # the command recorded beside it is the one whose configuration it holds
    assert f"--preset {config.name}" in command and f"--seed {raw['run']['seed']}" in command
    if config.augment.augment != "none":
        assert f"augment={config.augment.augment}" in command
    assert raw["run"]["export"]["frames"] == config.train.total_frames


def test_detect_with_the_shipped_agent_finds_rendered_people(tmp_path):
    """A fresh user's first command: frames and a calibration, no checkpoint. Scored against the renderer's truth."""
    import cv2

    from omnidrl.camera import save_calibration
    from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera
    from omnidrl.geometry import box_iou

    camera = synthetic_camera()
    save_calibration(tmp_path / "calibration.yaml", camera)
    (tmp_path / "frames").mkdir()
    renderer = SceneRenderer(camera, RenderConfig())
    truth = []
    for k in range(6):  # scenes of the default renderer, seeds far from synth-921's
        scene = renderer.render(10_000_000 + k)
        cv2.imwrite(str(tmp_path / "frames" / f"{k}.png"), cv2.cvtColor(scene.image.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
        truth.append(torch.tensor([p.box for p in scene.people], dtype=torch.float64))
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import detect as recipe
    finally:
        sys.path.pop(0)
    recipe.main(["--input", str(tmp_path / "frames"), "--calibration", str(tmp_path / "calibration.yaml"),
                 "--out", str(tmp_path / "out"), "--no-progress", "--no-record", "--threads", "1"])
    lines = [json.loads(line) for line in (tmp_path / "out" / "detections.jsonl").read_text().splitlines()]
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["checkpoint"] == str(pretrained_path())
    # the defaults: the shipped agent's own refiner, and rings of starts at 1, 2 and 3 times its training start distance
    assert metrics["refiner"] == str(pretrained_path(PRETRAINED[DEFAULT_AGENT]["refiner"]))
    rho0 = torch.load(pretrained_path(), weights_only=True)["config"]["env"]["start_rho"]
    rho0 = float(rho0[0] if isinstance(rho0, (list, tuple)) else rho0)
    assert metrics["start_rings"] == pytest.approx([rho0, 2 * rho0, 3 * rho0])
    found = 0
    for line, people in zip(sorted(lines, key=lambda ln: ln["frame"]), truth):
        boxes = torch.tensor([[d["rho"], d["beta"], d.get("z", 0.0), d["width"], d["height"]] for d in line["detections"]],
                             dtype=torch.float64).reshape(-1, 5)
        if len(boxes):
            iou = box_iou(camera.to("cpu", torch.float64), boxes[:, None], people[None])
            found += int((iou.max(0).values >= 0.5).any())
    assert found >= 4, f"the shipped agent found {found} of 6 rendered people"


def test_companion_refiners_are_shipped_refiners_and_only_for_shipped_agents(trained):
    from omnidrl.pretrained import companion_refiner

    for name, entry in PRETRAINED.items():
        if "refiner" in entry:
            assert PRETRAINED[entry["refiner"]]["kind"] == "refiner"
            assert companion_refiner(pretrained_path(name)) == pretrained_path(entry["refiner"])
    assert companion_refiner(trained) is None  # a user's own agent: no guess


def test_load_refiner_reads_every_refiner_choice(trained, tmp_path):
    """'auto': the shipped agent's own refiner (by the agent's file or name), none for a user's agent; 'none' and
    None: none; a shipped refiner's name or file; a missing file and 'auto' without an agent are clear errors."""
    from omnidrl.pretrained import load_refiner

    for name, entry in PRETRAINED.items():
        if "refiner" in entry:
            for agent in (name, pretrained_path(name)):
                refiner = load_refiner("auto", agent)
                assert refiner is not None and refiner.iterations >= 1
                mine = load_refiner(entry["refiner"], iterations=3)
                assert mine.iterations == 3
                assert torch.equal(next(refiner.net.parameters()), next(mine.net.parameters()))
    assert load_refiner("auto", trained) is None
    assert load_refiner("none", trained) is None and load_refiner(None) is None
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_refiner(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="needs the agent's checkpoint"):
        load_refiner("auto")


@pytest.mark.parametrize("name", REFINERS)
def test_the_shipped_refiner_brings_boxes_closer_to_rendered_people(name):
    """Boxes drawn around the people of scenes it never saw (the renderer's truth): refined, they sit nearer."""
    from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera
    from omnidrl.geometry import box_iou
    from omnidrl.refine import Refiner, RefineSettings, perturb_boxes

    path = pretrained_path(name)
    raw = torch.load(path, weights_only=True)
    assert raw["network"]["class"] == "omnidrl.refine:BoxRefiner" and path.stat().st_size < 4 * 2**20
    assert f"--seed {raw['run']['seed']}" in PRETRAINED[name]["command"] and raw["run"]["recipe"] == "refine_boxes"
    camera = synthetic_camera()
    renderer = SceneRenderer(camera, RenderConfig())
    images, boxes, owner = [], [], []
    for k in range(4):  # seeds far from synth-921's
        scene = renderer.render(20_000_000 + k)
        images.append(scene.image)
        for p in scene.people:
            boxes.append(p.box)
            owner.append(k)
    images = torch.stack(images)
    truth = torch.tensor(boxes, dtype=torch.float32)
    env = OmniDetectionEnv(camera, images, torch.zeros(len(images), 1, 5), torch.zeros(len(images), 1, dtype=torch.bool),
                           mode="eval", num_envs=1)
    start = perturb_boxes(truth, RefineSettings(), torch.Generator().manual_seed(1))
    refined = Refiner.load(path).refine(env, start, torch.tensor(owner))
    iou = lambda b: torch.stack([box_iou(camera.to(dtype=torch.float64), b[i].double(), truth[i].double())  # noqa: E731
                                 for i in range(len(b))])
    assert iou(refined).mean() > iou(start).mean() + 0.1
    assert (refined[:, 0] - truth[:, 0]).abs().mean() < 0.6 * (start[:, 0] - truth[:, 0]).abs().mean()
