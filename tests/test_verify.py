"""The box verifier: its training boxes and their labels, the ROC AUC, that it learns, its files, and its use in detection."""

from __future__ import annotations

import math

import pytest
import torch

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.checkpoint import CheckpointError
from omnidrl.detect import Detector, GridProposals
from omnidrl.geometry import box_iou
from omnidrl.refine import BoxRefiner, Refiner, RefineSettings, encode_offsets
from omnidrl.verify import BoxVerifier, Verifier, VerifySettings, make_verify_samples, roc_auc, train_verifier

from omnidrl.envs import OmniDetectionEnv
from omnidrl.envs.base import NUM_ACTIONS, TRIGGER
from omnidrl.geometry import box_mask

F64 = torch.float64


def paint(cam, people_per_image) -> torch.Tensor:
    """Grey frames (n, 3, 160, 160) uint8 with each image's people (lists of world boxes) in red."""
    images = torch.full((len(people_per_image), 3, 160, 160), 60, dtype=torch.uint8)
    for i, people in enumerate(people_per_image):
        for box in people:
            images[i, 0][box_mask(cam, torch.tensor(box, dtype=F64))] = 220
    return images


def painted_env(cam, people):
    """An eval env over one image per person (``people``: world boxes)."""
    return OmniDetectionEnv(cam, paint(cam, [[p] for p in people]), torch.tensor(people)[:, None, :],
                            torch.ones(len(people), 1, dtype=torch.bool), num_envs=8, mode="eval", crop_size=24)


def random_people(n, seed):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 4, generator=g)
    return [(1.4 + 1.6 * a, (2 * b - 1) * math.pi, 0.0, 0.5 + 0.3 * c, 1.5 + 0.4 * d) for a, b, c, d in u.tolist()]


@pytest.fixture(scope="module")
def cam():
    return UnifiedCamera.from_opencv([[60, 0, 80], [0, 60, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160), look_down_pose(1.3))


# ---------------------------------------------------------------------- the ROC AUC
def test_roc_auc_by_hand():
    # scikit-learn's example: of the 4 positive-negative pairs, 3 are ranked right
    assert roc_auc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1])) == pytest.approx(0.75)
    # a tie between a positive and a negative counts a half: pairs (0.5+, 0.5-) = 0.5, (0.5+, 0.2-) = 1, (0.9+, both) = 2
    assert roc_auc(torch.tensor([0.5, 0.5, 0.2, 0.9]), torch.tensor([1, 0, 0, 1])) == pytest.approx(3.5 / 4)
    assert roc_auc(-torch.arange(5.0), torch.tensor([0, 0, 1, 1, 1])) == 0.0
    assert math.isnan(roc_auc(torch.rand(4), torch.ones(4)))


# ---------------------------------------------------------------------- training boxes
def test_labels_are_the_best_iou_with_anyone_measured_independently(cam):
    people = [[p, q] for p, q in zip(random_people(5, 3), random_people(5, 4))]  # two people an image
    env = OmniDetectionEnv(cam, paint(cam, people), torch.tensor(people), torch.ones(5, 2, dtype=torch.bool), num_envs=8, mode="eval",
                           crop_size=24)
    s = make_verify_samples(env, 80, VerifySettings(around=0.7), crop_size=36, seed=1, keep_boxes=True)
    assert s.shape == (80,) and s["pixels"].dtype == torch.uint8 and s["pixels"].shape[1:] == (3, 36, 36)
    for k in range(80):
        box, img = s["box"][k].double(), int(s["image"][k])
        best = max(float(box_iou(cam, box, torch.tensor(p, dtype=F64))) for p in people[img])
        assert float(s["iou"][k]) == pytest.approx(best, abs=2e-3)
        assert float(s["label"][k]) == float(best >= 0.5)
    assert 0 < s["label"].sum() < 80  # both kinds drawn


