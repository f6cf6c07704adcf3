"""The multi-person detector, its metrics (precision, recall, COCO AP), frame reading and recipes/detect.py."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from omnidrl.camera import UnifiedCamera, look_down_pose, save_calibration
from omnidrl.ocam import load_camera
from omnidrl.detect import Detector, FrameError, draw_detections, read_frames
from omnidrl.envs import NUM_ACTIONS, TRIGGER, OmniDetectionEnv
from omnidrl.envs.oracle import GreedyIoUPolicy
from omnidrl.evaluation import average_precision, match_detections, multi_person_metrics
from omnidrl.geometry import box_iou, box_mask, box_outline, box_outline_area
from omnidrl.agent import Agent, extra_dim
from omnidrl.config import get_preset
from omnidrl.modules import DQNNet, MultiTaskNet

REPO = Path(__file__).resolve().parents[1]
SIZE = 128
PEOPLE = [(2.0, 0.5, 0.0, 0.6, 1.7), (2.4, -2.0, 0.0, 0.6, 1.7), (1.8, 2.6, 0.0, 0.6, 1.7)]


@pytest.fixture(scope="module")
def cam():
    f = 0.375 * SIZE
    return UnifiedCamera.from_opencv([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1]], [0, 0, 0, 0], 0.9, (SIZE, SIZE), look_down_pose(1.3))


def painted(cam, people) -> torch.Tensor:
    img = torch.full((3, SIZE, SIZE), 60, dtype=torch.uint8)
    for box in people:
        m = box_mask(cam, torch.tensor(box, dtype=torch.float64))
        img[0][m], img[1][m] = 220, 40
    return img


# ---------------------------------------------------------------------- metrics
def test_average_precision_by_hand():
    # 3 people; ranked detections TP, FP, TP: precision 1 at recall 1/3, 2/3 at recall 2/3, recall 1 never reached.
    # 101 recall points: r <= 0.33 (34 points) -> 1, 0.34..0.66 (33 points) -> 2/3, 0.67..1 (34) -> 0
    scores = torch.tensor([0.9, 0.8, 0.7])
    tp = torch.tensor([True, False, True])
    assert average_precision(scores, tp, 3) == pytest.approx((34 + 33 * 2 / 3) / 101)
    assert average_precision(scores[[2, 0, 1]], tp[[2, 0, 1]], 3) == pytest.approx((34 + 33 * 2 / 3) / 101)  # order-free
    assert average_precision(torch.tensor([0.5, 0.4]), torch.tensor([True, True]), 2) == pytest.approx(1.0)
    assert average_precision(torch.tensor([0.5]), torch.tensor([False]), 2) == 0.0
    assert math.isnan(average_precision(torch.tensor([0.5]), torch.tensor([False]), 0))


def test_match_detections_is_greedy_by_score_and_one_to_one():
    ious = torch.tensor([[0.7, 0.0], [0.9, 0.6], [0.2, 0.3]])  # detection 1 scores best and takes person 0
    tp = match_detections(torch.tensor([0.5, 0.9, 0.8]), ious, 0.5)
    assert tp.tolist() == [False, True, False]  # 0 finds person 0 taken; 2 never reaches 0.5
    tp = match_detections(torch.tensor([0.95, 0.9, 0.8]), ious, 0.5)
    assert tp.tolist() == [True, True, False]  # 0 takes person 0, 1 falls back to person 1 (0.6)
    assert match_detections(torch.zeros(0), torch.zeros(0, 2)).numel() == 0


def test_multi_person_metrics_on_hand_built_images(cam):
    gt = [torch.tensor(PEOPLE[:2], dtype=torch.float64), torch.zeros(0, 5, dtype=torch.float64)]
    dets = [
        (torch.tensor([PEOPLE[0], (4.0, 1.5, 0.0, 0.6, 1.7)], dtype=torch.float64), torch.tensor([0.9, 0.8])),
        (torch.tensor([PEOPLE[2]], dtype=torch.float64), torch.tensor([0.7])),  # a person-free image: a false positive
    ]
    m = multi_person_metrics(dets, gt, lambda a, b: box_iou(cam, a, b))
    assert m["people"] == 2 and m["detections"] == 3 and m["true_positives"] == 1
    assert m["precision"] == pytest.approx(1 / 3) and m["recall"] == pytest.approx(0.5)
    assert m["ap50"] == pytest.approx(51 / 101)  # precision 1 up to recall 0.5 (51 points), then nothing
    with pytest.raises(ValueError, match="same images"):
        multi_person_metrics(dets, gt[:1], lambda a, b: box_iou(cam, a, b))


# ---------------------------------------------------------------------- the detector
class TriggerAtOnce:
    """Triggers at the start box, with trigger value q."""

    def __init__(self, q: float = 0.0):
        self.q = q

    def __call__(self, td):
        n = td.batch_size[0]
        values = torch.zeros(n, NUM_ACTIONS)
        values[:, TRIGGER] = self.q
        td.set("action_value", values)
        return td.set("action", torch.nn.functional.one_hot(torch.full((n,), TRIGGER), NUM_ACTIONS))


def test_detector_proposals_outlines_and_duplicates(cam):
    det = Detector(cam, TriggerAtOnce(q=2.0), None, env_options={"crop_size": 16}, merge_iou=0.3, rounds=2, num_envs=12)
    frames = torch.stack([painted(cam, PEOPLE[:1]), painted(cam, [])])
    found = det.detect(frames)
    starts = OmniDetectionEnv(cam, frames, torch.zeros(2, 1, 5), torch.zeros(2, 1, dtype=torch.bool), mode="eval").test_starts()
    neighbours = box_iou(cam, starts[0].double(), starts[1].double())
    assert neighbours < 0.3  # so no start is a duplicate of another
    for dets in found:
        # every start triggers: six detections in round 0; round 1 proposes the same boxes again, all duplicates
        assert len(dets) == 6 and {d.search_round for d in dets} == {0}
        got = torch.tensor([d.box for d in dets], dtype=torch.float64)
        assert torch.allclose(got[torch.argsort(got[:, 1])], starts.double()[torch.argsort(starts[:, 1])], atol=1e-6)
        for d in dets:
            assert d.score == pytest.approx(1 / (1 + math.exp(-2.0)), abs=1e-6)  # no classifier: logistic of Q(trigger)
            ref = box_outline(cam, torch.tensor(d.box, dtype=torch.float64)[None])[0].numpy()
            assert np.allclose(d.outline[:-1], ref) and np.allclose(d.outline[-1], d.outline[0])
            x, y = d.position
            assert (x, y) == pytest.approx((d.box[0] * math.cos(d.box[1]), d.box[0] * math.sin(d.box[1])))
            j = d.to_json()
            assert j["x"] == pytest.approx(x, abs=1e-4) and len(j["outline"]) == len(d.outline)
    # merging: with merge_iou 0 every start overlapping a kept one is a duplicate (neighbours overlap a little)
    det0 = Detector(cam, TriggerAtOnce(), None, env_options={"crop_size": 16}, merge_iou=0.0, rounds=1, num_envs=12)
    kept = det0.detect(frames[:1])[0]
    assert len(kept) < 6
    # the same as greedy suppression measuring every pair (equal scores: the starts in order)
    greedy = []
    for box in starts.double():
        if all(float(box_iou(cam, box, other)) <= 0.0 for other in greedy):
            greedy.append(box)
    got = torch.tensor([d.box for d in kept], dtype=torch.float64)
    assert torch.allclose(got, torch.stack(greedy), atol=1e-6)


def red_share(td):
    """A classifier of the painted frames: the share of a crop's pixels in the people's red."""
    px = td["pixels"].float()
    scale = 255.0 if px.max() > 1.5 else 1.0
    return ((px[:, 0] > 0.6 * scale) & (px[:, 1] < 0.4 * scale)).float().mean((1, 2))



def left_half_red(td):
    """:func:`red_share` of the crops' left halves only: its mean over a crop and its mirror image is red_share."""
    px = td["pixels"]
    return red_share({"pixels": px[..., : px.shape[-1] // 2]})


def test_detector_mirrored_scores(cam):
    """With ``mirror_scores`` every score is the mean over the crop and its mirror image: a classifier of the left
    half then scores as one of the whole crop does, at twice the classifier's passes."""
    frames = torch.stack([painted(cam, PEOPLE[:2])])
    opts = dict(env_options={"crop_size": 16}, select_threshold=0.0, merge_iou=1.0, rounds=1, num_envs=6)
    whole = Detector(cam, TriggerAtOnce(q=2.0), red_share, **opts)
    mirrored = Detector(cam, TriggerAtOnce(q=2.0), left_half_red, mirror_scores=True, **opts)
    half = Detector(cam, TriggerAtOnce(q=2.0), left_half_red, **opts)
    (a,), (b,), (c,) = whole.detect(frames), mirrored.detect(frames), half.detect(frames)
    assert len(a) == len(b) == len(c) == 6  # every start triggers, none merged
    assert [d.box for d in b] == [d.box for d in a]
    assert [d.score for d in b] == pytest.approx([d.score for d in a], abs=1e-6)
    assert max(d.score for d in a) > 0.05  # crops on the people score ...
    assert max(abs(x.score - y.score) for x, y in zip(sorted(a, key=lambda d: d.box), sorted(c, key=lambda d: d.box))) > 1e-3
    # ... and the left half alone scores otherwise; the mirror doubles the six starts' and six proposals' passes
    assert mirrored.net_evals == whole.net_evals + 6 + 6

def test_detector_accepting_time_outs(cam, never_trigger):
    """Runs that never trigger propose nothing, unless time-outs are accepted: then every run's last box is a
    proposal, kept when it scores at least the bar, and scored as any proposal is."""
    frames = torch.stack([painted(cam, PEOPLE[:1]), painted(cam, [])])
    opts = dict(env_options={"crop_size": 16, "max_steps": 1}, select_threshold=0.0, rounds=1, num_envs=12, merge_iou=1.0)
    assert Detector(cam, never_trigger, red_share, **opts).detect(frames) == [[], []]
    every = Detector(cam, never_trigger, red_share, accept_timeouts=0.0, **opts).detect(frames)
    assert [len(d) for d in every] == [6, 6]  # every start's one-step box, none merged (merge_iou 1)
    # the score is the classifier's on the crop of the reported box, as for triggered proposals
    env = OmniDetectionEnv(cam, frames, torch.zeros(2, 1, 5), torch.zeros(2, 1, dtype=torch.bool), mode="eval", crop_size=16)
    box = torch.tensor([d.box for d in every[0]], dtype=torch.float32)
    crops, _ = env.crop(box, env.crop_images(), torch.zeros(6, dtype=torch.long), torch.zeros(6, dtype=torch.long))
    from omnidrl.envs.base import as_pixels
    from tensordict import TensorDict

    ref = red_share(TensorDict({"pixels": as_pixels(crops)}, batch_size=[6]))
    assert sorted(d.score for d in every[0]) == pytest.approx(sorted(ref.tolist()), abs=1e-5)
    assert max(d.score for d in every[1]) == 0.0 and max(d.score for d in every[0]) > 0.1  # the person is red
    bar = max(d.score for d in every[0]) - 1e-6
    kept = Detector(cam, never_trigger, red_share, accept_timeouts=bar, **opts).detect(frames)
    assert [len(d) for d in kept] == [1, 0] and kept[0][0].box == pytest.approx(max(every[0], key=lambda d: d.score).box)
    with pytest.raises(ValueError, match="accept_timeouts"):
        Detector(cam, never_trigger, red_share, accept_timeouts=2.0)


class TriggerOnTheFirstPerson:
    """Triggers where its box is the first person's (PEOPLE[0]), and turns (beta+) everywhere else."""

    def __call__(self, td):
        on = (td["box"] - torch.tensor(PEOPLE[0])).abs().amax(-1) < 1e-4
        action = torch.where(on, TRIGGER, 2)
        td.set("action_value", torch.nn.functional.one_hot(action, NUM_ACTIONS).float())
        return td.set("action", torch.nn.functional.one_hot(action, NUM_ACTIONS))


class SnapToTheFirstPerson:
    """A stand-in refiner that puts every box on the first person, recording how many boxes it was given."""

    iterations = 1

    def __init__(self):
        self.given = []

    def refine(self, env, box, image_idx, images=None):
        self.given.append(box.shape[0])
        return torch.tensor(PEOPLE[0]).to(box).expand_as(box).clone()


def test_detector_searching_time_outs_again(cam):
    """Runs from the starts never reach the person; searched again from their refined box, which is on her,
    they trigger at once: one detection there (the rest merged), and the second search's steps count."""
    frames = torch.stack([painted(cam, PEOPLE[:1])])
    opts = dict(env_options={"crop_size": 16, "max_steps": 2}, select_threshold=0.0, rounds=1, num_envs=6)
    refiner = SnapToTheFirstPerson()
    plain = Detector(cam, TriggerOnTheFirstPerson(), red_share, refiner=refiner, **opts)
    assert plain.detect(frames) == [[]] and plain.net_evals == 6 + 6 * 2  # six starts scored, six runs of two steps
    refiner.given.clear()
    again = Detector(cam, TriggerOnTheFirstPerson(), red_share, refiner=refiner, retry_timeouts=True, **opts)
    (found,) = again.detect(frames)
    assert len(found) == 1 and found[0].box == pytest.approx(PEOPLE[0], abs=1e-5)
    assert refiner.given == [6, 6]  # the six time-outs, then their six triggers
    # starts scored, first runs, refinements, second runs of one step, refinements, proposals scored
    assert again.net_evals == 6 + 12 + 6 + 6 + 6 + 6
    with pytest.raises(ValueError, match="needs a refiner"):
        Detector(cam, TriggerOnTheFirstPerson(), red_share, retry_timeouts=True)
    with pytest.raises(ValueError, match="choose one"):
        Detector(cam, TriggerOnTheFirstPerson(), red_share, refiner=refiner, retry_timeouts=True, accept_timeouts=0.5)



def test_detector_counts_the_runs_merged_into_a_detection(cam):
    """Every run triggers at its start and the refiner puts every box on the first person: six proposals of one box,
    one detection that the six runs ended on (its own proposal and five duplicates); apart, each start its own."""
    frames = torch.stack([painted(cam, PEOPLE[:1])])
    opts = dict(env_options={"crop_size": 16}, select_threshold=0.0, rounds=1, num_envs=6)
    (snapped,) = Detector(cam, TriggerAtOnce(q=2.0), red_share, refiner=SnapToTheFirstPerson(), **opts).detect(frames)
    assert len(snapped) == 1 and snapped[0].runs == 6 and snapped[0].to_json()["runs"] == 6
    (apart,) = Detector(cam, TriggerAtOnce(q=2.0), red_share, **opts).detect(frames)
    assert len(apart) == 6 and all(d.runs == 1 for d in apart)

class ShiftOutwards:
    """A stand-in refiner: every box 10 % further from the axis and 0.05 rad turned, recording what it was given."""

    iterations = 1

    def __init__(self):
        self.seen = []

    def refine(self, env, box, image_idx, images=None):
        self.seen.append((box.clone(), image_idx.clone()))
        out = box.clone()
        out[:, 0] *= 1.1
        out[:, 1] += 0.05
        return out


def test_detector_reports_the_refined_boxes(cam):
    frames = torch.stack([painted(cam, PEOPLE[:1]), painted(cam, [])])
    plain = Detector(cam, TriggerAtOnce(q=2.0), None, env_options={"crop_size": 16}, merge_iou=1.0, rounds=1, num_envs=12)
    refiner = ShiftOutwards()
    refined = Detector(cam, TriggerAtOnce(q=2.0), None, env_options={"crop_size": 16}, merge_iou=1.0, rounds=1, num_envs=12,
                       refiner=refiner)
    before, after = plain.detect(frames), refined.detect(frames)
    assert len(refiner.seen) == 1 and refiner.seen[0][0].shape == (12, 5)  # every trigger of the round, in one call
    for a, b in zip(before, after):
        assert len(a) == len(b) == 6
        got = torch.tensor(sorted(d.box for d in b), dtype=torch.float64)
        want = torch.tensor(sorted(d.box for d in a), dtype=torch.float64)
        want[:, 0] *= 1.1
        want[:, 1] += 0.05
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        for d in b:  # outline and floor position follow the refined box
            ref = box_outline(cam, torch.tensor(d.box, dtype=torch.float64)[None])[0].numpy()
            assert np.allclose(d.outline[:-1], ref, atol=1e-3)
    assert refined.net_evals == plain.net_evals + 12


class OracleOnTruth:
    """The greedy IoU oracle acting in the detector's ground-truth-free env through a twin env with the truth."""

    def __init__(self, cam, truth):
        self.cam, self.truth = cam, truth

    def bind(self, detector):
        make = detector._env

        def env_with_truth(frames):
            env = make(frames)
            boxes = torch.zeros(frames.shape[0], 3, 5)
            valid = torch.zeros(frames.shape[0], 3, dtype=torch.bool)
            for i, people in enumerate(self.truth):
                if people:
                    boxes[i, : len(people)] = torch.tensor(people)
                    valid[i, : len(people)] = True
            boxes[~valid] = torch.tensor([1.0, 0.0, 0.0, 0.5, 1.0])
            env.data_boxes, env.data_valid = boxes, valid
            env.found = torch.zeros(env.num_envs, 3, dtype=torch.bool)
            self.oracle = GreedyIoUPolicy(env)
            return env

        detector._env = env_with_truth
        return detector

    def __call__(self, td):
        return self.oracle(td)


def test_detector_finds_several_people_with_an_oracle_policy(cam):
    truth = [PEOPLE, PEOPLE[1:2], []]
    policy = OracleOnTruth(cam, truth)
    # the oracle's trigger value is its IoU, and the score without a classifier its logistic: keep IoU >= 0.5
    det = policy.bind(Detector(cam, policy, None, env_options={"crop_size": 16}, merge_iou=0.3, rounds=2, num_envs=18, skip_idle=False,
                               min_score=1 / (1 + math.exp(-0.5))))
    frames = torch.stack([painted(cam, p) for p in truth])
    found = det.detect(frames)
    gt = [torch.tensor(p, dtype=torch.float64).reshape(-1, 5) for p in truth]
    results = [(torch.tensor([d.box for d in dets], dtype=torch.float64).reshape(-1, 5), torch.tensor([d.score for d in dets])) for dets in found]
    m = multi_person_metrics(results, gt, lambda a, b: box_iou(cam, a, b))
    assert m["recall"] == 1.0  # every person is found, and once only (duplicates merged)
    assert m["precision"] == 1.0 and len(found[2]) == 0
    assert det.net_evals > 0


def test_detector_slots_follow_the_batch(cam):
    """By default a batch of B frames is searched with min(64, max(6, 3 B)) slots; an explicit count is kept."""
    from omnidrl.detect import detect_slots

    assert [detect_slots(b) for b in (1, 2, 3, 16, 21, 22, 100)] == [6, 6, 9, 48, 63, 64, 64]
    det = Detector(cam, TriggerAtOnce(), None, env_options={"crop_size": 16})
    assert det._env(torch.zeros(5, 3, SIZE, SIZE, dtype=torch.uint8)).num_envs == 15
    fixed = Detector(cam, TriggerAtOnce(), None, env_options={"crop_size": 16}, num_envs=7)
    assert fixed._env(torch.zeros(5, 3, SIZE, SIZE, dtype=torch.uint8)).num_envs == 7
    with pytest.raises(ValueError, match="num_envs"):
        Detector(cam, TriggerAtOnce(), num_envs=0)


def test_detector_crop_backend(cam):
    """On the CPU the detector crops with OpenCV by default and observes no crop bounds; the same detections as
    with the agent's own backend when nothing reads the pixels; bad choices are refused naming the argument."""
    frames = torch.stack([painted(cam, PEOPLE[:2]), painted(cam, PEOPLE[2:])])
    runs = {}
    for backend in ("auto", "kornia"):
        det = Detector(cam, TriggerAtOnce(q=2.0), None, env_options={"crop_size": 16}, rounds=2, crop_backend=backend)
        env = det._env(frames)
        assert env.crop_backend == ("opencv" if backend == "auto" else "kornia") and "crop_bounds" not in env.reset().keys()
        runs[backend] = [[(d.box, d.score) for d in dets] for dets in det.detect(frames)]
    assert runs["auto"] == runs["kornia"]
    with pytest.raises(ValueError, match="crop_backend must be 'auto' or one of"):
        Detector(cam, TriggerAtOnce(), crop_backend="cv2")
    with pytest.raises(ValueError, match="runs on the CPU only"):
        Detector(cam, TriggerAtOnce(), crop_backend="opencv", device="meta")
    assert Detector(cam, TriggerAtOnce(), env_options={"crop_backend": "torch"}, device="meta").crop_backend == "torch"


def test_detector_rejects_bad_frames(cam):
    det = Detector(cam, TriggerAtOnce(), None, env_options={"crop_size": 16})
    with pytest.raises(FrameError, match="calibration is for 128x128"):
        det.detect(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="uint8"):
        det.detect(torch.zeros(1, 3, SIZE, SIZE))
    with pytest.raises(ValueError, match="rounds"):
        Detector(cam, TriggerAtOnce(), rounds=0)
    with pytest.raises(ValueError, match="merge_iou"):
        Detector(cam, TriggerAtOnce(), merge_iou=1.5)


# ---------------------------------------------------------------------- frames
def test_read_frames_images_folders_and_video(cam, tmp_path):
    imgs = [painted(cam, PEOPLE[:k]) for k in range(3)]
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, img in enumerate(imgs):
        cv2.imwrite(str(folder / f"{k:02d}.png"), cv2.cvtColor(img.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
    (folder / "notes.txt").write_text("not an image")
    got = list(read_frames(folder))
    assert [Path(n).name for n, _ in got] == ["00.png", "01.png", "02.png"]
    assert all(torch.equal(f, img) for (_, f), img in zip(got, imgs))  # RGB order, exact (PNG)
    assert torch.equal(next(iter(read_frames(folder / "01.png")))[1], imgs[1])
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (SIZE, SIZE))
    for img in imgs:
        writer.write(cv2.cvtColor(img.permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
    writer.release()
    frames = list(read_frames(video))
    assert len(frames) == 3 and frames[2][0].endswith("clip.avi#2")
    assert (frames[1][1].float() - imgs[1].float()).abs().mean() < 8  # JPEG-compressed
    with pytest.raises(FileNotFoundError, match="input not found"):
        read_frames(tmp_path / "missing.mp4")
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(FrameError, match="empty.mp4: not a readable video"):
        read_frames(tmp_path / "empty.mp4")
    (tmp_path / "nothing").mkdir()
    with pytest.raises(FrameError, match="no image files"):
        read_frames(tmp_path / "nothing")


# ---------------------------------------------------------------------- the recipe
@pytest.fixture(scope="module")
def workspace(cam, tmp_path_factory):
    """A calibration, frames, a video, and checkpoints of an untrained agent in the recipes' format."""
    root = tmp_path_factory.mktemp("detect")
    save_calibration(root / "calibration.yaml", cam)
    frames = root / "frames"
    frames.mkdir()
    for k in range(3):
        cv2.imwrite(str(frames / f"{k}.png"), cv2.cvtColor(painted(cam, PEOPLE[: k + 1]).permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
    preset = get_preset("smoke")
    probe = OmniDetectionEnv(cam, torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8), torch.zeros(1, 1, 5),
                             torch.zeros(1, 1, dtype=torch.bool), crop_size=preset.env.crop_size,
                             history_length=preset.env.history_length, box_features=preset.env.box_features)
    for network, env in (("multitask", "omni"), ("dqn", "omni"), ("multitask", "image")):
        torch.manual_seed(0)
        net = (MultiTaskNet if network == "multitask" else DQNNet)(preset.env.crop_size, extra_dim(probe))
        run = {"recipe": "test", "env": env, "data": "none", "seed": 0}
        Agent(net, probe).save(root / f"{network}-{env}.pt", config=preset, run=run)
    return root


def test_detector_keeps_the_checkpoints_episode_rules(workspace, cam):
    """A checkpoint trained with the no-undo rule and crop context is searched with both."""
    state = torch.load(workspace / "multitask-omni.pt", weights_only=True)
    state["config"]["env"].update(no_undo=True, crop_context=0.1)
    torch.save(state, workspace / "rules.pt")
    detector = Detector.from_checkpoint(workspace / "rules.pt", cam)
    env = detector._env(torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8))
    assert env.no_undo and env.crop_context == 0.1
    assert "action_mask" in detector.policy.in_keys


def test_detector_start_rings(workspace, cam):
    """'auto' searches rings at 1, 2 and 3 times an agent's one start distance; None the agent's own; or as given."""
    from omnidrl.detect import detect_start_rings

    assert detect_start_rings(1.0) == (1.0, 2.0, 3.0) and detect_start_rings(1.5) == (1.5, 3.0, 4.5)
    assert detect_start_rings((1.0, 2.2)) == (1.0, 2.2)  # trained with several rings: its own
    rho0 = torch.load(workspace / "multitask-omni.pt", weights_only=True)["config"]["env"]["start_rho"]
    rho0 = float(rho0[0] if isinstance(rho0, (list, tuple)) else rho0)
    frame = torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8)
    for rings, want in (("auto", (rho0, 2 * rho0, 3 * rho0)), (None, (rho0,)), ((0.8, 1.9), (0.8, 1.9))):
        env = Detector.from_checkpoint(workspace / "multitask-omni.pt", cam, start_rings=rings)._env(frame)
        starts = env.test_starts()
        assert starts.shape[0] == 6 * len(want)  # one ring of the agent's six starts per distance
        assert sorted(set(round(float(r), 5) for r in starts[:, 0])) == pytest.approx(sorted(want))
    with pytest.raises(ValueError, match="start_rings"):
        Detector.from_checkpoint(workspace / "multitask-omni.pt", cam, start_rings=(1.0, -2.0))


def run_detect(*args):
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import detect as recipe
    finally:
        sys.path.pop(0)
    return recipe.main([str(a) for a in args] + ["--no-progress"])


def test_detect_recipe_batches_files_and_answers_live_frames_one_by_one():
    from omnidrl.detect import DETECT_BATCH

    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import detect as recipe
    finally:
        sys.path.pop(0)
    base = ["--calibration", "c.yaml"]
    assert recipe.parse_args(["--input", "frames/", *base]).batch == DETECT_BATCH
    assert recipe.parse_args(["--input", "0", *base]).batch == 1  # a camera
    assert recipe.parse_args(["--input", "rtsp://cam/stream", *base]).batch == 1
    assert recipe.parse_args(["--input", "0", "--batch", "4", *base]).batch == 4
    assert recipe.parse_args(["--input", "0", *base]).start_rings == "auto"
    assert recipe.parse_args(["--input", "0", "--start-rings", "agent", *base]).start_rings is None
    assert recipe.parse_args(["--input", "0", "--start-rings", "1", "2.5", *base]).start_rings == (1.0, 2.5)
    for bad in (["x"], ["0"], ["nan"], ["1", "200"]):
        with pytest.raises(SystemExit):
            recipe.parse_args(["--input", "0", "--start-rings", *bad, *base])


def test_detect_recipe_on_a_folder(workspace):
    out = workspace / "out-folder"
    m = run_detect("--checkpoint", workspace / "multitask-omni.pt", "--input", workspace / "frames",
                   "--calibration", workspace / "calibration.yaml", "--out", out, "--batch", 2)
    lines = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    assert [ln["frame"] for ln in lines] == [0, 1, 2] and lines[2]["source"].endswith("2.png")
    for ln in lines:
        for d in ln["detections"]:
            assert {"x", "y", "rho", "beta", "width", "height", "score", "outline"} <= set(d)
            assert d["x"] == pytest.approx(d["rho"] * math.cos(d["beta"]), abs=1e-3) and 0 <= d["score"] <= 1
    assert m["frames"] == 3 and m["frames_per_s"] > 0 and json.loads((out / "metrics.json").read_text())["frames"] == 3
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(out / "detections.rrd")).stream().to_chunks()}
    assert "/image/detect/image" in paths


def test_detect_recipe_on_a_dataset_scores_against_its_people(workspace, cam):
    from omnidrl.data.dataset import ImageRecord, PersonRecord, write_dataset

    records = [ImageRecord(file=f"{k}.png", split="test", people=[PersonRecord(box=b) for b in PEOPLE[: k + 1]]) for k in range(2)]
    write_dataset(workspace / "data", cam, records, [painted(cam, PEOPLE[: k + 1]) for k in range(2)], progress=False, name="two")
    m = run_detect("--checkpoint", workspace / "dqn-omni.pt", "--data", workspace / "data", "--out", workspace / "out-data", "--no-record")
    assert m["people"] == 3 and m["images"] == 2 and 0 <= m["ap50"] <= 1
    assert not (workspace / "out-data" / "detections.rrd").exists()
    from omnidrl.detect import DETECT_BATCH

    assert json.loads((workspace / "out-data" / "metrics.json").read_text())["batch"] == DETECT_BATCH  # files: batched


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing_input", "input not found"),
        ("empty_video", "not a readable video"),
        ("wrong_size", "calibration is for 64x64"),
        ("image_agent", "trained on the 'image' environment"),
        ("missing_checkpoint", "not found"),
        ("missing_calibration", "calibration file not found"),
    ],
)
def test_detect_recipe_bad_input_exits_with_one_message(workspace, case, message, capsys):
    small = workspace / "small.yaml"
    if not small.exists():
        f = 24.0
        save_calibration(small, UnifiedCamera.from_opencv([[f, 0, 32], [0, f, 32], [0, 0, 1]], [0, 0, 0, 0], 0.9, (64, 64), look_down_pose(1.3)))
    (workspace / "empty.mp4").write_bytes(b"")
    args = {"checkpoint": workspace / "multitask-omni.pt", "input": workspace / "frames", "calibration": workspace / "calibration.yaml"}
    if case == "missing_input":
        args["input"] = workspace / "nope.mp4"
    elif case == "empty_video":
        args["input"] = workspace / "empty.mp4"
    elif case == "wrong_size":
        args["calibration"] = small
    elif case == "image_agent":
        args["checkpoint"] = workspace / "multitask-image.pt"
    elif case == "missing_checkpoint":
        args["checkpoint"] = workspace / "none.pt"
    elif case == "missing_calibration":
        args["calibration"] = workspace / "none.yaml"
    out = workspace / f"out-{case}"
    with pytest.raises(SystemExit) as exc:
        run_detect(*sum(([f"--{k}", v] for k, v in args.items()), []), "--out", out, "--no-record")
    text = str(exc.value.code) + capsys.readouterr().err
    assert exc.value.code != 0 and message in text
    if case == "wrong_size":  # the frames were refused before any line was written; the file is valid (empty)
        assert (out / "detections.jsonl").read_text() == ""


def test_detect_recipe_as_a_command_prints_no_traceback(workspace):
    import os
    import subprocess

    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(REPO / "recipes" / "detect.py"), "--checkpoint", str(workspace / "multitask-omni.pt"),
                          "--input", str(workspace / "missing.mp4"), "--calibration", str(workspace / "calibration.yaml")],
                         capture_output=True, text=True, timeout=300, env=env, cwd=workspace)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "error: input not found" in res.stderr and "missing.mp4" in res.stderr


