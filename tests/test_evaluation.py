"""Tests of the test protocol (omnidrl.evaluation): the sequential reading of runs and the paper's
metrics on hand-built records, start selection, batched runs and the oracle end to end."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.envs import NUM_ACTIONS, TRIGGER, OmniDetectionEnv
from omnidrl.envs.oracle import GreedyIoUPolicy
from omnidrl.evaluation import RunRecords, box_scores, detection_metrics, roc_auc, evaluate, format_paper_table, run_pairs, select_pairs
from omnidrl.geometry import box_iou, box_mask

F64 = torch.float64
PEOPLE = [(2.0, 0.5, 0.0, 0.55, 1.7), (1.6, -2.2, 0.0, 0.6, 1.6), (2.5, 2.0, 0.0, 0.5, 1.8)]


pytestmark = pytest.mark.usefixtures("one_thread")


def records(rows) -> RunRecords:
    """RunRecords from rows (image, start, triggered, steps, iou, (rho, beta), (target rho, target beta))."""
    col = list(zip(*rows))
    box = torch.tensor([[r, b, 0.0, 0.5, 1.7] for r, b in col[5]])
    target = torch.tensor([[r, b, 0.0, 0.5, 1.7] for r, b in col[6]])
    return RunRecords(
        image_index=torch.tensor(col[0]), start_index=torch.tensor(col[1]), score=torch.zeros(len(rows)),
        triggered=torch.tensor(col[2]), steps=torch.tensor(col[3]), iou=torch.tensor(col[4]),
        box=box, target_box=target, confidence=torch.full((len(rows),), math.nan),
    )


# rows in scrambled order; rank is the order in which each image's runs are read
ROWS = [
    # image 1: its only run triggers badly
    ((1, 0, True, 8, 0.4, (1.0, 0.2), (1.3, 0.25)), 0),
    # image 0: rank 0 runs out of steps, rank 1 triggers (the detection), rank 2 would trigger too
    ((0, 4, True, 5, 0.9, (2.0, 0.5), (2.0, 0.5)), 2),
    ((0, 2, True, 12, 0.7, (2.1, 3.1), (2.0, -3.1)), 1),
    ((0, 3, False, 100, 0.1, (2.0, 1.0), (2.0, 0.5)), 0),
    # image 2: nothing triggers
    ((2, 1, False, 100, 0.0, (1.0, 0.0), (2.0, 2.0)), 1),
    ((2, 5, False, 100, 0.2, (1.0, 0.0), (2.0, 2.0)), 0),
    # image 3 has no run at all
]


def test_detection_metrics_by_hand():
    recs = records([r for r, _ in ROWS])
    rank = torch.tensor([k for _, k in ROWS])
    m = detection_metrics(recs, rank, num_images=4, iou_threshold=0.6)
    # steps per image: 100 + 12 (stops at the first trigger), 8, 100 + 100, 0 (no run)
    assert m["avg_steps"] == pytest.approx((112 + 8 + 200 + 0) / 4)
    assert m["images"] == 4 and m["detections"] == 2
    assert m["avg_iou"] == pytest.approx((0.7 + 0.4) / 2)
    assert m["correct_pct"] == pytest.approx(25.0)  # only image 0's detection has IoU >= 0.6
    # position errors of the two detections: rho 0.1 and -0.3; beta 3.1 - (-3.1) wraps to 6.2 - 2 pi, and -0.05
    e_rho = [0.1, -0.3]
    e_beta = [6.2 - 2 * math.pi, -0.05]
    assert m["rmse_rho"] == pytest.approx(math.sqrt(sum(e * e for e in e_rho) / 2), abs=1e-6)
    assert m["std_rho"] == pytest.approx(0.2, abs=1e-6)  # population std around the mean -0.1
    assert m["rmse_beta"] == pytest.approx(math.sqrt(sum(e * e for e in e_beta) / 2), abs=1e-6)
    assert m["std_beta"] == pytest.approx(abs(e_beta[0] - e_beta[1]) / 2, abs=1e-6)
    # tau moves the correct percentage only
    m2 = detection_metrics(recs, rank, num_images=4, iou_threshold=0.3)
    assert m2["correct_pct"] == pytest.approx(50.0) and m2["avg_iou"] == m["avg_iou"]


def test_accepted_time_outs_end_the_search_where_they_stand():
    """A run that ran out of steps but was accepted ends its image's search as a trigger would:
    the same records as the hand-worked test above, image 0's first run (100 steps, IoU 0.1)
    and image 2's second run accepted."""
    recs = records([r for r, _ in ROWS])
    rank = torch.tensor([k for _, k in ROWS])
    recs.accepted = torch.tensor([False, False, False, True, False, False])
    m = detection_metrics(recs, rank, num_images=4, iou_threshold=0.6)
    assert m["avg_steps"] == pytest.approx((100 + 8 + 200 + 0) / 4)  # image 0 stops at its first run now
    assert m["accepted_detections"] == 1 and "accepted_detections" not in detection_metrics(records([r for r, _ in ROWS]), rank, 4)
    assert m["detections"] == 2 and m["avg_iou"] == pytest.approx((0.1 + 0.4) / 2) and m["correct_pct"] == 0.0
    recs.accepted = torch.tensor([False, False, False, False, True, False])  # image 2: the second run read
    m = detection_metrics(recs, rank, num_images=4, iou_threshold=0.6)
    assert m["detections"] == 3 and m["accepted_detections"] == 1 and m["avg_steps"] == pytest.approx((112 + 8 + 200 + 0) / 4)
    assert m["avg_iou"] == pytest.approx((0.7 + 0.4 + 0.0) / 3)


