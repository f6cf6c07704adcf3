"""The box refiner: its offsets, its training samples, that it learns, its files, and its use in evaluation."""

from __future__ import annotations

import math

import pytest
import torch

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.checkpoint import CheckpointError
from omnidrl.envs import OmniDetectionEnv
from omnidrl.envs.oracle import GreedyIoUPolicy
from omnidrl.evaluation import evaluate
from omnidrl.geometry import box_iou, box_mask
from omnidrl.refine import (RHO_BOUNDS, W_BOUNDS, H_BOUNDS, BoxRefiner, Refiner, RefineSettings, box_features,
                            decode_offsets, encode_offsets, make_refine_samples, mirror, perturb_boxes, train_refiner)

F64 = torch.float64


@pytest.fixture(scope="module")
def cam():
    return UnifiedCamera.from_opencv([[60, 0, 80], [0, 60, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160), look_down_pose(1.3))


def painted_env(cam, people, **kwargs):
    """An eval env over one image per person, the person's region painted red on grey."""
    images = torch.full((len(people), 3, 160, 160), 60, dtype=torch.uint8)
    for i, box in enumerate(people):
        images[i, 0][box_mask(cam, torch.tensor(box, dtype=F64))] = 220
    gt = torch.tensor(people, dtype=torch.float32)[:, None, :]
    kwargs.setdefault("crop_size", 24)
    return OmniDetectionEnv(cam, images, gt, torch.ones(len(people), 1, dtype=torch.bool), num_envs=kwargs.pop("num_envs", 8),
                            mode="eval", **kwargs)


def random_people(n, seed):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 4, generator=g)
    return [(1.4 + 1.6 * a, (2 * b - 1) * math.pi, 0.0, 0.5 + 0.3 * c, 1.5 + 0.4 * d) for a, b, c, d in u.tolist()]


# ---------------------------------------------------------------------- offsets
def test_offsets_by_hand():
    box = torch.tensor([[2.0, 0.0, 0.0, 0.5, 1.7]])
    target = torch.tensor([[4.0, 0.1, 0.0, 0.6, 1.5]])
    t = encode_offsets(box, target)[0]
    width = 2 * math.atan(0.5 / 4.0)  # the box's angular width
    torch.testing.assert_close(t, torch.tensor([math.log(2.0), 0.1 / width, math.log(1.2), math.log(1.5 / 1.7)]))


def test_offsets_round_trip_across_the_seam():
    box = torch.tensor([[2.0, 3.1, 0.0, 0.5, 1.7], [1.0, -3.0, 0.0, 0.4, 1.2], [5.0, 0.3, 0.0, 1.0, 2.0]], dtype=F64)
    target = torch.tensor([[2.4, -3.1, 0.0, 0.6, 1.8], [1.3, 3.1, 0.0, 0.5, 1.6], [3.0, 0.2, 0.0, 0.7, 1.7]], dtype=F64)
    t = encode_offsets(box, target)
    assert t[0, 1] > 0 and t[1, 1] < 0  # the short way round: +0.08 rad and -0.18 rad
    torch.testing.assert_close(decode_offsets(box, t), target)
    torch.testing.assert_close(decode_offsets(box, torch.zeros(3, 4, dtype=F64)), box)


def test_decoded_boxes_stay_in_bounds():
    box = torch.tensor([[7.0, 0.0, 0.0, 2.5, 2.5]])
    out = decode_offsets(box, torch.tensor([[2.0, 0.0, 2.0, 2.0]]))
    assert out[0, 0] == RHO_BOUNDS[1] and out[0, 3] == W_BOUNDS[1] and out[0, 4] == H_BOUNDS[1]


def test_perturbed_boxes_lie_in_the_ranges():
    gt = torch.tensor([[2.0, 0.5, 0.0, 0.6, 1.7]]).expand(500, 5)
    s = RefineSettings()
    box = perturb_boxes(gt, s, torch.Generator().manual_seed(0))
    t = encode_offsets(box, gt)  # offsets from each box back to the person: minus the log-ratios drawn
    assert (-t[:, 0]).min() >= s.rho[0] - 1e-5 and (-t[:, 0]).max() <= s.rho[1] + 1e-5
    assert (-t[:, 2]).abs().max() <= s.width[1] + 1e-5 and (-t[:, 3]).abs().max() <= s.height[1] + 1e-5
    assert (box[:, 2] == 0).all()


