"""The exhaustive-search baseline: the multi-task network's classifier over a dense grid of world boxes.

    python recipes/exhaustive.py --checkpoint logs/multitask_ddqn-quick-s0/checkpoint.pt [--images N] [--out DIR]

Every box of the grid (ρ from ``--rho-min`` to ``--rho-max`` in steps of ``--rho-ratio``,
every ``--sizes`` (w, h), azimuths every ``--beta-step`` of the box's angular width) is
cropped as the agent's environment crops it and scored by the classification branch; the
best box is the image's detection, scored like the agent's (IoU ≥ τ is correct). The
number of network evaluations per detection is the grid size, to set against the agent's
steps. ``--oracle`` also reports the grid's ceiling: the best grid box by true IoU.
Prints the paper's table and writes ``metrics.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from omnidrl.baselines import ExhaustiveSearch, GridSpec, baseline_metrics, exhaustive_grid, match_people
from omnidrl.evaluation import format_paper_table
from omnidrl.geometry import box_overlap
from omnidrl.agent import Agent, checkpoint_config
from omnidrl.checkpoint import load_checkpoint
from omnidrl.cli import load_split, user_errors
from omnidrl.envs import make_env
from omnidrl.io import write_json


def parse_sizes(text: str) -> tuple[tuple[float, float], ...]:
    """``"0.35x1.6,0.55x1.85"`` → ((0.35, 1.6), (0.55, 1.85))."""
    try:
        sizes = tuple(tuple(float(x) for x in item.split("x")) for item in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"sizes must look like 0.35x1.6,0.55x1.85 (w x h in metres), got {text!r}") from None
    if not sizes or any(len(s) != 2 or min(s) <= 0 for s in sizes):
        raise argparse.ArgumentTypeError(f"sizes must be positive w x h pairs, got {text!r}")
    return sizes


def main(argv=None) -> dict:
    default = GridSpec()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="a checkpoint.pt of the multi-task agent (recipes/multitask_ddqn.py)")
    p.add_argument("--data", default=None, help="dataset name or folder (default: the checkpoint's)")
    p.add_argument("--split", default="test")
    p.add_argument("--images", type=int, default=0, help="only the first N images of the split (0: all)")
    p.add_argument("--out", default=None, help="run folder (default logs/exhaustive-<checkpoint folder>)")
    p.add_argument("--rho-min", type=float, default=default.rho[0])
    p.add_argument("--rho-max", type=float, default=default.rho[1])
    p.add_argument("--rho-ratio", type=float, default=default.rho_ratio, help="geometric step of ρ")
    p.add_argument("--beta-step", type=float, default=default.beta_step, help="azimuth step, fraction of the box's angular width")
    p.add_argument("--sizes", type=parse_sizes, default=default.sizes, help="box sizes, e.g. 0.35x1.6,0.55x1.85 (metres)")
    p.add_argument("--batch-size", type=int, default=256, help="crops per network call")
    p.add_argument("--oracle", action="store_true", help="also report the grid's ceiling (best grid box by true IoU)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    if args.images < 0 or args.batch_size < 1 or args.threads < 1:
        sys.exit("error: need --images >= 0, --batch-size >= 1 and --threads >= 1")
    torch.set_num_threads(args.threads)
    show = not args.no_progress
    with user_errors():
        state = load_checkpoint(args.checkpoint)  # weights only: a file that needs code to unpickle is refused
        preset = checkpoint_config(state, args.checkpoint)
    run = state["run"]
    if run.get("env", "omni") != "omni":
        sys.exit(f"error: {args.checkpoint} was trained on the {run['env']!r} environment; the search needs world boxes ('omni')")
    try:
        spec = GridSpec(rho=(args.rho_min, args.rho_max), rho_ratio=args.rho_ratio, sizes=args.sizes, beta_step=args.beta_step)
    except ValueError as exc:
        sys.exit(f"error: grid: {exc}")
    data = args.data or run["data"]
    dataset, test_set = load_split(data, args.split, args.images, show)
    out = Path(args.out or f"logs/exhaustive-{Path(args.checkpoint).resolve().parent.name}")

    env = make_env(test_set, preset, kind="omni", mode="eval", num_envs=1, device=args.device)
    with user_errors():
        agent, _ = Agent.load(args.checkpoint, env, device=args.device)
    if not agent.has_classifier:
        sys.exit(f"error: {args.checkpoint} holds a {state['network']['class']} network, which has no classification "
                 "branch; the search needs one (e.g. a multitask_ddqn.py checkpoint)")
    net = agent.eval().network
    try:
        search = ExhaustiveSearch(env, net, exhaustive_grid(spec), batch_size=args.batch_size)
    except ValueError as exc:
        sys.exit(f"error: {exc}")

    # detect: the clock covers cropping, the classifier and the choice of the best box
    detections, elapsed = [], 0.0
    for i in tqdm(range(len(test_set)), desc=f"exhaustive search ({search.evaluations} boxes/img)", unit="img", disable=not show):
        image = env.data_images[i]
        start = time.perf_counter()
        detections.append(search.detect(image))
        elapsed += time.perf_counter() - start

    gt_boxes, gt_valid = test_set.boxes()
    boxes = torch.stack([d.box for d in detections])
    scores = torch.tensor([d.score for d in detections])
    iou, targets = match_people(dataset.camera, boxes, gt_boxes, gt_valid)
    found = torch.ones(len(detections), dtype=torch.bool)
    metrics = baseline_metrics(found, iou, boxes, targets, scores, env.iou_threshold, elapsed=elapsed,
                               net_evals_per_image=float(search.evaluations))
    metrics["train_steps"] = (state.get("training") or {}).get("frames", 0)
    rows = {"exhaustive search (classifier)": metrics}

    if args.oracle:  # the grid's ceiling: its best box by true IoU, untimed
        cam = env.camera
        grid = search.grid
        best = []
        for i in tqdm(range(len(test_set)), desc="grid ceiling", unit="img", disable=not show):
            gt = gt_boxes[i][gt_valid[i]]
            if gt.shape[0] == 0:
                best.append(grid[0].double())
                continue
            inter, a, b = box_overlap(cam, grid[:, None, :], gt[None].to(grid))
            best.append(grid[int((inter / (a + b - inter).clamp_min(1e-12)).amax(-1).argmax())].double())
        oracle_boxes = torch.stack(best)
        o_iou, o_targets = match_people(dataset.camera, oracle_boxes, gt_boxes, gt_valid)
        oracle = baseline_metrics(found, o_iou, oracle_boxes, o_targets, torch.zeros(len(best)), env.iou_threshold,
                                  net_evals_per_image=float(search.evaluations))
        metrics.update({f"grid_oracle_{k}": oracle[k] for k in ("avg_iou", "correct_pct", "rmse_rho", "rmse_beta")})
        rows["grid ceiling (true IoU)"] = oracle

    write_json(out / "metrics.json", {"method": "exhaustive search", "data": data, "split": args.split,
                                      "checkpoint": str(args.checkpoint), "grid": spec.__dict__, **metrics})
    print(format_paper_table(rows))
    keys = ("overlap_pct", "rmse_rho", "rmse_beta", "detections_per_s", "net_evals_per_image")
    print({k: round(metrics[k], 4) for k in keys if not math.isnan(metrics[k])})
    return metrics


if __name__ == "__main__":
    main()
