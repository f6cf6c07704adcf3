"""Render a synthetic omnidirectional pedestrian dataset into a folder (omnidrl dataset format, v1).

    python recipes/make_dataset.py --out data/synth --num-images 921 --seed 0
    python recipes/make_dataset.py --out data/crowd --num-images 300 --seed 1 --people 0 4 \\
        --xi 0.8 1.0 --camera-height 1.1 1.6          # two numbers: drawn from that range
    python recipes/make_dataset.py --out data/dr --num-images 2000 --seed 2 --people 1 4 --randomise
    python recipes/make_dataset.py --out data/ceiling --num-images 1000 --seed 3 --people 1 8 --image-size 512 \\
        --camera fisheye --lens equidistant equisolid stereographic --fov 180 200 --camera-height 2.2 3.5 --randomise

Calibration options take one number (used as is) or two (a range the dataset's single
camera is drawn from, with the seed). ``--camera catadioptric`` (the default) is the
robot's mirror camera (``--xi``, ``--focal``, ``--k1`` ...); ``--camera fisheye`` a fisheye on
the ceiling looking straight down, built from its image circle (``--lens``, ``--fov``,
``--circle-radius``, ``--circle-shift``). ``--randomise`` renders with every variety option
on (``RenderConfig.randomised``). The result loads with ``omnidrl.data.dataset.load_dataset``.
"""

from __future__ import annotations

import argparse
import sys

from omnidrl.data.dataset import build_synthetic, sample_camera, sample_fisheye_camera
from omnidrl.data.render import ceiling_fields
from omnidrl.lenses import LENS_LAWS

CATADIOPTRIC = {"xi": [0.9], "focal": None, "camera_height": [1.3], "k1": [0.0], "k2": [0.0], "p1": [0.0], "p2": [0.0]}
FISHEYE = {"lens": ["equidistant"], "fov": [180.0, 200.0], "camera_height": [2.2, 3.5], "circle_radius": [0.95, 1.0],
           "circle_shift": [-0.01, 0.01]}
RANGES = ("xi", "focal", "camera_height", "k1", "k2", "p1", "p2", "fov", "circle_radius", "circle_shift", "person_rho")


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
    p.add_argument("--randomise", action="store_true", help="every variety option on (RenderConfig.randomised)")
    p.add_argument("--person-rho", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="people's distance from the camera axis, metres (default: the renderer's; 0.5 5 for --camera fisheye)")
    p.add_argument("--name", default=None, help="dataset name stored in annotations.json (default: the folder name)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--camera", choices=("catadioptric", "fisheye"), default="catadioptric",
                   help="the robot's catadioptric camera, or a fisheye on the ceiling looking down")
    calib = p.add_argument_group("calibration (one value, or LOW HIGH to draw from a range)")
    for flag, unit in (
        ("--xi", "catadioptric: mirror parameter (default 0.9)"),
        ("--focal", "catadioptric: pixels (default: the renderer's)"),
        ("--camera-height", "metres above the floor (default 1.3; fisheye 2.2 3.5)"),
        ("--k1", "catadioptric: radial distortion"),
        ("--k2", "catadioptric: radial distortion"),
        ("--p1", "catadioptric: tangential distortion"),
        ("--p2", "catadioptric: tangential distortion"),
        ("--fov", "fisheye: degrees the image circle spans (default 180 200)"),
        ("--circle-radius", "fisheye: circle radius over half the image side (default 0.95 1)"),
        ("--circle-shift", "fisheye: circle centre offset over the image side (default -0.01 0.01)"),
    ):
        calib.add_argument(flag, type=float, nargs="+", default=None, metavar="V", help=unit)
    calib.add_argument("--lens", nargs="+", choices=LENS_LAWS, default=None,
                       help="fisheye: lens law, or several to draw one from (default equidistant)")
    args = p.parse_args(argv)
    for name in RANGES:
        values = getattr(args, name)
        if values is not None and len(values) > 2:
            p.error(f"--{name.replace('_', '-')} takes one value or a LOW HIGH range, got {len(values)} values")
    own, other = (FISHEYE, CATADIOPTRIC) if args.camera == "fisheye" else (CATADIOPTRIC, FISHEYE)
    foreign = [n for n in other if n not in own and getattr(args, n) is not None]
    if foreign:
        p.error(f"--camera {args.camera} does not take --{foreign[0].replace('_', '-')}")
    for name, default in own.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    return args


def render(args: argparse.Namespace):
    overrides, meta = {}, {}
    if args.camera == "fisheye":
        camera, drawn = sample_fisheye_camera(
            args.image_size, args.seed, lens=args.lens, fov=value_or_range(args.fov),
            height=value_or_range(args.camera_height), radius=value_or_range(args.circle_radius), shift=value_or_range(args.circle_shift),
        )
        overrides.update(ceiling_fields(drawn["height"], drawn["fov_deg"]), person_rho=(0.5, 5.0))
        meta["camera"] = drawn
    else:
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
    if args.room_style is not None:
        overrides["room_style"] = args.room_style
    if args.person_rho is not None:
        overrides["person_rho"] = tuple(args.person_rho)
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
        meta=meta,
        overwrite=args.overwrite,
        progress=True,
        randomise=args.randomise,
        **overrides,
    )
    return dataset


def main(argv=None) -> None:
    args = parse_args(argv)
    try:
        dataset = render(args)
    except (ValueError, FileExistsError) as exc:  # bad settings or an existing dataset: one message, no traceback
        sys.exit(f"error: {exc}")
    print(dataset)


if __name__ == "__main__":
    main()
