"""Example: the main recipe (``recipes/multitask_ddqn.py``) with ε-greedy exploration.

    python recipes/examples/egreedy.py --preset smoke --out logs/example-egreedy

The one change: TorchRL's ``EGreedyModule`` replaces Boltzmann exploration, ε annealed
linearly over ``exploration.anneal_frames`` (``--set epsilon=1.0,0.05``). It is given the
env's ``action_mask``, so with the no-undo rule its random actions, like the greedy ones, are
drawn among the allowed moves only.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate

from omnidrl.agent import Agent, extra_dim
from omnidrl.augment import Compose, FlipHalf, make_augmentation
from omnidrl.checkpoint import seed_everything
from omnidrl.cli import default_out, load_splits, parse_training_args, run_info, training_parser, user_errors
from omnidrl.envs import EnvFactory, GreedyIoUPolicy, make_env
from omnidrl.evaluation import format_paper_table
from omnidrl.io import write_json
from omnidrl.logging import RerunLogger
from omnidrl.modules import GuidedExploration, MultiTaskNet
from omnidrl.objectives import ClassificationLoss, ExpertMarginLoss
from omnidrl.replay import make_start_crops
from omnidrl.run import RunFolder
from omnidrl.trainer import Evaluator, Learner, Trainer

RECIPE = "egreedy"


def main(argv=None) -> dict:
    args, cfg = parse_training_args(argv, training_parser(__doc__.split("\n")[0]))
    run = run_info(args, RECIPE, "omni")
    with user_errors():  # a finished run is never overwritten, a resume must be the same run
        folder = RunFolder.prepare(default_out(args, RECIPE, cfg), resume=args.resume, overwrite=args.overwrite,
                                   config=cfg, run=run)
    seed_everything(args.seed)
    show = not args.no_progress

    # data: training slots draw random train images; evaluation walks the test split
    _, train_set, test_set = load_splits(args.data, show)
    # environment and agent: a Q-network whose first convolutions a pedestrian classifier shares; TorchRL's
    # QValueActor over it (honouring the env's no-undo action_mask), and the classifier branch
    with user_errors(f"preset {cfg.name!r}: "):  # a value the environment or the network rejects: one line
        env = make_env(train_set, cfg, device=args.device, seed=args.seed)
        net = MultiTaskNet(cfg.env.crop_size, extra_dim(env), hidden=cfg.network.hidden, cls_hidden=cfg.network.cls_hidden)
    agent = Agent(net.to(args.device), env)

    # exploration: THE CHANGE, epsilon-greedy within the allowed actions; the greedy IoU oracle labels every
    # step and guides some actions
    exploration = EGreedyModule(env.action_spec, *cfg.exploration.epsilon, cfg.exploration.anneal_frames,
                                action_mask_key="action_mask" if env.no_undo else None)
    labeller = GreedyIoUPolicy(env, trigger_iou=cfg.expert.expert_trigger_iou or None, action_key="expert_action",
                               value_key="expert_value")
    guided = GuidedExploration(*cfg.expert.guided, cfg.expert.guided_frames, iou_threshold=env.iou_threshold,
                               generator=env.rng)
    oracle_aids = max(cfg.expert.guided) > 0 or cfg.loss.expert_margin > 0
    policy = TensorDictSequential(agent.actor, exploration, *([labeller, guided] if oracle_aids else []))

    # replay: uniform sampling (the paper's), memory-mapped in the run folder for big buffers
    storage = (LazyMemmapStorage(cfg.buffer.buffer_size, scratch_dir=folder.path / "replay") if cfg.buffer.memmap_buffer
               else LazyTensorStorage(cfg.buffer.buffer_size))
    buffer = TensorDictReplayBuffer(storage=storage, batch_size=cfg.buffer.batch_size)

    # losses: Double DQN with a hard target update every C updates (TorchRL copies after interval + 1 steps);
    # DQfD's margin on the oracle's labels; the classifier on replayed crops and crops of jittered test starts
    dqn_loss = DQNLoss(agent.actor, loss_function="l2", delay_value=True, double_dqn=True, action_space="one-hot")
    dqn_loss.make_value_estimator(gamma=cfg.loss.gamma)
    target_updater = HardUpdate(dqn_loss, value_network_update_interval=max(cfg.loss.target_update - 1, 1))
    margin_loss = ExpertMarginLoss(agent.actor, iou_threshold=env.iou_threshold) if cfg.loss.expert_margin > 0 else None
    cls_loss = ClassificationLoss(agent.classifier)
    augment = make_augmentation(cfg.augment)  # photometric augmentation of replayed crops (off in the paper's presets)
    start_crops = make_start_crops(train_set, cfg, device=args.device, seed=args.seed, images=env.data_images, progress=show,
                                   transform=Compose(FlipHalf() if cfg.classifier.cls_flip else None, augment),
                                   ) if cfg.classifier.cls_start_crops else None
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.optim.lr, fused=True)
    learner = Learner(dqn_loss, target_updater, optimizer, grad_clip=cfg.optim.grad_clip, margin_loss=margin_loss,
                      margin_weight=cfg.loss.expert_margin, classification_loss=cls_loss, start_crops=start_crops,
                      cls_mode=cfg.loss.cls_mode, cls_weight=cfg.loss.cls_weight, augment=augment)

    # the loop: collect, store, update, anneal, evaluate on a test subset, checkpoint
    evaluator = Evaluator(test_set, cfg, agent, device=args.device, seed=args.seed, progress=show)
    with user_errors():
        trainer = Trainer(env, policy, agent, buffer, learner, cfg, evaluator, folder.checkpoint_path, run,
                          schedules={"exploration": exploration, "guided": guided},
                          demonstrations=GreedyIoUPolicy(env, trigger_iou=cfg.expert.expert_trigger_iou or None),
                          env_factory=EnvFactory(args.data, "train", cfg, device=args.device, seed=args.seed),
                          workers=args.workers, device=args.device, progress=show, name=f"{RECIPE} [{cfg.name}]")
    if folder.checkpoint is not None:
        trainer.restore(folder.checkpoint["training"])
    folder.start()
    logger = RerunLogger(folder.path.name, folder.path.parent, spawn=args.rerun_spawn, connect=args.rerun_connect,
                         log_every=args.rerun_every, action_names=env.action_names, file_name=folder.recording_name)
    with logger:
        logger.log_hparams({**run, "config": cfg.to_dict()})
        metrics = trainer.fit(logger, resumed=args.resume)
    metrics.update(seed=args.seed, preset=cfg.name, data=args.data, recipe=RECIPE, env="omni")
    write_json(folder.metrics_path, metrics)
    print(format_paper_table({f"{RECIPE} ({cfg.name})": metrics}))
    print(f"wrote {folder.path}/checkpoint.pt, metrics.json, {folder.recording_name}")
    return metrics


if __name__ == "__main__":
    main()
