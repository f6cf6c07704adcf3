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
VERIFIERS = sorted(n for n, entry in PRETRAINED.items() if entry.get("kind") == "verifier")


def rendered_scenes(name: str, count: int, seed: int, num_people=(2, 4)):
    """A camera and ``count`` scenes like those the shipped model ``name`` trained on (the first built-in its run
    names: its camera kind, ranges and scene settings), from seeds far from the datasets'."""
    from omnidrl.data.dataset import BUILTIN_DATASETS, sample_fisheye_camera
    from omnidrl.data.render import RenderConfig, SceneRenderer, ceiling_fields, synthetic_camera

    spec = BUILTIN_DATASETS[torch.load(pretrained_path(name), weights_only=True)["run"]["data"].split("+")[0]]
    if spec.camera == "fisheye":
        camera, drawn = sample_fisheye_camera(spec.image_size, seed, **dict(spec.camera_params))
        config = RenderConfig.randomised(image_size=spec.image_size, **{**ceiling_fields(drawn["height"], drawn["fov_deg"]),
                                                                         **dict(spec.render), "num_people": num_people})
    else:
        camera, config = synthetic_camera(), RenderConfig()
    renderer = SceneRenderer(camera, config)
    return camera, [renderer.render(seed + k) for k in range(count)]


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
    base = ["--input", str(tmp_path / "frames"), "--calibration", str(tmp_path / "calibration.yaml"), "--no-progress",
            "--no-record", "--threads", "1"]
    settings = PRETRAINED[DEFAULT_AGENT].get("detect", {})

    def found(out: Path) -> int:
        lines = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
        n = 0
        for line, people in zip(sorted(lines, key=lambda ln: ln["frame"]), truth):
            boxes = torch.tensor([[d["rho"], d["beta"], d.get("z", 0.0), d["width"], d["height"]] for d in line["detections"]],
                                 dtype=torch.float64).reshape(-1, 5)
            if len(boxes):
                iou = box_iou(camera.to("cpu", torch.float64), boxes[:, None], people[None])
                n += int((iou.max(0).values >= 0.5).any())
        return n

    metrics = recipe.main(base + ["--out", str(tmp_path / "out")])
    assert metrics["checkpoint"] == str(pretrained_path())
    # the defaults: the shipped agent's own detector settings, its refiner and verifier among them
    assert metrics["proposals"] == settings.get("proposals", "agent")
    assert metrics["refiner"] == str(pretrained_path(settings.get("refiner", PRETRAINED[DEFAULT_AGENT]["refiner"])))
    assert metrics["verifier"] == (str(pretrained_path(settings["verifier"])) if "verifier" in settings else None)
    assert found(tmp_path / "out") >= 4, "the shipped agent's detector found fewer than 4 of 6 rendered people"
    # its own search (the fast mode): its companion refiner, rings of starts at 1, 2 and 3 times its training start distance
    fast = recipe.main(base + ["--out", str(tmp_path / "fast"), "--proposals", "agent", "--refiner", "auto", "--verifier", "none"])
    assert fast["refiner"] == str(pretrained_path(PRETRAINED[DEFAULT_AGENT]["refiner"])) and fast["verifier"] is None
    rho0 = torch.load(pretrained_path(), weights_only=True)["config"]["env"]["start_rho"]
    rho0 = float(rho0[0] if isinstance(rho0, (list, tuple)) else rho0)
    assert fast["start_rings"] == pytest.approx([rho0, 2 * rho0, 3 * rho0])
    assert found(tmp_path / "fast") >= 4, "the shipped agent's search found fewer than 4 of 6 rendered people"


def test_companion_refiners_are_shipped_refiners_and_only_for_shipped_agents(trained):
    from omnidrl.pretrained import companion, companion_refiner

    for name, entry in PRETRAINED.items():
        for kind in ("refiner", "verifier"):
            if kind in entry:
                assert PRETRAINED[entry[kind]]["kind"] == kind
                assert companion(pretrained_path(name), kind) == companion(name, kind) == pretrained_path(entry[kind])
            else:
                assert companion(name, kind) is None
    assert companion_refiner(DEFAULT_AGENT) == pretrained_path(PRETRAINED[DEFAULT_AGENT]["refiner"])
    assert companion_refiner(trained) is None and companion(trained / "checkpoint.pt", "verifier") is None  # no guess
    with pytest.raises(ValueError, match="kind must be"):
        companion(DEFAULT_AGENT, "agent")


