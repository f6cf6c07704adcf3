"""Tests of the agent's parts: networks (hand-derived layer sizes), Double-DQN loss and hard target
updates, Boltzmann exploration (sampling frequencies against softmax), the classification loss
(against a hand-written weighted cross-entropy) and checkpoints."""

from __future__ import annotations

import dataclasses
import json
import math
import os

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import OneHot
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type
from torchrl.modules import QValueActor

from torchrl.objectives import DQNLoss, HardUpdate

from omnidrl.agent import Agent, extra_dim
from omnidrl.augment import FlipHalf
from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.config import Config, get_preset
from omnidrl.envs import NUM_ACTIONS, TRIGGER, OmniDetectionEnv
from omnidrl.io import write_json
from omnidrl.modules import BoltzmannExploration, DQNNet, MultiTaskNet
from omnidrl.objectives import ClassificationLoss, ExpertMarginLoss, dqn_loss_with_values, pedestrian_labels
from omnidrl.replay import make_start_crops, replay_view

CHI2_8DOF_P001 = 26.124  # the 99.9 % quantile of the chi-square distribution with 8 degrees of freedom


pytestmark = pytest.mark.usefixtures("one_thread")


def trunk_out(size: int) -> int:
    """Spatial size after the shared layers conv 8/4, conv 4/2, conv 3/1 unpadded (Mnih et al.);
    the branch's padded 3x3 layers keep it."""
    a = (size - 8) // 4 + 1
    b = (a - 4) // 2 + 1
    return b - 2


def branch_channels(branch: torch.nn.Sequential) -> int:
    return [m for m in branch if isinstance(m, torch.nn.Conv2d)][-1].out_channels


def pixels(*lead, size=48, seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (*lead, 3, size, size), generator=g, dtype=torch.uint8)


# ---------------------------------------------------------------------- networks
@pytest.mark.parametrize("cls", [DQNNet, MultiTaskNet])
def test_network_shapes_crop_84(cls):
    net = cls(84, extra_dim=0)
    assert trunk_out(84) == 7
    with torch.no_grad():
        assert net.trunk(torch.zeros(1, 3, 84, 84)).shape == (1, 64, 7, 7)  # the classic DQN's 7 x 7 x 64
    branch, head = (net.branch, net.head) if cls is DQNNet else (net.q_branch, net.q_head)
    assert head[0].in_features == branch_channels(branch) * 7 * 7
    with torch.no_grad():
        assert net(pixels(5, size=84)).shape == (5, NUM_ACTIONS)
        assert net(pixels(2, 3, size=84)).shape == (2, 3, NUM_ACTIONS)  # any leading shape
        if cls is MultiTaskNet:
            assert net.classify(pixels(5, size=84)).shape == (5, 2)
            assert net.cls_head[0].in_features == branch_channels(net.cls_branch) * 7 * 7


def test_network_shapes_crop_224():
    net = MultiTaskNet(224, extra_dim=7)
    assert trunk_out(224) == 24  # 224 -> 55 -> 26 -> 24
    assert net.q_head[0].in_features == branch_channels(net.q_branch) * 24 * 24 + 7
    with torch.no_grad():
        x = pixels(1, size=224)
        assert net(x, torch.zeros(1, 7)).shape == (1, NUM_ACTIONS)
        assert net.classify(x).shape == (1, 2)


def test_network_extra_inputs_and_scaling():
    torch.manual_seed(0)
    net = DQNNet(48, extra_dim=18 + 5)
    x = pixels(4)
    hist, feats = torch.zeros(4, 18), torch.rand(4, 5) * 2 - 1
    with torch.no_grad():
        q = net(x, hist, feats)
        assert q.shape == (4, NUM_ACTIONS)
        # uint8 and float in [0, 255] are the same input
        torch.testing.assert_close(net(x.float(), hist, feats), q)
        # the extras reach the head: changing one changes the Q-values
        hist2 = hist.clone()
        hist2[:, 3] = 1
        assert not torch.allclose(net(x, hist2, feats), q)
        # leading shapes of pixels and extras are joined consistently
        q2 = net(x.reshape(2, 2, 3, 48, 48), hist.reshape(2, 2, 18), feats.reshape(2, 2, 5))
        torch.testing.assert_close(q2.reshape(4, -1), q)


@pytest.mark.parametrize("shape", [(2, 3, 47, 48), (2, 48, 48, 3), (3, 48, 48), (2, 1, 48, 48)])
def test_network_rejects_bad_pixels(shape):
    net = MultiTaskNet(48)
    bad = torch.zeros(shape, dtype=torch.uint8)
    with pytest.raises(ValueError, match="pixels"):
        net(bad)
    with pytest.raises(ValueError, match="pixels"):
        net.classify(bad)


def test_network_rejects_small_crops():
    with pytest.raises(ValueError, match="crop_size"):
        DQNNet(32)
    with pytest.raises(ValueError, match="extra_dim"):
        MultiTaskNet(48, extra_dim=-1)