def test_roc_auc_against_counting_pairs():
    """The Mann–Whitney AUC from mid-ranks equals the share of (positive, negative) pairs ordered right,
    ties counting half; by hand on a tiny case; NaN with one class only."""
    assert roc_auc(torch.tensor([0.9, 0.1, 0.5, 0.5]), torch.tensor([1, 0, 1, 0])) == pytest.approx((1 + 1 + 1 + 0.5) / 4)
    g = torch.Generator().manual_seed(0)
    for n in (7, 60, 301):
        scores = (torch.rand(n, generator=g) * 10).round() / 10  # many ties
        labels = (torch.rand(n, generator=g) < 0.4).long()
        labels[:2] = torch.tensor([0, 1])
        pos, neg = scores[labels == 1], scores[labels == 0]
        pairs = (pos[:, None] > neg[None]).double() + 0.5 * (pos[:, None] == neg[None]).double()
        assert roc_auc(scores, labels) == pytest.approx(float(pairs.mean()), abs=1e-12)
    assert math.isnan(roc_auc(torch.rand(5), torch.ones(5, dtype=torch.long)))


def test_detection_metrics_edge_cases():
    recs = records([((0, 0, False, 100, 0.1, (1.0, 0.0), (2.0, 0.0))), ((1, 0, False, 40, 0.0, (1.0, 0.0), (2.0, 0.0)))])
    m = detection_metrics(recs, torch.tensor([0, 0]), num_images=2)
    assert m["detections"] == 0 and m["correct_pct"] == 0 and m["avg_iou"] == 0 and m["avg_steps"] == 70
    assert all(math.isnan(m[k]) for k in ("rmse_rho", "rmse_beta", "std_rho", "std_beta"))
    m = detection_metrics(recs, torch.tensor([0, 0]), num_images=2, world_boxes=False)
    assert all(math.isnan(m[k]) for k in ("rmse_rho", "rmse_beta", "std_rho", "std_beta"))  # pixel boxes: no position


def test_select_pairs_threshold():
    scores = torch.tensor([[0.2, 0.9, 0.5, 0.1], [0.1, 0.2, 0.3, 0.4], [0.6, 0.6, 0.0, 0.7]])
    pairs, rank = select_pairs(scores, 0.5)
    # image 0: 0.9 then 0.5 (the threshold is inclusive); image 1: none reaches it, the best runs alone;
    # image 2: 0.7, then the tie 0.6 / 0.6 in start order
    assert pairs.tolist() == [[0, 1], [0, 2], [1, 3], [2, 3], [2, 0], [2, 1]]
    assert rank.tolist() == [0, 1, 0, 0, 1, 2]
    pairs, rank = select_pairs(scores, 0.95)
    assert pairs.tolist() == [[0, 1], [1, 3], [2, 3]] and rank.tolist() == [0, 0, 0]
    pairs, rank = select_pairs(scores, 0.0)
    assert len(pairs) == 12 and pairs[:4, 1].tolist() == [1, 2, 0, 3]