def test_shipped_detect_settings_are_detect_options_and_load_verifiers(trained, tmp_path):
    """An agent's "detect" entry holds only options recipes/detect.py has, at values it accepts; --verifier's
    values read as --refiner's: 'auto' (the agent's own, none for the others), 'none', a name, a file."""
    from omnidrl.pretrained import detect_settings, load_verifier

    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import detect as recipe
    finally:
        sys.path.pop(0)
    base = ["--input", "frames/", "--calibration", "calib.yaml"]
    plain = recipe.parse_args(base + ["--checkpoint", str(trained / "checkpoint.pt")])
    for name, entry in PRETRAINED.items():
        settings = entry.get("detect", {})
        assert detect_settings(name) == detect_settings(pretrained_path(name)) == settings
        assert set(settings) <= set(vars(plain)), f"{name}: {set(settings) - set(vars(plain))} are not detect.py options"
        if settings:
            args = recipe.parse_args(base + ["--checkpoint", name])
            assert {k: getattr(args, k) for k in settings} == settings
    assert detect_settings(trained / "checkpoint.pt") == {} and detect_settings(None) == PRETRAINED[DEFAULT_AGENT].get("detect", {})
    for name in VERIFIERS:
        v = load_verifier(name)
        assert v.path == pretrained_path(name)
        assert torch.equal(next(v.net.parameters()), next(load_verifier(pretrained_path(name)).net.parameters()))
    for name, entry in PRETRAINED.items():
        if "verifier" in entry:
            assert load_verifier("auto", name).path == pretrained_path(entry["verifier"])
    assert load_verifier("auto", trained / "checkpoint.pt") is None and load_verifier("none") is None and load_verifier(None) is None
    with pytest.raises(FileNotFoundError, match="absent.pt"):
        load_verifier(tmp_path / "absent.pt")
    with pytest.raises(ValueError, match="not a box verifier"):
        load_verifier(pretrained_path(REFINERS[0]))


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
    """Boxes drawn around the people of scenes it never saw, of its camera (the renderer's truth): refined, they sit nearer."""
    from omnidrl.geometry import box_iou
    from omnidrl.refine import Refiner, RefineSettings, perturb_boxes

    path = pretrained_path(name)
    raw = torch.load(path, weights_only=True)
    assert raw["network"]["class"] == "omnidrl.refine:BoxRefiner" and path.stat().st_size < 4 * 2**20
    assert f"--seed {raw['run']['seed']}" in PRETRAINED[name]["command"] and raw["run"]["recipe"] == "refine_boxes"
    camera, scenes = rendered_scenes(name, 4, 20_000_000)
    images, boxes, owner = [], [], []
    for k, scene in enumerate(scenes):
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


@pytest.mark.parametrize("name", VERIFIERS)
def test_the_shipped_verifier_tells_boxes_on_people_from_boxes_on_nobody(name):
    """Scenes of its camera it never saw: the renderer's people's boxes against boxes of a person's size that overlap
    nobody; the verifier ranks the first above the second (ROC AUC counted pair by pair here)."""
    from omnidrl.geometry import box_iou
    from omnidrl.verify import Verifier

    path = pretrained_path(name)
    raw = torch.load(path, weights_only=True)
    assert raw["network"]["class"] == "omnidrl.verify:BoxVerifier" and path.stat().st_size < 4 * 2**20
    assert f"--seed {raw['run']['seed']}" in PRETRAINED[name]["command"] and raw["run"]["recipe"] == "verify_boxes"
    assert f"--data {raw['run']['data']}" in PRETRAINED[name]["command"]
    camera, scenes = rendered_scenes(name, 4, 30_000_000)
    g = torch.Generator().manual_seed(0)
    on, off, on_img, off_img = [], [], [], []
    cam64 = camera.to(dtype=torch.float64)
    for k, scene in enumerate(scenes):
        people = torch.tensor([p.box for p in scene.people], dtype=torch.float64)
        on += people.tolist()
        on_img += [k] * len(people)
        cand = torch.stack([0.6 + 3.0 * torch.rand(64, generator=g, dtype=torch.float64),
                            (torch.rand(64, generator=g, dtype=torch.float64) * 2 - 1) * torch.pi, torch.zeros(64, dtype=torch.float64),
                            torch.full((64,), 0.6, dtype=torch.float64), torch.full((64,), 1.6, dtype=torch.float64)], -1)
        nobody = cand[box_iou(cam64, cand[:, None], people[None]).max(1).values < 0.05][:12]
        off += nobody.tolist()
        off_img += [k] * len(nobody)
    images = torch.stack([s.image for s in scenes])
    env = OmniDetectionEnv(camera, images, torch.zeros(len(images), 1, 5), torch.zeros(len(images), 1, dtype=torch.bool),
                           mode="eval", num_envs=1)
    verifier = Verifier.load(path)
    p_on = verifier.score(env, torch.tensor(on, dtype=torch.float32), torch.tensor(on_img))
    p_off = verifier.score(env, torch.tensor(off, dtype=torch.float32), torch.tensor(off_img))
    assert len(p_on) >= 8 and len(p_off) >= 24
    auc = ((p_on[:, None] > p_off[None]).double() + 0.5 * (p_on[:, None] == p_off[None]).double()).mean()
    assert auc > 0.8, f"{name}: ROC AUC {auc:.3f} on boxes of rendered people against boxes on nobody"


