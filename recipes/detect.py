"""Detect every person in omnidirectional images or video with a trained agent.

    python recipes/detect.py --input frames/ --calibration calib.yaml   # the shipped agent
    python recipes/detect.py --checkpoint logs/multitask_ddqn-quick-s0/checkpoint.pt \\
        --input footage.mp4 --calibration calibration.yaml
    python recipes/detect.py --checkpoint ... --input frames/ --calibration calib_results.txt
    python recipes/detect.py --checkpoint ... --data synth-multi     # a dataset: also precision, recall, AP

Writes, under ``--out`` (default ``logs/detect-<input>``): ``detections.jsonl`` (one line
per frame, flushed as it goes: every person's floor position x, y, ρ, β, box size, score
and image outline), ``detections.rrd`` (Rerun: outlines over each frame, boxes in 3D) and
``metrics.json`` (frames per second; with ``--data``, precision, recall and AP at IoU 0.5).
See :mod:`omnidrl.detect` for the search (starts, merging, inhibition of return).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
import time
from itertools import islice
from pathlib import Path

import cv2
import torch
from tqdm.auto import tqdm

from omnidrl.camera import CalibrationError
from omnidrl.cli import user_errors
from omnidrl.detect import (DETECT_BATCH, DETECT_MAX_STEPS, Detector, FrameError, GridProposals, coco_results, draw_detections,
                            read_frames, resolve_device, set_threads)
from omnidrl.evaluation import multi_person_metrics
from omnidrl.geometry import box_iou
from omnidrl.logging import RerunLogger, detection_blueprint
from omnidrl.memory import reuse_freed_memory
from omnidrl.ocam import load_camera
from omnidrl.pretrained import DEFAULT_AGENT, PRETRAINED, detect_settings, load_refiner, load_verifier, resolve_checkpoint, shipped_name
from omnidrl.rbox import load_rbox_annotations, score_against_rboxes
from omnidrl.run import check_writable_folder
from omnidrl.io import write_json


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default=None, help="checkpoint.pt of a world-box agent (multitask_ddqn.py, ddqn.py) or "
                   f"the name of a shipped agent ({', '.join(sorted(PRETRAINED))}); default: the shipped {DEFAULT_AGENT!r} agent. "
                   "A shipped agent may bring its own defaults for the options below (both shipped agents: --proposals grid "
                   "--refiner ceiling-refiner --verifier ceiling-verifier --verifier-weight 0.3, and a --show-score); an option "
                   "given replaces its setting ('--proposals agent --refiner auto --verifier none': the agent's own search, "
                   "8x as fast)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", help="an image, a folder of images, a video file, a camera (0, 1, ...) or a stream URL")
    src.add_argument("--data", help="a dataset (built-in name or folder): detect on its images and score against its people")
    p.add_argument("--calibration", help="the camera's calibration: YAML (omnidrl / OpenCV omnidir) or OCamCalib calib_results.txt; needed with --input")
    p.add_argument("--split", default="test", help="with --data: the split to use ('all' for every image)")
    p.add_argument("--images", type=int, default=0, help="only the first N frames (0: all)")
    p.add_argument("--scale", type=float, default=1.0, help="search frames resized by this factor (the calibration "
                   "scaled alike); outlines are reported in the input's pixels")
    p.add_argument("--rbox-annotations", default=None, metavar="FILE",
                   help="with --input: score against rotated-box annotations (CEPDOF/HABBOF/WEPDTOF COCO-like JSON), "
                        "frames matched by file name")
    p.add_argument("--out", default=None, help="output folder (default logs/detect-<input name>-<hash of its path>)")
    p.add_argument("--overwrite", action="store_true", help="replace the results already in --out")
    p.add_argument("--batch", type=int, default=None, help=f"frames searched at once (default {DETECT_BATCH}; 1 for a camera "
                   "or stream, so each frame is answered as it comes); larger batches share each step's fixed cost")
    p.add_argument("--rounds", type=int, default=8, help="the most searches per frame, with inhibition of return between "
                   "them; a frame is searched again only while its last round found someone new")
    p.add_argument("--max-steps", type=int, default=DETECT_MAX_STEPS, help="the most steps of one run (the agents "
                   "train with 100); fewer is faster, at some recall (docs/results.md)")
    p.add_argument("--refiner", default="auto", help="a box refiner (recipes/refine_boxes.py's refiner.pt, or a shipped "
                   "one's name) correcting every detection's world box; 'auto' (default): the shipped refiner of a shipped "
                   "agent that has one, none for other agents; 'none': no refiner")
    p.add_argument("--start-rings", nargs="+", default=["auto"], metavar="RHO",
                   help="start distances (metres) of the rings of starts searched; 'auto' (default): 1, 2 and 3 times an "
                        "agent's single training start distance (its own rings if it trained with several); 'agent': the "
                        "agent's own")
    p.add_argument("--merge-iou", type=float, default=0.3, help="proposals overlapping a detection more than this are merged")
    p.add_argument("--select-threshold", type=float, default=0.5, help="classifier score a start needs to be searched")
    p.add_argument("--crop-backend", default="auto", choices=["auto", "opencv", "kornia", "torch"],
                   help="how crops are resampled: auto = OpenCV on the CPU (fastest), the agent's own (kornia, as in "
                        "training) on a GPU")
    p.add_argument("--continue-score", type=float, default=0.5, help="a frame is searched again while its last round found "
                   "a detection scoring at least this (see --continue-on)")
    p.add_argument("--continue-on", choices=("own", "score"), default="own",
                   help="which score of a new detection --continue-score reads: 'own', the agent's (its classifier's), so a "
                        "--verifier re-ranks the detections without changing where frames are searched; or 'score', the "
                        "score the detection is reported with")
    p.add_argument("--min-score", type=float, default=0.0, help="drop detections scoring below this")
    p.add_argument("--show-score", type=float, default=0.0,
                   help="draw only the detections scoring at least this in the recording, --save-images and --save-video "
                        "(the files keep them all; with --proposals grid, 0.5 shows the confident ones)")
    p.add_argument("--accept-timeouts", type=float, default=None, metavar="P",
                   help="also propose the boxes of runs that ran out of steps without triggering, kept when they score at "
                        "least P (default: triggers only)")
    p.add_argument("--retry-timeouts", action="store_true",
                   help="a run that ran out of steps without triggering is refined (needs a refiner) and searched again "
                        "from its refined box; a trigger there proposes its box")
    p.add_argument("--trigger-bias", type=float, default=0.0, metavar="D",
                   help="add D to the trigger's Q-value before each greedy choice of the agent's search: a run ends where "
                        "the agent rates stopping within D of its best move (0: the agent as trained)")
    p.add_argument("--verifier", default="auto", help="a box verifier (recipes/verify_boxes.py's verifier.pt, or a shipped "
                   "one's name) scoring every detection (after the refiner) with or in place of the agent's classifier; the "
                   "classifier still selects the starts. 'auto' (default): the shipped verifier of a shipped agent that has "
                   "one, none for other agents; 'none': no verifier")
    p.add_argument("--verifier-weight", type=float, default=1.0, metavar="W",
                   help="with --verifier: a detection scores P_agent^(1-W) * P_verifier^W (1: the verifier's alone)")
    p.add_argument("--mirror", action="store_true",
                   help="test-time mirroring: every refinement and every classifier (and verifier) score is the mean of the "
                        "crop's and of its mirror image's (twice those networks' passes)")
    p.add_argument("--proposals", choices=("agent", "grid", "both"), default="agent",
                   help="where detections come from: the agent's runs; 'grid': boxes of a person's size on rings around "
                        "the axis, each refined where it lies (no agent run; needs a refiner); 'both' (the grid's join "
                        "the first round's)")
    p.add_argument("--grid-rings", type=float, nargs="+", default=list(GridProposals.rings), metavar="RHO",
                   help="the grid's ring distances, metres")
    p.add_argument("--grid-per-ring", type=int, default=GridProposals.per_ring, help="the grid's boxes a ring")
    p.add_argument("--grid-size", type=float, nargs=2, default=list(GridProposals.size), metavar=("W", "H"),
                   help="the grid boxes' width and height, metres")
    p.add_argument("--grid-iterations", type=int, default=GridProposals.iterations,
                   help="refinements in a row from each grid box")
    p.add_argument("--device", default="cpu", help="cpu, cuda, ... or auto (CUDA when available)")
    p.add_argument("--save-images", action="store_true", help="also write every frame with its detections to <out>/frames/")
    p.add_argument("--save-video", action="store_true", help="also write the frames with their detections as <out>/detections.mp4")
    p.add_argument("--threads", type=int, default=0, help="CPU threads of torch and of OpenCV's crops (0: their choice)")
    p.add_argument("--no-record", action="store_true", help="do not write the Rerun recording")
    p.add_argument("--rerun-spawn", action="store_true", help="also open the Rerun viewer")
    p.add_argument("--rerun-connect", default=None, metavar="URL", help="also stream to a running Rerun viewer")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    args.agent_settings = detect_settings(args.checkpoint)  # a shipped agent's own defaults, {} for the others
    if args.agent_settings:
        p.set_defaults(**args.agent_settings)
        args = argparse.Namespace(**vars(p.parse_args(argv)), agent_settings=args.agent_settings)
    if args.input and not args.calibration:
        p.error("--input needs --calibration (the camera's calibration file)")
    if args.batch is None:
        args.batch = 1 if args.input and (args.input.isdigit() or "://" in args.input) else DETECT_BATCH
    for name in ("batch", "rounds"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        p.error("--max-steps must be >= 1")
    if args.images < 0 or args.threads < 0:
        p.error("--images and --threads must be >= 0")
    if not (0 < args.scale <= 4):
        p.error(f"--scale must be in (0, 4], got {args.scale}")
    if args.proposals == "grid":  # no agent run: these options change nothing (benches pass them to every detector)
        idle = [f"--{n.replace('_', '-')}" for n in ("rounds", "max_steps", "start_rings", "select_threshold", "continue_score",
                                                     "continue_on") if getattr(args, n) != p.get_default(n)]
        if idle:
            print(f"note: {', '.join(idle)} set the agent's search, which --proposals grid does not run: "
                  "they change nothing (--proposals agent or both runs it)", file=sys.stderr)
    if args.start_rings in (["auto"], ["agent"]):
        args.start_rings = "auto" if args.start_rings == ["auto"] else None
    else:
        try:
            args.start_rings = tuple(float(r) for r in args.start_rings)
        except ValueError:
            p.error(f"--start-rings takes distances in metres, 'auto' or 'agent', got {' '.join(args.start_rings)}")
        if not all(0 < r < 100 for r in args.start_rings):
            p.error(f"--start-rings: distances must lie in (0, 100) metres, got {' '.join(map(str, args.start_rings))}")
    if args.rbox_annotations and not args.input:
        p.error("--rbox-annotations goes with --input (the annotated frames)")
    if not (0.0 <= args.show_score <= 1.0):
        p.error(f"--show-score must be in [0, 1], got {args.show_score}")
    if not (0.0 <= args.verifier_weight <= 1.0):
        p.error(f"--verifier-weight must be in [0, 1], got {args.verifier_weight}")
    no_verifier = args.verifier == "none" or (
        args.verifier == "auto" and "verifier" not in PRETRAINED.get(shipped_name(args.checkpoint), {}))
    if no_verifier and args.verifier_weight != 1.0 and args.verifier_weight != args.agent_settings.get("verifier_weight"):
        p.error("--verifier-weight weighs a verifier's score: it needs --verifier (this agent ships none for 'auto')")
    args.grid = None
    grid_given = [f"--grid-{n.replace('_', '-')}" for n, default in (("rings", list(GridProposals.rings)), ("per_ring", GridProposals.per_ring),
                  ("size", list(GridProposals.size)), ("iterations", GridProposals.iterations)) if getattr(args, f"grid_{n}") != default]
    if not math.isfinite(args.trigger_bias):
        p.error(f"--trigger-bias must be a finite number, got {args.trigger_bias}")
    search_given = [name for name, given in (("--accept-timeouts", args.accept_timeouts is not None),
                                             ("--retry-timeouts", args.retry_timeouts),
                                             ("--trigger-bias", args.trigger_bias != 0)) if given]
    if search_given and args.proposals == "grid":  # (the shipped agents' default) no run of the agent to apply them to
        p.error(f"{', '.join(search_given)} change the agent's runs: they need --proposals agent or both (now grid)")
    if grid_given and args.proposals == "agent":
        p.error(f"{', '.join(grid_given)} set the grid's proposals: they need --proposals grid or both")
    if args.proposals != "agent":
        if args.refiner == "none":
            p.error(f"--proposals {args.proposals}: grid boxes are refined where they lie: they need a --refiner")
        try:
            args.grid = GridProposals(tuple(args.grid_rings), args.grid_per_ring, tuple(args.grid_size), args.grid_iterations)
        except ValueError as exc:  # GridProposals names its field first: rings, per_ring, size or iterations
            p.error(f"--grid-{str(exc).split()[0].replace('_', '-')}: {exc}")
    return args


def dataset_frames(data: str, split: str, show: bool):
    """Cameras, frames ``(name, frame, camera index)``, and the ground truth of a dataset's split."""
    from omnidrl.data import get_dataset

    dataset = get_dataset(data, progress=show)
    part = dataset if split == "all" else dataset.split(split)
    if len(part) == 0:
        raise ValueError(f"the {split!r} split of {data} has no images")
    boxes, valid = part.boxes()
    truth = [boxes[i][valid[i]] for i in range(len(part))]
    index = part.camera_index.tolist() if part.camera_index is not None else [0] * len(part)
    frames = ((str(part.image_path(i)), _load(part, i), index[i]) for i in range(len(part)))
    return part.cameras, frames, truth, len(part)