def test_mirroring_negates_the_azimuth_offset():
    from tensordict import TensorDict

    td = TensorDict({"pixels": torch.arange(2 * 3 * 4 * 4, dtype=torch.uint8).reshape(2, 3, 4, 4),
                     "features": torch.randn(2, 5), "offsets": torch.randn(2, 4)}, [2])
    m = mirror(td)
    assert torch.equal(m["pixels"][..., 0], td["pixels"][..., -1])
    torch.testing.assert_close(m["offsets"][:, 1], -td["offsets"][:, 1])
    torch.testing.assert_close(m["offsets"][:, [0, 2, 3]], td["offsets"][:, [0, 2, 3]])
    torch.testing.assert_close(m["features"][:, 2], -td["features"][:, 2])
    assert torch.equal(mirror(m)["pixels"], td["pixels"])



def test_mirrored_refinement_is_the_mean_of_both_views_and_mirror_symmetric():
    """With ``mirror`` the offsets are the mean of the crop's and of its mirror image's (the azimuth offset read back
    negated), so mirroring the input mirrors the answer exactly, which the network alone does not."""
    torch.manual_seed(3)
    net = BoxRefiner(36, 0.25, hidden=16)
    torch.nn.init.normal_(net.head[-1].weight, std=0.1)
    pixels = torch.randint(0, 256, (5, 3, 36, 36), dtype=torch.uint8)
    features = torch.randn(5, 5)
    flipped = features.clone()
    flipped[:, 2] = -flipped[:, 2]
    sign = torch.tensor([1.0, -1.0, 1.0, 1.0])
    with torch.no_grad():
        plain, back = net(pixels, features), net(pixels.flip(-1), flipped) * sign
        both = Refiner(net, mirror=True)
        torch.testing.assert_close(both.offsets(pixels, features), (plain + back) / 2)
        torch.testing.assert_close(both.offsets(pixels.flip(-1), flipped), both.offsets(pixels, features) * sign)
        assert not torch.allclose(plain, back, atol=1e-3)  # the network alone is not symmetric
        torch.testing.assert_close(Refiner(net).offsets(pixels, features), plain)
    assert Refiner(net, iterations=2, mirror=True).passes == 4 and Refiner(net, iterations=2).passes == 2

# ---------------------------------------------------------------------- crops and samples
def test_crop_overrides_match_an_env_built_with_them(cam):
    people = random_people(3, 1)
    env = painted_env(cam, people, crop_size=24, crop_mode="enclosing")
    other = painted_env(cam, people, crop_size=40, crop_mode="rectified", crop_context=0.25)
    box = torch.tensor(people, dtype=torch.float32)
    idx = torch.arange(3)
    images = env.data_images.to(torch.float32)
    mine, _ = env.crop(box, images, idx, idx, size=40, context=0.25, mode="rectified")
    theirs, _ = other.crop(box, images, idx, idx)
    torch.testing.assert_close(mine, theirs)
    with pytest.raises(ValueError, match="crop mode"):
        env.crop(box, images, idx, idx, mode="fisheye")


def test_crops_of_float_images_are_those_of_the_uint8_images(cam):
    """crop_boxes reads float images in place and converts uint8 ones: the same crops, and the
    same as the env's own crop of the whole batch."""
    from omnidrl.refine import crop_boxes

    people = random_people(3, 2)
    env = painted_env(cam, people)
    box = torch.tensor(people + people[:1], dtype=torch.float32)
    idx = torch.tensor([0, 1, 2, 0])
    from_uint8 = crop_boxes(env, box, idx, 40, 0.25)
    from_float = crop_boxes(env, box, idx, 40, 0.25, images=env.data_images.to(torch.float32))
    assert from_uint8.dtype == torch.uint8 and torch.equal(from_uint8, from_float)
    direct, _ = env.crop(box, env.data_images[idx].to(torch.float32), None, idx, size=40, context=0.25, mode="rectified", grid=16)
    assert torch.equal(from_uint8, direct.clamp(0, 255).add(0.5).to(torch.uint8))


def test_samples_lead_back_to_their_person(cam):
    people = random_people(6, 2)
    env = painted_env(cam, people)
    samples = make_refine_samples(env, 60, crop_size=36, seed=3)
    assert samples.shape == (60,) and samples["pixels"].dtype == torch.uint8 and samples["pixels"].shape[1:] == (3, 36, 36)
    # the box back from its features (their inverse), then its offsets: a person of the dataset, exactly
    f = samples["features"].double()
    unnorm = lambda x, b: (x + 1) / 2 * (b[1] - b[0]) + b[0]  # noqa: E731
    box = torch.stack((unnorm(f[:, 0], RHO_BOUNDS), torch.atan2(f[:, 2], f[:, 1]), torch.zeros(60), unnorm(f[:, 3], W_BOUNDS),
                       unnorm(f[:, 4], H_BOUNDS)), -1)
    person = decode_offsets(box, samples["offsets"].double())
    truth = torch.tensor(people, dtype=F64)
    distance = (person[:, None, [0, 3, 4]] - truth[None, :, [0, 3, 4]]).abs().amax(-1)
    distance = distance + (torch.cos(person[:, None, 1] - truth[None, :, 1]) < 1 - 1e-6)
    assert (distance.min(1).values < 1e-4).all()
    # and every sample's box overlaps that person by at least min_iou, as the settings ask
    who = distance.argmin(1)
    ious = torch.stack([box_iou(cam, box[i], truth[who[i]]) for i in range(60)])
    assert (ious >= RefineSettings().min_iou - 0.02).all()


