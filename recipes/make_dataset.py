"""Render a synthetic omnidirectional pedestrian dataset into a folder (omnidrl dataset format).

    python recipes/make_dataset.py --out data/synth --num-images 921 --seed 0
    python recipes/make_dataset.py --out data/crowd --num-images 300 --seed 1 --people 0 4 \\
        --xi 0.8 1.0 --camera-height 1.1 1.6          # two numbers: drawn from that range
    python recipes/make_dataset.py --out data/dr --num-images 2000 --seed 2 --people 1 4 --randomise
    python recipes/make_dataset.py --out data/ceiling --num-images 1000 --seed 3 --people 1 8 --image-size 512 \\
        --camera fisheye --lens equidistant equisolid stereographic --fov 180 200 --camera-height 2.2 3.5 --randomise
    python recipes/make_dataset.py --out data/ceilings --num-images 1000 --seed 4 --people 1 8 --image-size 512 \
        --camera fisheye --lens equidistant equisolid --camera-pool 8 --randomise   # 8 cameras, one per image

Calibration options take one number (used as is) or two (a range the dataset's camera is
drawn from, with the seed); ``--camera-pool K`` draws K cameras from those ranges and
renders each image with one of them (a format-2 dataset, a camera per image).
``--camera catadioptric`` (the default) is the robot's mirror camera (``--xi``, ``--focal``,
``--k1`` ...); ``--camera fisheye`` a fisheye on the ceiling looking straight down, built
from its image circle (``--lens``, ``--fov``, ``--circle-radius``, ``--circle-shift``).
``--randomise`` renders with every variety option on (``RenderConfig.randomised``).

The build goes to the hidden folder ``.<out>.partial`` beside ``--out`` and is renamed into
place when complete. A second run with the same arguments has nothing to do, or resumes an
interrupted build; an ``--out`` holding another dataset, or a build of other arguments in
progress or interrupted, is refused (``--overwrite`` replaces a dataset, or discards an
interrupted build). The result loads with ``omnidrl.data.dataset.load_dataset``.
"""

from __future__ import annotations

import argparse
import sys

from omnidrl.data.dataset import build_synthetic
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
    p.add_argument("--camera-pool", type=int, default=0, metavar="K",
                   help="draw K cameras from the calibration ranges, each image rendered with one of them (0: one camera)")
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
    if args.camera_pool < 0:
        p.error(f"--camera-pool must be >= 0, got {args.camera_pool}")
    return args


def render(args: argparse.Namespace):
    overrides = {}
    if args.camera == "fisheye":
        params = dict(lens=args.lens, fov=value_or_range(args.fov), height=value_or_range(args.camera_height),
                      radius=value_or_range(args.circle_radius), shift=value_or_range(args.circle_shift))
        overrides["person_rho"] = (0.5, 5.0)
    else:
        params = dict(xi=value_or_range(args.xi), focal=None if args.focal is None else value_or_range(args.focal),
                      height=value_or_range(args.camera_height), k1=value_or_range(args.k1), k2=value_or_range(args.k2),
                      p1=value_or_range(args.p1), p2=value_or_range(args.p2))
    if args.room_style is not None:
        overrides["room_style"] = args.room_style
    if args.person_rho is not None:
        overrides["person_rho"] = tuple(args.person_rho)
    return build_synthetic(
        args.out,
        args.num_images,
        args.seed,
        image_size=args.image_size,
        num_people=tuple(args.people),
        camera=args.camera,
        camera_params=params,
        camera_pool=args.camera_pool,
        test_fraction=args.test_fraction,
        val_fraction=args.val_fraction,
        image_format=args.image_format,
        name=args.name,
        overwrite=args.overwrite,
        progress=True,
        randomise=args.randomise,
        **overrides,
    )


def main(argv=None) -> None:
    args = parse_args(argv)
    try:
        dataset = render(args)
    except (ValueError, FileExistsError) as exc:  # bad settings, another dataset or build there: one message, no traceback
        sys.exit(f"error: {exc}")
    except KeyboardInterrupt:
        sys.exit(f"interrupted: run the same command again to resume the build of {args.out}")
    print(dataset)


if __name__ == "__main__":
    main()
