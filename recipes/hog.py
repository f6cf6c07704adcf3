"""The HOG baseline: OpenCV's people detector, its best window mapped to a world box and scored like the agent.

    python recipes/hog.py --mode panorama   [--data synth-921] [--images N] [--out logs/hog-panorama]
    python recipes/hog.py --mode distorted  [--upscale 2]
    python recipes/hog.py --mode rotated    [--rotations 8]

Modes (``omnidrl/baselines.py``): ``distorted`` runs the detector on the omnidirectional
image as it is, ``rotated`` on the image turned in steps so that each sector's people stand
upright, ``panorama`` on the unwarped panorama. The detection of an image is its
highest-scoring window; "correct" when its world box has IoU ≥ τ (0.6) with the person,
"overlap" when IoU > 0. Prints the paper's table and writes ``metrics.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from omnidrl.baselines import HOGBaseline, HOGSettings, baseline_metrics, match_people
from omnidrl.cli import load_split
from omnidrl.evaluation import format_paper_table
from omnidrl.io import write_json

PLACEHOLDER = (1.0, 0.0, 0.0, 0.5, 1.0)  # the box of an image without a detection (never scored)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mode", default="panorama", choices=HOGBaseline.MODES)
    p.add_argument("--data", default="synth-921", help="dataset name or folder")
    p.add_argument("--split", default="test")
    p.add_argument("--images", type=int, default=0, help="only the first N images of the split (0: all)")
    p.add_argument("--out", default=None, help="run folder (default logs/hog-<mode>)")
    p.add_argument("--panorama-width", type=int, default=2048, help="panorama mode: width in pixels (square pixels)")
    p.add_argument("--upscale", type=float, default=2.0, help="distorted and rotated modes: enlarge the image first")
    p.add_argument("--rotations", type=int, default=8, help="rotated mode: number of turns")
    p.add_argument("--scale", type=float, default=1.05, help="the detector's pyramid step")
    p.add_argument("--hit-threshold", type=float, default=0.0, help="the SVM score a window needs")
    p.add_argument("--iou-threshold", type=float, default=0.6, help="τ: IoU of a correct detection")
    p.add_argument("--threads", type=int, default=1, help="OpenCV and torch threads")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    if args.images < 0:
        sys.exit(f"error: --images must be >= 0, got {args.images}")
    if args.threads < 1:
        sys.exit(f"error: --threads must be >= 1, got {args.threads}")
    if args.panorama_width < 64 or args.upscale <= 0 or args.rotations < 1 or args.scale <= 1:
        sys.exit("error: need --panorama-width >= 64, --upscale > 0, --rotations >= 1 and --scale > 1")
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    show = not args.no_progress
    dataset, test_set = load_split(args.data, args.split, args.images, show)
    out = Path(args.out or f"logs/hog-{args.mode}")

    settings = HOGSettings(scale=args.scale, hit_threshold=args.hit_threshold, upscale=args.upscale if args.mode != "panorama" else 1.0)
    try:
        detector = HOGBaseline(dataset.camera, args.mode, settings, panorama_width=args.panorama_width, rotations=args.rotations)
    except ValueError as exc:
        sys.exit(f"error: {exc}")

    # detect: the clock runs from the decoded image to the chosen box (unwarping included)
    detections, elapsed, unwarp_s = [], 0.0, 0.0
    for i in tqdm(range(len(test_set)), desc=f"HOG ({args.mode})", unit="img", disable=not show):
        image = np.ascontiguousarray(test_set.load_image(i).permute(1, 2, 0).numpy())
        start = time.perf_counter()
        det = detector.detect(image)
        elapsed += time.perf_counter() - start
        unwarp_s += det.unwarp_s
        detections.append(det)

    # score every image's detection against its people, as the agent's boxes are scored
    m = len(detections)
    found = torch.tensor([d.box is not None for d in detections])
    boxes = torch.stack([d.box if d.box is not None else torch.tensor(PLACEHOLDER, dtype=torch.float64) for d in detections])
    scores = torch.tensor([d.score if d.box is not None else math.nan for d in detections])
    gt_boxes, gt_valid = test_set.boxes()
    iou, targets = match_people(dataset.camera, boxes, gt_boxes, gt_valid)
    windows = float(np.mean([d.windows for d in detections]))
    metrics = baseline_metrics(found, iou, boxes, targets, scores, args.iou_threshold, elapsed=elapsed, net_evals_per_image=windows)
    metrics["unwarp_ms_per_image"] = 1000 * unwarp_s / m if args.mode == "panorama" else math.nan
    metrics["train_steps"] = math.nan  # the detector's SVM was trained on INRIA people, not on this data

    name = f"HOG ({args.mode})"
    options = {"panorama_width": args.panorama_width} if args.mode == "panorama" else {"upscale": args.upscale}
    if args.mode == "rotated":
        options["rotations"] = args.rotations
    write_json(out / "metrics.json", {"method": name, "data": args.data, "split": args.split, "mode": args.mode,
                                      "hog": {**settings.__dict__, **options}, **metrics})
    print(format_paper_table({name: metrics}))
    keys = ("overlap_pct", "detections", "rmse_rho", "rmse_beta", "detections_per_s", "net_evals_per_image", "unwarp_ms_per_image")
    print({k: round(metrics[k], 4) for k in keys})
    return metrics


if __name__ == "__main__":
    main()
