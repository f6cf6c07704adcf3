"""Train a box verifier: the network that scores whether a detection's world box is on a person (omnidrl.verify).

    python recipes/verify_boxes.py --data synth-ceiling+synth-ceiling-everyday      # ~25 minutes on one core
    python recipes/verify_boxes.py --data synth-ceiling --agent logs/multitask_ddqn-ceiling-s0/checkpoint.pt
    python recipes/detect.py --checkpoint CKPT --verifier logs/verify_boxes-synth-ceiling-s0/verifier.pt ...

Writes ``verifier.pt`` (weights and plain data) and ``metrics.json`` under ``logs/<run>/``: the
training loss, and the verifier's ROC AUC and accuracy on boxes drawn the same way from the test
split; with ``--agent``, the AUC of that agent's classifier on the same boxes (its P(pedestrian)
of each box's crop, as a detector scores detections without a verifier).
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
from omnidrl.evaluation import box_scores
from omnidrl.io import write_json
from omnidrl.memory import reuse_freed_memory
from omnidrl.pretrained import resolve_checkpoint
from omnidrl.run import check_writable_folder
from omnidrl.verify import BoxVerifier, Verifier, VerifySettings, make_verify_samples, roc_auc, train_verifier


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="synth-921", help="dataset name or folder (trains on its 'train' split)")
    p.add_argument("--samples", type=int, default=80_000, help="boxes drawn from the training images")
    p.add_argument("--updates", type=int, default=12_000, help="Adam steps")
    p.add_argument("--test-samples", type=int, default=4_000, help="boxes drawn from the test split to score it on")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--crop-size", type=int, default=64)
    p.add_argument("--context", type=float, default=0.25, help="context around each box in its crop, a fraction per side")
    p.add_argument("--around", type=float, default=VerifySettings().around, help="the fraction of boxes drawn around people (the rest anywhere)")
    p.add_argument("--augment", choices=("photometric", "none"), default="photometric")
    p.add_argument("--agent", default=None, help="an agent's checkpoint (or a shipped agent's name): its classifier's "
                                                 "AUC on the same test boxes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--out", default=None, help="run folder (default logs/verify_boxes-<data>-s<seed>)")
    p.add_argument("--overwrite", action="store_true", help="replace a finished run in --out")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    with user_errors():  # freed tensors' memory is kept for the next ones (omnidrl.memory)
        reuse_freed_memory()
    if min(args.samples, args.updates, args.batch_size, args.test_samples) < 1 or args.lr <= 0:
        p.error("--samples, --updates, --test-samples and --batch-size must be >= 1 and --lr > 0")
    if args.crop_size < 36 or not 0 <= args.context <= 1:
        p.error(f"--crop-size must be >= 36 and --context in [0, 1], got {args.crop_size} and {args.context}")
    if not 0 <= args.around <= 1:
        p.error(f"--around must be a fraction in [0, 1], got {args.around}")
    if args.threads:
        torch.set_num_threads(args.threads)
    show = not args.no_progress
    out = Path(args.out or f"logs/verify_boxes-{Path(args.data).name}-s{args.seed}")
    with user_errors():
        check_writable_folder(out)
        if (out / "verifier.pt").exists() and not args.overwrite:
            raise ValueError(f"--out {out}: holds a trained verifier; pass --overwrite to replace it, or another --out")
    with user_errors("--agent: "):
        agent_path = resolve_checkpoint(args.agent) if args.agent else None
    seed_everything(args.seed)

    # data: boxes around the people and anywhere a person could stand, labelled by their best IoU with anyone
    _, train_set, test_set = load_splits(args.data, show)
    scorer = None
    if agent_path is not None:  # read before training, so a bad file costs seconds, not the training
        with user_errors("--agent: "):
            state = load_checkpoint(agent_path)
            agent_env = make_env(test_set, checkpoint_config(state, agent_path), mode="eval", num_envs=1)
            agent, _ = Agent.load(agent_path, agent_env)
            scorer = agent.eval().scorer()
            if scorer is None:
                raise ValueError(f"{agent_path}: the agent has no classifier to compare with (a DQN-only agent)")
    settings = VerifySettings(around=args.around)
    crop_env = make_env(train_set, get_preset("quick"), mode="eval", num_envs=1)
    start = time.perf_counter()
    augment = PhotometricAugment(keys=("pixels",)) if args.augment == "photometric" else None  # each crop once
    samples = make_verify_samples(crop_env, args.samples, settings, crop_size=args.crop_size, crop_context=args.context,
                                  seed=args.seed, augment=augment, progress=show)
    sample_s = time.perf_counter() - start

    # the network and its training: logistic regression of "IoU >= 0.5", a random half of each batch mirrored
    net = BoxVerifier(args.crop_size, args.context)
    losses = train_verifier(net, samples, updates=args.updates, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                            progress=show)
    train_s = time.perf_counter() - start - sample_s
    verifier = Verifier(net)
    out.mkdir(parents=True, exist_ok=True)
    run = {"recipe": "verify_boxes", "data": args.data, "seed": args.seed, "samples": args.samples, "updates": args.updates,
           "around": args.around}
    verifier.save(out / "verifier.pt", run=run)

    # boxes of the test split drawn the same way (unaugmented), scored by the verifier (and an agent's classifier)
    test_env = make_env(test_set, get_preset("quick"), mode="eval", num_envs=1)
    test = make_verify_samples(test_env, args.test_samples, settings, crop_size=args.crop_size, crop_context=args.context,
                               seed=args.seed + 1, progress=show, keep_boxes=True)
    with torch.no_grad():
        p_test = verifier.probabilities(test["pixels"], test["features"])
    metrics = {**run, "sample_seconds": sample_s, "train_seconds": train_s,
               "final_loss": sum(losses[-100:]) / len(losses[-100:]), "test_positives": float(test["label"].mean()),
               "test_auc": roc_auc(p_test, test["label"]),
               "test_accuracy": float(((p_test >= 0.5).float() == test["label"]).float().mean())}
    print(f"verifier: {args.samples} samples in {sample_s:.0f} s, {args.updates} updates in {train_s:.0f} s, final loss "
          f"{metrics['final_loss']:.4f}; test boxes ({metrics['test_positives']:.0%} positive): AUC {metrics['test_auc']:.3f}, "
          f"accuracy {metrics['test_accuracy']:.3f} -> {out / 'verifier.pt'}")
    if scorer is not None:
        with torch.no_grad():
            p_agent = box_scores(agent_env, scorer, test["box"], test["image"])
        metrics["agent"] = str(args.agent)
        metrics["agent_test_auc"] = roc_auc(p_agent, test["label"])
        print(f"the agent's classifier on the same boxes: AUC {metrics['agent_test_auc']:.3f}")
    write_json(out / "metrics.json", metrics)
    return metrics


if __name__ == "__main__":
    main()