# ---------------------------------------------------------------------- the losses on a replay batch
@pytest.fixture(scope="module")
def env():
    cam = UnifiedCamera.from_opencv([[60, 0, 80], [0, 60, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160), look_down_pose(1.3))
    gt = torch.tensor([[[2.0, 0.5, 0.0, 0.55, 1.7]], [[3.0, -1.0, 0.0, 0.6, 1.8]]])
    images = torch.randint(0, 256, (2, 3, 160, 160), generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    return OmniDetectionEnv(cam, images, gt, torch.ones(2, 1, dtype=torch.bool), num_envs=4, crop_size=48,
                            history_length=2, box_features=True, seed=0, max_steps=3)


@pytest.fixture(scope="module")
def batch(env):
    """A replay batch of 16 transitions as the recipes store them (person_coverage set by hand)."""
    torch.manual_seed(0)
    data = replay_view(env.rollout(4, RandomPolicy(env.action_spec), break_when_any_done=False).reshape(-1))
    data["person_coverage"] = torch.tensor([0.0, 0.49, 0.5, 0.9, 0.2, 0.1, 0.7, 0.0, 0.3, 0.55, 0.05, 0.6, 0.0, 0.0, 0.45, 0.1])[:, None]
    return data


def preset(**changes):
    return get_preset("smoke").replace(**changes)


def make_network(kind: str, env, cfg):
    """The recipes' networks for ``env``: "multitask" (multitask_ddqn.py) or "dqn" (ddqn.py)."""
    return (MultiTaskNet if kind == "multitask" else DQNNet)(cfg.env.crop_size, extra_dim(env))


def make_actor(net, env):
    return Agent(net, env).actor


def make_classifier(net):
    from omnidrl.agent import ClassifierHead

    return TensorDictModule(ClassifierHead(net), in_keys=["pixels"], out_keys=["class_logits"])


def make_dqn_loss(actor, cfg):
    """The recipes' Double-DQN loss and hard target updater (TorchRL copies after interval + 1 steps)."""
    loss = DQNLoss(actor, loss_function="l2", delay_value=True, double_dqn=True, action_space="one-hot")
    loss.make_value_estimator(gamma=cfg.loss.gamma)
    return loss, HardUpdate(loss, value_network_update_interval=max(cfg.loss.target_update - 1, 1))


def grads(module: torch.nn.Module) -> list[torch.Tensor | None]:
    return [p.grad for p in module.parameters()]


def nonzero(gs) -> bool:
    return all(g is not None for g in gs) and any(g.abs().sum() > 0 for g in gs)


def absent_or_zero(gs) -> bool:
    return all(g is None or not g.any() for g in gs)


def test_dqn_loss_gradients_and_untouched_input(env, batch):
    torch.manual_seed(0)
    net = make_network("multitask", env, preset())
    loss, _ = make_dqn_loss(make_actor(net, env), preset())
    data = batch.clone()
    out = loss(data)
    # existing entries keep their values (TorchRL adds the priority key td_error for prioritized buffers)
    for key in batch.keys(True, True):
        assert torch.equal(data[key], batch[key]), key
    assert set(data.keys(True, True)) - set(batch.keys(True, True)) <= {"td_error"}
    out["loss"].backward()
    assert torch.isfinite(out["loss"]) and out["loss"] > 0
    assert nonzero(grads(net.trunk)) and nonzero(grads(net.q_branch)) and nonzero(grads(net.q_head))
    assert absent_or_zero(grads(net.cls_branch)) and absent_or_zero(grads(net.cls_head))
    assert all(p.grad is None for p in loss.target_value_network_params.values(True, True))


def test_classification_loss_gradients_and_untouched_input(env, batch):
    torch.manual_seed(0)
    net = make_network("multitask", env, preset())
    loss = ClassificationLoss(make_classifier(net))
    data = batch.clone()
    out = loss(data)
    assert set(data.keys(True, True)) == set(batch.keys(True, True))
    for key in batch.keys(True, True):
        assert torch.equal(data[key], batch[key]), key
    out["loss_classification"].backward()
    assert nonzero(grads(net.trunk)) and nonzero(grads(net.cls_branch)) and nonzero(grads(net.cls_head))
    assert absent_or_zero(grads(net.q_branch)) and absent_or_zero(grads(net.q_head))


def hand_cross_entropy(logits, labels, weight=None):
    nll = torch.logsumexp(logits, -1) - logits.gather(-1, labels[:, None])[:, 0]
    w = torch.ones_like(nll) if weight is None else weight[labels]
    return (w * nll).sum() / w.sum()


def test_classification_loss_value(env, batch):
    torch.manual_seed(0)
    net = make_network("multitask", env, preset())
    with torch.no_grad():
        logits = net.classify(batch["pixels"])
        # coverage >= 0.5 is a pedestrian: 0.5, 0.9, 0.7, 0.55, 0.6
        labels = torch.tensor([0, 0, 1, 1, 0, 0, 1, 0, 0, 1, 0, 1, 0, 0, 0, 0])
        assert torch.equal(pedestrian_labels(batch["person_coverage"]), labels)
        # balanced: w_c = N / (2 n_c) = 16 / 22 for the 11 background crops, 16 / 10 for the 5 pedestrians
        out = ClassificationLoss(make_classifier(net))(batch)
        expected = hand_cross_entropy(logits, labels, torch.tensor([16 / 22, 16 / 10]))
        torch.testing.assert_close(out["loss_classification"], expected)
        assert not torch.allclose(expected, hand_cross_entropy(logits, labels))  # the weights matter here
        plain = ClassificationLoss(make_classifier(net), balance=False)(batch)
        torch.testing.assert_close(plain["loss_classification"], hand_cross_entropy(logits, labels))
        acc = (logits.argmax(-1) == labels).float().mean()
        torch.testing.assert_close(out["accuracy"], acc)
        assert out["positive_fraction"].item() == pytest.approx(5 / 16)
        # one class only: its weight is 1 and the loss the plain mean
        single = batch.clone()
        single["person_coverage"] = torch.full((16, 1), 0.8)
        out = ClassificationLoss(make_classifier(net))(single)
        torch.testing.assert_close(out["loss_classification"], hand_cross_entropy(logits, torch.ones(16, dtype=torch.long)))
        # another threshold
        out = ClassificationLoss(make_classifier(net), coverage_threshold=0.3)(batch)
        labels3 = (batch["person_coverage"][:, 0] >= 0.3).long()
        n1 = int(labels3.sum())
        torch.testing.assert_close(out["loss_classification"], hand_cross_entropy(logits, labels3, torch.tensor([16 / (2 * (16 - n1)), 16 / (2 * n1)])))


def test_expert_margin_loss_value_and_the_labels_it_leaves_out():
    """DQfD's J = mean over kept samples of max_a (Q + m [a != a_E]) - Q(a_E), by hand; a label
    that triggers below tau (no move gains: no example to copy) is left out."""
    q = torch.tensor([[1.0, 2.0, 0.0, 0, 0, 0, 0, 0, 0.5],
                      [3.0, 0.0, 0.0, 0, 0, 0, 0, 0, 2.9],
                      [0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 1.0],
                      [0.0, 1.0, 0.0, 0, 0, 0, 0, 0, 4.0]])
    net = TensorDictModule(lambda x: q.clone().requires_grad_(), in_keys=["x"], out_keys=["action_value"])
    expert = torch.nn.functional.one_hot(torch.tensor([0, 8, 8, 8]), 9)
    td = TensorDict({"x": torch.zeros(4, 1), "expert_action": expert, "iou": torch.tensor([[0.3], [0.7], [0.0], [0.59]])}, [4])
    m = 0.8
    # sample 0: max(1, 2 + .8, .5 + .8) - 1 = 1.8; sample 1: max(3 + .8, 2.9) - 2.9 = 0.9; samples 2 and 3 trigger below 0.6
    out = ExpertMarginLoss(net, margin=m)(td)
    assert out["loss_margin"].item() == pytest.approx((1.8 + 0.9) / 2)
    assert out["expert_kept"].item() == pytest.approx(0.5)
    assert out["expert_agreement"].item() == pytest.approx(0.0)  # neither kept sample's greedy action is the expert's
    every = ExpertMarginLoss(net, margin=m, iou_threshold=None)(td)
    # sample 2: max(0 + .8, 1) - 1 = 0; sample 3: max(1.8, 4) - 4 = 0 (both agree)
    assert every["loss_margin"].item() == pytest.approx((1.8 + 0.9 + 0 + 0) / 4)
    assert every["expert_agreement"].item() == pytest.approx(0.5)
    with pytest.raises(KeyError, match="iou"):
        ExpertMarginLoss(net)(td.exclude("iou"))
    with pytest.raises(ValueError, match="iou_threshold"):
        ExpertMarginLoss(net, iou_threshold=0.0)


def test_dqn_loss_with_values_shares_the_margin_losss_forward_pass(env, batch):
    """The Q-values read from the DQN loss are the online net's on the batch (a separate
    forward pass), and DQN + margin from them has the gradients of the two computed apart."""
    torch.manual_seed(0)
    net = make_network("multitask", env, preset())
    actor = make_actor(net, env)
    loss, _ = make_dqn_loss(actor, preset())
    data = batch.clone()
    data["expert_action"] = torch.nn.functional.one_hot(torch.arange(16) % 9, 9)
    data["iou"] = torch.linspace(0, 1, 16)[:, None]
    margin = ExpertMarginLoss(actor, margin=0.8)
    out, q = dqn_loss_with_values(loss, data.clone())
    with torch.no_grad():
        alone = actor(data.select(*actor.in_keys).copy())["action_value"]
    torch.testing.assert_close(q.detach(), alone)
    assert q.requires_grad
    (out["loss"] + margin(data, action_value=q)["loss_margin"]).backward()
    shared = [p.grad.clone() for p in net.parameters() if p.grad is not None]
    net.zero_grad(set_to_none=True)
    (loss(data.clone())["loss"] + margin(data)["loss_margin"]).backward()
    apart = [p.grad.clone() for p in net.parameters() if p.grad is not None]
    assert len(shared) == len(apart) > 0
    for a, b in zip(shared, apart):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="action_value"):
        margin(data, action_value=q[:, :4])


def test_start_crops_are_the_envs_start_observations(tmp_path, write_tiny_dataset):
    """make_start_crops: the requested number of crops of jittered test starts, each with the
    coverage the env reports; both classes appear, and none when the preset asks for none."""
    from omnidrl.data import get_dataset

    ds = get_dataset(str(write_tiny_dataset(tmp_path / "tiny")), progress=False).split("train")
    p = preset(crop_size=36, cls_start_crops=90, batch_size=8)
    buf = make_start_crops(ds, p, seed=1)
    assert len(buf) == 90
    data = buf[:]
    assert data["pixels"].shape == (90, 3, 36, 36) and data["pixels"].dtype == torch.uint8
    cov = data["person_coverage"][:, 0]
    assert ((cov >= 0) & (cov <= 1 + 1e-5)).all()
    labels = pedestrian_labels(data["person_coverage"])
    assert 0 < labels.float().mean() < 1
    assert buf.sample().shape == (4,)  # half a batch (cls_start_fraction): the other half comes from the replay buffer
    assert make_start_crops(ds, p.replace(cls_start_crops=8, cls_start_fraction=0.75)).sample().shape == (6,)
    with pytest.raises(ValueError, match="cls_start_fraction"):
        make_start_crops(ds, p.replace(cls_start_fraction=0.0))
    # a crop showing a person (painted red on grey) is redder than one that shows none
    red = data["pixels"][:, 0].float().mean((1, 2)) - data["pixels"][:, 1].float().mean((1, 2))
    assert red[cov >= 0.5].mean() > red[cov == 0].mean() + 10
    with pytest.raises(ValueError, match="cls_start_crops"):
        make_start_crops(ds, preset(cls_start_crops=0))


def test_flip_half_mirrors_about_half_and_keeps_the_rest():
    torch.manual_seed(0)
    n = 2000
    x = torch.randint(0, 256, (n, 3, 5, 7), dtype=torch.uint8)
    cov = torch.rand(n, 1)
    out = FlipHalf()(TensorDict({"pixels": x.clone(), "person_coverage": cov.clone()}, [n]))
    same = (out["pixels"] == x).flatten(1).all(1)
    mirrored = (out["pixels"] == x[..., torch.arange(6, -1, -1)]).flatten(1).all(1)
    assert (same ^ mirrored).all()  # each crop is itself or its mirror image (random crops are never symmetric)
    assert abs(int(mirrored.sum()) - n / 2) < 4 * (n / 4) ** 0.5  # Binomial(n, 1/2): 4 sigma
    assert torch.equal(out["person_coverage"], cov)
    assert torch.equal(FlipHalf(p=0.0)(TensorDict({"pixels": x.clone()}, [n]))["pixels"], x)
    assert torch.equal(FlipHalf(p=1.0)(TensorDict({"pixels": x.clone()}, [n]))["pixels"], x.flip(-1))
    with pytest.raises(ValueError, match="p must"):
        FlipHalf(p=1.5)


def test_config_from_an_older_flat_preset_fields_it_lacks_take_their_default():
    """A checkpoint written before a field existed ran as that field's default does, whatever
    the named preset says now; stored fields win over both. Older checkpoints stored the
    preset as one flat dict; the retired field ``exploration="boltzmann"`` is what runs now."""
    stored = get_preset("quick").flat()
    del stored["cls_flip"]  # quick mirrors start crops now; an older quick run did not
    stored.update(lr=1e-3, name="quick", exploration="boltzmann", temperature=[1.0, 0.05])
    p = Config.from_dict(stored)
    assert get_preset("quick").classifier.cls_flip is True and p.classifier.cls_flip is False
    assert p.optim.lr == 1e-3 and p.env.crop_mode == get_preset("quick").env.crop_mode
    assert p.exploration.temperature == (1.0, 0.05)  # lists (JSON) back to tuples
    with pytest.raises(ValueError, match="preset name"):
        Config.from_dict({})
    with pytest.raises(ValueError, match="exploration"):
        Config.from_dict({**stored, "exploration": "egreedy"})  # a run this version cannot reproduce
    # the nested form round-trips exactly
    cfg = get_preset("quick").replace(lr=3e-4, **{"env.crop_context": 0.25})
    assert Config.from_dict(cfg.to_dict()) == cfg


def test_config_overrides_flat_or_dotted_and_clear_errors():
    from omnidrl.config import FIELD_SECTION, parse_overrides

    assert parse_overrides(["lr=1e-3", "env.no_undo=true", "guided=0.3,0.01"]) == {
        "optim.lr": 1e-3, "env.no_undo": True, "expert.guided": (0.3, 0.01)}
    assert get_preset("smoke").replace(lr=5e-4).optim.lr == get_preset("smoke").replace(**{"optim.lr": 5e-4}).optim.lr == 5e-4
    assert len(FIELD_SECTION) == sum(len(dataclasses.fields(c)) for c in __import__("omnidrl.config").config.SECTIONS.values())
    for item, message in (("lr=fast", "lr takes a float"), ("nope=1", "FIELD=VALUE"), ("lr", "FIELD=VALUE"),
                          ("lr=nan", "finite"), ("guided=0.3", "guided takes a tuple"), ("no_undo=maybe", "no_undo takes a bool"),
                          ("optim.crop_size=64", "FIELD=VALUE")):
        with pytest.raises(ValueError, match=message):
            parse_overrides([item])
    with pytest.raises(ValueError, match="unknown config fields"):
        get_preset("smoke").replace(crop_sise=3)


def test_learning_rate_decay_by_hand_and_its_resume(env, batch, tmp_path):
    """LinearDecay's factors by hand; the Learner steps the schedule once an update (its optimizer's
    lr is lr * factor(updates) after every step); a checkpoint round trip (torch.load with
    weights_only) restores the count and keeps the resumed run's own plan."""
    from omnidrl.trainer import Learner, LinearDecay, lr_schedule, planned_updates

    decay = LinearDecay(hold=2, total=6, end=0.2)
    assert [decay(u) for u in range(9)] == pytest.approx([1, 1, 1, 0.8, 0.6, 0.4, 0.2, 0.2, 0.2])
    assert LinearDecay(0, 4, 0.5)(2) == pytest.approx(0.75) and LinearDecay(3, 3, 0.1)(4) == pytest.approx(0.1)
    for args, message in (((3, 2, 0.5), "hold <= total"), ((0, 0, 0.5), "total >= 1"), ((0, 4, 0.0), "end must"),
                          ((0, 4, float("nan")), "end must")):
        with pytest.raises(ValueError, match=message):
            LinearDecay(*args)

    # smoke: 96 frames in batches of 16, 2 updates each, the 16 demonstrations cover the warm-up: 6 * 2 updates
    cfg = preset(lr=1e-3, lr_end=0.25, lr_decay_from=0.5)
    assert planned_updates(cfg) == 12 and planned_updates(cfg.replace(demo_frames=0, warmup_frames=40)) == 4 * 2
    assert planned_updates(cfg.replace(pretrain_updates=5)) == 17
    expected = [1e-3 * LinearDecay(6, 12, 0.25)(u) for u in range(1, 13)]

    def learner(cfg):
        torch.manual_seed(0)
        net = make_network("dqn", env, cfg)
        loss, updater = make_dqn_loss(make_actor(net, env), cfg)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.optim.lr)
        return Learner(loss, updater, opt, scheduler=lr_schedule(opt, cfg))

    first = learner(cfg)
    lrs = []
    for _ in range(8):
        first.step(batch.clone())
        lrs.append(first.optimizer.param_groups[0]["lr"])
    assert lrs == pytest.approx(expected[:8])
    torch.save(first.state_dict(), tmp_path / "state.pt")
    # resumed with twice the frames: the count (8) loads, the plan is the new one (24 updates, decay from 12)
    longer = learner(cfg.replace(total_frames=192))
    longer.load_state_dict(torch.load(tmp_path / "state.pt", weights_only=True))
    assert longer.scheduler.last_epoch == 8 and longer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    longer.step(batch.clone())
    assert longer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * LinearDecay(12, 24, 0.25)(9))
    same = learner(cfg)
    same.load_state_dict(torch.load(tmp_path / "state.pt", weights_only=True))
    assert same.optimizer.param_groups[0]["lr"] == pytest.approx(expected[7])

    # constant in every preset; a run that decays refuses a state without the schedule's
    assert all(lr_schedule(torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))]), get_preset(n)) is None
               for n in ("quick", "general", "paper", "smoke"))
    with pytest.raises(ValueError, match="no learning-rate schedule state"):
        learner(cfg).load_state_dict({k: v for k, v in first.state_dict().items() if k != "scheduler"})
    with pytest.raises(ValueError, match="scheduler must schedule the learner's optimizer"):
        other = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])
        Learner(first.dqn_loss, first.target_updater, first.optimizer, scheduler=lr_schedule(other, cfg))
    for item, message in (("lr_end=0", r"optim.lr_end must be in \(0, 1\], got 0.0"), ("lr_end=1.5", "lr_end must"),
                          ("lr_decay_from=-0.1", r"optim.lr_decay_from must be in \[0, 1\]")):
        with pytest.raises(ValueError, match=message):
            preset(**__import__("omnidrl.config").config.parse_overrides([item]))


