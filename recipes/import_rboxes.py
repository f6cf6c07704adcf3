"""Turn frames annotated with rotated boxes (CEPDOF, HABBOF, MW-R, WEPDTOF) into an OmniDRL dataset.

    python recipes/import_rboxes.py --images FRAMES/images --annotations FRAMES/annotations.json \\
        --circle 1022.5 1024 1027.9 --fov 180 --lens equidistant --height 2.6 --size 640 --out data/my-frames
    python recipes/import_rboxes.py --images FRAMES/images --annotations FRAMES/annotations.json \\
        --calibration calib_results.txt --size 640 --out data/my-frames

Each annotated person's rotated rectangle ``[cx, cy, w, h, angle]`` is given the world box
``(ρ, β, z, w, h)`` standing on the floor whose distorted image outline overlaps it best
(:func:`omnidrl.rbox.fit_world_box`); each person is tagged with that IoU. The camera is the
frames' calibration (``--calibration``, full-size pixels) or, as such datasets ship none, one
modelled from the image circle (``--circle`` centre and radius, or ``--circle-json`` with a
``default`` entry ``{"cx", "cy", "r"}``; ``--fov``, ``--lens``, ``--height``). Frames are resized
to ``--size`` pixels across (the calibration and the rectangles alike) and written as PNG.

The dataset then works wherever a recipe takes ``--data``: e.g.
``python recipes/evaluate.py --checkpoint ceiling --data data/my-frames --split test`` scores an
agent's search of the real frames with the paper's protocol. An ``--out`` holding a dataset is
refused unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from omnidrl.lenses import LENS_LAWS


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--images", required=True, help="folder holding the annotated frames")
    p.add_argument("--annotations", required=True, help="COCO-like JSON with rotated boxes (omnidrl.rbox)")
    p.add_argument("--out", required=True, help="the dataset folder to write")
    camera = p.add_mutually_exclusive_group(required=True)
    camera.add_argument("--calibration", help="the frames' calibration file (calib_results.txt or calibration.yaml)")
    camera.add_argument("--circle", type=float, nargs=3, metavar=("CX", "CY", "R"), help="image circle, pixels")
    camera.add_argument("--circle-json", help="JSON with the image circle under 'default': {cx, cy, r}")
    p.add_argument("--fov", type=float, default=180.0, help="degrees the image circle spans (with --circle)")
    p.add_argument("--lens", choices=LENS_LAWS, default="equidistant", help="lens law (with --circle)")
    p.add_argument("--height", type=float, default=2.6, help="camera height above the floor, metres (with --circle)")
    p.add_argument("--size", type=int, default=640, help="frames resized to this many pixels across")
    p.add_argument("--split", choices=("train", "val", "test"), default="test")
    p.add_argument("--min-iou", type=float, default=0.0, help="leave out people whose best world box overlaps less")
    p.add_argument("--name", default=None)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.size < 16:
        p.error(f"--size must be at least 16 pixels, got {args.size}")
    if not 0.0 <= args.min_iou <= 1.0:
        p.error(f"--min-iou must be in [0, 1], got {args.min_iou}")
    return args


def main(argv=None):
    args = parse_args(argv)

    from omnidrl.lenses import image_circle_camera
    from omnidrl.ocam import load_camera
    from omnidrl.rbox import RBoxError, import_rbox_dataset, load_rbox_annotations

    try:
        frames = load_rbox_annotations(args.annotations)
        if not frames:
            raise RBoxError(f"{args.annotations}: no images")
        width, height = frames[0].width, frames[0].height
        if args.calibration:
            camera = load_camera(args.calibration)
        else:
            if args.circle_json:
                try:
                    c = json.loads(Path(args.circle_json).read_text())["default"]
                    circle = (float(c["cx"]), float(c["cy"]), float(c["r"]))
                except (OSError, ValueError, KeyError, TypeError) as exc:
                    raise ValueError(f"{args.circle_json}: expected {{'default': {{'cx', 'cy', 'r'}}}} ({exc!r})") from None
            else:
                circle = tuple(args.circle)
            camera = image_circle_camera(circle[:2], circle[2], args.fov, args.lens, (width, height), args.height)
        dataset = import_rbox_dataset(args.out, args.images, args.annotations, camera, scale=args.size / camera.width,
                                      split=args.split, min_iou=args.min_iou, name=args.name, overwrite=args.overwrite,
                                      progress=not args.no_progress)
    except (OSError, ValueError) as exc:
        sys.exit(f"error: {exc}")
    fit = dataset.meta.get("rbox_import", {}) if isinstance(dataset.meta, dict) else {}
    print(f"{args.out}: {len(dataset.records)} frames, {fit.get('people')} people, world boxes fitted with mean IoU "
          f"{fit.get('mean_fit_iou', float('nan')):.3f}")
    return dataset


if __name__ == "__main__":
    main()
