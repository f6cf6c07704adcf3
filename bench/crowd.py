"""Crowds: recall, precision, AP50 and time per frame against the number of people in a frame.

    python bench/crowd.py                               # the shipped agent, 1-20 people, 8 frames each
    python bench/crowd.py --checkpoint CKPT --people 1 5 10 15 20 --frames 8 --rounds 2 8
    python bench/crowd.py --quick                       # a check that it runs

Scenes of the default renderer (the robot's catadioptric camera, 640 × 640, 2–4 pieces of
furniture so that the people fit) with exactly N people each, seeds of their own (not any
dataset's). Every frame is searched by :class:`omnidrl.detect.Detector` with each budget of
``--rounds`` (a frame is searched again while its last round found someone new), one torch
thread, frames in batches of ``--batch``, as ``recipes/detect.py --proposals agent --refiner auto
--verifier none`` runs the agent's search otherwise (the shipped refiner of a shipped agent, three rings of
starts, three slots a frame). People seen less than ``--min-visible`` (hidden by
others or by furniture) are left out of the truth, so a detection of one counts as a false
positive: a conservative reading of precision. Prints a Markdown table and writes it with the
raw numbers to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default=None, help="an agent's checkpoint or a shipped agent's name (default: the shipped one)")
    p.add_argument("--people", type=int, nargs="+", default=[1, 5, 10, 15, 20])
    p.add_argument("--frames", type=int, default=8, help="frames per crowd size")
    p.add_argument("--rounds", type=int, nargs="+", default=[2, 8], help="search budgets to compare")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--min-visible", type=float, default=0.5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=777_000)
    p.add_argument("--quick", action="store_true", help="2 frames of 1 and 5 people, one budget")
    p.add_argument("--out", default="logs/bench-crowd")
    args = p.parse_args(argv)
    if args.quick:
        args.people, args.frames, args.rounds = [1, 5], 2, [args.rounds[-1]]
    from omnidrl.detect import set_threads

    set_threads(args.threads)

    from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera
    from omnidrl.detect import DETECT_MAX_STEPS, Detector
    from omnidrl.evaluation import multi_person_metrics
    from omnidrl.geometry import box_iou
    from omnidrl.pretrained import load_refiner, resolve_checkpoint

    checkpoint = resolve_checkpoint(args.checkpoint)
    refiner = load_refiner("auto", checkpoint)  # recipes/detect.py's defaults: --refiner auto, the rings of starts, the slots
    camera = synthetic_camera(640)
    iou_camera = camera.to("cpu", torch.float64)
    rows, raw = [], []
    for n in args.people:
        renderer = SceneRenderer(camera, RenderConfig(num_people=(n, n), furniture=(2, 4)))
        scenes = [renderer.render(args.seed + 1000 * n + k) for k in range(args.frames)]
        frames = torch.stack([s.image for s in scenes])
        truth = [torch.tensor([q.box for q in s.people if q.visible >= args.min_visible], dtype=torch.float64).reshape(-1, 5)
                 for s in scenes]
        for rounds in args.rounds:
            detector = Detector.from_checkpoint(checkpoint, camera, rounds=rounds, max_steps=DETECT_MAX_STEPS, refiner=refiner)
            detector.detect(frames[:1])  # warm-up
            detector.net_evals = 0
            results, start = [], time.perf_counter()
            for i in range(0, len(frames), args.batch):
                for dets in detector.detect(frames[i : i + args.batch]):
                    results.append((torch.tensor([d.box for d in dets], dtype=torch.float64).reshape(-1, 5),
                                    torch.tensor([d.score for d in dets], dtype=torch.float64)))
            seconds = (time.perf_counter() - start) / len(frames)
            m = multi_person_metrics(results, truth, lambda a, b: box_iou(iou_camera, a, b))
            row = {"people": n, "rounds": rounds, "truth": int(m["people"]), "recall": m["recall"], "precision": m["precision"],
                   "ap50": m["ap50"], "s_per_frame": seconds, "net_evals_per_frame": detector.net_evals / len(frames)}
            raw.append(row)
            rows.append(f"| {n} | {rounds} | {row['truth'] / len(frames):.1f} | {m['recall']:.3f} | {m['precision']:.3f} | "
                        f"{m['ap50']:.3f} | {seconds:.2f} | {row['net_evals_per_frame']:.0f} |")
            print(rows[-1], flush=True)
    table = "\n".join([
        f"Crowds ({checkpoint.name}, {args.frames} frames a size, {args.threads} thread(s), batch {args.batch})", "",
        "| people in the frame | rounds (budget) | seen people a frame | recall | precision | AP50 | s / frame | network evaluations / frame |",
        "|---|---|---|---|---|---|---|---|", *rows])
    print("\n" + table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "crowd.md").write_text(table + "\n")
    (out / "crowd.json").write_text(json.dumps({"checkpoint": str(checkpoint), "rows": raw}, indent=1))


if __name__ == "__main__":
    main()