def test_detect_with_the_shipped_ceiling_agent_uses_its_settings_unless_told_otherwise(tmp_path, capsys):
    """A user's first command on a ceiling fisheye: frames and an OCamCalib calibration, --checkpoint ceiling. It
    brings its refiner, its verifier and its detector's settings (said on stderr), finds the rendered people, and
    each option given replaces one of its settings."""
    import cv2

    from omnidrl.geometry import box_iou
    from omnidrl.ocam import save_ocam_calibration

    entry = PRETRAINED["ceiling"]
    camera, scenes = rendered_scenes("ceiling", 2, 40_000_000)
    save_ocam_calibration(tmp_path / "calib_results.txt", camera)
    (tmp_path / "frames").mkdir()
    for k, scene in enumerate(scenes):
        cv2.imwrite(str(tmp_path / "frames" / f"{k}.png"), cv2.cvtColor(scene.image.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import detect as recipe
    finally:
        sys.path.pop(0)
    base = ["--checkpoint", "ceiling", "--input", str(tmp_path / "frames"), "--calibration", str(tmp_path / "calib_results.txt"),
            "--no-progress", "--no-record", "--threads", "1"]
    capsys.readouterr()
    metrics = recipe.main(base + ["--out", str(tmp_path / "own")])
    err = capsys.readouterr().err
    assert "the shipped agent 'ceiling' brings its own settings" in err
    for key, value in entry["detect"].items():
        assert f"--{key.replace('_', '-')} {value}" in err
    assert metrics["proposals"] == entry["detect"]["proposals"] == "grid"
    assert metrics["verifier"] == str(pretrained_path(entry["verifier"]))
    assert metrics["refiner"] == str(pretrained_path(entry["refiner"]))
    assert metrics["verifier_weight"] == entry["detect"]["verifier_weight"]
    lines = sorted((json.loads(x) for x in (tmp_path / "own" / "detections.jsonl").read_text().splitlines()), key=lambda ln: ln["frame"])
    found = people = 0
    cam64 = camera.to(dtype=torch.float64)
    for line, scene in zip(lines, scenes):
        truth = torch.tensor([p.box for p in scene.people], dtype=torch.float64)
        boxes = torch.tensor([[d["rho"], d["beta"], d.get("z", 0.0), d["width"], d["height"]] for d in line["detections"]],
                             dtype=torch.float64).reshape(-1, 5)
        people += len(truth)
        if len(boxes):
            found += int((box_iou(cam64, boxes[:, None], truth[None]).max(0).values >= 0.5).sum())
    assert people >= 4 and found >= people / 2, f"the ceiling agent found {found} of {people} rendered people"
    # options given replace its settings: its own search, no verifier (and so no weight), the catadioptric refiner
    mine = recipe.main(base + ["--out", str(tmp_path / "mine"), "--proposals", "agent", "--verifier", "none",
                               "--refiner", "catadioptric-refiner", "--images", "1"])
    assert mine["proposals"] == "agent" and mine["verifier"] is None and mine["verifier_weight"] == 1.0
    assert mine["refiner"] == str(pretrained_path("catadioptric-refiner"))
    weighed = recipe.main(base + ["--out", str(tmp_path / "weighed"), "--verifier-weight", "0.6", "--images", "1"])
    assert weighed["verifier_weight"] == 0.6 and weighed["verifier"] == str(pretrained_path(entry["verifier"]))
    capsys.readouterr()
    for search_only in (["--accept-timeouts", "0.5"], ["--retry-timeouts"], ["--trigger-bias", "0.4"]):  # a search it does not run
        with pytest.raises(SystemExit):
            recipe.main(base + ["--out", str(tmp_path / "bad")] + search_only)
        assert f"{search_only[0]} change the agent's runs: they need --proposals agent or both" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        recipe.main(base + ["--out", str(tmp_path / "bad"), "--verifier", "none", "--verifier-weight", "0.6"])
    assert "--verifier-weight weighs a verifier's score: it needs --verifier" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_for_agent_is_the_detector_the_recipe_builds(tmp_path):
    """``Detector.for_agent(camera)`` (the library) gives the detections ``recipes/detect.py`` writes for the same
    frame with no option given (the default agent's refiner, verifier and settings), and each keyword replaces a
    setting as an option does."""
    import cv2

    from omnidrl.camera import load_calibration, save_calibration

    camera, scenes = rendered_scenes(DEFAULT_AGENT, 1, 50_000_000)
    save_calibration(tmp_path / "camera.yaml", camera)
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "0.png"), cv2.cvtColor(scenes[0].image.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import detect as recipe
    finally:
        sys.path.pop(0)
    metrics = recipe.main(["--input", str(tmp_path / "frames"), "--calibration", str(tmp_path / "camera.yaml"), "--out",
                           str(tmp_path / "run"), "--no-progress", "--no-record", "--threads", "1"])
    written = json.loads((tmp_path / "run" / "detections.jsonl").read_text().splitlines()[0])["detections"]
    detector = Detector.for_agent(load_calibration(tmp_path / "camera.yaml"), num_envs=None)
    own = PRETRAINED[DEFAULT_AGENT]["detect"]
    assert detector.settings["proposals"] == own["proposals"] == metrics["proposals"]
    assert detector.refiner is not None and detector.verifier is not None and detector.grid is not None
    assert detector.verifier_weight == own["verifier_weight"] and not detector.search
    found = detector.detect(scenes[0].image[None])[0]
    keys = ("rho", "beta", "width", "height", "score")
    assert len(found) == len(written) >= 2
    assert [[d.to_json()[k] for k in keys] for d in found] == [[d[k] for k in keys] for d in written]
    # keywords replace settings: the agent's search alone; a weight without a verifier is refused
    search = Detector.for_agent(camera, DEFAULT_AGENT, proposals="agent", verifier="none", refiner="auto")
    assert search.search and search.grid is None and search.verifier is None and search.verifier_weight == 1.0
    assert search.refiner is not None and search.settings["refiner"] == str(pretrained_path("catadioptric-refiner"))
    assert detector.settings["refiner"] == metrics["refiner"] and detector.settings["verifier"] == metrics["verifier"]
    assert search.env_options["max_steps"] == 40
    with pytest.raises(ValueError, match="weighs a verifier's score"):
        Detector.for_agent(camera, verifier="none", verifier_weight=0.5)
    with pytest.raises(ValueError, match="need a refiner"):
        Detector.for_agent(camera, refiner="none")
    with pytest.raises(FileNotFoundError, match="^refiner: .*missing.pt"):
        Detector.for_agent(camera, refiner=str(tmp_path / "missing.pt"))


def test_search_options_with_grid_proposals_are_said_to_change_nothing(capsys):
    """With grid proposals (both shipped agents' default) no agent run is searched: the search's options given are
    named on the console; with the agent's search they are not."""
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import detect as recipe
    finally:
        sys.path.pop(0)
    base = ["--input", "frames", "--calibration", "camera.yaml"]
    recipe.parse_args(base + ["--rounds", "3", "--start-rings", "1", "2"])
    err = capsys.readouterr().err
    assert "note: --rounds, --start-rings set the agent's search, which --proposals grid does not run" in err
    recipe.parse_args(base + ["--rounds", "3", "--proposals", "agent", "--verifier", "none", "--refiner", "auto"])
    recipe.parse_args(base)
    assert "note:" not in capsys.readouterr().err