def test_pedestrian_labels_threshold():
    cov = torch.tensor([[0.0], [0.4999], [0.5], [1.0]])
    assert pedestrian_labels(cov).tolist() == [0, 0, 1, 1]
    assert pedestrian_labels(cov, 0.25).tolist() == [0, 1, 1, 1]
    assert pedestrian_labels(cov).dtype == torch.long
    with pytest.raises(ValueError, match="threshold"):
        pedestrian_labels(cov, 0.0)


def flat(params) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in params.flatten_keys().items()}


def run_updates(env, batch, c, updates):
    """Adam steps on the DQN loss with make_dqn_loss's updater; target == online after each update?"""
    torch.manual_seed(0)
    net = make_network("dqn", env, preset())
    loss, updater = make_dqn_loss(make_actor(net, env), preset(target_update=c))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    initial = flat(loss.target_value_network_params)
    assert all(torch.equal(initial[k], v) for k, v in flat(loss.value_network_params).items())
    equal, frozen = [], []
    previous = initial
    for _ in range(updates):
        opt.zero_grad()
        loss(batch.clone())["loss"].backward()
        opt.step()
        updater.step()
        target, online = flat(loss.target_value_network_params), flat(loss.value_network_params)
        equal.append(all(torch.equal(target[k], online[k]) for k in target))
        frozen.append(all(torch.equal(target[k], previous[k]) for k in target))
        previous = target
    return equal, frozen


