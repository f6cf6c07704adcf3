"""Train a box refiner: the regression that corrects a detection's world box (omnidrl.refine).

    python recipes/refine_boxes.py                                  # on synth-921's train split, ~4 minutes on one core
    python recipes/refine_boxes.py --agent logs/multitask_ddqn-quick-s0/checkpoint.pt   # and score an agent with it
    python recipes/evaluate.py --checkpoint CKPT --refiner logs/refine_boxes-synth-921-s0/refiner.pt

Writes ``refiner.pt`` (weights and plain data) and ``metrics.json`` under ``logs/<run>/``;
with ``--agent``, the agent is evaluated on the test split without and with the refiner.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from omnidrl.agent import Agent, checkpoint_config
from omnidrl.augment import PhotometricAugment
from omnidrl.checkpoint import load_checkpoint, seed_everything
from omnidrl.cli import load_splits, user_errors
from omnidrl.config import get_preset
from omnidrl.envs import make_env
from omnidrl.evaluation import evaluate
from omnidrl.io import write_json
from omnidrl.memory import reuse_freed_memory
from omnidrl.pretrained import resolve_checkpoint
from omnidrl.refine import BoxRefiner, Refiner, RefineSettings, make_refine_samples, train_refiner
from omnidrl.run import check_writable_folder


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="synth-921", help="dataset name or folder (trains on its 'train' split)")
    p.add_argument("--samples", type=int, default=20_000, help="boxes drawn around the training people")
    p.add_argument("--updates", type=int, default=3_000, help="Adam steps")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--crop-size", type=int, default=64)
    p.add_argument("--context", type=float, default=0.25, help="context around each box in its crop, a fraction per side")
    p.add_argument("--iterations", type=int, default=2, help="refinements applied in a row at test time")
    p.add_argument("--augment", choices=("photometric", "none"), default="photometric")
    p.add_argument("--agent", default=None, help="an agent's checkpoint (or a shipped agent's name) to score with it")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--out", default=None, help="run folder (default logs/refine_boxes-<data>-s<seed>)")
    p.add_argument("--overwrite", action="store_true", help="replace a finished run in --out")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    with user_errors():  # freed tensors' memory is kept for the next ones (omnidrl.memory)
        reuse_freed_memory()
    if min(args.samples, args.updates, args.batch_size, args.iterations) < 1 or args.lr <= 0:
        p.error("--samples, --updates, --batch-size and --iterations must be >= 1 and --lr > 0")
    if args.crop_size < 36 or not 0 <= args.context <= 1:
        p.error(f"--crop-size must be >= 36 and --context in [0, 1], got {args.crop_size} and {args.context}")
    if args.threads:
        torch.set_num_threads(args.threads)
    show = not args.no_progress
    out = Path(args.out or f"logs/refine_boxes-{Path(args.data).name}-s{args.seed}")
    with user_errors():
        check_writable_folder(out)
        if (out / "refiner.pt").exists() and not args.overwrite:
            raise ValueError(f"--out {out}: holds a trained refiner; pass --overwrite to replace it, or another --out")
        agent_path = resolve_checkpoint(args.agent) if args.agent else None
    seed_everything(args.seed)

    # data: boxes drawn around the people of the training images, cropped as the refiner sees them
    _, train_set, test_set = load_splits(args.data, show)
    crop_env = make_env(train_set, get_preset("quick"), mode="eval", num_envs=1)
    start = time.perf_counter()
    augment = PhotometricAugment(keys=("pixels",)) if args.augment == "photometric" else None  # each crop once
    samples = make_refine_samples(crop_env, args.samples, RefineSettings(), crop_size=args.crop_size,
                                  crop_context=args.context, seed=args.seed, augment=augment, progress=show)
    sample_s = time.perf_counter() - start

    # the network and its training: Huber regression of the offsets, a random half of each batch mirrored
    net = BoxRefiner(args.crop_size, args.context)
    losses = train_refiner(net, samples, updates=args.updates, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                           progress=show)
    train_s = time.perf_counter() - start - sample_s
    refiner = Refiner(net, iterations=args.iterations)
    out.mkdir(parents=True, exist_ok=True)
    run = {"recipe": "refine_boxes", "data": args.data, "seed": args.seed, "samples": args.samples, "updates": args.updates}
    refiner.save(out / "refiner.pt", run=run)
    metrics = {**run, "sample_seconds": sample_s, "train_seconds": train_s,
               "final_loss": sum(losses[-100:]) / len(losses[-100:])}
    print(f"refiner: {args.samples} samples in {sample_s:.0f} s, {args.updates} updates in {train_s:.0f} s, "
          f"final loss {metrics['final_loss']:.4f} -> {out / 'refiner.pt'}")

    # an agent's test detections without and with the refiner
    if agent_path is not None:
        state = load_checkpoint(agent_path)
        config = checkpoint_config(state, agent_path)
        env = make_env(test_set, config, mode="eval", num_envs=64)
        agent, _ = Agent.load(agent_path, env)
        agent.eval()
        with torch.no_grad():
            for name, use in (("agent", None), ("agent+refiner", refiner)):
                result, _ = evaluate(env, agent.actor, agent.scorer(), 0.5, progress=show, refiner=use)
                metrics[name] = result
                print(f"{name:>14}: {result['correct_pct']:.1f} % correct, IoU {result['avg_iou']:.3f}, "
                      f"{result['avg_steps']:.2f} steps, RMSE rho {result['rmse_rho']:.3f} m, beta {result['rmse_beta']:.4f} rad")
    write_json(out / "metrics.json", metrics)
    return metrics


if __name__ == "__main__":
    main()
