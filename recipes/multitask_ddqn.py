"""Train the multi-task Double-DQN agent (the paper's "Ours") and evaluate it.

    python recipes/multitask_ddqn.py                      # the main job: the general preset (quick + augmentation)
    python recipes/multitask_ddqn.py --preset quick       # the paper's setting (synth-921), its tables
    python recipes/multitask_ddqn.py --preset dr          # domain-randomised scenes (synth-dr)
    python recipes/multitask_ddqn.py --preset ceiling     # ceiling fisheye cameras
    python recipes/multitask_ddqn.py --preset smoke       # seconds

Writes ``checkpoint.pt``, ``metrics.json`` and ``recording.rrd`` (Rerun) under ``logs/<run>/``.
Every component is built below with its real class. The three that new recipes most often
change have a function of their own, which ``main`` takes as an argument: swap one in a line
(``recipes/examples/`` do), or copy this file and change any other line.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import DQNLoss, HardUpdate

from omnidrl.agent import Agent, extra_dim
from omnidrl.augment import Compose, FlipHalf, make_augmentation
from omnidrl.checkpoint import seed_everything
from omnidrl.cli import default_out, load_splits, parse_training_args, run_info, training_parser, user_errors
from omnidrl.envs import EnvFactory, GreedyIoUPolicy, make_env
from omnidrl.logging import RerunLogger
from omnidrl.modules import BoltzmannExploration, GuidedExploration, MultiTaskNet
from omnidrl.objectives import ClassificationLoss, ExpertMarginLoss
from omnidrl.replay import make_start_crops
from omnidrl.run import RunFolder
from omnidrl.trainer import Evaluator, Learner, Trainer, lr_schedule


def make_network(cfg, env):
    """The paper's multi-task network: three shared convolutions, a Q branch and a pedestrian classifier."""
    return MultiTaskNet(cfg.env.crop_size, extra_dim(env), hidden=cfg.network.hidden, cls_hidden=cfg.network.cls_hidden)


def make_exploration(cfg, env):
    """Boltzmann exploration (the paper), its temperature annealed over the frames collected."""
    return BoltzmannExploration(*cfg.exploration.temperature, cfg.exploration.anneal_frames)


def make_replay_buffer(cfg, folder):
    """Uniform replay (the paper's), memory-mapped in the run folder for big buffers."""
    storage = (LazyMemmapStorage(cfg.buffer.buffer_size, scratch_dir=folder.path / "replay") if cfg.buffer.memmap_buffer
               else LazyTensorStorage(cfg.buffer.buffer_size))
    return TensorDictReplayBuffer(storage=storage, batch_size=cfg.buffer.batch_size)


def main(argv=None, *, recipe: str = "multitask_ddqn", make_network=make_network, make_exploration=make_exploration,
         make_replay_buffer=make_replay_buffer) -> dict:
    args, cfg = parse_training_args(argv, training_parser(__doc__.split("\n")[0], default_preset="general"))
    run = run_info(args, recipe, "omni")
    with user_errors():  # a finished run is never overwritten, a resume must be the same run
        folder = RunFolder.prepare(default_out(args, recipe, cfg), resume=args.resume, overwrite=args.overwrite,
                                   config=cfg, run=run)
    seed_everything(args.seed)
    show = not args.no_progress

    # data: training slots draw random train images; evaluation walks the test split
    _, train_set, test_set = load_splits(args.data, show)
    # environment and agent: TorchRL's QValueActor over the network (honouring the env's no-undo action_mask),
    # and its classifier branch
    oracle_aids = max(cfg.expert.guided) > 0 or cfg.loss.expert_margin > 0  # guided exploration, DQfD's margin
    with user_errors(f"preset {cfg.name!r}: "):  # a value the environment or the network rejects: one line
        env = make_env(train_set, cfg, device=args.device, seed=args.seed, oracle_labels=oracle_aids)
        agent = Agent(make_network(cfg, env).to(args.device), env)

    # exploration; the env's OracleLabels transform labels every state with the greedy IoU oracle's move,
    # which guides some actions (Caicedo & Lazebnik)
    exploration = make_exploration(cfg, env)
    guided = GuidedExploration(*cfg.expert.guided, cfg.expert.guided_frames, iou_threshold=env.iou_threshold,
                               generator=env.rng)
    policy = TensorDictSequential(agent.actor, exploration, *([guided] if oracle_aids else []))
    buffer = make_replay_buffer(cfg, folder)

    # losses: Double DQN with a hard target update every C updates (TorchRL copies after interval + 1 steps);
    # DQfD's margin on the oracle's labels; the classifier on replayed crops and crops of jittered test starts
    dqn_loss = DQNLoss(agent.actor, loss_function="l2", delay_value=True, double_dqn=True, action_space="one-hot")
    dqn_loss.make_value_estimator(gamma=cfg.loss.gamma)
    target_updater = HardUpdate(dqn_loss, value_network_update_interval=max(cfg.loss.target_update - 1, 1))
    margin_loss = ExpertMarginLoss(agent.actor, iou_threshold=env.iou_threshold) if cfg.loss.expert_margin > 0 else None
    cls_loss = ClassificationLoss(agent.classifier) if agent.has_classifier else None
    augment = make_augmentation(cfg.augment)  # photometric augmentation of replayed crops (off in the paper's presets)
    start_crops = make_start_crops(train_set, cfg, device=args.device, seed=args.seed, images=env.data_images, progress=show,
                                   transform=Compose(FlipHalf() if cfg.classifier.cls_flip else None, augment),
                                   ) if cls_loss is not None and cfg.classifier.cls_start_crops else None
    optimizer = torch.optim.Adam(agent.network.parameters(), lr=cfg.optim.lr, fused=True)
    learner = Learner(dqn_loss, target_updater, optimizer, grad_clip=cfg.optim.grad_clip, margin_loss=margin_loss,
                      margin_weight=cfg.loss.expert_margin, classification_loss=cls_loss, start_crops=start_crops,
                      cls_mode=cfg.loss.cls_mode, cls_weight=cfg.loss.cls_weight, augment=augment,
                      scheduler=lr_schedule(optimizer, cfg))  # Adam's lr decay (constant in every preset)

    # the loop: collect, store, update, anneal, evaluate on a test subset, checkpoint; then the whole test split
    evaluator = Evaluator(test_set, cfg, agent, device=args.device, seed=args.seed, progress=show)
    with user_errors():
        trainer = Trainer(env, policy, agent, buffer, learner, cfg, evaluator, folder, run,
                          final_images=args.eval_images, schedules={"exploration": exploration, "guided": guided},
                          demonstrations=GreedyIoUPolicy(env, trigger_iou=cfg.expert.expert_trigger_iou or None),
                          env_factory=EnvFactory(args.data, "train", cfg, device=args.device, seed=args.seed,
                                                 oracle_labels=oracle_aids),
                          workers=args.workers, collector=args.collector, device=args.device, progress=show,
                          name=f"{recipe} [{cfg.name}]")
    folder.start()  # (with --overwrite, the old run's files go now)
    with RerunLogger(folder.path.name, folder.path.parent, spawn=args.rerun_spawn, connect=args.rerun_connect,
                     log_every=args.rerun_every, action_names=env.action_names, file_name=folder.recording_name) as logger:
        return trainer.fit(logger)


if __name__ == "__main__":
    main()