def test_target_network_frozen_between_hard_updates(env, batch):
    equal, frozen = run_updates(env, batch, c=3, updates=6)
    # the online net moves at every step; the target only jumps at hard updates, and holds otherwise
    assert sum(equal) >= 1
    for e, f in zip(equal, frozen):
        assert e or f  # a step either copies the online weights or leaves the target alone
    assert frozen[0] and frozen[1] and not equal[0] and not equal[1]


def test_target_network_equals_online_after_the_c_th_update(env, batch):
    equal, _ = run_updates(env, batch, c=3, updates=6)
    assert equal == [False, False, True, False, False, True]


# ---------------------------------------------------------------------- Boltzmann exploration
Q = torch.tensor([0.0, 0.5, 1.0, -0.5, 0.2, 0.8, -1.0, 0.3, 0.6])


def explore_td(n: int) -> TensorDict:
    greedy = torch.nn.functional.one_hot(Q.argmax().expand(n), NUM_ACTIONS)
    return TensorDict({"action_value": Q.expand(n, -1).clone(), "action": greedy}, [n])


def chi_square(counts: torch.Tensor, probs: torch.Tensor) -> float:
    expected = probs * counts.sum()
    return float(((counts - expected) ** 2 / expected).sum())


@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_boltzmann_frequencies_match_softmax(temperature):
    module = BoltzmannExploration(temperature, temperature, 10, generator=torch.Generator().manual_seed(0))
    n = 20_000
    td = module(explore_td(n))  # outside any exploration context: sampling
    action = td["action"]
    assert action.shape == (n, NUM_ACTIONS) and (action.sum(-1) == 1).all()
    counts = action.sum(0).double()
    probs = torch.exp(Q.double() / temperature) / torch.exp(Q.double() / temperature).sum()
    torch.testing.assert_close(module.probabilities(Q).double(), probs)
    assert chi_square(counts, probs) < CHI2_8DOF_P001
    # and not the distribution of another temperature
    other = torch.exp(Q.double() / (2 * temperature))
    assert chi_square(counts, other / other.sum()) > 10 * CHI2_8DOF_P001