def test_detect_recipe_scaled_and_scored_against_rotated_boxes(workspace, cam, capsys):
    """--scale searches smaller frames but reports outlines in the input's pixels (each outline is its
    world box's outline through the input's calibration); --rbox-annotations scores them."""
    from omnidrl.rbox import enclosing_rbox

    annotations = {"images": [], "annotations": [], "categories": [{"id": 1, "name": "person"}]}
    for k in range(3):
        annotations["images"].append({"id": k, "file_name": f"{k}.png", "width": SIZE, "height": SIZE})
        for box in PEOPLE[: k + 1]:
            outline = box_outline(cam, torch.tensor(box, dtype=torch.float64)[None])[0].numpy()
            annotations["annotations"].append({"image_id": k, "bbox": enclosing_rbox(outline), "category_id": 1})
    (workspace / "rboxes.json").write_text(json.dumps(annotations))
    out = workspace / "out-rbox"
    m = run_detect("--checkpoint", workspace / "multitask-omni.pt", "--input", workspace / "frames", "--calibration",
                   workspace / "calibration.yaml", "--scale", "0.5", "--rbox-annotations", workspace / "rboxes.json",
                   "--out", out, "--no-record", "--rounds", "1")
    assert m["rbox"]["people"] == 6 and m["rbox"]["images"] == 3 and 0 <= m["rbox"]["ap50"] <= 1 and m["scale"] == 0.5
    lines = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    dets = [d for ln in lines for d in ln["detections"]]
    assert dets, "the untrained agent proposes something"
    for d in dets:
        box = torch.tensor([d["rho"], d["beta"], d["z"], d["width"], d["height"]], dtype=torch.float64)
        expected = box_outline(cam, box[None])[0].numpy()
        assert np.abs(np.asarray(d["outline"])[:-1] - expected).max() < 0.05  # the input's pixels, not the searched ones
        assert len(d["rbox"]) == 5 and d["rbox"][2] > 0
    with pytest.raises(SystemExit):
        run_detect("--checkpoint", workspace / "multitask-omni.pt", "--data", workspace / "data", "--rbox-annotations", "x.json")
    assert "--rbox-annotations goes with --input" in capsys.readouterr().err