def _load(dataset, i: int):
    try:
        return dataset.load_image(i)
    except ValueError as exc:
        return FrameError(str(exc))


def default_out(args) -> Path:
    """``logs/detect-<name>-<8 hex digits of the input's resolved path>``: one folder per input."""
    live = args.input and (args.input.isdigit() or "://" in args.input)  # a camera or a stream
    source = args.input if live else str(Path(args.input).resolve()) if args.input else f"{args.data}:{args.split}"
    return Path("logs") / f"detect-{Path(args.input or args.data).stem or 'frames'}-{hashlib.sha1(source.encode()).hexdigest()[:8]}"


RESULT_FILES = ("detections.jsonl", "detections.coco.json", "metrics.json", "detections.rrd", "detections.mp4", "frames")


def resize(frame: torch.Tensor, camera) -> torch.Tensor:
    """A (3, H, W) uint8 frame resized to ``camera``'s size (area averaging when shrinking)."""
    import cv2

    h, w = frame.shape[-2:]
    interp = cv2.INTER_AREA if camera.width < w else cv2.INTER_LINEAR
    out = cv2.resize(frame.permute(1, 2, 0).numpy(), (camera.width, camera.height), interpolation=interp)
    return torch.from_numpy(out).permute(2, 0, 1).contiguous()