def test_boxes_around_people_lie_in_the_jitter_and_the_others_anywhere(cam):
    people = random_people(6, 2)
    env = painted_env(cam, people)
    truth = torch.tensor(people)
    around = make_verify_samples(env, 60, VerifySettings(around=1.0), crop_size=36, seed=3, keep_boxes=True)
    t = encode_offsets(around["box"], truth[around["image"]])  # from each box back to its image's person
    jitter = RefineSettings()
    assert (-t[:, 0]).min() >= jitter.rho[0] - 1e-5 and (-t[:, 0]).max() <= jitter.rho[1] + 1e-5
    assert (-t[:, 2]).abs().max() <= jitter.width[1] + 1e-5
    spread = 0.3
    anywhere = make_verify_samples(env, 200, VerifySettings(around=0.0, rho_spread=spread), crop_size=36, seed=3,
                                   keep_boxes=True)
    rho = anywhere["box"][:, 0]
    assert rho.min() >= truth[:, 0].min() * math.exp(-spread) - 1e-4 and rho.max() <= truth[:, 0].max() * math.exp(spread) + 1e-4
    # a person's size and height above the floor, at any azimuth: all four quadrants are drawn
    sizes = {(round(w, 4), round(h, 4)) for w, h in truth[:, 3:].tolist()}
    assert {(round(w, 4), round(h, 4)) for w, h in anywhere["box"][:, 3:].tolist()} <= sizes
    quadrant = ((anywhere["box"][:, 1] > 0).long() * 2 + (anywhere["box"][:, 1].abs() > math.pi / 2).long())
    assert set(quadrant.tolist()) == {0, 1, 2, 3}
    assert anywhere["iou"].mean() < around["iou"].mean()