def test_samples_need_people(cam):
    env = painted_env(cam, random_people(2, 0))
    env.data_valid[:] = False
    with pytest.raises(ValueError, match="no person"):
        make_refine_samples(env, 10, crop_size=36)


# ---------------------------------------------------------------------- learning
@pytest.mark.usefixtures("one_thread")
def test_a_trained_refiner_brings_boxes_closer_to_unseen_people(cam):
    torch.manual_seed(0)
    train_env = painted_env(cam, random_people(24, 10))
    test_env = painted_env(cam, random_people(8, 11))
    settings = RefineSettings(min_iou=0.35)
    samples = make_refine_samples(train_env, 1500, settings, crop_size=36, seed=0)
    net = BoxRefiner(36, 0.25, hidden=64)
    losses = train_refiner(net, samples, updates=500, batch_size=32, lr=2e-3, seed=0)
    assert sum(losses[-50:]) / 50 < 0.5 * sum(losses[:50]) / 50
    # boxes drawn around people it never saw: refined, they overlap their person more, and sit nearer in rho
    g = torch.Generator().manual_seed(5)
    gt = test_env.data_boxes[:, 0].repeat(6, 1)
    img = torch.arange(8).repeat(6)
    box = perturb_boxes(gt, settings, g)
    refined = Refiner(net).refine(test_env, box, img)
    iou = lambda b: torch.stack([box_iou(cam, b[i].double(), gt[i].double()) for i in range(b.shape[0])])  # noqa: E731
    assert iou(refined).mean() > iou(box).mean() + 0.05
    assert (refined[:, 0] - gt[:, 0]).abs().mean() < 0.8 * (box[:, 0] - gt[:, 0]).abs().mean()


# ---------------------------------------------------------------------- files and use
def test_refiner_file_round_trip(cam, tmp_path):
    net = BoxRefiner(36, 0.25, hidden=16)
    torch.nn.init.normal_(net.head[-1].weight, std=0.01)
    path = tmp_path / "refiner.pt"
    Refiner(net, iterations=2).save(path, run={"recipe": "test"})
    state = torch.load(path, weights_only=True)  # plain data and tensors only
    assert state["network"]["class"] == "omnidrl.refine:BoxRefiner"
    loaded = Refiner.load(path)
    assert loaded.iterations == 2 and Refiner.load(path, iterations=1).iterations == 1
    env = painted_env(cam, random_people(2, 4))
    box = torch.tensor(random_people(2, 4))
    torch.testing.assert_close(loaded.refine(env, box, torch.arange(2)), Refiner(net, 2).refine(env, box, torch.arange(2)))
    assert not loaded.mirror and Refiner.load(path, mirror=True).mirror


def test_refiner_refuses_bad_input(cam, tmp_path):
    from omnidrl.agent import Agent
    from omnidrl.modules import MultiTaskNet

    env = painted_env(cam, random_people(2, 4))
    refiner = Refiner(BoxRefiner(36, hidden=16))
    with pytest.raises(ValueError, match="box must be"):
        refiner.refine(env, torch.zeros(2, 4), torch.arange(2))
    with pytest.raises(ValueError, match="NaN"):
        refiner.refine(env, torch.full((1, 5), float("nan")), torch.zeros(1, dtype=torch.long))
    with pytest.raises(ValueError, match="pixels must have shape"):
        refiner.net(torch.zeros(1, 3, 20, 20, dtype=torch.uint8), torch.zeros(1, 5))
    with pytest.raises(ValueError, match="iterations"):
        Refiner(BoxRefiner(36, hidden=16), iterations=0)
    agent_env = painted_env(cam, random_people(2, 4), crop_size=36, history_length=0, box_features=False)
    agent = Agent(MultiTaskNet(36, 0, hidden=16, cls_hidden=16), agent_env)
    from omnidrl.config import get_preset

    agent.save(tmp_path / "agent.pt", config=get_preset("smoke"), run={"recipe": "test"})
    with pytest.raises(CheckpointError, match="not a box refiner"):
        Refiner.load(tmp_path / "agent.pt")