def test_boltzmann_is_greedy_when_deterministic():
    class FixedQ(torch.nn.Module):
        def forward(self, x):
            return Q.expand(x.shape[0], -1)

    actor = QValueActor(TensorDictModule(FixedQ(), ["obs"], ["action_value"]), spec=OneHot(NUM_ACTIONS), action_space="one-hot")
    policy = TensorDictSequential(actor, BoltzmannExploration(5.0, 5.0, 10, generator=torch.Generator().manual_seed(0)))
    td = TensorDict({"obs": torch.zeros(500, 1)}, [500])
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.MODE):
        with set_exploration_type(kind):
            action = policy(td.clone())["action"]
        assert (action.long().argmax(-1) == Q.argmax()).all()
    with set_exploration_type(ExplorationType.RANDOM):
        action = policy(td.clone())["action"]
    assert len(action.long().argmax(-1).unique()) > 5  # T = 5: close to uniform


def test_boltzmann_temperature_anneals_linearly():
    module = BoltzmannExploration(2.0, 0.5, annealing_num_steps=100)
    seen = []
    for frames in (0, 25, 25, 30, 20, 100):
        module.step(frames)
        seen.append(module.temperature)
    # T(k) = 2.0 + min(k / 100, 1) (0.5 - 2.0) at k = 0, 25, 50, 80, 100, 200
    assert seen == pytest.approx([2.0, 1.625, 1.25, 0.8, 0.5, 0.5])
    # the annealing state travels with the module's state_dict (checkpoints)
    other = BoltzmannExploration(2.0, 0.5, annealing_num_steps=100)
    other.load_state_dict(module.state_dict())
    assert other.temperature == pytest.approx(0.5)
    half = BoltzmannExploration(2.0, 0.5, annealing_num_steps=100)
    half.step(50)
    probs = half.probabilities(Q)
    torch.testing.assert_close(probs, torch.softmax(Q / 1.25, -1))


