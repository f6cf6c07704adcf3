"""An agent on real overhead-fisheye frames annotated with rotated boxes (CEPDOF-style), scored with AP50.

    python bench/real_dev.py --checkpoint ceiling --frames ../shared/real-dev/cepdof-lunch3

The folder holds ``images/``, ``annotations.json`` (rotated boxes ``[cx, cy, w, h, angle]``,
see :mod:`omnidrl.rbox`) and, as no calibration ships with such data, ``calibration_estimate.json``
with the image circle (``default``: ``cx``, ``cy``, ``r``). The camera is modelled from that circle
(:func:`omnidrl.lenses.image_circle_camera`: ``--lens`` law, ``--fov`` across the circle) at
``--height`` metres, and ``recipes/detect.py`` runs on the frames resized to ``--size`` pixels
with ``--rbox-annotations``; any option not named below goes to ``recipes/detect.py`` as it is
(``--grid-iterations 4``, ``--show-score 0.7``, ...). Prints precision, recall, AP50 and the matched rotated-box IoU, and
with ``--draw N`` writes N frames with the detections (red) and the annotations (green) to the
output folder. Everything it writes goes to ``--out`` (default ``logs/real-dev/<name>``): the frames'
licence may not allow copying them, so nothing here is meant to be committed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--frames", required=True, help="folder with images/, annotations.json, calibration_estimate.json")
    p.add_argument("--lens", default="equidistant", choices=("equidistant", "equisolid", "stereographic"))
    p.add_argument("--fov", type=float, default=180.0, help="degrees spanned by the image circle")
    p.add_argument("--height", type=float, default=2.6, help="camera height above the floor, metres")
    p.add_argument("--size", type=int, default=640, help="search frames resized to this width")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--select-threshold", type=float, default=0.5)
    p.add_argument("--refiner", default="auto", help="recipes/detect.py's --refiner (a refiner file, a shipped one's name, "
                   "'auto' or 'none')")
    p.add_argument("--accept-timeouts", type=float, default=None, metavar="P", help="recipes/detect.py's --accept-timeouts")
    p.add_argument("--max-steps", type=int, default=None, help="recipes/detect.py's --max-steps (default: its own)")
    p.add_argument("--retry-timeouts", action="store_true", help="recipes/detect.py's --retry-timeouts")
    p.add_argument("--mirror", action="store_true", help="recipes/detect.py's --mirror")
    # left out, these are recipes/detect.py's defaults (a shipped agent's own settings where it has them)
    p.add_argument("--verifier", default=None, help="recipes/detect.py's --verifier")
    p.add_argument("--verifier-weight", type=float, default=None, help="recipes/detect.py's --verifier-weight")
    p.add_argument("--continue-on", choices=("own", "score"), default=None, help="recipes/detect.py's --continue-on")
    p.add_argument("--proposals", choices=("agent", "grid", "both"), default=None, help="recipes/detect.py's --proposals")
    p.add_argument("--start-rings", nargs="+", default=None, metavar="RHO", help="recipes/detect.py's --start-rings")
    p.add_argument("--draw", type=int, default=3, help="frames to draw with detections and annotations")
    p.add_argument("--out", default=None)
    p.add_argument("--threads", type=int, default=1)
    args, passed = p.parse_known_args(argv)  # the options not named here go to recipes/detect.py as they are

    import cv2

    from omnidrl.io import decode_image
    from omnidrl.lenses import image_circle_camera
    from omnidrl.ocam import save_ocam_calibration
    from omnidrl.rbox import load_rbox_annotations, rbox_corners

    root = Path(args.frames)
    try:
        circle = json.loads((root / "calibration_estimate.json").read_text())["default"]
        images = load_rbox_annotations(root / "annotations.json")
    except (OSError, KeyError, ValueError) as exc:
        sys.exit(f"error: {root}: {exc}")
    width, height = images[0].width, images[0].height
    camera = image_circle_camera((circle["cx"], circle["cy"]), circle["r"], args.fov, args.lens, (width, height), args.height)
    out = Path(args.out or REPO / "logs" / "real-dev" / root.name)
    out.mkdir(parents=True, exist_ok=True)
    calibration = out / "calib_results.txt"
    save_ocam_calibration(calibration, camera)

    sys.path.insert(0, str(REPO / "recipes"))
    import detect

    metrics = detect.main(["--checkpoint", args.checkpoint, "--input", str(root / "images"), "--calibration", str(calibration),
                           "--scale", str(args.size / width), "--rbox-annotations", str(root / "annotations.json"),
                           "--out", str(out / "detect"), "--overwrite", "--rounds", str(args.rounds),
                           "--select-threshold", str(args.select_threshold), "--refiner", args.refiner, "--no-record", "--no-progress",
                           "--threads", str(args.threads),
                           *(["--accept-timeouts", str(args.accept_timeouts)] if args.accept_timeouts is not None else []),
                           *(["--max-steps", str(args.max_steps)] if args.max_steps is not None else []),
                           *(["--start-rings", *args.start_rings] if args.start_rings else []),
                           *(["--retry-timeouts"] if args.retry_timeouts else []), *(["--mirror"] if args.mirror else []),
                           *(["--verifier", args.verifier] if args.verifier else []),
                           *(["--verifier-weight", str(args.verifier_weight)] if args.verifier_weight is not None else []),
                           *(["--continue-on", args.continue_on] if args.continue_on else []),
                           *(["--proposals", args.proposals] if args.proposals else []), *passed])
    r = metrics["rbox"]
    print(f"{root.name}: {int(r['images'])} frames, {int(r['people'])} people: precision {r['precision']:.3f}, recall "
          f"{r['recall']:.3f}, AP50 {r['ap50']:.3f}, matched rotated-box IoU {r['matched_iou']:.3f} "
          f"({int(r['detections'])} detections; camera {args.lens} {args.fov:.0f} deg at {args.height} m)")
    lines = [json.loads(x) for x in (out / "detect" / "detections.jsonl").read_text().splitlines()]
    by_name = {a.file_name: a for a in images}
    for line in lines[: args.draw]:
        name = Path(line["source"]).name
        frame = decode_image(Path(line["source"]).read_bytes(), line["source"]).permute(1, 2, 0).numpy()[..., ::-1].copy()
        for rb in by_name[name].rboxes if name in by_name else []:
            cv2.polylines(frame, [np.round(rbox_corners(rb)).astype(np.int32)], True, (40, 200, 40), 5, cv2.LINE_AA)
        for d in line["detections"]:
            cv2.polylines(frame, [np.round(np.asarray(d["outline"])).astype(np.int32)], True, (40, 40, 230), 5, cv2.LINE_AA)
            x, y = np.asarray(d["outline"]).mean(0)
            cv2.putText(frame, f"{d['score']:.2f}", (int(x), int(y)), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (40, 40, 230), 3)
        small = cv2.resize(frame, (1024, int(1024 * frame.shape[0] / frame.shape[1])), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(out / f"{Path(name).stem}-detections.png"), small)
    summary = {**r, "accept_timeouts": args.accept_timeouts, "max_steps": args.max_steps, "start_rings": args.start_rings,
               "retry_timeouts": args.retry_timeouts, "mirror": args.mirror, "lens": args.lens, "fov": args.fov,
               "height": args.height, "size": args.size, "rounds": args.rounds,
               "checkpoint": args.checkpoint, "refiner": metrics.get("refiner"), "verifier": metrics.get("verifier"),
               "verifier_weight": metrics.get("verifier_weight"), "proposals": metrics.get("proposals")}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