def test_detect_and_evaluate_on_a_dataset_with_a_camera_per_image(workspace, cam):
    """A version-2 dataset of two calibrations: each frame is searched through its own camera."""
    from omnidrl.data.dataset import ImageRecord, PersonRecord, write_dataset

    f = 0.3 * SIZE
    other = UnifiedCamera.from_opencv([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1]], [0, 0, 0, 0], 0.9, (SIZE, SIZE), look_down_pose(1.3))
    records = [ImageRecord(file=f"{k}.png", split="test", camera=("a", "b")[k % 2], people=[PersonRecord(box=PEOPLE[k])])
               for k in range(3)]
    images = [painted((cam, other)[k % 2], PEOPLE[k : k + 1]) for k in range(3)]
    write_dataset(workspace / "two-cams", {"a": cam, "b": other}, records, images, progress=False, name="two-cams")
    m = run_detect("--checkpoint", workspace / "multitask-omni.pt", "--data", workspace / "two-cams",
                   "--out", workspace / "out-two-cams", "--no-record")
    assert m["images"] == 3 and m["people"] == 3 and m["frames"] == 3
    lines = [json.loads(x) for x in (workspace / "out-two-cams" / "detections.jsonl").read_text().splitlines()]
    assert sorted(ln["frame"] for ln in lines) == [0, 1, 2]
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import evaluate
    finally:
        sys.path.pop(0)
    metrics = evaluate.main(["--checkpoint", str(workspace / "multitask-omni.pt"), "--data", str(workspace / "two-cams"),
                             "--no-record", "--out", str(workspace / "eval-two-cams")])
    assert metrics["images"] == 3


