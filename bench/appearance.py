"""How well a pedestrian classifier tells people from the rest on data it did not train on (ROC AUC).

    python bench/appearance.py --checkpoint logs/multitask_ddqn-ceiling-s0/checkpoint.pt \\
        --test synth-ceiling logs/real-dev/lunch3      # an agent's own classifier
    python bench/appearance.py --train synth-ceiling --preset ceiling --augment photometric \\
        --test synth-ceiling synth-dr logs/real-dev/lunch3 --updates 3000   # a classifier trained here

The classifier decides where an agent starts and scores every detection, so whether it
recognises people in images of another kind bounds what an agent can do there. Each test set
gives ``--crops`` crops of jittered start boxes (the preset's starts, as the test protocol
draws them: half uniform, half among those holding a person), labelled as training labels
them (a person covered by half or more: :func:`omnidrl.objectives.pedestrian_labels`); the
score is the ROC AUC of P(pedestrian), with the accuracy at 0.5 and the mean score of each
class. With ``--train``, a multi-task network's trunk and classification branch are trained
here alone (cross-entropy, balanced classes, mirrored halves, ``--augment``) on the same kind
of crops of the training split: a quick way of comparing what training data teaches about
appearance, minutes instead of an agent's hour. A real set is any dataset folder, e.g. one
``recipes/import_rboxes.py`` wrote from rotated-box annotated frames.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def start_crops(dataset, config, count: int, seed: int, positive_prob: float):
    """``count`` crops of the preset's jittered starts on ``dataset``'s images with their labels."""
    from omnidrl.envs import make_env
    from omnidrl.objectives import pedestrian_labels

    env = make_env(dataset, config.replace(train_start="test"), kind="omni", num_envs=min(64, count), seed=seed)
    env.positive_start_prob = positive_prob
    pixels, labels, have = [], [], 0
    with torch.no_grad():
        while have < count:
            td = env.reset()
            pixels.append(td["pixels"][: count - have])
            labels.append(pedestrian_labels(td["person_coverage"][: count - have]))
            have += pixels[-1].shape[0]
    return torch.cat(pixels), torch.cat(labels)


def labelled_crops(dataset, config, count: int, seed: int):
    a = start_crops(dataset, config, count // 2, seed, 0.0)
    b = start_crops(dataset, config, count - count // 2, seed + 1, 1.0)
    return torch.cat((a[0], b[0])), torch.cat((a[1], b[1]))


def train_classifier(pixels, labels, crop_size: int, updates: int, augment: str, seed: int, batch: int = 64):
    from omnidrl.augment import FlipHalf, PhotometricAugment
    from omnidrl.modules.networks import MultiTaskNet
    from tensordict import TensorDict
    from tqdm.auto import tqdm

    torch.manual_seed(seed)
    net = MultiTaskNet(crop_size=crop_size)
    params = [p for name, p in net.named_parameters() if not name.startswith(("q_branch", "q_head"))]
    opt = torch.optim.Adam(params, lr=2.5e-4)
    flip = FlipHalf()
    photo = PhotometricAugment(keys=("pixels",)) if augment == "photometric" else None
    g = torch.Generator().manual_seed(seed)
    counts = torch.bincount(labels, minlength=2).double()
    weight = (counts.sum() / (2 * counts.clamp_min(1))).float()
    net.train()
    for _ in tqdm(range(updates), desc="training the classifier", unit="update"):
        idx = torch.randint(0, labels.numel(), (batch,), generator=g)
        td = TensorDict({"pixels": pixels[idx].clone()}, batch_size=[batch])
        td = flip(td)
        if photo is not None:
            td = photo(td)
        loss = torch.nn.functional.cross_entropy(net.classify(td["pixels"]), labels[idx], weight=weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    net.eval()
    return lambda x: torch.softmax(net.classify(x), -1)[..., 1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="an agent's checkpoint (its classifier is scored)")
    who.add_argument("--train", help="train a classifier here on this dataset's training split")
    p.add_argument("--test", nargs="+", required=True, help="datasets (names or folders) to score on")
    p.add_argument("--test-split", default="test", help="split of each test set (a folder with one split: that one)")
    p.add_argument("--preset", default="ceiling", help="with --train: the preset whose starts and crops are used")
    p.add_argument("--augment", choices=("none", "photometric"), default="photometric")
    p.add_argument("--updates", type=int, default=3000)
    p.add_argument("--train-crops", type=int, default=20000)
    p.add_argument("--crops", type=int, default=2000, help="crops a test set")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    for name in ("updates", "train_crops", "crops"):
        if getattr(args, name) < 2:
            p.error(f"--{name.replace('_', '-')} must be at least 2, got {getattr(args, name)}")
    torch.set_num_threads(1)

    from omnidrl.agent import Agent, checkpoint_config
    from omnidrl.checkpoint import load_checkpoint
    from omnidrl.config import get_preset
    from omnidrl.data import get_dataset
    from omnidrl.envs import make_env
    from omnidrl.evaluation import roc_auc

    t0 = time.perf_counter()
    if args.checkpoint:
        state = load_checkpoint(args.checkpoint)
        config = checkpoint_config(state, args.checkpoint)
        probe = get_dataset(args.test[0]).split(args.test_split)
        agent, _ = Agent.load(args.checkpoint, make_env(probe, config, kind="omni", mode="eval", num_envs=1))
        agent.eval()
        net = agent.network
        scorer = lambda x: torch.softmax(net.classify(x), -1)[..., 1]  # noqa: E731
        source = args.checkpoint
    else:
        config = get_preset(args.preset)
        train = get_dataset(args.train).split("train")
        pixels, labels = labelled_crops(train, config, args.train_crops, args.seed)
        print(f"{args.train}: {labels.numel()} training crops, {float(labels.float().mean()):.2f} pedestrians")
        scorer = train_classifier(pixels, labels, config.env.crop_size, args.updates, args.augment, args.seed)
        source = f"trained on {args.train} ({args.updates} updates, augment {args.augment})"
    results = {}
    for name in args.test:
        data = get_dataset(name)
        splits = {r.split for r in data.records}
        split = args.test_split if args.test_split in splits or len(splits) != 1 else next(iter(splits))
        pixels, labels = labelled_crops(data.split(split), config, args.crops, args.seed + 1000)
        with torch.no_grad():
            scores = torch.cat([scorer(pixels[i:i + 256]) for i in range(0, labels.numel(), 256)]).float()
        res = {"auc": roc_auc(scores, labels), "accuracy": float(((scores >= 0.5).long() == labels).float().mean()),
               "positives": int(labels.sum()), "crops": int(labels.numel()),
               "mean_score_pos": float(scores[labels == 1].mean()), "mean_score_neg": float(scores[labels == 0].mean())}
        results[name] = res
        print(f"{Path(name).name:>24}: AUC {res['auc']:.3f}, accuracy {res['accuracy']:.3f} ({res['positives']}/{res['crops']} "
              f"pedestrians; mean P {res['mean_score_pos']:.2f} on them, {res['mean_score_neg']:.2f} on the rest)")
    summary = {"classifier": source, "preset": config.name, "seconds": time.perf_counter() - t0, "results": results}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
