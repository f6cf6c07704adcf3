"""Render a synthetic omnidirectional pedestrian dataset into a folder (omnidrl dataset format, v1).

    python recipes/make_dataset.py --out data/synth --num-images 921 --seed 0
    python recipes/make_dataset.py --out data/crowd --num-images 300 --seed 1 --people 0 4 \\
        --xi 0.8 1.0 --camera-height 1.1 1.6          # two numbers: drawn from that range

Calibration options take one number (used as is) or two (a range the dataset's single
camera is drawn from, with the seed). The result loads with ``omnidrl.data.dataset.load_dataset``.
"""

from __future__ import annotations

import argparse
import sys

from omnidrl.data.dataset import build_synthetic, sample_camera


def value_or_range(values: list[float]) -> float | tuple[float, float]:
    return values[0] if len(values) == 1 else (values[0], values[1])


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="output folder (must not hold a dataset unless --overwrite)")
    p.add_argument("--num-images", type=int, required=True)
    p.add_argument("--seed", type=int, required=True, help="seeds the images, the split and the calibration draw")
    p.add_argument("--people", type=int, nargs=2, default=(1, 1), metavar=("MIN", "MAX"), help="people per image")
    p.add_argument("--image-size", type=int, default=640, help="square image side in pixels")
    p.add_argument("--test-fraction", type=float, default=0.3)
    p.add_argument("--val-fraction", type=float, default=0.0)
    p.add_argument("--image-format", choices=("png", "jpg"), default="png")
    p.add_argument("--room-style", default=None, help="one room style for every image (default: the renderer's mix)")
    p.add_argument("--name", default=None, help="dataset name stored in annotations.json (default: the folder name)")
    p.add_argument("--overwrite", action="store_true")
    calib = p.add_argument_group("calibration (one value, or LOW HIGH to draw from a range)")
    for flag, default, unit in (
        ("--xi", [0.9], "mirror parameter"),
        ("--focal", None, "pixels, default: the renderer's"),
        ("--camera-height", [1.3], "metres above the floor"),
        ("--k1", [0.0], "radial distortion"),
        ("--k2", [0.0], "radial distortion"),
        ("--p1", [0.0], "tangential distortion"),
        ("--p2", [0.0], "tangential distortion"),
    ):
        calib.add_argument(flag, type=float, nargs="+", default=default, metavar="V", help=unit)
    args = p.parse_args(argv)
    for name in ("xi", "focal", "camera_height", "k1", "k2", "p1", "p2"):
        values = getattr(args, name)
        if values is not None and len(values) > 2:
            p.error(f"--{name.replace('_', '-')} takes one value or a LOW HIGH range, got {len(values)} values")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    try:
        dataset = render(args)
    except (ValueError, FileExistsError) as exc:  # bad settings or an existing dataset: one message, no traceback
        sys.exit(f"error: {exc}")
    print(dataset)


def render(args: argparse.Namespace):
    camera = sample_camera(
        args.image_size,
        args.seed,
        xi=value_or_range(args.xi),
        focal=None if args.focal is None else value_or_range(args.focal),
        height=value_or_range(args.camera_height),
        k1=value_or_range(args.k1),
        k2=value_or_range(args.k2),
        p1=value_or_range(args.p1),
        p2=value_or_range(args.p2),
    )
    overrides = {} if args.room_style is None else {"room_style": args.room_style}
    dataset = build_synthetic(
        args.out,
        args.num_images,
        args.seed,
        image_size=args.image_size,
        num_people=tuple(args.people),
        camera=camera,
        test_fraction=args.test_fraction,
        val_fraction=args.val_fraction,
        image_format=args.image_format,
        name=args.name,
        overwrite=args.overwrite,
        progress=True,
        **overrides,
    )
    return dataset


if __name__ == "__main__":
    main()