def main(argv=None) -> dict:
    args = parse_args(argv)
    with user_errors():  # freed tensors' memory is kept for the next ones (omnidrl.memory)
        reuse_freed_memory()
    args.device = resolve_device(args.device)
    if args.threads:
        set_threads(args.threads)
    show = not args.no_progress
    out = Path(args.out) if args.out else default_out(args)
    with user_errors():  # the output folder is checked before anything is loaded, and never overwritten silently
        check_writable_folder(out)
        held = [n for n in RESULT_FILES if (out / n).exists()]
        if held and not args.overwrite:
            raise ValueError(f"{out} already holds results ({', '.join(held)}): choose another --out or pass --overwrite")

    # the cameras, the frames, and (for a dataset or rotated-box annotations) the people to score against
    truth = rboxes = None
    try:
        checkpoint = resolve_checkpoint(args.checkpoint)
        if args.data:
            cameras, frames, truth, total = dataset_frames(args.data, args.split, show)
        else:
            cameras = [load_camera(args.calibration)]
            frames, total = ((name, frame, 0) for name, frame in read_frames(args.input)), None
        if args.rbox_annotations:
            rboxes = {Path(a.file_name).name: a for a in load_rbox_annotations(args.rbox_annotations)}
        with user_errors("--refiner: "):
            refiner = load_refiner(args.refiner, checkpoint, device=args.device, mirror=args.mirror)
        if args.grid is not None and refiner is None:
            sys.exit(f"error: --proposals {args.proposals}: grid boxes are refined where they lie, and this agent has no "
                     "shipped refiner: give --refiner FILE (recipes/refine_boxes.py's refiner.pt)")
        with user_errors("--verifier: "):
            verifier = load_verifier(args.verifier, checkpoint, device=args.device, mirror=args.mirror)
        if verifier is None:
            args.verifier_weight = 1.0  # (a shipped agent's weight, with its verifier turned off: parse_args refuses a weight given)
        if args.agent_settings:
            given = " ".join(f"--{k.replace('_', '-')} {getattr(args, k)}" for k in args.agent_settings)
            print(f"the shipped agent {Path(checkpoint).stem!r} brings its own settings (an option given replaces one): "
                  f"{given}", file=sys.stderr)
        search_cameras = [c.scaled(args.scale) if args.scale != 1 else c for c in cameras]
        # one detector per camera (a dataset may have a calibration per image), all with the checkpoint's agent
        detectors = [Detector.for_agent(c, checkpoint, device=args.device, rounds=args.rounds, max_steps=args.max_steps,
                                        merge_iou=args.merge_iou, select_threshold=args.select_threshold, continue_score=args.continue_score,
                                        continue_on=args.continue_on, min_score=args.min_score, refiner=refiner, start_rings=args.start_rings,
                                        crop_backend=args.crop_backend, accept_timeouts=args.accept_timeouts,
                                        retry_timeouts=args.retry_timeouts, mirror=args.mirror, verifier=verifier,
                                        verifier_weight=args.verifier_weight, proposals=args.proposals, grid=args.grid,
                                        trigger_bias=args.trigger_bias)
                     for c in search_cameras]
    except (FileNotFoundError, ValueError, CalibrationError) as exc:  # (CheckpointError is a ValueError)
        sys.exit(f"error: {exc}")
    if args.images:
        frames, total = islice(frames, args.images), min(total or args.images, args.images)

    out.mkdir(parents=True, exist_ok=True)
    logger = None
    if not args.no_record:
        logger = RerunLogger(out.name, out.parent, spawn=args.rerun_spawn, connect=args.rerun_connect,
                             file_name="detections.rrd", blueprint=detection_blueprint())
    iou_cameras = [c.to("cpu", torch.float64) for c in search_cameras]
    results, scored_truth, result_iou, failed, people, start = [], [], [], [], 0, time.perf_counter()
    lines, video = [], None  # every frame's detection line (for the COCO file), the --save-video writer
    outlines, annotated = [], []  # with --rbox-annotations: each annotated frame's outlines and scores, and its people
    done = 0
    bar = tqdm(total=total, desc="detecting", unit="frame", disable=not show)
    status = 0

    def search(k: int, batch: list[tuple[int, str, torch.Tensor]], jsonl) -> None:
        nonlocal people, done
        camera, scale = search_cameras[k], (search_cameras[k].width / cameras[k].width, search_cameras[k].height / cameras[k].height)
        images = torch.stack([f for _, _, f in batch])
        nonlocal video
        for (index, name, image), dets in zip(batch, detectors[k].detect(images)):
            line = {"frame": index, "source": name, "detections": [d.to_json(scale) for d in dets]}
            jsonl.write(json.dumps(line) + "\n")
            jsonl.flush()
            lines.append(line)
            shown = [d for d in dets if d.score >= args.show_score]  # what the pictures and the recording draw
            if args.save_images or args.save_video:
                picture = draw_detections(image, [d.to_json() for d in shown], camera)
                if args.save_images:
                    (out / "frames").mkdir(exist_ok=True)
                    cv2.imwrite(str(out / "frames" / f"{index:06d}.jpg"), picture)
                if args.save_video:
                    if video is None:
                        video = cv2.VideoWriter(str(out / "detections.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10.0,
                                                (picture.shape[1], picture.shape[0]))
                    video.write(picture)  # every frame has the calibration's size
            if rboxes is not None and Path(name).name in rboxes:
                outlines.append(([d.image_outline(scale) for d in dets], [d.score for d in dets]))
                annotated.append(rboxes[Path(name).name].rboxes)
            boxes = torch.tensor([d.box for d in dets], dtype=torch.float64).reshape(-1, 5)
            scores = torch.tensor([d.score for d in dets], dtype=torch.float64)
            gt = truth[index] if truth is not None else None
            if gt is not None:
                results.append((boxes, scores))
                scored_truth.append(gt)
                result_iou.append(lambda a, b, cam=iou_cameras[k]: box_iou(cam, a, b))
            if logger is not None:
                keep = scores >= args.show_score
                logger.log_detections(index, image, camera, boxes[keep], scores[keep].tolist(), name=name, gt_boxes=gt)
            people += len(dets)
            done += 1
        bar.set_postfix(people=people, failed=len(failed))

    with open(out / "detections.jsonl", "w", encoding="utf-8") as jsonl:
        try:
            pending: dict[int, list] = {}
            for index, (name, frame, k) in enumerate(frames):
                camera = cameras[k]
                problem = frame if isinstance(frame, FrameError) else None
                if problem is None and tuple(frame.shape[-2:]) != (camera.height, camera.width):
                    problem = FrameError(f"{name}: the frame is {frame.shape[-1]}x{frame.shape[-2]} pixels but the "
                                         f"calibration is for {camera.width}x{camera.height}")
                bar.update(1)
                if problem is not None:  # reported on its own line; the other frames go on
                    print(f"error: {problem}", file=sys.stderr)
                    failed.append({"frame": index, "source": name, "error": str(problem)})
                    continue
                if search_cameras[k] is not camera:
                    frame = resize(frame, search_cameras[k])
                pending.setdefault(k, []).append((index, name, frame))
                if len(pending[k]) == args.batch:
                    search(k, pending.pop(k), jsonl)
            for k, batch in pending.items():
                search(k, batch, jsonl)
        except KeyboardInterrupt:
            print(f"\ninterrupted after {done} frame(s)", file=sys.stderr)
            status = 130
        finally:
            bar.close()
            if logger is not None:
                logger.close()
            if video is not None:
                video.release()
    elapsed = time.perf_counter() - start
    metrics = {"frames": done, "failed_frames": failed, "detections": people, "seconds": elapsed,
               "frames_per_s": done / elapsed if elapsed else 0.0, "net_evals_per_frame": sum(d.net_evals for d in detectors) / max(done, 1),
               "checkpoint": str(checkpoint), "refiner": None if refiner is None else str(refiner.path),
               "start_rings": list(detectors[0].env_options["start_rho"]), "input": args.input or f"{args.data}:{args.split}", "device": args.device,
               "batch": args.batch, "rounds": args.rounds, "max_steps": detectors[0].env_options.get("max_steps"),
               "merge_iou": args.merge_iou, "select_threshold": args.select_threshold, "continue_score": args.continue_score,
               "continue_on": args.continue_on, "crop_backend": detectors[0].crop_backend, "mirror": args.mirror,
               "verifier": None if verifier is None else str(verifier.path), "verifier_weight": args.verifier_weight,
               "trigger_bias": args.trigger_bias, "proposals": args.proposals, "grid": None if args.grid is None else dataclasses.asdict(args.grid)}
    if truth is not None and done:
        scored = multi_person_metrics(results, scored_truth, result_iou, iou_threshold=0.5)
        metrics.update(scored)
        print(f"precision {scored['precision']:.3f}  recall {scored['recall']:.3f}  AP50 {scored['ap50']:.3f}  "
              f"({int(scored['true_positives'])} of {int(scored['people'])} people, {int(scored['detections'])} detections)")
    if rboxes is not None:
        if not annotated:
            print(f"error: no frame of {args.input} is named in {args.rbox_annotations}", file=sys.stderr)
            status = status or 1
        else:
            scored = score_against_rboxes(outlines, annotated)
            metrics["rbox"] = {**scored, "annotations": str(args.rbox_annotations)}
            print(f"rotated boxes: precision {scored['precision']:.3f}  recall {scored['recall']:.3f}  AP50 {scored['ap50']:.3f}  "
                  f"matched IoU {scored['matched_iou']:.3f}  ({int(scored['true_positives'])} of {int(scored['people'])} people, "
                  f"{int(scored['detections'])} detections, {len(annotated)} frames)")
    metrics.update(scale=args.scale)
    write_json(out / "detections.coco.json", coco_results(lines))
    write_json(out / "metrics.json", metrics)
    print(f"{done} frame(s), {people} detection(s), {metrics['frames_per_s']:.2f} frames/s; wrote {out}/detections.jsonl"
          + ("" if args.no_record else ", detections.rrd") + ", detections.coco.json, metrics.json")
    if failed:
        print(f"error: {len(failed)} frame(s) could not be searched (listed above and under failed_frames in metrics.json)",
              file=sys.stderr)
        status = status or 1
    if status:
        sys.exit(status)
    return metrics


if __name__ == "__main__":
    main()