def test_boltzmann_rejects_bad_arguments():
    with pytest.raises(ValueError, match="temperature"):
        BoltzmannExploration(0.0, 0.1)
    with pytest.raises(ValueError, match="annealing"):
        BoltzmannExploration(1.0, 0.1, annealing_num_steps=0)
    td = explore_td(2)
    td["action_value"][0, 3] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        BoltzmannExploration()(td)


# ---------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_rebuilds_the_network_from_its_record(tmp_path, env):
    from omnidrl.checkpoint import load_checkpoint

    torch.manual_seed(0)
    net = DQNNet(48, extra_dim(env), hidden=64)
    assert net.init_args == {"crop_size": 48, "extra_dim": extra_dim(env), "num_actions": 9, "hidden": 64}
    path = tmp_path / "run" / "checkpoint.pt"
    Agent(net, env).save(path, config=get_preset("smoke"), run={"recipe": "ddqn", "env": "omni"}, training={"frames": 48})
    state = load_checkpoint(path)
    assert state["network"]["class"] == "omnidrl.modules.networks:DQNNet" and state["network"]["file"] is None
    assert state["training"]["frames"] == 48 and Config.from_dict(state["config"]) == get_preset("smoke")
    agent, _ = Agent.load(path, env)
    assert type(agent.network) is DQNNet and agent.network.init_args["hidden"] == 64 and not agent.has_classifier
    td = env.reset()
    with torch.no_grad():
        torch.testing.assert_close(agent.actor(td.clone())["action_value"], Agent(net, env).actor(td.clone())["action_value"])
    assert os.listdir(path.parent) == ["checkpoint.pt"]  # no temporary file left


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch, env):
    path = tmp_path / "checkpoint.pt"
    agent = Agent(DQNNet(48, extra_dim(env)), env)
    agent.save(path, config=get_preset("smoke"), run={})
    before = path.read_bytes()

    def crash(obj, f, *args, **kwargs):
        with open(f, "wb") as fh:
            fh.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        agent.save(path, config=get_preset("smoke"), run={})
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["checkpoint.pt"]


def test_bad_checkpoints_raise_clear_errors(tmp_path, env):
    from omnidrl.checkpoint import CheckpointError, load_checkpoint

    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="garbage.pt.*not a readable checkpoint"):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt.*not an OmniDRL checkpoint"):
        load_checkpoint(foreign)
    # weights that do not fit the class the checkpoint names, and a network for another observation
    path = tmp_path / "ckpt.pt"
    Agent(DQNNet(48, extra_dim(env)), env).save(path, config=get_preset("smoke"), run={})
    state = torch.load(path, weights_only=True)
    state["network"]["kwargs"]["hidden"] = 32
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="ckpt.pt: its weights do not fit omnidrl.modules.networks:DQNNet"):
        Agent.load(path, env)
    state["network"]["kwargs"].update(hidden=512, extra_dim=3)
    state["network"]["state_dict"] = DQNNet(48, 3).state_dict()
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="does not fit this environment's observation"):
        Agent.load(path, env)


