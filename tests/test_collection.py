"""Collection that scales: the oracle's labels as an environment transform, several collector processes."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.config import get_preset
from omnidrl.envs import NUM_ACTIONS, EnvFactory, GreedyIoUPolicy, OmniDetectionEnv, OracleLabels
from omnidrl.geometry import box_mask

F64 = torch.float64
PEOPLE = [(2.0, 0.4, 0.0, 0.6, 1.7), (2.5, -1.2, 0.0, 0.6, 1.7), (1.8, 2.5, 0.0, 0.6, 1.7)]


def train_env(num_envs=5, **kwargs):
    cam = UnifiedCamera.from_opencv([[60, 0, 80], [0, 60, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160), look_down_pose(1.3))
    images = torch.full((len(PEOPLE), 3, 160, 160), 60, dtype=torch.uint8)
    for i, box in enumerate(PEOPLE):
        images[i, 0][box_mask(cam, torch.tensor(box, dtype=F64))] = 220
    gt = torch.tensor(PEOPLE)[:, None, :]
    return OmniDetectionEnv(cam, images, gt, torch.ones(len(PEOPLE), 1, dtype=torch.bool), num_envs=num_envs, crop_size=36,
                            max_steps=4, seed=3, **kwargs)


@pytest.mark.parametrize("no_undo", [False, True])
def test_oracle_labels_are_the_oracles_moves_at_every_step_and_partial_reset(no_undo):
    env = TransformedEnv(train_env(no_undo=no_undo), OracleLabels(trigger_iou=0.8))
    base = env.base_env
    oracle = GreedyIoUPolicy(base, trigger_iou=0.8, action_key="want_action", value_key="want_value")
    assert "expert_action" in env.observation_spec.keys() and "expert_value" in env.observation_spec.keys()
    g = torch.Generator().manual_seed(0)
    td = env.reset()
    partial = 0
    for _ in range(14):
        # the labels in the observation are what the oracle module computes from the env's current state
        ref = oracle(td.clone())
        torch.testing.assert_close(td["expert_action"], ref["want_action"])
        torch.testing.assert_close(td["expert_value"], ref["want_value"])
        torch.testing.assert_close(td["expert_value"][:, -1:], td["iou"])  # the last value: the current IoU
        allowed = td["action_mask"] if no_undo else torch.ones(base.num_envs, NUM_ACTIONS, dtype=torch.bool)
        weights = allowed.float()
        action = torch.multinomial(weights, 1, generator=g).squeeze(-1)
        td["action"] = torch.nn.functional.one_hot(action, NUM_ACTIONS)
        td = env.step(td)
        done = td["next", "done"].reshape(-1)
        td = step_mdp(td)
        if done.any():
            partial += int(not done.all())
            td["_reset"] = done[:, None]
            td = env.reset(td)
    assert partial > 0  # partial resets happened (max_steps 4, random triggers)


def test_the_oracle_as_a_policy_module_is_refused_with_several_workers():
    from tensordict.nn import TensorDictSequential

    from omnidrl.trainer import Trainer

    policy = TensorDictSequential(GreedyIoUPolicy(train_env(), action_key="expert_action", value_key="expert_value"))
    with pytest.raises(ValueError, match=r"oracle_labels=True"):
        Trainer(None, policy, None, None, None, None, None, None, {}, workers=2)


@pytest.mark.parametrize("n", [0, 2.5, True])
def test_the_trainer_refuses_a_bad_n_steps(n):
    import dataclasses

    from omnidrl.config import get_preset
    from omnidrl.trainer import Trainer

    quick = get_preset("quick")
    config = dataclasses.replace(quick, loss=dataclasses.replace(quick.loss, n_steps=n))
    with pytest.raises(ValueError, match="loss.n_steps must be an integer >= 1"):
        Trainer(None, None, None, None, None, config, None, None, {})


def test_oracle_labels_need_a_box_search_env():
    with pytest.raises(TypeError, match="BoxSearchEnv"):
        OracleLabels().oracle  # noqa: B018 - not attached to any environment


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, write_tiny_dataset):
    return str(write_tiny_dataset(tmp_path_factory.mktemp("tiny") / "tiny", train=3, size=96))


def test_two_collector_processes_carry_the_oracles_labels(tiny_data):
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import MultiSyncCollector

    from omnidrl.agent import Agent, extra_dim
    from omnidrl.modules import BoltzmannExploration, GuidedExploration, MultiTaskNet

    cfg = get_preset("smoke").replace(num_envs=3, crop_size=36)
    factories = [EnvFactory(tiny_data, "train", cfg, seed=10 + 1000 * k, oracle_labels=True) for k in range(2)]
    env = factories[0]()
    agent = Agent(MultiTaskNet(36, extra_dim(env), hidden=16, cls_hidden=16), env)
    guided = GuidedExploration(1.0, 1.0, 10, iou_threshold=0.6, generator=torch.Generator().manual_seed(0))
    policy = TensorDictSequential(agent.actor, BoltzmannExploration(1.0, 1.0, 10), guided)
    collector = MultiSyncCollector(factories, policy, frames_per_batch=24, total_frames=48, cat_results="stack")
    try:
        batches = [b.clone() for b in collector]
    finally:
        collector.shutdown()
    data = torch.cat(batches, 1) if batches[0].ndim > 2 else torch.stack(batches)
    assert data["expert_action"].shape[-1] == NUM_ACTIONS
    # labels computed on the state they travel with: the oracle's last value is that state's IoU
    torch.testing.assert_close(data["expert_value"][..., -1:], data["iou"])
    # guided exploration with p = 1 always takes a move the oracle rates positive (or the oracle's own)
    value, act = data["expert_value"], data["action"].argmax(-1)
    chosen = value[..., :-1].gather(-1, act.clamp(max=NUM_ACTIONS - 2)[..., None])[..., 0]
    positive = torch.where(act == NUM_ACTIONS - 1, value[..., -1] >= 0.6, chosen > value[..., -1] + 1e-4)
    assert (positive | (act == data["expert_action"].argmax(-1))).all()
    # each process drew its own images and starts (seeds 10 and 1010)
    flat = data.reshape(2, -1) if data.shape[0] == 2 else data.transpose(0, 1).reshape(2, -1)
    assert not torch.equal(flat[0]["box"], flat[1]["box"])


def test_multitask_recipe_with_two_workers_and_the_oracles_aids(tiny_data, tmp_path):
    import runpy

    recipe = runpy.run_path("recipes/multitask_ddqn.py")
    metrics = recipe["main"](["--preset", "smoke", "--data", tiny_data, "--workers", "2", "--set", "guided=0.5,0.1",
                              "--set", "expert_margin=1", "--set", "crop_size=36", "--out", str(tmp_path / "run"),
                              "--no-progress", "--threads", "1"])
    assert metrics["train_steps"] >= 96 and math.isfinite(metrics["avg_steps"])
    assert metrics["workers"] == 2 and metrics["frames_per_s"] > 0 and metrics["updates_per_s"] > 0


def test_exploration_modules_travel_to_other_processes_with_their_generator():
    import pickle

    from omnidrl.modules import GuidedExploration

    g = torch.Generator().manual_seed(7)
    torch.rand(3, generator=g)  # a state that is not the seed's
    module = GuidedExploration(0.5, 0.1, 100, generator=g)
    module.step(40)
    copy = pickle.loads(pickle.dumps(module))
    assert copy.probability == pytest.approx(module.probability)
    assert torch.equal(torch.rand(5, generator=copy.generator), torch.rand(5, generator=module.generator))
    assert pickle.loads(pickle.dumps(GuidedExploration(0.5, 0.1, 100))).generator is None


def test_ray_collector_on_a_local_cluster(tiny_data, tmp_path):
    """TorchRL's RayCollector, two remote collectors on a local Ray cluster, oracle aids on."""
    pytest.importorskip("ray", reason="the distributed extra: pip install 'omnidrl[distributed]'")
    import os
    import runpy

    os.environ.pop("RAY_ADDRESS", None)  # a local cluster, started for the run and stopped after it
    recipe = runpy.run_path("recipes/multitask_ddqn.py")
    metrics = recipe["main"](["--preset", "smoke", "--data", tiny_data, "--collector", "ray", "--workers", "2",
                              "--set", "guided=0.5,0.1", "--set", "expert_margin=1", "--set", "crop_size=36",
                              "--out", str(tmp_path / "run"), "--no-progress", "--threads", "1"])
    assert metrics["train_steps"] >= 96 and metrics["updates"] > 0 and math.isfinite(metrics["avg_iou"])
    import ray

    assert not ray.is_initialized()  # the collector's shutdown stopped the local cluster