def test_detect_writes_coco_results_pictures_and_a_video(workspace, cam):
    """The COCO results file holds every detection line's outline as segmentation and bbox, and the
    world position; --save-images and --save-video draw the frames."""
    out = workspace / "out-coco"
    run_detect("--checkpoint", workspace / "multitask-omni.pt", "--input", workspace / "frames", "--calibration",
               workspace / "calibration.yaml", "--out", out, "--no-record", "--save-images", "--save-video", "--device", "auto")
    lines = [json.loads(x) for x in (out / "detections.jsonl").read_text().splitlines()]
    coco = json.loads((out / "detections.coco.json").read_text())
    dets = [d for ln in lines for d in ln["detections"]]
    assert [im["id"] for im in coco["images"]] == [ln["frame"] for ln in lines] and len(coco["annotations"]) == len(dets)
    for a, d in zip(coco["annotations"], dets):
        outline = np.asarray(d["outline"])
        assert a["segmentation"][0] == pytest.approx(outline.reshape(-1).tolist(), abs=0.01)
        assert a["bbox"][:2] == pytest.approx(outline.min(0).tolist(), abs=0.01)
        assert a["world"]["x"] == d["x"] and a["category_id"] == 1 and a["score"] == d["score"]
    assert len(list((out / "frames").glob("*.jpg"))) == 3
    capture = cv2.VideoCapture(str(out / "detections.mp4"))
    assert capture.isOpened() and int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    capture.release()
    # --show-score: the pictures draw only the detections scoring at least it; the files keep every one
    shown = workspace / "out-shown"
    run_detect("--checkpoint", workspace / "multitask-omni.pt", "--input", workspace / "frames", "--calibration",
               workspace / "calibration.yaml", "--out", shown, "--save-images", "--show-score", "1")
    assert (shown / "detections.jsonl").read_text() == (out / "detections.jsonl").read_text()
    frames = {Path(name).name: f for name, f in read_frames(workspace / "frames")}
    camera = load_camera(workspace / "calibration.yaml")
    for k, ln in enumerate(lines):
        bare = draw_detections(frames[Path(ln["source"]).name], [d for d in ln["detections"] if d["score"] >= 1], camera)
        drawn = cv2.imread(str(shown / "frames" / f"{k:06d}.jpg"))
        assert np.abs(drawn.astype(int) - bare.astype(int)).mean() < 2  # JPEG's rounding: no outline drawn
        if ln["detections"]:
            full = cv2.imread(str(out / "frames" / f"{k:06d}.jpg"))
            assert np.abs(full.astype(int) - bare.astype(int)).mean() > np.abs(drawn.astype(int) - bare.astype(int)).mean()
    assert any(ln["detections"] for ln in lines)