class _Payload:
    """Unpickling this calls ``open(marker, "w")``: a stand-in for code a crafted file would run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_pickle_payload_is_refused_unread(tmp_path, env):
    """A checkpoint that looks normal but carries an object whose unpickling runs code: refused,
    and the code never runs (the marker file does not appear)."""
    from omnidrl.checkpoint import CheckpointError, load_checkpoint

    path, marker = tmp_path / "checkpoint.pt", tmp_path / "marker"
    Agent(DQNNet(48, extra_dim(env)), env).save(path, config=get_preset("smoke"), run={"env": "omni"})
    state = torch.load(path, weights_only=True)
    state["run"]["note"] = _Payload(marker)
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="refused: not a weights-only checkpoint"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError):
        Agent.load(path, env)
    assert not marker.exists()
    torch.load(path, weights_only=False)  # the payload is real: unpickled without weights_only it runs
    assert marker.exists()


def test_network_classes_only_from_omnidrl_or_trusted_files(tmp_path, env, monkeypatch):
    from omnidrl.checkpoint import CheckpointError, build_network, network_spec

    spec = network_spec(DQNNet(48, 5))
    assert isinstance(build_network(spec), DQNNet)
    for bad, message in (({**spec, "class": "os:system"}, "neither in omnidrl nor in a file"),
                         ({**spec, "class": "omnidrl.checkpoint:load_checkpoint"}, "not a torch.nn.Module class"),
                         ({**spec, "kwargs": {"crop_size": 48, "nope": 1}}, "failed"),
                         ({"class": "x"}, "no class and kwargs")):
        with pytest.raises(CheckpointError, match=message):
            build_network(bad)
    # a network defined in a file: imported only from a trusted folder (the module body runs there, so it must be trusted)
    code = tmp_path / "code" / "mynet.py"
    code.parent.mkdir()
    code.write_text("from omnidrl.modules import DQNNet\nclass Wider(DQNNet):\n    pass\n")
    file_spec = {"class": "mynet:Wider", "file": str(code), "kwargs": {"crop_size": 48, "extra_dim": 5}}
    monkeypatch.delenv("OMNIDRL_TRUSTED_CODE", raising=False)
    with pytest.raises(CheckpointError, match="outside the folders trusted"):
        build_network(file_spec)
    monkeypatch.setenv("OMNIDRL_TRUSTED_CODE", str(code.parent))
    net = build_network(file_spec)
    assert type(net).__name__ == "Wider" and isinstance(net, DQNNet)
    with pytest.raises(CheckpointError, match="does not record"):
        network_spec(torch.nn.Linear(2, 2))


def test_version_1_checkpoints_still_load(tmp_path, env):
    """A checkpoint of the recipes before this layout (a flat dict, NumPy RNG state) loads weights-only."""
    import random

    import numpy as np

    from omnidrl.checkpoint import load_checkpoint

    net = MultiTaskNet(48, extra_dim(env))
    legacy = {"network": net.state_dict(), "frames": 96, "updates": 10, "elapsed": 3.0, "curve": [],
              "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()},
              "config": {"recipe": "multitask_ddqn", "network": "multitask", "env": "omni", "data": "synth-921", "seed": 0,
                         "preset": {**get_preset("smoke").flat(), "name": "smoke", "exploration": "boltzmann"}},
              "observation": {"crop_size": 48, "extra_dim": extra_dim(env)}}
    path = tmp_path / "old.pt"
    torch.save(legacy, path)
    state = load_checkpoint(path)
    assert state["upgraded_from"] == 1 and state["run"]["data"] == "synth-921" and state["training"]["frames"] == 96
    agent, _ = Agent.load(path, env)
    assert agent.has_classifier
    torch.testing.assert_close(agent.network.state_dict()["q_head.0.weight"], net.state_dict()["q_head.0.weight"])


def test_write_json_atomic_and_nan_as_null(tmp_path):
    path = tmp_path / "m" / "metrics.json"
    write_json(path, {"avg_iou": 0.5, "rmse_rho": math.nan, "nested": {"x": [1.0, math.inf]}})
    assert json.loads(path.read_text()) == {"avg_iou": 0.5, "rmse_rho": None, "nested": {"x": [1.0, None]}}
    assert os.listdir(path.parent) == ["metrics.json"]


def test_the_main_job_is_the_measured_configuration():
    """general (the README's main job) is quick's training with photometric augmentation, the run measured in
    docs/results.md and shipped as the catadioptric agent; dr is quick on synth-dr."""
    import dataclasses

    import torch

    from omnidrl.config import Config, get_preset
    from omnidrl.pretrained import pretrained_path

    general, quick, dr = get_preset("general"), get_preset("quick"), get_preset("dr")
    assert general.augment.augment == "photometric" and quick.augment.augment == "none"
    assert dataclasses.replace(general, name="quick", augment=quick.augment) == quick
    assert dataclasses.replace(dr, name="quick", data=quick.data) == quick and dr.data.dataset == "synth-dr"
    shipped = Config.from_dict(torch.load(pretrained_path("catadioptric"), weights_only=True)["config"])
    assert dataclasses.replace(shipped, name="general") == general


@pytest.mark.parametrize("no_undo", [False, True])
def test_greedy_step_is_the_actors(env, no_undo):
    """Agent.greedy writes what TorchRL's QValueActor writes (under deterministic exploration): the same action
    values, masked where the no-undo rule forbids a move, one-hot actions and chosen values; ties give every tied
    action, as the actor's one-hot does. Agent.scorer is the softmax of the network's classify."""
    cam = env.camera
    images = torch.randint(0, 256, (2, 3, 160, 160), generator=torch.Generator().manual_seed(2), dtype=torch.uint8)
    e = OmniDetectionEnv(cam, images, env.data_boxes[:2], torch.ones(2, 1, dtype=torch.bool), num_envs=4, crop_size=48,
                         history_length=2, box_features=True, no_undo=no_undo, seed=0)
    torch.manual_seed(0)
    net = MultiTaskNet(48, extra_dim(e)).eval()
    agent = Agent(net, e)
    td = e.reset()
    for step in range(3):  # later steps carry an action mask with forbidden moves
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            want, got = agent.actor(td.clone()), agent.greedy()(td.clone())
        for key in ("action_value", "action", "chosen_action_value"):
            assert torch.equal(got[key], want[key]), (step, key)
        if no_undo and step:
            assert (got["action_value"] == torch.finfo(torch.float32).min).any()
        td = e.step(want.set("action", torch.nn.functional.one_hot(torch.full((4,), 2 * step), NUM_ACTIONS)))
        td = td["next"].exclude("reward", "done", "terminated", "truncated")
    class Zeros(torch.nn.Module):  # a stand-in whose values tie everywhere
        def forward(self, pixels, *extras):
            return torch.zeros(pixels.shape[0], NUM_ACTIONS)

    flat = Agent(Zeros(), e)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(flat.greedy()(td.clone())["action"], flat.actor(td.clone())["action"])
    with torch.no_grad():
        probs = agent.scorer()(td)
        assert torch.allclose(probs, torch.softmax(net.classify(td["pixels"]), -1)[:, 1]) and probs.shape == (4,)


def test_trigger_bias_adds_to_the_triggers_value_only(env):
    """Agent.greedy_values(d) is the network's values with d added to the trigger's alone; the greedy step then
    triggers exactly where the trigger's value is within d of the best move's (values set by hand); a bias that is
    not a finite number is refused by name."""
    class Fixed(torch.nn.Module):  # trigger 1.0, the best move 1.3 (action 2), the rest lower
        def forward(self, pixels, *extras):
            q = torch.linspace(-1.0, 0.0, NUM_ACTIONS).expand(pixels.shape[0], -1).clone()
            q[:, 2], q[:, TRIGGER] = 1.3, 1.0
            return q

    e = OmniDetectionEnv(env.camera, env.data_images, env.data_boxes, torch.ones(2, 1, dtype=torch.bool), num_envs=4,
                         crop_size=48, history_length=2, box_features=True, seed=0)
    td = e.reset()
    agent = Agent(Fixed(), e)
    plain, biased = agent.greedy_values()(td), agent.greedy_values(0.25)(td)
    diff = biased - plain
    assert torch.allclose(diff[:, TRIGGER], torch.full((4,), 0.25))
    assert torch.equal(diff[:, [a for a in range(NUM_ACTIONS) if a != TRIGGER]], torch.zeros(4, NUM_ACTIONS - 1))
    for bias, want in ((0.0, 2), (0.25, 2), (0.35, TRIGGER), (-5.0, 2)):  # 1.0 + bias against 1.3
        action = agent.greedy(bias)(td.clone())["action"]
        assert torch.equal(action.argmax(-1), torch.full((4,), want)) and torch.equal(action.sum(-1), torch.ones(4, dtype=action.dtype)), bias
    for bad in (float("nan"), float("inf"), "high", None):
        with pytest.raises(ValueError, match="trigger_bias"):
            agent.greedy_values(bad)


def _search_env(cam, images, gt, no_undo, **kwargs):
    return OmniDetectionEnv(cam, images, gt, gt[..., 0] > 0, num_envs=4, crop_size=48,
                            history_length=2, box_features=True, no_undo=no_undo, mode="eval", share_images=True,
                            crop_backend="opencv", crop_bounds=False, **kwargs)


@pytest.mark.parametrize("no_undo", [False, True])
def test_advance_and_policy_inputs_are_the_envs_step_and_observation(env, no_undo):
    """BoxSearchEnv.advance moves the slots as TorchRL's step does (boxes, step counts, history, the no-undo rule's
    last moves; triggers and truncation) and policy_inputs gives the observation's entries the policy reads,
    bit for bit, for actions that include forbidden moves, refused moves and triggers."""
    a = _search_env(env.camera, env.data_images[:2], env.data_boxes[:2], no_undo, max_steps=4)
    b = _search_env(env.camera, env.data_images[:2], env.data_boxes[:2], no_undo, max_steps=4)
    td = a.reset()
    b._load_slots(torch.arange(4))
    rows = torch.arange(4)
    actions = torch.tensor([[0, 2, 4, 6], [1, 3, 5, 7], [2, 8, 0, 0], [1, 3, 6, 4]])
    triggers = []
    for step, action in enumerate(actions):
        got = b.policy_inputs(rows)
        for key in ("pixels", "action_history", "box_features") + (("action_mask",) if no_undo else ()):
            assert torch.equal(got[key], td[key]), (step, key)
        nxt = a.step(td.set("action", torch.nn.functional.one_hot(action, NUM_ACTIONS)))["next"]
        trigger, truncated = b.advance(rows, action)
        triggers.append(int(trigger.sum()))
        assert torch.equal(trigger, nxt["terminated"].reshape(4)) and torch.equal(truncated, nxt["truncated"].reshape(4))
        for name in ("box", "step_count", "history", "last_move"):
            assert torch.equal(getattr(b, name), getattr(a, name)), (step, name)
        td = nxt.exclude("reward", "done", "terminated", "truncated")
    assert triggers == [0, 0, 1, 0] and truncated.all()  # the fourth step runs every slot out (step() does not reset)
    if no_undo:
        assert not td["action_mask"].all()



def test_n_step_transitions_discount_the_bootstrap_by_gamma_to_the_m(env, batch):
    """With steps_to_next_obs = m in a transition, the recipes' Double-DQN loss bootstraps with γ^m: each sample's
    TD error is the one a loss built with discount γ^m gives the same transition without the key."""
    torch.manual_seed(0)
    net = make_network("multitask", env, preset())
    actor = make_actor(net, env)
    gamma = 0.8
    data = batch.clone()
    data["next", "reward"] = torch.linspace(-1, 2, data.shape[0])[:, None]
    data["next", "terminated"][:] = False  # every sample bootstraps
    data["next", "done"][:] = False
    steps = torch.tensor([1, 2, 3] * 5 + [2])[:, None]
    errors = {}
    for m in (1, 2, 3):
        loss = DQNLoss(actor, loss_function="l2", delay_value=True, double_dqn=True, action_space="one-hot")
        loss.make_value_estimator(gamma=gamma ** m)
        plain = data.clone()
        loss(plain)
        errors[m] = plain["td_error"]
    loss = DQNLoss(actor, loss_function="l2", delay_value=True, double_dqn=True, action_space="one-hot")
    loss.make_value_estimator(gamma=gamma)
    mixed = data.clone().set("steps_to_next_obs", steps)
    loss(mixed)
    want = torch.stack([errors[int(m)][i] for i, m in enumerate(steps.flatten())])
    torch.testing.assert_close(mixed["td_error"], want)
    assert not torch.allclose(errors[1], errors[3])  # the discount matters for these values
