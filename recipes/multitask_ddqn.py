"""Train the multi-task Double-DQN agent (the paper's "Ours") and evaluate it.

    python recipes/multitask_ddqn.py                      # the CPU preset on synth-921
    python recipes/multitask_ddqn.py --preset smoke       # seconds
    python recipes/multitask_ddqn.py --preset paper --device cuda

Writes ``checkpoint.pt``, ``metrics.json`` and ``recording.rrd`` (Rerun) under
``logs/<run>/``. ``ddqn.py`` (DQN only) and ``caicedo.py`` (the image-domain baseline)
run this same loop with another network or environment.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from omnidrl.data import get_dataset
from omnidrl.evaluation import evaluate, format_paper_table
from omnidrl.logging import RerunLogger
from omnidrl.objectives import ClassificationLoss, ExpertMarginLoss, dqn_loss_with_values
from omnidrl.training import (
    PRESETS,
    EnvFactory,
    classifier_scorer,
    first_images,
    get_preset,
    load_checkpoint,
    log_collected,
    make_actor,
    make_classifier,
    make_dqn_loss,
    make_env,
    make_exploration,
    make_expert_modules,
    make_network,
    make_optimizer,
    make_oracle,
    make_start_crops,
    parse_overrides,
    start_crops_per_batch,
    make_replay_buffer,
    replay_view,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
    write_json,
)


def parse_args(argv, network: str, env_kind: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    p.add_argument("--data", default="synth-921", help="a built-in dataset name or a dataset folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run folder (default logs/<recipe>-<preset>-s<seed>)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--workers", type=int, default=1, help="collector processes (TorchRL multi-process collectors)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's choice); small batched ops "
                   "run far faster on one thread, so run one training per core instead")
    p.add_argument("--network", default=network, choices=("multitask", "dqn"))
    p.add_argument("--env", default=env_kind, choices=("omni", "image", "panorama"), dest="env_kind")
    p.add_argument("--unwarp", action="store_const", const="panorama", dest="env_kind", help="same as --env panorama")
    p.add_argument("--demos", type=int, default=None, help="oracle demonstration frames to seed the buffer (preset default)")
    p.add_argument("--pretrain", type=int, default=None, help="updates on the demonstrations alone before collection (DQfD)")
    p.add_argument("--guided", type=float, default=None, help="initial probability of guided (oracle) exploration")
    p.add_argument("--margin", type=float, default=None, help="weight of the expert margin loss (0: off)")
    p.add_argument("--frames", type=int, default=None, help="override the preset's total frames")
    p.add_argument("--crop-mode", default=None, choices=("enclosing", "rectified"),
                   help="world-box crops: the outline's enclosing rectangle (the paper) or the box's rectified 3D rectangle")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override any preset field (see omnidrl.training.Preset), e.g. --set lr=1e-4; repeatable")
    p.add_argument("--eval-images", type=int, default=0, help="final evaluation on the first N test images (0: all)")
    p.add_argument("--rerun-spawn", action="store_true", help="also open the Rerun viewer")
    p.add_argument("--rerun-connect", default=None, metavar="URL", help="also stream to a running Rerun viewer")
    p.add_argument("--rerun-every", type=int, default=1, help="log every k-th step of env 0")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv=None, *, network: str = "multitask", env_kind: str = "omni", recipe: str = "multitask_ddqn") -> dict:
    args = parse_args(argv, network, env_kind)
    if args.threads < 0:
        sys.exit(f"--threads must be >= 0, got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = {k: v for k, v in (("demo_frames", args.demos), ("total_frames", args.frames), ("expert_margin", args.margin),
                                           ("pretrain_updates", args.pretrain), ("crop_mode", args.crop_mode)) if v is not None}
    if args.guided is not None:
        overrides["guided"] = (args.guided, min(args.guided, PRESETS[args.preset].guided[1]))
    try:
        overrides.update(parse_overrides(args.overrides))
        preset = get_preset(args.preset, **overrides)
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    if args.workers > 1 and (max(preset.guided) > 0 or preset.expert_margin > 0):
        sys.exit("--workers > 1 needs the expert off (--guided 0 --margin 0): the oracle reads the env in this process")
    if args.env_kind == "panorama":
        recipe = f"{recipe}-unwarp"
    run_dir = Path(args.out or f"logs/{recipe}-{preset.name}-s{args.seed}")
    ckpt_path = run_dir / "checkpoint.pt"
    if args.resume and not ckpt_path.is_file():
        sys.exit(f"--resume: no checkpoint at {ckpt_path}")
    seed_everything(args.seed)
    show = not args.no_progress

    # data and environments: training slots draw random train images; evaluation walks the test split
    try:
        dataset = get_dataset(args.data, progress=show)
    except (FileNotFoundError, ValueError) as exc:
        sys.exit(f"error: --data {args.data}: {exc}")
    train_set, test_set = dataset.split("train"), dataset.split("test")
    if len(train_set) == 0 or len(test_set) == 0:
        sys.exit(f"error: --data {args.data} needs images in both the 'train' and 'test' splits")
    factory = EnvFactory(args.data, "train", preset, kind=args.env_kind, device=args.device, seed=args.seed)
    unwarper = None
    if args.env_kind == "panorama":
        from omnidrl.data.unwarp import Unwarper

        unwarper = Unwarper(dataset.camera)
    try:
        env = make_env(train_set, preset, kind=args.env_kind, device=args.device, seed=args.seed, unwarper=unwarper)
    except ValueError as exc:  # a preset value the environment rejects (e.g. from --set)
        sys.exit(f"error: preset {preset.name!r}: {exc}")

    # model: Q-network (+ classifier sharing the first convolutions), Boltzmann exploration
    net = make_network(args.network, env, preset).to(args.device)
    actor = make_actor(net, env)
    exploration = make_exploration(preset, env)
    # optional expert: the oracle labels every step, and guides some exploratory actions (Caicedo & Lazebnik)
    expert = make_expert_modules(preset, env)
    guided = expert[1] if len(expert) > 1 else None
    policy = TensorDictSequential(actor, exploration, *expert)
    dqn_loss, target_updater = make_dqn_loss(actor, preset)
    classifier = make_classifier(net) if args.network == "multitask" else None
    cls_loss = ClassificationLoss(classifier) if classifier is not None else None
    margin_loss = ExpertMarginLoss(actor, iou_threshold=env.iou_threshold) if preset.expert_margin > 0 else None
    # the classifier also learns on the large start boxes it scores at test time
    start_crops = make_start_crops(train_set, preset, kind=args.env_kind, device=args.device, seed=args.seed,
                                   unwarper=unwarper, images=env.data_images, progress=show) if cls_loss is not None else None
    optim = make_optimizer(net, preset)
    buffer = make_replay_buffer(preset, scratch_dir=run_dir / "replay")

    frames, updates, start_time = 0, 0, time.time()
    curve: list[dict] = []  # the learning curve: periodic evaluations on a test subset (preset.eval_every)
    if args.resume:
        state = load_checkpoint(ckpt_path)
        net.load_state_dict(state["network"])
        dqn_loss.load_state_dict(state["dqn_loss"])
        optim.load_state_dict(state["optimizer"])
        exploration.load_state_dict(state["exploration"])
        if guided is not None:
            guided.load_state_dict(state["guided"], strict=False)
        frames, updates = state["frames"], state["updates"]
        curve = list(state.get("curve", []))
        set_rng_state(state["rng"])
        env.rng.set_state(state["env_rng"])
        start_time -= state["elapsed"]

    config = {"recipe": recipe, "network": args.network, "env": args.env_kind, "data": args.data, "seed": args.seed,
              "preset": preset.__dict__, "device": args.device, "workers": args.workers}
    logger = RerunLogger(run_dir.name, run_dir.parent, spawn=args.rerun_spawn, connect=args.rerun_connect,
                         log_every=args.rerun_every, action_names=env.action_names)
    logger.log_hparams(config)

    def checkpoint() -> None:
        save_checkpoint(ckpt_path, {
            "network": net.state_dict(), "dqn_loss": dqn_loss.state_dict(), "optimizer": optim.state_dict(),
            "exploration": exploration.state_dict(), "guided": guided.state_dict() if guided is not None else {}, "frames": frames, "updates": updates, "rng": rng_state(),
            "env_rng": env.rng.get_state(), "elapsed": time.time() - start_time, "config": config, "curve": curve,
            "observation": {"crop_size": preset.crop_size, "extra_dim": getattr(net, "extra_dim", 0)},
        })

    replayed = max(preset.batch_size - start_crops_per_batch(preset), 0) if start_crops is not None else preset.batch_size

    def classifier_batch(batch):
        """The classifier's batch: the replayed crops, or some of them and start crops (preset.cls_start_fraction)."""
        if start_crops is None:
            return batch
        starts = start_crops.sample().select("pixels", "person_coverage").to(batch.device)
        return torch.cat((batch[:replayed].select("pixels", "person_coverage"), starts))

    def update(batch) -> dict:
        """One Double-DQN step, then (alternately, as in the paper) one classifier step."""
        out = {}
        loss_td, q_values = dqn_loss_with_values(dqn_loss, batch)  # the Q-values also serve the margin loss
        loss = loss_td["loss"]
        if margin_loss is not None:
            m = margin_loss(batch, action_value=q_values)
            loss = loss + preset.expert_margin * m["loss_margin"]
            out["margin_loss"], out["expert_agreement"] = m["loss_margin"].item(), m["expert_agreement"].item()
        if cls_loss is not None and preset.cls_mode == "sum":
            c = cls_loss(classifier_batch(batch))
            loss = loss + preset.cls_weight * c["loss_classification"]
            out["classification_loss"], out["cls_accuracy"] = c["loss_classification"].item(), c["accuracy"].item()
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), preset.grad_clip)
        optim.step()
        target_updater.step()
        if cls_loss is not None and preset.cls_mode == "alternate":
            c = cls_loss(classifier_batch(batch))
            optim.zero_grad()
            (preset.cls_weight * c["loss_classification"]).backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), preset.grad_clip)
            optim.step()
            out["classification_loss"], out["cls_accuracy"] = c["loss_classification"].item(), c["accuracy"].item()
        out["dqn_loss"] = loss_td["loss"].item()
        return out

    # optional DQfD-style seeding: the oracle's transitions fill the buffer before training
    if preset.demo_frames and not args.resume:
        oracle = make_oracle(preset, env)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            demos = env.rollout(preset.demo_frames // env.num_envs + 1, oracle, break_when_any_done=False)
        demos.set("expert_action", demos.get("action"))
        buffer.extend(replay_view(demos.reshape(-1))[: preset.demo_frames])
        # DQfD's pre-training phase: learn from the demonstrations alone before acting
        for _ in tqdm(range(preset.pretrain_updates), desc="pre-training on demonstrations", unit="update", disable=not show):
            update(buffer.sample().to(args.device))
            updates += 1

    def curve_point(m: dict) -> dict:
        return {"frames": frames, "updates": updates, "seconds": round(time.time() - start_time, 1),
                **{k: m[k] for k in ("correct_pct", "avg_iou", "avg_steps", "images")}}

    def run_eval(images: int) -> dict:
        eval_set = first_images(test_set, images)
        eval_env = make_env(eval_set, preset, kind=args.env_kind, mode="eval", num_envs=min(64, 6 * len(eval_set)),
                            device=args.device, seed=args.seed, unwarper=unwarper)
        scorer = classifier_scorer(classifier) if classifier is not None else None
        net.eval()
        metrics, _ = evaluate(eval_env, actor, scorer, progress=show)
        net.train()
        metrics["train_steps"] = frames
        return metrics

    # the loop: collect a batch, store it, learn from uniform replay samples
    remaining = preset.total_frames - frames
    if args.workers > 1:
        collector = MultiSyncCollector([factory] * args.workers, policy, frames_per_batch=preset.frames_per_batch,
                                       total_frames=max(remaining, preset.frames_per_batch), device=args.device)
    else:
        collector = Collector(env, policy, frames_per_batch=preset.frames_per_batch, auto_register_policy_transforms=False,
                              total_frames=max(remaining, preset.frames_per_batch), device=args.device)
    bar = tqdm(total=preset.total_frames, initial=frames, desc=f"{recipe} [{preset.name}]", unit="frame", disable=not show)
    last_ckpt, last_eval, stats = frames, frames, {}
    with logger:
        try:
            for data in collector:
                if frames >= preset.total_frames:
                    break
                frames += data.numel()
                bar.update(data.numel())
                if args.workers == 1:
                    log_collected(logger, env, data if data.ndim == 2 else data.unsqueeze(0), frames)
                buffer.extend(replay_view(data.reshape(-1)))
                exploration.step(data.numel())
                if guided is not None:
                    guided.step(data.numel())
                if len(buffer) >= preset.warmup_frames:
                    for _ in range(preset.updates_per_batch):
                        stats = update(buffer.sample().to(args.device))
                        updates += 1
                    collector.update_policy_weights_()
                episode_reward = data["next", "reward"][data["next", "done"]].float()
                logger.log_update(frames, temperature=getattr(exploration, "temperature", None), lr=preset.lr,
                                  replay_fill=len(buffer), updates=updates, mean_q=data["chosen_action_value"].mean().item(),
                                  **stats)
                bar.set_postfix(loss=f"{stats.get('dqn_loss', float('nan')):.3f}",
                                agree=f"{stats.get('expert_agreement', float('nan')):.2f}",
                                T=f"{exploration.temperature:.2f}" if hasattr(exploration, "temperature") else "",
                                trig=f"{episode_reward.mean().item():.1f}" if episode_reward.numel() else "")
                if preset.eval_every and frames - last_eval >= preset.eval_every:
                    point = run_eval(preset.eval_images)
                    curve.append(curve_point(point))
                    logger.log_eval(point, frames)
                    last_eval = frames
                if frames - last_ckpt >= preset.checkpoint_every:
                    checkpoint()
                    last_ckpt = frames
        except KeyboardInterrupt:
            checkpoint()
            collector.shutdown()
            sys.exit(f"\ninterrupted at frame {frames}: checkpoint written to {ckpt_path}; continue with --resume")
        collector.shutdown()
        bar.close()
        checkpoint()
        train_seconds = time.time() - start_time
        metrics = run_eval(args.eval_images)
        metrics.update(train_seconds=train_seconds, wall_seconds=time.time() - start_time, updates=updates, seed=args.seed, preset=preset.name,
                       network=args.network, env=args.env_kind, data=args.data, curve=curve + [curve_point(metrics)])
        logger.log_eval({k: v for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}, frames)
    write_json(run_dir / "metrics.json", metrics)
    print(format_paper_table({f"{recipe} ({args.network}, {args.env_kind})": metrics}))
    print(f"wrote {run_dir}/checkpoint.pt, metrics.json, recording.rrd")
    return metrics


if __name__ == "__main__":
    main()