def test_read_frames_refuses_a_camera_that_is_not_there():
    with pytest.raises(FrameError, match="could not read a frame from this camera or stream"):
        read_frames("97")


def test_detect_max_steps_caps_every_run(workspace, cam):
    """--max-steps replaces the checkpoint's step limit: an untrained agent (which rarely triggers) then stops each
    run at that many steps, so the frame costs at most starts x steps evaluations."""
    det = Detector.from_checkpoint(workspace / "multitask-omni.pt", cam, max_steps=3, rounds=1)
    assert det._env(torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8)).max_steps == 3
    det.detect(torch.stack([painted(cam, PEOPLE)]))
    assert 0 < det.net_evals <= 6 + 6 * 3 + 6  # start scores, at most 3 steps of 6 runs, the proposals' scores
    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        Detector.from_checkpoint(workspace / "multitask-omni.pt", cam, max_steps=0)
    # a trigger bias above any value: every run triggers at its first step (the starts' scores, one step of each run
    # selected, the proposals' scores), where the unbiased agent's runs took more
    unbiased = det.net_evals
    det = Detector.from_checkpoint(workspace / "multitask-omni.pt", cam, max_steps=3, rounds=1, trigger_bias=1e6)
    k = det._env(torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8)).num_starts
    found = det.detect(torch.stack([painted(cam, PEOPLE)]))
    assert 0 < det.net_evals <= 3 * k and det.net_evals < unbiased and len(found[0]) >= 1
    for bad in (float("nan"), "big"):
        with pytest.raises(ValueError, match="trigger_bias must be a"):
            Detector.from_checkpoint(workspace / "multitask-omni.pt", cam, trigger_bias=bad)
    out = workspace / "out-steps"
    m = run_detect("--checkpoint", workspace / "multitask-omni.pt", "--input", workspace / "frames", "--calibration",
                   workspace / "calibration.yaml", "--out", out, "--max-steps", 5)
    assert json.loads((out / "metrics.json").read_text())["max_steps"] == 5 and m["frames"] == 3