def test_samples_and_settings_refuse_bad_input(cam):
    env = painted_env(cam, random_people(2, 0))
    with pytest.raises(ValueError, match="count"):
        make_verify_samples(env, 0)
    for bad in ({"around": 1.5}, {"rho_spread": -1.0}, {"positive_iou": 0.0}, {"around": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            VerifySettings(**bad)
    env.data_valid[:] = False
    with pytest.raises(ValueError, match="no person"):
        make_verify_samples(env, 10, crop_size=36)


# ---------------------------------------------------------------------- learning
@pytest.mark.usefixtures("one_thread")
def test_a_trained_verifier_ranks_boxes_of_unseen_people(cam):
    torch.manual_seed(0)
    train_env = painted_env(cam, random_people(24, 10))
    test_env = painted_env(cam, random_people(8, 11))
    samples = make_verify_samples(train_env, 1500, crop_size=36, seed=0)
    net = BoxVerifier(36, 0.25, hidden=64)
    losses = train_verifier(net, samples, updates=400, batch_size=32, lr=2e-3, seed=0)
    assert sum(losses[-50:]) / 50 < 0.7 * sum(losses[:50]) / 50
    test = make_verify_samples(test_env, 400, crop_size=36, seed=1, keep_boxes=True)
    p = Verifier(net).score(test_env, test["box"], test["image"])
    assert roc_auc(p, test["label"]) > 0.9
    # and its scores follow the boxes' IoU: the best boxes score above the near misses, which score above the rest
    iou = test["iou"]
    assert p[iou >= 0.5].mean() > p[(iou > 0.2) & (iou < 0.4)].mean() > p[iou < 0.05].mean()


def test_mirrored_scores_are_the_mean_of_both_views(cam):
    torch.manual_seed(1)
    net = BoxVerifier(36, hidden=16)
    pixels = torch.randint(0, 255, (5, 3, 36, 36), dtype=torch.uint8)
    features = torch.rand(5, 5) * 2 - 1
    flipped = features.clone()
    flipped[:, 2] = -flipped[:, 2]
    plain = torch.sigmoid(net(pixels, features)).reshape(-1)
    other = torch.sigmoid(net(pixels.flip(-1), flipped)).reshape(-1)
    both = Verifier(net, mirror=True)
    torch.testing.assert_close(both.probabilities(pixels, features), (plain + other) / 2)
    torch.testing.assert_close(both.probabilities(pixels.flip(-1), flipped), both.probabilities(pixels, features))
    assert both.passes == 2 and Verifier(net).passes == 1


# ---------------------------------------------------------------------- files
def test_verifier_file_round_trip_and_refusals(cam, tmp_path):
    torch.manual_seed(2)
    net = BoxVerifier(36, 0.25, hidden=16)
    path = tmp_path / "verifier.pt"
    Verifier(net).save(path, run={"recipe": "test"})
    state = torch.load(path, weights_only=True)  # plain data and tensors only
    assert state["network"]["class"] == "omnidrl.verify:BoxVerifier"
    loaded = Verifier.load(path)
    env = painted_env(cam, random_people(2, 4))
    box = torch.tensor(random_people(2, 4))
    torch.testing.assert_close(loaded.score(env, box, torch.arange(2)), Verifier(net).score(env, box, torch.arange(2)))
    assert Verifier.load(path, mirror=True).mirror
    # a refiner's file is not a verifier's, nor the other way round
    Refiner(BoxRefiner(36, hidden=16)).save(tmp_path / "refiner.pt", run={"recipe": "test"})
    with pytest.raises(CheckpointError, match="not a box verifier"):
        Verifier.load(tmp_path / "refiner.pt")
    with pytest.raises(CheckpointError, match="not a box refiner"):
        Refiner.load(path)
    with pytest.raises(FileNotFoundError):
        Verifier.load(tmp_path / "absent.pt")
    with pytest.raises(ValueError, match="box must be"):
        loaded.score(env, torch.zeros(2, 4), torch.arange(2))
    with pytest.raises(ValueError, match="NaN"):
        loaded.score(env, torch.full((1, 5), float("nan")), torch.zeros(1, dtype=torch.long))


# ---------------------------------------------------------------------- in detection
def trigger_at_once(td):
    """A policy that triggers at its start box, with Q(trigger) 2."""
    n = td.batch_size[0]
    values = torch.zeros(n, NUM_ACTIONS)
    values[:, TRIGGER] = 2.0
    td.set("action_value", values)
    return td.set("action", torch.nn.functional.one_hot(torch.full((n,), TRIGGER), NUM_ACTIONS))


def brightness(td):
    """A stand-in classifier: the crop's mean brightness."""
    return td["pixels"].float().mean((1, 2, 3)) / 255


class FarScoresHigh:
    """A stand-in verifier: P = ρ / 10 of each box, recording what it scored."""

    passes = 1

    def __init__(self):
        self.seen = []

    def score(self, env, box, image_idx, images=None, chunk=256):
        self.seen.append(box.clone())
        return (box[:, 0] / 10).float().cpu()


def test_detector_scores_with_the_verifier(cam):
    frames = paint(cam, [random_people(2, 5)])
    opts = dict(env_options={"crop_size": 16}, select_threshold=0.0, merge_iou=1.0, rounds=1, num_envs=6)
    plain = Detector(cam, trigger_at_once, brightness, **opts)
    verifier = FarScoresHigh()
    verified = Detector(cam, trigger_at_once, brightness, verifier=verifier, **opts)
    mixed = Detector(cam, trigger_at_once, brightness, verifier=FarScoresHigh(), verifier_weight=0.5, **opts)
    (a,), (b,), (c,) = plain.detect(frames), verified.detect(frames), mixed.detect(frames)
    assert len(a) == len(b) == len(c) == 6 and len(verifier.seen) == 1 and verifier.seen[0].shape == (6, 5)
    own = {d.box: d.score for d in a}
    for d in b:  # the verifier's score alone, the detections ranked by it
        assert d.score == pytest.approx(d.box[0] / 10, abs=1e-6)
    assert [d.score for d in b] == sorted((d.score for d in b), reverse=True)
    for d in c:  # the geometric mean of the classifier's and the verifier's
        assert d.score == pytest.approx(math.sqrt(max(own[d.box], 1e-12) * d.box[0] / 10), abs=1e-6)
    assert verified.net_evals == plain.net_evals and mixed.net_evals == plain.net_evals + 6
    with pytest.raises(ValueError, match="verifier_weight"):
        Detector(cam, trigger_at_once, brightness, verifier=FarScoresHigh(), verifier_weight=1.5)


class ConstantVerifier(FarScoresHigh):
    """A stand-in verifier scoring every box ``value``, recording what it scored (one entry a round)."""

    def __init__(self, value):
        super().__init__()
        self.value = value

    def score(self, env, box, image_idx, images=None, chunk=256):
        self.seen.append(box.clone())
        return torch.full((box.shape[0],), self.value)


def test_whether_a_frame_is_searched_again_reads_the_own_or_the_reported_score(cam):
    """Round 0 triggers at every start; a second round (searched only while round 0 found a detection scoring at
    least continue_score) proposes the same boxes again, which the verifier records before they merge."""
    frames = paint(cam, [random_people(2, 5)])
    opts = dict(env_options={"crop_size": 16}, select_threshold=0.0, rounds=3, num_envs=6)
    high = lambda td: torch.full((td.shape[0],), 0.9)  # noqa: E731 - stand-in classifiers of one score
    low = lambda td: torch.full((td.shape[0],), 0.1)  # noqa: E731
    rounds = {}
    for cls_name, scorer in (("high", high), ("low", low)):
        for ver_value in (0.9, 0.1):
            for on in ("own", "score"):
                verifier = ConstantVerifier(ver_value)
                (dets,) = Detector(cam, trigger_at_once, scorer, verifier=verifier, continue_on=on, **opts).detect(frames)
                assert len(dets) == 6 and all(d.search_round == 0 for d in dets)  # round 1 found no one new
                assert all(d.score == pytest.approx(ver_value) for d in dets)  # reported: the verifier's alone
                rounds[cls_name, ver_value, on] = len(verifier.seen)
    for (cls_name, ver_value, on), n in rounds.items():  # a second round exactly when the score read is >= 0.5
        expect = (cls_name == "high") if on == "own" else (ver_value > 0.5)
        assert n == (2 if expect else 1), (cls_name, ver_value, on, n)
    with pytest.raises(ValueError, match="continue_on"):
        Detector(cam, trigger_at_once, high, continue_on="verifier")


# ---------------------------------------------------------------------- grid proposals
def test_grid_boxes_lie_on_their_rings_evenly_spaced():
    grid = GridProposals(rings=(1.0, 2.0, 3.5), per_ring=8, size=(0.5, 1.4), iterations=2)
    boxes = grid.boxes()
    assert boxes.shape == (24, 5) and boxes.dtype == torch.float32
    for k, rho in enumerate((1.0, 2.0, 3.5)):
        ring = boxes[8 * k : 8 * (k + 1)].double()
        assert torch.allclose(ring[:, 0], torch.full((8,), rho, dtype=F64))
        assert torch.allclose(ring[:, 2:], torch.tensor([0.0, 0.5, 1.4], dtype=F64).expand(8, 3))
        beta = torch.sort(torch.remainder(ring[:, 1], 2 * math.pi)).values  # 45 degrees apart, odd rings turned by 22.5
        expect = torch.tensor([i * math.pi / 4 + (k % 2) * math.pi / 8 for i in range(8)], dtype=F64)
        assert torch.allclose(beta, expect, atol=1e-6)
    for bad in (dict(rings=()), dict(rings=(1.0, -1.0)), dict(per_ring=0), dict(size=(0.5, math.nan)), dict(iterations=0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GridProposals(**bad)


class SnapToPeople:
    """A stand-in refiner: a box within 1 m (on the floor) of one of ``people`` becomes that person's box, others stay;
    records each call's number of boxes and iterations."""

    mirror = False

    def __init__(self, people, iterations=2):
        self.people = torch.tensor(people, dtype=torch.float32)
        self.iterations = iterations
        self.calls = []

    @property
    def passes(self):
        return self.iterations

    def refine(self, env, boxes, image_idx, images=None):
        self.calls.append((boxes.shape[0], self.iterations))
        xy = lambda b: torch.stack((b[:, 0] * b[:, 1].cos(), b[:, 0] * b[:, 1].sin()), -1)  # noqa: E731
        d = torch.cdist(xy(boxes.float()), xy(self.people))
        near, who = d.min(1)
        return torch.where((near < 1.0)[:, None], self.people[who], boxes.float())


class OnPeople(FarScoresHigh):
    """A stand-in verifier: 0.9 for a box that is one of ``people``, 0.1 for any other."""

    def __init__(self, people):
        super().__init__()
        self.people = torch.tensor(people, dtype=torch.float32)

    def score(self, env, box, image_idx, images=None, chunk=256):
        self.seen.append(box.clone())
        on = (box[:, None, :].float() - self.people[None]).abs().amax(-1).amin(1) < 1e-5
        return torch.where(on, 0.9, 0.1)


def test_grid_proposals_are_refined_scored_and_merged_with_or_without_the_agent(cam, monkeypatch):
    import omnidrl.detect as detect_module

    people = [(1.6, 0.3, 0.0, 0.6, 1.7), (2.4, -2.2, 0.0, 0.6, 1.6)]
    frames = paint(cam, [people])
    grid = GridProposals(rings=(1.5, 2.5), per_ring=8, size=(0.6, 1.5), iterations=3)
    opts = dict(env_options={"crop_size": 16}, select_threshold=0.0, rounds=1, num_envs=6)
    refiner, verifier = SnapToPeople(people), OnPeople(people)
    alone = Detector(cam, trigger_at_once, brightness, refiner=refiner, verifier=verifier, grid=grid, search=False, **opts)
    (dets,) = alone.detect(frames)
    assert refiner.calls == [(16, 3)] and [v.shape[0] for v in verifier.seen] == [16]  # the grid's own refinements
    assert alone.net_evals == 16 * 3 + 16  # no agent step, no start scored
    top = sorted((d.box for d in dets[:2]), key=lambda b: b[0])
    assert [d.score for d in dets[:2]] == pytest.approx([0.9, 0.9])
    for got, want in zip(top, people):  # every grid box near a person became that person's box, merged into one
        assert got == pytest.approx(want, abs=1e-6)
    plain = {tuple(round(v, 5) for v in b) for b in grid.boxes().double().tolist()}
    assert all(d.score == pytest.approx(0.1) and tuple(round(v, 5) for v in d.box) in plain for d in dets[2:])
    floor = lambda b: (b[0] * math.cos(b[1]), b[0] * math.sin(b[1]))  # noqa: E731
    left = [b for b in grid.boxes().tolist() if min(math.dist(floor(b), floor(p)) for p in people) >= 1.0]
    assert len(dets) == 2 + len(left) and 0 < len(left) < 16  # the others as they were: 0.6 m boxes 1.2 m or more apart
    near = [sum(math.dist(floor(b), floor(p)) < 1.0 and min(range(2), key=lambda q: math.dist(floor(b), floor(people[q]))) == k
                for b in grid.boxes().tolist()) for k, p in enumerate(people)]
    runs = {round(d.box[0], 4): d.runs for d in dets[:2]}
    assert [runs[round(p[0], 4)] for p in people] == near  # every grid box that became a person merged into it
    for chunk in (1, 3):  # merged a few proposals a call or one at a time: the same detections
        monkeypatch.setattr(detect_module, "MERGE_CHUNK", chunk)
        (again,) = Detector(cam, trigger_at_once, brightness, refiner=SnapToPeople(people), verifier=OnPeople(people),
                            grid=grid, search=False, **opts).detect(frames)
        assert [(d.box, d.score, d.runs) for d in again] == [(d.box, d.score, d.runs) for d in dets]
    refiner, verifier = SnapToPeople(people), OnPeople(people)
    both = Detector(cam, trigger_at_once, brightness, refiner=refiner, verifier=verifier, grid=grid, **opts)
    both.detect(frames)  # the agent's six runs (refined as ever), then the grid's boxes, scored in one call
    assert refiner.calls == [(6, 2), (16, 3)] and [v.shape[0] for v in verifier.seen] == [6 + 16]
    with pytest.raises(ValueError, match="refiner"):
        Detector(cam, trigger_at_once, brightness, grid=grid)
    with pytest.raises(ValueError, match="grid"):
        Detector(cam, trigger_at_once, brightness, refiner=refiner, search=False)


# ---------------------------------------------------------------------- the recipes
def test_the_verify_recipe_and_detect_with_its_verifier(tmp_path, write_tiny_dataset, capsys):
    import json
    import runpy
    import sys
    from pathlib import Path

    data = str(write_tiny_dataset(tmp_path / "tiny"))
    recipe = runpy.run_path("recipes/verify_boxes.py")
    args = ["--data", data, "--samples", "48", "--updates", "10", "--test-samples", "24", "--crop-size", "36",
            "--out", str(tmp_path / "ver"), "--no-progress"]
    metrics = recipe["main"](args)
    assert metrics["samples"] == 48 and metrics["train_seconds"] > 0 and 0 <= metrics["test_positives"] <= 1
    assert json.loads((tmp_path / "ver" / "metrics.json").read_text())["updates"] == 10
    written = (tmp_path / "ver" / "verifier.pt").read_bytes()
    with pytest.raises(SystemExit, match="holds a trained verifier"):  # a finished run is not replaced silently
        recipe["main"](args)
    assert (tmp_path / "ver" / "verifier.pt").read_bytes() == written
    with pytest.raises(SystemExit):
        recipe["main"](args[:-3] + ["--around", "2", "--no-progress"])
    assert "--around" in capsys.readouterr().err
    # with an agent: its classifier's AUC on the same test boxes; a missing agent file is refused before training
    compared = recipe["main"](args[:-3] + ["--out", str(tmp_path / "ver-agent"), "--agent", "catadioptric", "--no-progress"])
    assert compared["agent"] == "catadioptric" and (0 <= compared["agent_test_auc"] <= 1 or math.isnan(compared["agent_test_auc"]))
    with pytest.raises(SystemExit, match="--agent: "):
        recipe["main"](args[:-3] + ["--out", str(tmp_path / "ver-none"), "--agent", str(tmp_path / "absent.pt"), "--no-progress"])
    assert not (tmp_path / "ver-none" / "verifier.pt").exists()

    sys.path.insert(0, str(Path("recipes").resolve()))
    try:
        import detect
    finally:
        sys.path.pop(0)
    # the shipped agent's search with its own refiner, not its detector's settings (each option given replaces one)
    base = ["--checkpoint", "catadioptric", "--data", data, "--rounds", "1", "--max-steps", "5", "--no-record", "--no-progress",
            "--proposals", "agent", "--refiner", "auto", "--verifier", "none", "--verifier-weight", "1"]
    m = detect.main(base + ["--verifier", str(tmp_path / "ver" / "verifier.pt"), "--out", str(tmp_path / "det")])
    assert m["verifier"] == str(tmp_path / "ver" / "verifier.pt") and m["verifier_weight"] == 1.0
    lines = [json.loads(x) for x in (tmp_path / "det" / "detections.jsonl").read_text().splitlines()]
    assert lines and all(0 <= d["score"] <= 1 for line in lines for d in line["detections"])
    with pytest.raises(SystemExit, match="--verifier: "):
        detect.main(base + ["--verifier", str(tmp_path / "absent.pt"), "--out", str(tmp_path / "det2")])
    with pytest.raises(SystemExit):
        detect.main(base + ["--verifier-weight", "0.5", "--out", str(tmp_path / "det3")])
    assert "needs --verifier" in capsys.readouterr().err
    # grid proposals through the recipe: no agent run, the grid's boxes refined and scored; refused without a refiner
    g = detect.main(base + ["--proposals", "grid", "--grid-rings", "1.5", "2.5", "--grid-per-ring", "6",
                            "--verifier", str(tmp_path / "ver" / "verifier.pt"), "--out", str(tmp_path / "det-grid")])
    assert g["proposals"] == "grid" and list(g["grid"]["rings"]) == [1.5, 2.5] and g["grid"]["per_ring"] == 6
    assert g["net_evals_per_frame"] == 12 * 3 + 12  # the refiner's three passes and the verifier's one, per grid box
    for bad, said in ((["--proposals", "both", "--refiner", "none"], "need a --refiner"),
                      (["--proposals", "grid", "--grid-per-ring", "0"], "per_ring"),
                      (["--grid-iterations", "2"], "--grid-iterations set the grid")):
        with pytest.raises(SystemExit):
            detect.main(base + bad + ["--out", str(tmp_path / "det-bad")])
        assert said in capsys.readouterr().err
