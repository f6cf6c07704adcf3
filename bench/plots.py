"""The README's figures: learning curves of every trained method, and a gallery of detections.

    python bench/plots.py                                   # reads logs/paper (bench/paper_tables.py)
    python bench/plots.py --runs logs/paper --out docs/img --gallery-checkpoint logs/paper/ours-s0/checkpoint.pt

``training_curves.png``: correct % and average IoU against training frames, from the periodic
evaluations each training run stores in its ``metrics.json`` (``curve``; the preset's
``eval_every`` and ``eval_images``): one thin line per seed, the mean in bold, and each run's
final evaluation on the whole test split as a diamond.

``gallery.png``: test images of synth-921 with the ground truth outline (green), the agent's
triggered box (red, with its IoU) or its last box when it did not trigger (orange), run with
the paper's test protocol by :func:`omnidrl.evaluation.evaluate`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from paper_tables import METHODS, TRAINED  # noqa: E402


def load_curves(runs: Path) -> dict[str, list[list[dict]]]:
    curves = defaultdict(list)
    for method in TRAINED:
        for path in sorted(runs.glob(f"{method}-s*/metrics.json")):
            curve = json.loads(path.read_text()).get("curve") or []
            if curve:
                curves[method].append(curve)
    return curves


def plot_curves(curves: dict[str, list[list[dict]]], out: Path) -> Path:
    """Periodic evaluations (test subset) as lines, thin per seed and bold for their mean; each
    run's final evaluation on the whole test split as a diamond."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for (method, seeds), color in zip(curves.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        for ax, key, label in ((axes[0], "correct_pct", "correct %"), (axes[1], "avg_iou", "avg IoU")):
            periodic = [c[:-1] for c in seeds if len(c) > 1]  # the last point is the final, full-split evaluation
            for curve in periodic:
                ax.plot([p["frames"] for p in curve], [p[key] for p in curve], color=color, alpha=0.35, linewidth=1, marker=".")
            if periodic:
                grid = min((np.array([p["frames"] for p in c], dtype=float) for c in periodic), key=len)
                mean = np.mean([np.interp(grid, [p["frames"] for p in c], [p[key] for p in c]) for c in periodic], axis=0)
                ax.plot(grid, mean, color=color, linewidth=2.2, marker="o", markersize=3,
                        label=f"{METHODS[method][0]} ({len(periodic)} seed{'s' * (len(periodic) > 1)})")
            finals = [c[-1] for c in seeds]
            ax.scatter([p["frames"] for p in finals], [p[key] for p in finals], color=color, marker="D", s=28, zorder=3,
                       label=None if periodic else METHODS[method][0])
            ax.set_xlabel("training frames")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left")
    axes[0].set_title("correct detections (IoU ≥ 0.6)")
    axes[1].set_title("average IoU of the detections")
    fig.text(0.5, 0.005, "lines: evaluations on a 46-image test subset during training; diamonds: each run's final "
             "evaluation on the whole test split", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    out.mkdir(parents=True, exist_ok=True)
    path = out / "training_curves.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def gallery(checkpoint: Path, data: str, images: int, out: Path, tile: int = 320, columns: int = 4) -> Path:
    import cv2
    import torch

    from omnidrl.data import get_dataset
    from omnidrl.evaluation import evaluate
    from omnidrl.geometry import box_outline
    from omnidrl.agent import Agent, checkpoint_config
    from omnidrl.checkpoint import load_checkpoint
    from omnidrl.envs import first_images, make_env

    config = checkpoint_config(load_checkpoint(checkpoint), checkpoint)
    test = first_images(get_dataset(data).split("test"), images)
    env = make_env(test, config, mode="eval", num_envs=min(64, 6 * len(test)))
    agent, _ = Agent.load(checkpoint, env)
    agent.eval()
    with torch.no_grad():
        _, records = evaluate(env, agent.actor, agent.scorer(), progress=False)
    camera = test.camera.to("cpu", torch.float64)
    boxes, valid = test.boxes()
    tiles = []
    for i in range(len(test)):
        img = cv2.cvtColor(test.load_image(i).permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR).copy()
        for b in boxes[i][valid[i]]:
            pts = box_outline(camera, b.double()[None])[0].numpy()
            cv2.polylines(img, [np.round(pts).astype(np.int32)], True, (80, 200, 40), 2, cv2.LINE_AA)
        runs = (records.image_index == i).nonzero().flatten().tolist()
        trig = [r for r in runs if bool(records.triggered[r])]
        pick = trig[0] if trig else (runs[0] if runs else None)  # the protocol's detection: the first trigger
        text = "no run"
        if pick is not None:
            color = (50, 50, 235) if trig else (0, 150, 255)
            pts = box_outline(camera, records.box[pick].double()[None])[0].numpy()
            cv2.polylines(img, [np.round(pts).astype(np.int32)], True, color, 2, cv2.LINE_AA)
            text = f"IoU {float(records.iou[pick]):.2f}" + ("" if trig else " (no trigger)")
        img = cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA)
        cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(img)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[k : k + columns], axis=1) for k in range(0, len(tiles), columns)]
    out.mkdir(parents=True, exist_ok=True)
    path = out / "gallery.png"
    cv2.imwrite(str(path), np.concatenate(rows, axis=0))
    return path


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=Path, default=REPO / "logs" / "paper")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "img")
    p.add_argument("--gallery-checkpoint", type=Path, default=None, help="default: <runs>/ours-s0/checkpoint.pt")
    p.add_argument("--data", default="synth-921")
    p.add_argument("--gallery-images", type=int, default=8)
    args = p.parse_args(argv)
    curves = load_curves(args.runs)
    if curves:
        print(f"wrote {plot_curves(curves, args.out)}")
    else:
        print(f"no learning curves in {args.runs}/*/metrics.json (run bench/paper_tables.py first)")
    ckpt = args.gallery_checkpoint or args.runs / "ours-s0" / "checkpoint.pt"
    if ckpt.is_file():
        print(f"wrote {gallery(ckpt, args.data, args.gallery_images, args.out)}")
    else:
        print(f"no gallery: {ckpt} not found")


if __name__ == "__main__":
    main()