def test_an_identity_refiner_leaves_the_evaluation_as_it_was(cam):
    env = painted_env(cam, random_people(3, 6), max_steps=40)
    scorer = lambda td: td["iou"].reshape(-1)  # noqa: E731
    plain, recs = evaluate(env, GreedyIoUPolicy(env), scorer, select_threshold=1e-6, progress=False)
    identity = Refiner(BoxRefiner(36, hidden=16))  # its last layer starts at zero: every offset 0
    same, recs2 = evaluate(env, GreedyIoUPolicy(env), scorer, select_threshold=1e-6, progress=False, refiner=identity)
    torch.testing.assert_close(recs2.box, recs.box)
    for key in ("correct_pct", "avg_iou", "avg_steps", "rmse_rho", "rmse_beta"):
        assert same[key] == pytest.approx(plain[key], abs=1e-5), key


def test_box_features_are_in_range():
    box = torch.tensor([[RHO_BOUNDS[0], 0.0, 0.0, W_BOUNDS[0], H_BOUNDS[0]], [RHO_BOUNDS[1], math.pi / 2, 0.0, W_BOUNDS[1], H_BOUNDS[1]]])
    torch.testing.assert_close(box_features(box), torch.tensor([[-1.0, 1.0, 0.0, -1.0, -1.0], [1.0, 0.0, 1.0, 1.0, 1.0]]),
                               atol=1e-6, rtol=0)


def test_the_refine_recipe_and_evaluate_with_its_refiner(tmp_path, write_tiny_dataset, capsys):
    import json
    import runpy

    data = str(write_tiny_dataset(tmp_path / "tiny"))
    recipe = runpy.run_path("recipes/refine_boxes.py")
    args = ["--data", data, "--samples", "48", "--updates", "10", "--crop-size", "36", "--out", str(tmp_path / "ref"),
            "--no-progress"]
    metrics = recipe["main"](args)
    assert metrics["samples"] == 48 and metrics["train_seconds"] > 0
    written = (tmp_path / "ref" / "refiner.pt").read_bytes()
    with pytest.raises(SystemExit, match="holds a trained refiner"):  # a finished run is not replaced silently
        recipe["main"](args)
    assert (tmp_path / "ref" / "refiner.pt").read_bytes() == written
    evaluate = runpy.run_path("recipes/evaluate.py")["main"]
    out = tmp_path / "eval"
    m = evaluate(["--policy", "oracle", "--preset", "smoke", "--data", data, "--refiner", str(tmp_path / "ref" / "refiner.pt"),
                  "--no-record", "--out", str(out)])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["method"].endswith("+ refiner") and saved["correct_pct"] == m["correct_pct"]
    assert saved["refine_mirror"] is False
    plain = m
    with pytest.raises(SystemExit, match="--refiner: checkpoint not found"):
        evaluate(["--policy", "oracle", "--preset", "smoke", "--data", data, "--refiner", str(tmp_path / "absent.pt"),
                  "--no-record", "--out", str(out)])
    # time-outs searched again from their refined box: the second search's steps count, at most twice the limit a run
    m = evaluate(["--policy", "oracle", "--preset", "smoke", "--data", data, "--refiner", str(tmp_path / "ref" / "refiner.pt"),
                  "--set", "max_steps=2", "--retry-timeouts", "--no-record", "--out", str(out)])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["method"].endswith("(time-outs searched again)") and saved["retry_timeouts"] is True
    assert 0 <= saved["accepted_detections"] <= saved["detections"] and 0 < m["avg_steps"] <= 2 * 2 * 6
    # the refiner mirrored: recorded, and the same search (the oracle's runs do not depend on the refiner)
    mirrored = evaluate(["--policy", "oracle", "--preset", "smoke", "--data", data, "--refiner",
                         str(tmp_path / "ref" / "refiner.pt"), "--refine-mirror", "--no-record", "--out", str(out)])
    assert json.loads((out / "metrics.json").read_text())["refine_mirror"] is True
    assert mirrored["avg_steps"] == plain["avg_steps"]
    # accepting time-outs needs an agent's classifier, and a probability; a second search needs a refiner
    ref = ["--refiner", str(tmp_path / "ref" / "refiner.pt")]
    for extra, message in ((["--policy", "oracle", "--accept-timeouts", "0.5"], "needs --checkpoint"),
                           (["--checkpoint", "catadioptric", "--accept-timeouts", "1.5"], "probability in [0, 1]"),
                           (["--policy", "oracle", "--retry-timeouts"], "it needs --refiner"),
                           (["--policy", "oracle", "--refine-mirror"], "it needs --refiner"),
                           (["--checkpoint", "catadioptric", *ref, "--retry-timeouts", "--accept-timeouts", "0.5"], "choose one")):
        with pytest.raises(SystemExit):
            evaluate([*extra, "--data", data, "--no-record", "--out", str(out)])
        assert message in capsys.readouterr().err