def test_select_pairs_without_threshold_runs_all_starts():
    pairs, rank = select_pairs(torch.zeros(2, 3), None)
    assert pairs.tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]] and rank.tolist() == [0, 1, 2, 0, 1, 2]


def test_select_pairs_without_threshold_keeps_start_order():
    pairs, _ = select_pairs(torch.tensor([[0.1, 0.9, 0.5]]), None)
    assert pairs.tolist() == [[0, 0], [0, 1], [0, 2]]


# ---------------------------------------------------------------------- batched runs and the oracle
@pytest.fixture(scope="module")
def cam():
    return UnifiedCamera.from_opencv([[60, 0, 80], [0, 60, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160), look_down_pose(1.3))


def eval_env(cam, num_envs, **kwargs):
    images = torch.full((len(PEOPLE), 3, 160, 160), 60, dtype=torch.uint8)
    for i, box in enumerate(PEOPLE):
        images[i, 0][box_mask(cam, torch.tensor(box, dtype=F64))] = 220
    gt = torch.tensor(PEOPLE)[:, None, :]
    kwargs.setdefault("crop_size", 24)
    return OmniDetectionEnv(cam, images, gt, torch.ones(len(PEOPLE), 1, dtype=torch.bool), num_envs=num_envs,
                            mode="eval", **kwargs)


class TriggerAfterStartIndex(TensorDictModuleBase):
    """Moves (rho+) until it has taken start_index actions, then triggers: each run lasts start_index + 1 steps."""

    in_keys = ["step_count", "start_index"]
    out_keys = ["action", "action_value"]

    def forward(self, td):
        trigger = td["step_count"][:, 0] >= td["start_index"]
        action = torch.where(trigger, TRIGGER, 0)
        td.set("action", torch.nn.functional.one_hot(action, NUM_ACTIONS))
        td.set("action_value", torch.nn.functional.one_hot(action, NUM_ACTIONS).float() * 0.5)
        return td


@pytest.mark.parametrize("num_envs", [4, 32])  # fewer slots than runs (slots are recycled), and spare slots
def test_run_pairs_bookkeeping(cam, num_envs):
    env = eval_env(cam, num_envs)
    pairs = torch.tensor([[i, k] for i in range(3) for k in range(6)])[torch.randperm(18, generator=torch.Generator().manual_seed(0))]
    out = run_pairs(env, TriggerAfterStartIndex(), pairs)
    assert out["triggered"].all()
    assert torch.equal(out["steps"], pairs[:, 1] + 1)
    torch.testing.assert_close(out["target_box"], torch.tensor(PEOPLE)[pairs[:, 0]])  # one person per image
    assert (out["confidence"] == 0.5).all()
    # the final boxes: the start moved outwards start_index times by 0.2 w (w = 1.6 m)
    torch.testing.assert_close(out["box"][:, 0], 1.0 + 0.32 * pairs[:, 1].float(), rtol=0, atol=1e-5)


def test_evaluate_with_the_oracle(cam):
    env = eval_env(cam, num_envs=8, max_steps=60)
    scorer = lambda td: td["iou"].reshape(-1)  # noqa: E731 - the oracle's classifier: the true IoU
    metrics, recs = evaluate(env, GreedyIoUPolicy(env), scorer, select_threshold=1e-6, progress=False)
    # the first run of each image starts from the start box that truly overlaps its person most
    starts = env.test_starts().double()
    truth = torch.stack([box_iou(cam, starts, torch.tensor(p, dtype=F64)) for p in PEOPLE])  # (3, 6)
    first = [int(recs.start_index[(recs.image_index == i)][0]) for i in range(3)]
    assert first == truth.argmax(1).tolist()
    assert len(recs.image_index) == int((truth > 0).sum())  # every overlapping start is selected
    assert metrics["images"] == 3 and metrics["detections"] == 3
    assert metrics["correct_pct"] == 100.0 and 0.6 <= metrics["avg_iou"] <= 1.0
    # each search stops at its first run's trigger: that run is the detection
    first_run = torch.stack([torch.nonzero(recs.image_index == i)[0, 0] for i in range(3)])
    assert recs.triggered[first_run].all()
    assert metrics["avg_steps"] == pytest.approx(recs.steps[first_run].float().mean().item())
    assert metrics["avg_iou"] == pytest.approx(recs.iou[first_run].mean().item())
    # position errors against the ground truth, by hand
    det, truth_box = recs.box[first_run].double(), torch.tensor(PEOPLE, dtype=F64)
    torch.testing.assert_close(recs.target_box[first_run].double(), truth_box)
    e_rho = det[:, 0] - truth_box[:, 0]
    e_beta = torch.remainder(det[:, 1] - truth_box[:, 1] + math.pi, 2 * math.pi) - math.pi
    assert metrics["rmse_rho"] == pytest.approx(e_rho.pow(2).mean().sqrt().item(), abs=1e-6)
    assert metrics["std_rho"] == pytest.approx(e_rho.std(unbiased=False).item(), abs=1e-6)
    assert metrics["rmse_beta"] == pytest.approx(e_beta.pow(2).mean().sqrt().item(), abs=1e-6)
    assert metrics["std_beta"] == pytest.approx(e_beta.std(unbiased=False).item(), abs=1e-6)
    # sensible magnitudes: IoU >= 0.6 pins the azimuth well, the distance less (the paper's RMSE rho is 0.55 m)
    assert metrics["rmse_beta"] < 0.1 and metrics["rmse_rho"] < 1.0
    assert 1 <= metrics["avg_steps"] <= 60
    assert metrics["detections_per_s"] > 0 and metrics["net_evals_per_image"] >= metrics["avg_steps"]
    # without a scorer all six starts run, in start order
    metrics, recs = evaluate(env, GreedyIoUPolicy(env), None, progress=False)
    assert recs.start_index.tolist() == list(range(6)) * 3
    assert 0 <= metrics["correct_pct"] <= 100


def red_fraction(td):
    """A classifier of the painted scenes: the share of a crop's pixels that are the people's red."""
    px = td["pixels"].float()
    scale = 255.0 if px.max() > 1.5 else 1.0  # uint8 or [0, 1] crops alike
    return ((px[:, 0] > 0.5 * scale) & (px[:, 1] < 0.4 * scale)).float().mean((1, 2))


def test_box_scores_crop_the_boxes_as_the_env_observes_them(cam):
    env = eval_env(cam, num_envs=4)
    truth = torch.tensor(PEOPLE)
    away = truth.clone()
    away[:, 1] += math.pi  # the far side of the mirror: no red there
    scores = box_scores(env, red_fraction, torch.cat((truth, away)), torch.arange(3).repeat(2), chunk=2)
    assert (scores[:3] > 0.3).all() and (scores[3:] == 0).all()
    # the same numbers as the classifier on the observation of a run standing on that box: its first reset
    td = env.reset()
    first = box_scores(env, red_fraction, td["box"].cpu(), td["image_index"].reshape(-1).cpu())
    torch.testing.assert_close(first, red_fraction(td).reshape(-1).float(), rtol=0, atol=1e-6)


def test_evaluate_accepting_time_outs(cam, never_trigger):
    """Runs that never trigger; accepted at P >= 0, each image's search stops at its first run (two
    steps an image), and the detection is that run's box; at P >= 1 nothing is accepted."""
    env = eval_env(cam, num_envs=8, max_steps=2)
    plain, recs = evaluate(env, never_trigger, red_fraction, select_threshold=1e-6, progress=False)
    assert not recs.triggered.any() and plain["detections"] == 0 and recs.accepted is None
    m, recs = evaluate(env, never_trigger, red_fraction, select_threshold=1e-6, progress=False, accept_timeouts=0.0)
    assert recs.accepted.all() and m["detections"] == 3 and m["avg_steps"] == 2.0 and m["accepted_detections"] == 3
    torch.testing.assert_close(recs.verified, box_scores(env, red_fraction, recs.box, recs.image_index))
    first = torch.stack([torch.nonzero(recs.image_index == i)[0, 0] for i in range(3)])
    assert m["avg_iou"] == pytest.approx(recs.iou[first].mean().item())
    assert float(recs.verified.max()) < 1.0  # a crop with context around the box is never all red
    m, recs = evaluate(env, never_trigger, red_fraction, select_threshold=1e-6, progress=False, accept_timeouts=1.0)
    assert m["detections"] == 0 and not recs.accepted.any()
    with pytest.raises(ValueError, match="needs a scorer"):
        evaluate(env, never_trigger, None, progress=False, accept_timeouts=0.5)
    with pytest.raises(ValueError, match="probability"):
        evaluate(env, never_trigger, red_fraction, progress=False, accept_timeouts=1.5)


def test_run_pairs_from_given_boxes(cam):
    """Runs start at the boxes given, one per pair (their start index still reported), and move from there."""
    env = eval_env(cam, num_envs=4)
    pairs = torch.tensor([[0, 1], [1, 3], [2, 0], [0, 2], [1, 0]])
    boxes = torch.tensor([[1.5, 0.3, 0.0, 0.5, 1.6], [2.0, -1.0, 0.0, 1.0, 1.8], [1.2, 2.0, 0.0, 0.8, 1.7],
                          [2.2, 0.1, 0.0, 0.6, 1.7], [1.0, 0.0, 0.0, 0.4, 1.5]])
    out = run_pairs(env, TriggerAfterStartIndex(), pairs, boxes=boxes)
    assert out["triggered"].all() and torch.equal(out["steps"], pairs[:, 1] + 1)
    moved = boxes.clone()
    moved[:, 0] += 0.2 * boxes[:, 3] * pairs[:, 1].float()  # start_index moves outwards by 0.2 w each
    torch.testing.assert_close(out["box"], moved, rtol=0, atol=1e-5)
    # the IoU is the ended box's own, against the image's person
    truth = torch.tensor(PEOPLE, dtype=F64)[pairs[:, 0]]
    iou = torch.stack([box_iou(cam, b[None].double(), t)[0] for b, t in zip(out["box"], truth)])
    torch.testing.assert_close(out["iou"].double(), iou, rtol=0, atol=2e-3)
    # the next walk without boxes starts at the test starts again
    env.set_eval_pairs(None)
    out = run_pairs(env, TriggerAfterStartIndex(), pairs)
    torch.testing.assert_close(out["box"][:, 0], 1.0 + 0.32 * pairs[:, 1].float(), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="one per pair"):
        env.set_eval_pairs(pairs, boxes[:2])
    with pytest.raises(ValueError, match="finite"):
        env.set_eval_pairs(pairs, torch.full_like(boxes, math.nan))
    with pytest.raises(ValueError, match="needs the pairs"):
        env.set_eval_pairs(None, boxes)


class TriggerOnAPerson(TensorDictModuleBase):
    """Triggers where its box is (almost exactly) a person's, and moves outwards (rho+) everywhere else."""

    in_keys = ["iou"]
    out_keys = ["action", "action_value"]

    def forward(self, td):
        action = torch.where(td["iou"][:, 0] >= 0.99, TRIGGER, 0)
        td.set("action", torch.nn.functional.one_hot(action, NUM_ACTIONS))
        td.set("action_value", torch.nn.functional.one_hot(action, NUM_ACTIONS).float())
        return td


class SnapToThePerson:
    """A refiner that moves every box onto the first person of its image (what a perfect one would do)."""

    def __init__(self) -> None:
        from omnidrl.refine import Refiner

        self.refine_runs = lambda env, image_index, runs, every_run=False: Refiner.refine_runs(self, env, image_index, runs, every_run)

    def refine(self, env, box, image_idx):
        return env.data_boxes[image_idx.to(env.device), 0].to(box)


def test_evaluate_searching_time_outs_again(cam, never_trigger):
    """Runs from the test starts never reach a person (3 steps each); searched again from their refined box,
    which stands on the person, the agent triggers at once: every image is found in 3 + 1 steps."""
    env = eval_env(cam, num_envs=8, max_steps=3)
    policy, refiner = TriggerOnAPerson(), SnapToThePerson()
    plain, recs = evaluate(env, policy, red_fraction, select_threshold=1e-6, progress=False, refiner=refiner)
    assert not recs.triggered.any() and plain["detections"] == 0
    m, recs = evaluate(env, policy, red_fraction, select_threshold=1e-6, progress=False, refiner=refiner, retry_timeouts=True)
    assert not recs.triggered.any() and recs.accepted.all()
    assert m["detections"] == 3 and m["accepted_detections"] == 3 and m["avg_steps"] == 4.0
    assert m["correct_pct"] == 100.0 and m["avg_iou"] == pytest.approx(1.0, abs=1e-3)
    assert m["rmse_rho"] == pytest.approx(0.0, abs=1e-5) and m["rmse_beta"] == pytest.approx(0.0, abs=1e-5)
    assert torch.equal(recs.steps, torch.full_like(recs.steps, 4))
    # a policy that never triggers gets nothing more from a second search, which costs its steps
    m, recs = evaluate(env, never_trigger, red_fraction, select_threshold=1e-6, progress=False, refiner=refiner, retry_timeouts=True)
    assert m["detections"] == 0 and not recs.accepted.any() and torch.equal(recs.steps, torch.full_like(recs.steps, 6))
    assert m["avg_steps"] == pytest.approx(6.0 * len(recs.steps) / 3)
    with pytest.raises(ValueError, match="needs a refiner"):
        evaluate(env, policy, red_fraction, progress=False, retry_timeouts=True)
    with pytest.raises(ValueError, match="choose one"):
        evaluate(env, policy, red_fraction, progress=False, refiner=refiner, retry_timeouts=True, accept_timeouts=0.5)


def test_evaluate_needs_an_eval_env(cam):
    images = torch.zeros(1, 3, 160, 160, dtype=torch.uint8)
    env = OmniDetectionEnv(cam, images, torch.tensor([[PEOPLE[0]]]), torch.ones(1, 1, dtype=torch.bool), num_envs=2, crop_size=24)
    with pytest.raises(ValueError, match="eval"):
        evaluate(env, GreedyIoUPolicy(env), progress=False)


def test_format_paper_table():
    table = format_paper_table({"ours": {"avg_steps": 21.391, "avg_iou": 0.7181, "correct_pct": 86.54, "train_steps": 936000.0},
                                "baseline": {"avg_steps": 28.46, "avg_iou": math.nan, "correct_pct": 77.2}})
    lines = table.splitlines()
    assert lines[0] == "| method | avg steps | avg IoU | correct % | training steps |"
    assert lines[2] == "| ours | 21.39 | 0.718 | 86.5 | 9.36e+05 |"
    assert lines[3] == "| baseline | 28.46 | – | 77.2 | – |"


@pytest.mark.parametrize("num_envs", [4, 32])
def test_run_pairs_skipping_idle_slots_gives_the_same_runs(cam, num_envs):
    """Idle slots (no run left for them) are neither cropped nor given to the policy, yet every run's result is the
    one of the plain loop: here with a bookkeeping policy and with an untrained network reading the crops."""
    from omnidrl.agent import Agent, extra_dim
    from omnidrl.modules import MultiTaskNet

    pairs = torch.tensor([[i, k] for i in range(3) for k in range(6)])[torch.randperm(18, generator=torch.Generator().manual_seed(1))]
    plain = run_pairs(eval_env(cam, num_envs), TriggerAfterStartIndex(), pairs)
    env = eval_env(cam, num_envs)
    seen = []
    skipping = run_pairs(env, TriggerAfterStartIndex(), pairs, on_step=lambda e, td: seen.append(td["next", "pixels"].clone()),
                         skip_idle=True)
    for key in plain:
        torch.testing.assert_close(skipping[key], plain[key], equal_nan=True)
    if num_envs == 32:  # 18 runs in 32 slots: the 14 spare slots' crops were never computed
        assert (seen[0][18:] == 0).all() and (seen[0][:18] > 0).any()
    assert env.idle is None
    torch.manual_seed(0)
    net_env = lambda: eval_env(cam, num_envs, history_length=2, crop_size=36)  # noqa: E731
    probe = net_env()
    actor = Agent(MultiTaskNet(36, extra_dim(probe)), probe).eval().actor
    a = run_pairs(net_env(), actor, pairs)
    b = run_pairs(net_env(), actor, pairs, skip_idle=True)
    assert torch.equal(a["steps"], b["steps"]) and torch.equal(a["triggered"], b["triggered"])
    torch.testing.assert_close(a["box"], b["box"])