def test_detector_search_without_tensordicts_is_run_pairs():
    """The shipped agent (no-undo rule, rings of starts) on rendered scenes: BoxSearchEnv.search, which the detector
    runs, gives every run what run_pairs gives through TorchRL's step with skip_idle (the same triggers and step
    counts, boxes and trigger values), with more runs than slots; the detections are those of the TensorDict path;
    search is refused outside eval mode and with continue_after_trigger."""
    from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera
    from omnidrl.evaluation import run_pairs
    from omnidrl.pretrained import pretrained_path

    camera = synthetic_camera(256)
    renderer = SceneRenderer(camera, RenderConfig(image_size=(256, 256)))
    frames = torch.stack([renderer.render(i).image for i in range(2)])
    detector = Detector.from_checkpoint(pretrained_path("catadioptric"), camera, max_steps=40)
    env = detector._env(frames.clone(memory_format=torch.channels_last))
    pairs = torch.stack(torch.meshgrid(torch.arange(2), torch.arange(env.num_starts), indexing="ij"), -1).reshape(-1, 2)
    assert env.no_undo and pairs.shape[0] > 2 * env.num_envs
    with torch.no_grad():
        want = run_pairs(env, detector.policy, pairs, skip_idle=True)
        got = env.search(detector.values, pairs)
    assert 0 < int(got["triggered"].sum()) < pairs.shape[0] and (got["steps"][~got["triggered"]] == 40).all()
    assert torch.equal(got["triggered"], want["triggered"]) and torch.equal(got["steps"], want["steps"])
    torch.testing.assert_close(got["box"], want["box"], rtol=0, atol=1e-5)
    torch.testing.assert_close(got["confidence"], want["confidence"], rtol=0, atol=1e-4)
    # and from given boxes (a second search from where the first runs ended): the same again
    with torch.no_grad():
        want = run_pairs(env, detector.policy, pairs, skip_idle=True, boxes=got["box"])
        again = env.search(detector.values, pairs, got["box"])
    assert torch.equal(again["triggered"], want["triggered"]) and torch.equal(again["steps"], want["steps"])
    torch.testing.assert_close(again["box"], want["box"], rtol=0, atol=1e-5)
    assert not torch.equal(again["steps"], got["steps"])  # they did start elsewhere
    fast = detector.detect(frames)
    detector.values = None  # the TensorDict path: run_pairs with the greedy policy
    slow = detector.detect(frames)
    assert [len(d) for d in fast] == [len(d) for d in slow] and sum(len(d) for d in fast) > 0
    for a, b in zip(sum(fast, []), sum(slow, [])):
        assert a.score == pytest.approx(b.score, abs=1e-5) and np.allclose(a.box, b.box, atol=1e-5)
    gt = torch.zeros(2, 1, 5)
    with pytest.raises(ValueError, match="eval mode"):
        OmniDetectionEnv(camera, frames, gt, torch.zeros(2, 1, dtype=torch.bool), num_envs=2).search(detector.values, pairs)
    with pytest.raises(ValueError, match="continue_after_trigger"):
        OmniDetectionEnv(camera, frames, gt, torch.zeros(2, 1, dtype=torch.bool), num_envs=2, mode="eval",
                         continue_after_trigger=True).search(detector.values, pairs)


def test_detector_frame_after_frame_reuses_its_environment():
    """Frames searched one by one (a camera) reuse the last frame's environment with the new image in it (the
    last frame's inhibition of return gone): the detections of a detector that builds a new one for every frame."""
    from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera
    from omnidrl.pretrained import pretrained_path

    camera = synthetic_camera(256)
    renderer = SceneRenderer(camera, RenderConfig(image_size=(256, 256), num_people=(2, 3)))
    frames = [renderer.render(10 + i).image[None] for i in range(3)]
    detector = Detector.from_checkpoint(pretrained_path("catadioptric"), camera, max_steps=40)
    reused, fresh, envs = [], [], set()
    for frame in frames:
        reused.append(detector.detect(frame)[0])
        envs.add(id(detector._last_env[1]))
    for frame in frames:
        detector._last_env = None
        fresh.append(detector.detect(frame)[0])
    assert len(envs) == 1 and sum(len(d) for d in reused) >= 3
    for a, b in zip(reused, fresh):
        assert [(d.box, d.score, d.search_round) for d in a] == [(d.box, d.score, d.search_round) for d in b]
    detector.crop_backend = "kornia"  # another setting: a new environment
    detector.detect(frames[0])
    assert id(detector._last_env[1]) not in envs


def test_merging_measures_every_pair_that_could_be_a_duplicate(cam):
    """The pairs the merge skips (their outline rectangles overlap too little) are exactly pairs whose IoU is at most
    merge_iou: against every pair's IoU measured by box_iou, on boxes crowded on one frame."""
    g = torch.Generator().manual_seed(3)
    n = 60
    u = torch.rand(n, 5, generator=g, dtype=torch.float64)
    boxes = torch.stack((1.2 + 0.8 * u[:, 0], 0.6 * u[:, 1], torch.zeros(n), 0.4 + 0.4 * u[:, 3], 1.4 + 0.4 * u[:, 4]), -1)
    outlines = box_outline(cam.to("cpu", torch.float64), boxes)
    rects = torch.cat((outlines.amin(1) - 2.0, outlines.amax(1) + 2.0), -1)
    order = torch.randperm(n, generator=g)
    rank = torch.empty(n, dtype=torch.long)
    rank[order] = torch.arange(n)
    for merge_iou in (0.1, 0.3, 0.6):
        det = Detector(cam, lambda td: td, merge_iou=merge_iou)
        areas = box_outline_area(cam.to("cpu", torch.float64), boxes)
        every = torch.arange(n)
        got = det._overlaps(boxes, rects, areas, torch.zeros(n, dtype=torch.long), rank, every, every, [[]], [[]], [[]])
        ii, jj = torch.tril_indices(n, n, -1)
        ious = box_iou(cam.to("cpu", torch.float64), boxes[ii], boxes[jj])
        want = set()
        for i, j, iou in zip(ii.tolist(), jj.tolist(), ious.tolist()):
            if iou > merge_iou:  # the later-ranked one of the pair is the candidate duplicate
                want.add((i, j) if rank[i] > rank[j] else (j, i))
        found = {(i, j) for i, pairs in got.items() for j, iou in pairs if iou > merge_iou}
        assert found == want and len(want) > 5, merge_iou
        measured = sum(len(v) for v in got.values())
        assert measured < n * (n - 1) / 2  # and not every pair was measured


def test_grid_proposals_of_an_agent_without_a_shipped_refiner_are_refused_naming_the_option(workspace):
    out = workspace / "out-grid-no-refiner"
    with pytest.raises(SystemExit, match="--proposals grid: .*give --refiner FILE"):
        run_detect("--checkpoint", workspace / "multitask-omni.pt", "--input", workspace / "frames", "--calibration",
                   workspace / "calibration.yaml", "--out", out, "--proposals", "grid")
    assert not out.exists()  # refused before anything is written
